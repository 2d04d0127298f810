"""The simulator node (``l2c sim``): the urban search env on the bus, in lockstep.

Per step id t (see ``protocol.keys`` for the whole contract) it publishes each
agent's ``state`` (empty for an agent without a vector observation) and
``image`` (agents with a camera), both onboard link, and one team ``outcome``; then
it waits for the ``command`` of step t from every actuated agent, steps the
env and publishes t + 1. A command that does not come within the timeout is
replaced by the safe fallback (zero: hover in place) and counted. When an
episode ends it resets at once and publishes t + 1 as the next episode's first
step. Episode e is reset with ``episode_seed(sim.seed, e)``, the rule the serial trainer
uses (``deploy.build.seeds.episode_seed``, given by ``l2c sim``), so a distributed run sees the
same episodes as a serial one. With ``real_time``
the steps follow a 10 Hz wall clock: commands are awaited until the next tick
at most. ``record_every`` writes every N-th episode as an MP4.

Bad input never stops the node: undecodable payloads are dropped by the inbox,
and commands for the wrong agent, with a wrong size, from a wrong sender, of another
epoch (``protocol.trust``: every message of this simulator's lifetime carries its epoch,
its start time in ns), for a past step or for a step more than ``COMMAND_WINDOW`` ahead
are counted, logged once per kind and dropped.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.tally import EpisodeTally
from protocol import keys
from protocol.bus import BusConfig, serve
from protocol.faults import Timeouts
from protocol.keys import Role
from protocol.layout import IMAGE, STATE
from protocol.node import NodeRuntime
from protocol.schemas import ImageMessage, OutcomeMessage, SpacesMessage, StateMessage
from protocol.trust import STEP_WINDOW, in_window
from simulator.config import SimConfig
from simulator.env import UrbanSearchEnv
from simulator.recorder import EpisodeRecorder

log = logging.getLogger("l2c.sim")

SENDER = "sim"

COMMAND_WINDOW = 2
"""Early commands are kept for at most this many steps ahead (an agent acts only on a step
the simulator has published, so a real command is never early): pending ones stay bounded."""

STEP_IDS_RESERVED = STEP_WINDOW // 2
"""Step ids the counters file reserves at a time (``SimNode._reserve_ids``): a restarted simulator's first step is at
most this far past the last one its peers stored, well within their step window (``protocol.trust.STEP_WINDOW``)."""


@dataclass
class SimNodeConfig:
    """Simulator node: the urban search env published on the bus."""

    run: str = "l2c"
    """Run id: the first chunk of every key; all roles of one run share it."""
    group: int = 0
    """Rollout group of this simulator (0 .. groups - 1): each group is an independent copy of the task with its own
    episodes, step ids and keys (``protocol.keys``); the agents and the critic serve every group."""
    timeout_s: float = 30.0
    """Seconds to wait for each actuated agent's command of a step before the fallback (hover, marked in the
    outcome so that it is never stored as the agents' action); the step is republished every
    ``protocol.faults.Timeouts(timeout_s).resend_s`` meanwhile, for peers that missed it."""
    state_path: str = ""
    """File where the step and episode counters are kept, so that a restarted simulator continues them with a
    fresh episode (empty: they restart at 0)."""
    real_time: bool = False
    """Advance at the decision rate in wall-clock time (10 Hz) instead of as fast as commands come."""
    start_timeout_s: float = 0.0
    """Seconds to wait for every agent's liveliness token before the first step (0: forever)."""
    max_steps: int = 0
    """Stop after publishing this many step ids (0: run until stopped)."""
    max_episodes: int = 0
    """Stop after this many finished episodes (0: run until stopped)."""
    metrics_every: int = 50
    """Publish sim metrics every this many steps (and at every episode end)."""
    record_every: int = 0
    """Record every N-th episode (0, N, 2N, ...) as MP4 under record_dir (0: never; slows the sim)."""
    record_dir: str = "runs/videos"
    """Folder for episode videos: third-person view beside both cameras."""
    bus: BusConfig = field(default_factory=BusConfig)
    """How this process joins the Zenoh bus."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The simulated task."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        keys.check_group(self.group)
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s={self.timeout_s!r} must be > 0")
        for name in ("start_timeout_s",):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        for name in ("max_steps", "max_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        if self.record_every < 0:
            raise ValueError(f"record_every={self.record_every!r} must be >= 0")
        if self.metrics_every < 1:
            raise ValueError(f"metrics_every={self.metrics_every!r} must be >= 1")


@dataclass
class SimStats:
    """What the node counts; also the source of its metrics messages."""

    steps: int = 0
    missing_commands: int = 0
    resends: int = 0
    """Times the step in flight was republished while waiting for its commands."""
    dropped_commands: Counter[str] = field(default_factory=Counter)
    tally: EpisodeTally = field(default_factory=EpisodeTally)
    """Return, length and success of the episode in flight and of the finished ones."""

    @property
    def episodes(self) -> int:
        return self.tally.episodes

    @property
    def successes(self) -> int:
        return self.tally.successes

    @property
    def last_return(self) -> float:
        return self.tally.last.ret if self.tally.last is not None else 0.0


class SimNode:
    def __init__(self, config: SimNodeConfig, stop: threading.Event | None = None, *,
                 episode_seed: Callable[[int, int], int]) -> None:
        self.config = config
        self.episode_seed = episode_seed
        """(seed, episode index) -> the reset seed of that episode."""
        self.stop = stop or threading.Event()
        self.env = UrbanSearchEnv(config.sim)
        self.agents = list(self.env.possible_agents)
        self.actuated = [a for a in self.agents if self.env.action_space(a).shape[0] > 0]
        self.stats = SimStats()
        self._pending: dict[tuple[str, int], np.ndarray] = {}
        self.timeouts = Timeouts(config.timeout_s)
        self._last_publish: tuple | None = None
        self._commands_missing = False
        self.epoch = time.time_ns()
        """This simulator's lifetime: a restarted simulator has a larger one (``protocol.trust.EpochGate``);
        its step and episode counters still continue the earlier lifetime's (``state_path``)."""
        self._logged_missing = False
        self._ids_reserved_until = 0
        """The first step id the counters file does not cover yet (``_reserve_ids``)."""
        self._episode_reserved = -1
        self._recorder: EpisodeRecorder | None = None
        self._first = (0, 0)
        """(first step id, first episode id) of this run (``_load_counters``)."""

    # -- helpers ----------------------------------------------------------------------
    def _spaces_message(self, agent: str) -> SpacesMessage:
        space = self.env.observation_space(agent)
        parts = dict(space.spaces) if hasattr(space, "spaces") else {STATE: space}
        vector = parts.get(STATE)
        image = parts.get(IMAGE)
        return SpacesMessage(
            run=self.config.run, sender=SENDER, episode=self.stats.episodes, step=self.stats.steps, epoch=self.epoch,
            vector_dim=int(vector.shape[0]) if vector is not None else 0,
            image_shape=np.array(image.shape if image is not None else (), dtype=np.int64),
            action_dim=int(self.env.action_space(agent).shape[0]),
        )

    def _split(self, observation: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
        if isinstance(observation, dict):
            return observation.get(STATE), observation.get(IMAGE)
        return observation, None

    def _drop(self, node: NodeRuntime, key: str, reason: str, detail: str) -> None:
        self.stats.dropped_commands[reason] += 1
        node.bad.refuse(key, reason, detail)

    # -- the loop ---------------------------------------------------------------------
    def run(self) -> int:
        c = self.config
        g = c.group
        with NodeRuntime(c.run, Role.SIM, keys.ENV_ID, c.bus, announce_on_enter=False, group=g) as node:
            if node.stop_event is not self.stop:
                # One stop flag: signals (NodeRuntime) and callers (tests) both end the loop.
                node.stop_event = self.stop
            # Every agent gets a state each step (an empty vector if it has none): it is
            # also the agent's signal that step t's observation is complete.
            states = {a: node.publisher(keys.STATE, a, group=g) for a in self.agents}
            images = {a: node.publisher(keys.IMAGE, a, group=g) for a in self.agents
                      if len(self._spaces_message(a).image_shape)}
            outcome_pub = node.publisher(keys.OUTCOME, keys.ENV_ID, group=g)
            # Metrics may be dropped under congestion: they must never stall the lockstep.
            metrics_pub = node.publisher(keys.SIM_METRICS, keys.ENV_ID, must_arrive=False, group=g)
            commands = node.inbox(keys.COMMAND, "*", groups=(g,))
            # Before the spaces are served: they tell resumed peers the step the run goes on from, which anchors
            # their step windows (a resumed agent or critic judges the first step by it, not by its checkpoint).
            self._first = self._load_counters()
            self.stats.steps = self._first[0]
            queryables = [
                serve(node.session, keys.data_key(c.run, keys.SPACES, a, g),
                      lambda a=a: self._spaces_message(a))
                for a in self.agents
            ]
            node.announce()  # only now: agents that see the token find everything declared
            try:
                wanted = {(Role.AGENT, a) for a in self.agents}
                if not node.wait_for(wanted, timeout=c.start_timeout_s or None):
                    if self.stop.is_set():
                        return 0
                    log.error("agents %s did not come up; stopping", sorted(a for _, a in wanted))
                    return 1
                for pub in [*states.values(), *images.values(), outcome_pub]:
                    pub.wait_matched(timeout=self.timeouts.command_s)
                self._loop(node, states, images, outcome_pub, metrics_pub, commands)
            finally:
                self._stop_recording()
                for queryable in queryables:
                    queryable.undeclare()
                self.env.close()
        log.info("sim: %d steps, %d episodes (%d successes), %d missing commands, dropped %s",
                 self.stats.steps, self.stats.episodes, self.stats.successes,
                 self.stats.missing_commands, dict(self.stats.dropped_commands))
        return 0

    def _loop(self, node: NodeRuntime, states: dict, images: dict, outcome_pub: Any,
              metrics_pub: Any, commands: Any) -> None:
        c = self.config
        dt = c.sim.decision_dt_s
        first_step, episode = self._first
        step = first_step
        tally = self.stats.tally
        observations, infos = self.env.reset(seed=self.episode_seed(c.sim.seed, episode))
        started = time.monotonic()
        tick = started
        self._publish(states, images, outcome_pub, observations, step, episode, 0.0,
                      False, False, infos, episode_start=True)
        self._start_recording(episode, infos)
        while not self.stop.is_set():
            if c.max_steps and step - first_step + 1 >= c.max_steps:
                break
            tick += dt
            deadline = tick if c.real_time else time.monotonic() + self.timeouts.command_s
            actions = self._collect(node, commands, step, episode, deadline)
            if actions is None:  # stopped while waiting: no step, no fallback counted
                break
            if c.real_time:
                time.sleep(max(0.0, tick - time.monotonic()))
            observations, rewards, terms, truncs, infos = self.env.step(actions)
            step += 1
            node.meter.count_step()
            reward = float(rewards[self.agents[0]])
            ended = any(terms.values()) or any(truncs.values())
            finished = tally.step(reward, ended, bool(infos[self.agents[0]]["success"]))
            self._publish(states, images, outcome_pub, observations, step, episode, reward,
                          any(terms.values()), any(truncs.values()), infos, episode_start=False,
                          commands_missing=self._commands_missing)
            self.stats.steps = step
            if self._recorder is not None:
                self._capture(infos, tally.ret if finished is None else finished.ret)
            if finished is not None:
                self._stop_recording()
                self._metrics(node, metrics_pub, step, episode, started)
                if c.max_episodes and tally.episodes >= c.max_episodes:
                    break
                if c.max_steps and step - first_step + 1 >= c.max_steps:
                    break
                episode += 1
                observations, infos = self.env.reset(seed=self.episode_seed(c.sim.seed, episode))
                step += 1
                if c.real_time:
                    tick += dt
                    time.sleep(max(0.0, tick - time.monotonic()))
                self._publish(states, images, outcome_pub, observations, step, episode, 0.0,
                              False, False, infos, episode_start=True)
                self.stats.steps = step
                self._start_recording(episode, infos)
            elif step % c.metrics_every == 0:
                self._metrics(node, metrics_pub, step, episode, started)

    # -- recording ------------------------------------------------------------------
    def _start_recording(self, episode: int, infos: dict) -> None:
        every = self.config.record_every
        if not every or episode % every:
            return
        group = f"-g{self.config.group}" if self.config.group else ""
        path = Path(self.config.record_dir) / f"{self.config.run}{group}-episode{episode:06d}.mp4"
        self._recorder = EpisodeRecorder(self.env, path)
        self._capture(infos, 0.0)

    def _capture(self, infos: dict, total: float) -> None:
        assert self._recorder is not None
        info = infos[self.agents[0]]
        outcome = (info["reason"] or "") + (f" ({info['collision']})" if info["collision"] else "")
        self._recorder.capture(f"step {info['step']}  d={info['distance']:.1f} m  "
                               f"return={total:.1f}  {outcome}")

    def _stop_recording(self) -> None:
        if self._recorder is not None:
            self._recorder.close()
            log.info("sim: recorded %s (%d frames)", self._recorder.path, self._recorder.frames)
            self._recorder = None

    def _collect(self, node: NodeRuntime, commands: Any, step: int, episode: int,
                 deadline: float) -> dict[str, np.ndarray] | None:
        """Commands of `step` from every actuated agent, or the fallback after `deadline`;
        None if the node was stopped meanwhile."""
        actions: dict[str, np.ndarray] = {}
        for agent in self.actuated:
            pending = self._pending.pop((agent, step), None)
            if pending is not None:
                actions[agent] = pending
        self._pending = {k: v for k, v in self._pending.items() if k[1] > step}
        resend_at = time.monotonic() + self.timeouts.resend_s
        while len(actions) < len(self.actuated) and not self.stop.is_set():
            now = time.monotonic()
            remaining = deadline - now
            if remaining <= 0:
                break
            if now >= resend_at and self._last_publish is not None:
                # A peer may have missed this step (or restarted): publish it again; agents that had
                # already acted on it answer by resending their commands and messages.
                self._publish(*self._last_publish[0], **self._last_publish[1])
                self.stats.resends += 1
                resend_at = now + self.timeouts.resend_s
            received = commands.get(timeout=max(0.0, min(remaining, resend_at - now, 0.5)))
            if received is None:
                continue
            self._accept(node, received, step, episode, actions)
        if self.stop.is_set():
            return None
        self._commands_missing = False
        for agent in self.actuated:
            if agent not in actions:
                self._commands_missing = True
                self.stats.missing_commands += 1
                if not self._logged_missing:
                    self._logged_missing = True
                    log.warning("sim: no command from %s for step %d within the timeout; "
                                "hovering (further misses are counted silently)", agent, step)
                actions[agent] = np.zeros(self.env.action_space(agent).shape, np.float32)
        return actions

    def _accept(self, node: NodeRuntime, received: Any, step: int, episode: int,
                actions: dict[str, np.ndarray]) -> None:
        parsed = keys.parse_data_key(received.key)
        message = received.message
        agent = parsed.entity_id if parsed else ""
        if agent not in self.actuated:
            self._drop(node, received.key, "command_for_unknown_agent", f"agent {agent!r}")
            return
        if message.sender != agent:
            self._drop(node, received.key, "command_sender_mismatch",
                       f"sender {message.sender!r} on {agent!r}'s key")
            return
        shape = self.env.action_space(agent).shape
        if message.command.shape != shape:
            self._drop(node, received.key, "command_bad_size",
                       f"shape {message.command.shape}, expected {shape}")
            return
        if message.epoch != self.epoch:
            self._drop(node, received.key, "command_other_epoch", f"epoch {message.epoch}, now {self.epoch}")
            return
        if message.step < step or (message.step == step and message.episode != episode):
            self._drop(node, received.key, "command_stale",
                       f"step {message.step} episode {message.episode}, now {step}/{episode}")
            return
        if not in_window(message.step, step, COMMAND_WINDOW) or (agent, message.step) in self._pending:
            self._drop(node, received.key, "command_future", f"step {message.step}, now {step}")
            return
        command = np.clip(message.command, -1.0, 1.0)
        if message.step > step:
            self._pending[(agent, message.step)] = command  # early: keep for its step
        elif agent in actions:  # the first command of a step is the one executed; a resent copy is no news
            if not np.array_equal(actions[agent], command):
                self._drop(node, received.key, "command_duplicate", f"a second, different command for step {step}")
        else:
            actions[agent] = command

    def _publish(self, states: dict, images: dict, outcome_pub: Any, observations: dict,
                 step: int, episode: int, reward: float, terminated: bool, truncated: bool,
                 infos: dict, episode_start: bool, commands_missing: bool = False) -> None:
        self._last_publish = ((states, images, outcome_pub, observations, step, episode, reward, terminated,
                               truncated, infos),
                              {"episode_start": episode_start, "commands_missing": commands_missing})
        self._reserve_ids(step, episode)  # before the step is sent: a restart never sends its id again
        head = {"run": self.config.run, "sender": SENDER, "episode": episode, "step": step, "epoch": self.epoch}
        for agent in self.agents:
            vector, image = self._split(observations[agent])
            vector = np.zeros(0, np.float32) if vector is None else np.asarray(vector, np.float32)
            states[agent].put(StateMessage(vector=vector, **head))
            if image is not None and agent in images:
                images[agent].put(ImageMessage(image=image, **head))
        info = infos[self.agents[0]]
        outcome_pub.put(OutcomeMessage(
            episode_start=episode_start, reward=reward, terminated=terminated,
            truncated=truncated, distance=float(info["distance"]), success=bool(info["success"]),
            collision=info["collision"], reason=info["reason"], commands_missing=commands_missing, **head,
        ))

    # -- counters across restarts -----------------------------------------------------
    def _load_counters(self) -> tuple[int, int]:
        """(first step id, first episode id): after the last ones an earlier run of this simulator reserved
        (``_reserve_ids``; a restart or --resume starts a fresh episode), else (0, 0)."""
        path = Path(self.config.state_path) if self.config.state_path else None
        if path is None or not path.exists():
            return 0, 0
        try:
            saved = json.loads(path.read_text())
            step, episode = int(saved["step"]), int(saved["episode"])
        except (ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"sim: cannot read the counters file {path}: {err} (delete it to restart at 0)") from None
        log.info("sim: continuing after step %d, episode %d (%s)", step, episode, path)
        return step + 1, episode + 1

    def _reserve_ids(self, step: int, episode: int) -> None:
        """Make sure the counters file covers ``step`` and ``episode`` before they are sent.

        It holds the last step id reserved, ``STEP_IDS_RESERVED`` ahead, and the episode. So it is rewritten once
        per that many steps and once per episode, not every step (an atomic rewrite per step was the largest part
        of the simulator's CPU in lockstep on the ground-truth task, by py-spy), and a restarted simulator skips
        the ids its predecessor did not use. Step ids may jump at a restart (a fresh episode, of a new epoch),
        never repeat."""
        if not self.config.state_path or (step < self._ids_reserved_until and episode == self._episode_reserved):
            return
        last = step + STEP_IDS_RESERVED - 1
        path = Path(self.config.state_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"step": last, "episode": episode}))
        tmp.replace(path)
        self._ids_reserved_until, self._episode_reserved = last + 1, episode

    def _metrics(self, node: NodeRuntime, publisher: Any, step: int, episode: int,
                 started: float) -> None:
        s = self.stats
        elapsed = max(time.monotonic() - started, 1e-9)
        node.publish_metrics(publisher, step, episode, {
            "env/steps_per_s": step / elapsed,
            "env/episodes": s.episodes,
            "env/success_rate": s.successes / s.episodes if s.episodes else 0.0,
            "env/last_return": s.last_return,
            "env/missing_commands": s.missing_commands,
            "env/resends": s.resends,
            "env/dropped_commands": sum(s.dropped_commands.values()),
            "env/bad_inputs": node.bad.total,
        })
