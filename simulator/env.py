"""The urban search task as a PettingZoo ParallelEnv, for a team of K seekers and M observers.

Agents (``SimConfig.agent_names``): the seekers uav1 .. uavK (low, actuated: normalised forward speed and yaw
rate), then the observers uav(K+1) .. uav(K+M) (hovering, empty action). The default team, one of each, is uav1
and uav2, the task as it always was. Messages between them are the learning framework's business, not the env's.
Rewards are the team reward, the same for every agent (``SimConfig.reward_split = "own"``: each seeker its own, the
team's in every info's "team_reward"). Success when any seeker comes within the success radius of
the person; failure when the closest is beyond the failure radius or any seeker touches an obstacle or another
seeker (collision ``uav``). The step reward pays the approach of the seekers' mean distance to the person
(``SimConfig.progress_distance``; one seeker: its own). Episode logic lives in
`rewards.py`, physics in `world.py`, images in `cameras.py`; this module only wires them to the PettingZoo API.

Observations (channels first; stacks are ordered oldest first, newest last):
- observation="camera": a seeker {"image": (3, H, W) uint8 grayscale front frames t-2, t-1, t; "state":
  (36 + 2 (K - 1),) float32 states t-2, t-1, t, then the other seekers' x, y relative to it at t
  (``SimConfig.seekers_see_seekers``; off or K = 1: (36,))}, an observer {"image": (3, H, W) uint8 RGB view
  down, image up = world +y}, of its own part of the area when there are several (``SimConfig.observer_views``).
- observation="ground_truth" (nothing is rendered): a seeker the same "state" vector alone; an observer
  (2 + 2K,) float32 = person x, y and every seeker's x, y in the world frame, metres, not normalised (the
  intersection spans about +-12 m); with several observers the person's x, y are zeros for an observer whose
  view does not hold the person (one observer is told it wherever it is, as UAV 2 always was).
The 12-dim state is [x, y, z (m, world), vx, vy, vz (m/s, world), roll, pitch,
yaw (rad), p, q, r (rad/s, body axes)]. At reset the stacks hold three copies
of the first frame/state.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from protocol.layout import IMAGE, STATE
from simulator.config import SimConfig, drawn_city
from simulator.rewards import Outcome, agent_rewards, judge, team_reward
from simulator.scene import Footprint
from simulator.world import World

STACK = 3
STATE_DIM = 12
AGENTS = SimConfig().agent_names
"""The default team's agents: ("uav1", "uav2"), one seeker and one observer."""
PERSON_CLEARANCE_M = 0.5


class UrbanSearchEnv(ParallelEnv):
    metadata = {"name": "urban_search_v0", "render_modes": ["rgb_array"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.render_mode = self.config.render_mode
        self.possible_agents = list(self.config.agent_names)
        self.seekers = list(self.config.seeker_names)
        self.observers = list(self.config.observer_names)
        self.agents: list[str] = []
        self.world = World(self.config)
        self._cameras: Any = None  # simulator.cameras.Cameras, created on first render
        self._rng = np.random.default_rng(self.config.seed)
        c = self.config
        self._sees_seekers = c.seekers_see_seekers and c.seekers > 1
        self._observation_spaces = self._make_observation_spaces()
        self._action_spaces = {
            **{a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.seekers},
            **{a: spaces.Box(-1.0, 1.0, shape=(0,), dtype=np.float32) for a in self.observers},
        }
        k, m = len(self.seekers), len(self.observers)
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(k * STATE_DIM + 2 + 3 * m + 1,), dtype=np.float32)
        self._states = np.zeros((k, STACK, STATE_DIM), dtype=np.float32)
        self._frames = np.zeros((k, STACK, c.front_height, c.front_width), dtype=np.uint8)
        self._tops = [np.zeros((3, c.top_height, c.top_width), dtype=np.uint8) for _ in self.observers]
        self._step = 0
        self._distance = 0.0
        self._progress = 0.0  # the distance whose approach the step reward pays (progress_distance)
        self._distances: list[float] = []  # each seeker's, in team order (reward_split = "own" pays its own)

    # -- spaces -----------------------------------------------------------------------
    def _make_observation_spaces(self) -> dict[str, spaces.Space]:
        c = self.config
        k = c.seekers

        others = 2 * (k - 1) if self._sees_seekers else 0

        def state() -> spaces.Box:
            return spaces.Box(-np.inf, np.inf, shape=(STACK * STATE_DIM + others,), dtype=np.float32)

        if c.observation == "ground_truth":
            return {**{a: state() for a in c.seeker_names},
                    **{a: spaces.Box(-np.inf, np.inf, shape=(2 + 2 * k,), dtype=np.float32)
                       for a in c.observer_names}}
        return {
            **{a: spaces.Dict({
                IMAGE: spaces.Box(0, 255, shape=(STACK, c.front_height, c.front_width), dtype=np.uint8),
                STATE: state(),
            }) for a in c.seeker_names},
            **{a: spaces.Dict({
                IMAGE: spaces.Box(0, 255, shape=(3, c.top_height, c.top_width), dtype=np.uint8),
            }) for a in c.observer_names},
        }

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    @property
    def layout_seed(self) -> int:
        """The city of the current episode (``config.layout_seed`` unless ``random_cities`` drew another)."""
        return self.world.layout_seed

    @property
    def has_cameras(self) -> bool:
        """Whether this env holds cameras (and their GL context) now: made on the first render or camera
        observation, released by ``close``."""
        return self._cameras is not None

    @property
    def cameras(self) -> Any:
        if self._cameras is None:
            from simulator.cameras import Cameras  # only envs that render need a GL context

            self._cameras = Cameras(self.world)
        return self._cameras

    # -- episode ----------------------------------------------------------------------
    def reset(self, seed: int | None = None,
              options: dict | None = None) -> tuple[dict[str, Any], dict[str, dict]]:
        """Start an episode. `options` may pin the start (tests, demos): "person_xy",
        "person_yaw", "uav_xy", "uav_yaw" (metres, rad; "uav_xy" (2,) and a number "uav_yaw" pin UAV 1, a (K, 2)
        array and K numbers every seeker); the rest is drawn as usual. Under
        ``random_cities`` the episode's city is ``drawn_city(seed)`` (without a seed: drawn from the
        episode generator), repainted before the start is drawn on its roads; option "city" (a layout seed,
        an evaluation city included) shows that city instead, as an env built for it alone does (its buildings
        in the fixed city's light: what ``l2c eval --sim-layout-seed N`` shows), so one env evaluates many."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        if "city" in options:
            city = options["city"]
            if not self.config.random_cities:
                raise ValueError(f"reset option city={city!r}: this env shows only its own city "
                                 f"{self.config.layout_seed}; build it with random_cities to choose one per episode")
            if not isinstance(city, (int, np.integer)) or isinstance(city, bool) or city < 0:
                raise ValueError(f"reset option city={city!r}: must be a non-negative layout seed")
            self.world.set_city(int(city), visuals=False)
        elif self.config.random_cities:
            self.world.set_city(drawn_city(seed if seed is not None else int(self._rng.integers(2**62))))
        person_xy, uav_xy = self._sample_start()
        person_yaw = float(self._rng.uniform(-math.pi, math.pi))
        uav_yaw = [float(self._rng.uniform(-math.pi, math.pi)) for _ in self.seekers]
        person_xy = np.asarray(options.get("person_xy", person_xy), dtype=np.float64)
        person_yaw = float(options.get("person_yaw", person_yaw))
        if "uav_xy" in options:
            pinned = np.asarray(options["uav_xy"], dtype=np.float64)
            uav_xy[: len(pinned.reshape(-1, 2))] = pinned.reshape(-1, 2)
        if "uav_yaw" in options:
            pinned_yaw = [float(y) for y in np.atleast_1d(np.asarray(options["uav_yaw"], dtype=np.float64))]
            uav_yaw[: len(pinned_yaw)] = pinned_yaw
        self.world.reset(uav_xy, uav_yaw, person_xy, person_yaw)
        self.agents = list(self.possible_agents)
        self._step = 0
        self._set_distances()
        for i in range(len(self.seekers)):
            self._states[i] = self.world.uav_state(i).vector()
        if self.config.observation == "camera":
            for i in range(len(self.seekers)):
                self._frames[i] = self.cameras.front_gray(i)
            self._tops = [self._render_top(j) for j in range(len(self.observers))]
        info = self._info(Outcome(False, False, False, None), None)
        return self._observations(), {agent: dict(info) for agent in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            return {}, {}, {}, {}, {}
        collision = self.world.step_team([self._command(actions.get(a)) for a in self.seekers])
        self._step += 1
        previous, previous_each = self._progress, self._distances
        self._set_distances()
        outcome = judge(self.config, self._distance, collision, self._step)
        reward = team_reward(self.config, previous, self._progress, outcome)
        if self.config.reward_split == "own":
            own = agent_rewards(self.config, previous_each, self._distances, outcome,
                                set(self.world.touching_seekers), reward, len(self.observers))
            rewards = dict(zip(self.possible_agents, own, strict=True))
        else:
            rewards = dict.fromkeys(self.possible_agents, reward)

        self._states[:, :-1] = self._states[:, 1:]
        for i in range(len(self.seekers)):
            self._states[i, -1] = self.world.uav_state(i).vector()
        if self.config.observation == "camera":
            self._frames[:, :-1] = self._frames[:, 1:]
            for i in range(len(self.seekers)):
                self._frames[i, -1] = self.cameras.front_gray(i)
            self._tops = [self._render_top(j) for j in range(len(self.observers))]

        agents = self.agents
        observations = self._observations()
        info = self._info(outcome, collision)
        if self.config.reward_split == "own":
            info["team_reward"] = reward
        rewards = {agent: rewards[agent] for agent in agents}
        terminations = {agent: outcome.terminated for agent in agents}
        truncations = {agent: outcome.truncated for agent in agents}
        infos = {agent: dict(info) for agent in agents}
        if outcome.terminated or outcome.truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _set_distances(self) -> None:
        """The team distance (the closest seeker's, for success and failure) and the one the reward pays."""
        distances = self.world.distances()
        self._distances = distances
        self._distance = min(distances)
        mean = self.config.progress_distance == "mean"
        self._progress = sum(distances) / len(distances) if mean else self._distance

    def _command(self, action: np.ndarray | None) -> tuple[float, float]:
        """Scale a seeker's normalised action; a missing or non-finite one means hover."""
        if action is None:
            return 0.0, 0.0
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            return 0.0, 0.0
        a = np.clip(a, -1.0, 1.0)
        return float(a[0]) * self.config.max_speed_mps, float(a[1]) * self.config.max_yaw_rate_rad_s

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Person and the seekers (K, 2) uniformly on the road cross, clear of obstacles, each seeker away from the
        person and from the seekers drawn before it (twice the obstacle clearance)."""
        c = self.config
        footprints = self.world.scene.footprints  # this episode's city's
        person = self._sample_on_roads(footprints, PERSON_CLEARANCE_M)
        seekers: list[np.ndarray] = []
        for _ in self.seekers:
            for _ in range(10_000):
                uav = self._sample_on_roads(footprints, c.spawn_clearance_m)
                if np.hypot(*(uav - person)) >= c.min_start_distance_m and all(
                        np.hypot(*(uav - other)) >= 2 * c.spawn_clearance_m for other in seekers):
                    seekers.append(uav)
                    break
            else:
                raise RuntimeError(f"could not place seeker {len(seekers) + 1} away from the person and the other "
                                   "seekers; check the layout")
        return person, np.array(seekers)

    def _sample_on_roads(self, footprints: list[Footprint], clearance: float) -> np.ndarray:
        c = self.config
        arm, half = c.spawn_arm_length_m, c.road_half_width_m - clearance
        for _ in range(10_000):
            # Uniform on the union of the two road rectangles: draw from either with
            # equal odds and drop the second rectangle's share of the shared square.
            along, across = self._rng.uniform(-arm, arm), self._rng.uniform(-half, half)
            if self._rng.integers(2):
                x, y = along, across
            elif abs(along) > half:
                x, y = across, along
            else:
                continue
            if all(fp.distance_to(x, y) >= clearance for fp in footprints):
                return np.array([x, y])
        raise RuntimeError("no free start position on the roads; check the layout")

    # -- observations -----------------------------------------------------------------
    def _render_top(self, observer: int) -> np.ndarray:
        # A fresh channels-first array each step: observations never alias buffers.
        return np.ascontiguousarray(self.cameras.top_rgb(observer).transpose(2, 0, 1))

    def person_in_view(self, observer: int) -> bool:
        """Whether the person stands inside observer ``observer``'s view (``SimConfig.observer_views``)."""
        x, y, half = self.config.observer_views()[observer]
        px, py = self.world.person_xy
        return abs(px - x) <= half and abs(py - y) <= half

    def _observations(self) -> dict[str, Any]:
        if self.config.observation == "ground_truth":
            person = self.world.person_xy
            seekers = [float(v) for i in range(len(self.seekers)) for v in self.world.uav_xy(i)]
            told = len(self.observers) == 1  # one observer is told where the person is, wherever it is
            return {
                **{a: self._seeker_state(i) for i, a in enumerate(self.seekers)},
                **{a: np.array([*(person if told or self.person_in_view(j) else (0.0, 0.0)), *seekers],
                               dtype=np.float32) for j, a in enumerate(self.observers)},
            }
        return {
            **{a: {IMAGE: self._frames[i].copy(), STATE: self._seeker_state(i)}
               for i, a in enumerate(self.seekers)},
            **{a: {IMAGE: self._tops[j]} for j, a in enumerate(self.observers)},
        }

    def _seeker_state(self, i: int) -> np.ndarray:
        """Seeker ``i``'s state vector: its stacked states, then (``seekers_see_seekers``, K > 1) the others' x, y
        relative to it at the newest step."""
        stacked = self._states[i].reshape(-1)
        if not self._sees_seekers:
            return stacked.copy()
        here = self._states[i, -1, :2]
        others = [self._states[j, -1, :2] - here for j in range(len(self.seekers)) if j != i]
        return np.concatenate([stacked, *others]).astype(np.float32)

    def _info(self, outcome: Outcome, collision: str | None) -> dict[str, Any]:
        return {"distance": self._distance, "success": outcome.success, "collision": collision,
                "reason": outcome.reason, "step": self._step}

    def state(self) -> np.ndarray:
        """Centralised view: every seeker's 12-dim state, person x y, every observer's x y z, elapsed fraction
        (one of each: UAV 1's state, person, UAV 2, elapsed)."""
        return np.concatenate([
            *(self.world.uav_state(i).vector() for i in range(len(self.seekers))),
            self.world.person_xy,
            *(self.world.data.body(a).xpos for a in self.observers),
            [self._step / self.config.max_episode_steps],
        ]).astype(np.float32)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='rgb_array'")
            return None
        return self.cameras.third_person()

    def close(self) -> None:
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None


def parallel_env(config: SimConfig | None = None, **kwargs: Any) -> UrbanSearchEnv:
    """PettingZoo entry point: keyword arguments are SimConfig fields (overriding `config`'s)."""
    if config is not None and kwargs:
        config = dataclasses.replace(config, **kwargs)
    return UrbanSearchEnv(config or SimConfig(**kwargs))
