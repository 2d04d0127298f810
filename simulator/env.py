"""The urban search task as a PettingZoo ParallelEnv.

Agents: "uav1" (low, actuated: normalised forward speed and yaw rate) and
"uav2" (hovering, empty action). Messages between them are the learning
framework's business, not the env's. Rewards are the team reward, the same
for both agents. Episode logic lives in `rewards.py`, physics in `world.py`,
images in `cameras.py`; this module only wires them to the PettingZoo API.

Observations (channels first; stacks are ordered oldest first, newest last):
- observation="camera": uav1 {"image": (3, H, W) uint8 grayscale front frames
  t-2, t-1, t; "state": (36,) float32 states t-2, t-1, t}, uav2 {"image":
  (3, H, W) uint8 RGB top view, image up = world +y}.
- observation="ground_truth" (nothing is rendered): uav1 (36,) float32 stacked
  states; uav2 (4,) float32 = person x, y and UAV 1 x, y in the world frame,
  metres, not normalised (the intersection spans about +-12 m).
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
from simulator.rewards import Outcome, judge, team_reward
from simulator.scene import Footprint
from simulator.world import World

STACK = 3
STATE_DIM = 12
AGENTS = ("uav1", "uav2")
PERSON_CLEARANCE_M = 0.5


class UrbanSearchEnv(ParallelEnv):
    metadata = {"name": "urban_search_v0", "render_modes": ["rgb_array"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.render_mode = self.config.render_mode
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.world = World(self.config)
        self._cameras: Any = None  # simulator.cameras.Cameras, created on first render
        self._rng = np.random.default_rng(self.config.seed)
        c = self.config
        self._observation_spaces = self._make_observation_spaces()
        self._action_spaces = {
            "uav1": spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32),
            "uav2": spaces.Box(-1.0, 1.0, shape=(0,), dtype=np.float32),
        }
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(STATE_DIM + 6,), dtype=np.float32)
        self._states = np.zeros((STACK, STATE_DIM), dtype=np.float32)
        self._frames = np.zeros((STACK, c.front_height, c.front_width), dtype=np.uint8)
        self._top = np.zeros((3, c.top_height, c.top_width), dtype=np.uint8)
        self._step = 0
        self._distance = 0.0

    # -- spaces -----------------------------------------------------------------------
    def _make_observation_spaces(self) -> dict[str, spaces.Space]:
        c = self.config
        state = spaces.Box(-np.inf, np.inf, shape=(STACK * STATE_DIM,), dtype=np.float32)
        if c.observation == "ground_truth":
            return {"uav1": state,
                    "uav2": spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)}
        return {
            "uav1": spaces.Dict({
                IMAGE: spaces.Box(0, 255, shape=(STACK, c.front_height, c.front_width),
                                  dtype=np.uint8),
                STATE: state,
            }),
            "uav2": spaces.Dict({
                IMAGE: spaces.Box(0, 255, shape=(3, c.top_height, c.top_width),
                                  dtype=np.uint8),
            }),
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
        "person_yaw", "uav_xy", "uav_yaw" (metres, rad); the rest is drawn as usual. Under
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
        uav_yaw = float(self._rng.uniform(-math.pi, math.pi))
        person_xy = np.asarray(options.get("person_xy", person_xy), dtype=np.float64)
        uav_xy = np.asarray(options.get("uav_xy", uav_xy), dtype=np.float64)
        person_yaw = float(options.get("person_yaw", person_yaw))
        uav_yaw = float(options.get("uav_yaw", uav_yaw))
        self.world.reset(uav_xy, uav_yaw, person_xy, person_yaw)
        self.agents = list(self.possible_agents)
        self._step = 0
        self._distance = self.world.distance()
        state = self.world.uav_state().vector()
        self._states[:] = state
        if self.config.observation == "camera":
            self._frames[:] = self.cameras.front_gray()
            self._top = self._render_top()
        info = self._info(Outcome(False, False, False, None), None)
        return self._observations(), {agent: dict(info) for agent in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            return {}, {}, {}, {}, {}
        forward, yaw_rate = self._command(actions.get("uav1"))
        collision = self.world.step(forward, yaw_rate)
        self._step += 1
        previous, self._distance = self._distance, self.world.distance()
        outcome = judge(self.config, self._distance, collision, self._step)
        reward = team_reward(self.config, previous, self._distance, outcome)

        self._states[:-1] = self._states[1:]
        self._states[-1] = self.world.uav_state().vector()
        if self.config.observation == "camera":
            self._frames[:-1] = self._frames[1:]
            self._frames[-1] = self.cameras.front_gray()
            self._top = self._render_top()

        agents = self.agents
        observations = self._observations()
        info = self._info(outcome, collision)
        rewards = {agent: reward for agent in agents}
        terminations = {agent: outcome.terminated for agent in agents}
        truncations = {agent: outcome.truncated for agent in agents}
        infos = {agent: dict(info) for agent in agents}
        if outcome.terminated or outcome.truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _command(self, action: np.ndarray | None) -> tuple[float, float]:
        """Scale a normalised uav1 action; a missing or non-finite one means hover."""
        if action is None:
            return 0.0, 0.0
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            return 0.0, 0.0
        a = np.clip(a, -1.0, 1.0)
        return float(a[0]) * self.config.max_speed_mps, float(a[1]) * self.config.max_yaw_rate_rad_s

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Person and UAV 1 uniformly on the road cross, clear of obstacles and apart."""
        c = self.config
        footprints = self.world.scene.footprints  # this episode's city's
        person = self._sample_on_roads(footprints, PERSON_CLEARANCE_M)
        for _ in range(10_000):
            uav = self._sample_on_roads(footprints, c.spawn_clearance_m)
            if np.hypot(*(uav - person)) >= c.min_start_distance_m:
                return person, uav
        raise RuntimeError("could not place UAV 1 away from the person; check the layout")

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
    def _render_top(self) -> np.ndarray:
        # A fresh channels-first array each step: observations never alias buffers.
        return np.ascontiguousarray(self.cameras.top_rgb().transpose(2, 0, 1))

    def _observations(self) -> dict[str, Any]:
        if self.config.observation == "ground_truth":
            person = self.world.person_xy
            uav = self.world.uav_xy()
            return {
                "uav1": self._states.reshape(-1).copy(),
                "uav2": np.array([person[0], person[1], uav[0], uav[1]], dtype=np.float32),
            }
        return {
            "uav1": {IMAGE: self._frames.copy(), STATE: self._states.reshape(-1).copy()},
            "uav2": {IMAGE: self._top},
        }

    def _info(self, outcome: Outcome, collision: str | None) -> dict[str, Any]:
        return {"distance": self._distance, "success": outcome.success, "collision": collision,
                "reason": outcome.reason, "step": self._step}

    def state(self) -> np.ndarray:
        """Centralised view: UAV 1's 12-dim state, person x y, UAV 2 x y z, elapsed fraction."""
        uav2 = self.world.data.body("uav2").xpos
        return np.concatenate([
            self.world.uav_state().vector(),
            self.world.person_xy,
            uav2,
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
