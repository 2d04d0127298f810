"""The simulator's protocol state machine (pure: no bus, no env): steps out, commands in (``protocol.outbox``).

``publish`` turns one env step (observations, reward, infos) into the messages of step id t: each agent's
``state`` (an empty vector for an agent without a vector observation), its ``image`` (agents with a camera) and the
team ``outcome``, after the counters file covers t (``simulator.counters``). While the node waits for t's commands
(``await_commands``), ``on_command`` judges each one by ``protocol.trust`` and keeps the first of each actuated
agent, ``tick`` republishes step t every ``Timeouts.resend_s`` for peers that missed it (``protocol.faults``), and
``take_actions`` hands over what came, with the fallback (zero: hover in place, counted, marked in the next outcome)
for every agent whose command did not.

Refused and counted, logged once per kind (``BadInputLog``): a command for an agent that is not actuated, with a
sender that is not its key's, of a wrong size, of another epoch, for a past step (or for this step of another
episode), for a step more than ``COMMAND_WINDOW`` ahead or early for a step already held, and a second, different
command for the step in flight. The agent resending the very command it sent (``protocol.faults``) is no refusal.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.tally import EpisodeTally
from protocol import keys
from protocol.faults import Timeouts
from protocol.layout import IMAGE, STATE
from protocol.outbox import Outgoing, ProtocolState
from protocol.schemas import CommandMessage, ImageMessage, OutcomeMessage, StateMessage
from protocol.trust import BadInputLog, in_window
from simulator.counters import StepCounters

log = logging.getLogger("l2c.sim")

SENDER = "sim"

COMMAND_WINDOW = 2
"""Early commands are kept for at most this many steps ahead (an agent acts only on a step
the simulator has published, so a real command is never early): pending ones stay bounded."""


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


def split_observation(observation: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(vector, image) of one agent's observation: a dict of both, or a bare vector."""
    if isinstance(observation, dict):
        return observation.get(STATE), observation.get(IMAGE)
    return observation, None


class SimProtocol(ProtocolState):
    """One simulator lifetime's lockstep: the step in flight, the commands for it, what to (re)publish."""

    def __init__(self, run: str, bad: BadInputLog, *, epoch: int, action_shapes: dict[str, tuple[int, ...]],
                 cameras: Collection[str], timeouts: Timeouts, group: int = 0, counters: StepCounters | None = None,
                 stats: SimStats | None = None) -> None:
        """``action_shapes``: every agent's command shape, in the team's order (an empty one: not actuated);
        ``cameras``: the agents whose image is published."""
        super().__init__(run, bad)
        self.epoch = epoch
        """This simulator's lifetime (``protocol.trust.EpochGate``): every message it sends carries it."""
        self.group = group
        self.agents = list(action_shapes)
        self.action_shapes = dict(action_shapes)
        self.actuated = [a for a, shape in action_shapes.items() if shape[0] > 0]
        self.cameras = frozenset(cameras)
        self.timeouts = timeouts
        self.counters = counters or StepCounters("")
        self.stats = stats or SimStats()
        self.step = -1
        """The step id in flight: the last one published, whose commands are awaited."""
        self.episode = -1
        self.actions: dict[str, np.ndarray] = {}
        """The first command of each actuated agent for the step in flight (clipped to [-1, 1])."""
        self._early: dict[tuple[str, int], np.ndarray] = {}
        """Commands for a later step (at most ``COMMAND_WINDOW`` ahead), kept for it."""
        self._in_flight: Outgoing = []
        """The messages of the step in flight, republished while its commands are awaited."""
        self.resend_at = 0.0
        """When ``tick`` next republishes the step in flight (``time.monotonic`` seconds)."""
        self.commands_missing = False
        """Some command of the last step executed was the fallback (the next outcome says so)."""
        self._logged_missing = False

    # ------------------------------------------------------------------ steps out
    def publish(self, step: int, episode: int, observations: dict[str, Any], infos: dict[str, dict], *,
                reward: float = 0.0, terminated: bool = False, truncated: bool = False,
                episode_start: bool = False, agent_rewards: np.ndarray | None = None) -> Outgoing:
        """The messages of step id ``step`` (the first of ``episode`` with ``episode_start``), now in flight;
        ``agent_rewards``: each agent's own reward, in team order, where the task pays them apart."""
        self.counters.reserve(step, episode)  # before the step is sent: a restart never sends its id again
        self.step, self.episode = step, episode
        head = {"run": self.run, "sender": SENDER, "episode": episode, "step": step, "epoch": self.epoch}
        for agent in self.agents:
            vector, image = split_observation(observations[agent])
            vector = np.zeros(0, np.float32) if vector is None else np.asarray(vector, np.float32)
            self.send(keys.STATE, agent, StateMessage(vector=vector, **head), self.group)
            if image is not None and agent in self.cameras:
                self.send(keys.IMAGE, agent, ImageMessage(image=image, **head), self.group)
        info = infos[self.agents[0]]
        self.send(keys.OUTCOME, keys.ENV_ID, OutcomeMessage(
            episode_start=episode_start, reward=reward, terminated=terminated,
            truncated=truncated, distance=float(info["distance"]), success=bool(info["success"]),
            collision=info["collision"], reason=info["reason"],
            commands_missing=self.commands_missing and not episode_start, agent_rewards=agent_rewards, **head,
        ), self.group)
        self._in_flight = self.take()
        return list(self._in_flight)

    def tick(self, now: float) -> Outgoing:
        """The step in flight again if a resend interval has passed since ``resend_at`` was set: a peer may have
        missed it (or restarted); agents that had already acted on it answer by resending their commands."""
        if now < self.resend_at or not self._in_flight:
            return []
        self.stats.resends += 1
        self.resend_at = now + self.timeouts.resend_s
        return list(self._in_flight)

    def metrics(self, step: int, episode: int, elapsed_s: float) -> Outgoing:
        s = self.stats
        self.publish_metrics(step, episode, {
            "env/steps_per_s": step / max(elapsed_s, 1e-9),
            "env/episodes": s.episodes,
            "env/success_rate": s.successes / s.episodes if s.episodes else 0.0,
            "env/last_return": s.last_return,
            "env/missing_commands": s.missing_commands,
            "env/resends": s.resends,
            "env/dropped_commands": sum(s.dropped_commands.values()),
            "env/bad_inputs": self.bad.total,
        })
        return self.take()

    # ------------------------------------------------------------------ commands in
    def await_commands(self, now: float) -> None:
        """Start waiting for the commands of the step in flight: the early ones kept for it are taken, those of
        steps before it forgotten, and the first republish is due a resend interval from ``now``."""
        self.actions = {}
        for agent in self.actuated:
            early = self._early.pop((agent, self.step), None)
            if early is not None:
                self.actions[agent] = early
        self._early = {k: v for k, v in self._early.items() if k[1] > self.step}
        self.resend_at = now + self.timeouts.resend_s

    @property
    def complete(self) -> bool:
        """Every actuated agent's command for the step in flight has come."""
        return len(self.actions) >= len(self.actuated)

    @property
    def early_steps(self) -> list[tuple[str, int]]:
        """(agent, step) of the commands kept for a later step."""
        return sorted(self._early)

    def on_command(self, key: str, message: CommandMessage) -> None:
        """Judge one command that came on ``key`` (identity comes from the key) against the step in flight: kept for
        the step in flight or an early one, or refused and counted. A command makes the simulator send nothing."""
        parsed = keys.parse_data_key(key)
        agent = parsed.entity_id if parsed else ""
        step, episode = self.step, self.episode
        if agent not in self.actuated:
            self._drop(key, "command_for_unknown_agent", f"agent {agent!r}")
            return
        if message.sender != agent:
            self._drop(key, "command_sender_mismatch", f"sender {message.sender!r} on {agent!r}'s key")
            return
        shape = self.action_shapes[agent]
        if message.command.shape != shape:
            self._drop(key, "command_bad_size", f"shape {message.command.shape}, expected {shape}")
            return
        if message.epoch != self.epoch:
            self._drop(key, "command_other_epoch", f"epoch {message.epoch}, now {self.epoch}")
            return
        if message.step < step or (message.step == step and message.episode != episode):
            self._drop(key, "command_stale", f"step {message.step} episode {message.episode}, now {step}/{episode}")
            return
        if not in_window(message.step, step, COMMAND_WINDOW) or (agent, message.step) in self._early:
            self._drop(key, "command_future", f"step {message.step}, now {step}")
            return
        command = np.clip(message.command, -1.0, 1.0)
        if message.step > step:
            self._early[(agent, message.step)] = command  # early: keep for its step
        elif agent in self.actions:  # the first command of a step is the one executed; a resent copy is no news
            if not np.array_equal(self.actions[agent], command):
                self._drop(key, "command_duplicate", f"a second, different command for step {step}")
        else:
            self.actions[agent] = command

    def take_actions(self) -> dict[str, np.ndarray]:
        """The commands of the step in flight, the wait over: the fallback (zero: hover in place) for every
        actuated agent whose command did not come, counted (and logged the first time)."""
        actions = self.actions
        self.actions = {}
        self.commands_missing = False
        for agent in self.actuated:
            if agent not in actions:
                self.commands_missing = True
                self.stats.missing_commands += 1
                if not self._logged_missing:
                    self._logged_missing = True
                    log.warning("sim: no command from %s for step %d within the timeout; "
                                "hovering (further misses are counted silently)", agent, self.step)
                actions[agent] = np.zeros(self.action_shapes[agent], np.float32)
        return actions

    def _drop(self, key: str, reason: str, detail: str) -> None:
        self.stats.dropped_commands[reason] += 1
        self.bad.refuse(key, reason, detail)
