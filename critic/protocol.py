"""The critic's protocol state machine (pure: no bus): messages in, what to send out (``protocol.outbox``).

Per step ``t`` it stores the start of an episode or the transition into ``t``, runs its update rounds
(``critic.update_round``), then reports its progress, which agents in lockstep mode wait for before acting. The
update-to-data credit and the episode figures are the pure ``critic.rounds`` and ``common.tally``, the very calls
the serial trainer makes. Rollout groups: each group's steps are assembled, stored and reported on their own
(``CriticLine``), the replay keeps each group's episodes apart (one stream per group), and the credit counts every
group's transitions. What it believes follows ``protocol.trust`` (see ``critic.node``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from common.checkpoint import CheckpointFile, checkpoint_problem, layout_record
from common.schedules import sync_due
from common.tally import EpisodeTally, MetricMeans
from critic.frames import ReplayFrames
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer
from critic.rounds import ActorCopy, UpdateCredit
from critic.update_round import RoundHead, UpdateRounds
from protocol import keys
from protocol.faults import PROGRESS_BATCH_S, PROGRESS_BATCH_STEPS, Timeouts, transition_continues
from protocol.follower import Lifetime, SimulatorLine
from protocol.layout import AgentLayout
from protocol.lockstep import StepAssembler
from protocol.outbox import Outgoing, ProtocolState
from protocol.schemas import BatchReply, CriticProgress, ObservationMessage, OutcomeMessage, WeightsWanted
from protocol.trust import BadInputLog, EpochGate, Refusal, bounded_problem, repeats, stored_parts, stored_problem

if TYPE_CHECKING:
    from critic.node import CriticNodeSettings

log = logging.getLogger("l2c.critic")


@dataclass
class CriticLine(SimulatorLine):
    """One rollout group's lockstep, as the critic follows it (``restarts``: frames of an older simulator are
    always sent as slices)."""

    previous_step: int | None = None
    previous_episode: int | None = None
    popped: tuple[int, dict] | None = None
    """The last step taken from the assembler (a copy of one of its parts, sent again, is not hostile)."""
    stored_before_restart: int = -1
    """The last step taken from the assembler before this critic restarted (the journal's): what arrives of it
    or of an earlier step is what peers send again after the restart, not a new step."""
    last_progress: CriticProgress | None = None
    last_progress_sent: float = 0.0
    unreported: int = 0
    """Steps stored since ``last_progress`` was last sent (free-running: progress goes out in batches)."""


@dataclass
class _Tallies:
    means: MetricMeans = field(default_factory=MetricMeans)
    counters: dict[str, int] = field(default_factory=lambda: {
        "rounds_abandoned": 0, "episode_breaks": 0, "slices_sent": 0, "requests_resent": 0, "progress_resent": 0,
        "unexecuted_skipped": 0, "unheard_skipped": 0, "replay_rows_dropped": 0})
    episodes: EpisodeTally = field(default_factory=EpisodeTally)
    started: float = field(default_factory=time.monotonic)
    started_transitions: int = 0


class CriticProtocol(ProtocolState):
    """The critic's steps, rounds and progress around ``CentralCritic`` and ``ReplayBuffer``."""

    def __init__(self, settings: CriticNodeSettings, run: str, bad: BadInputLog,
                 layouts: list[AgentLayout], critic: CentralCritic, replay: ReplayBuffer, copies: list[ActorCopy],
                 starts: list[tuple[int | None, int | None]]) -> None:
        """``starts``: each group's simulator epoch and current step when the critic joined (None: unknown)."""
        super().__init__(run, bad)
        self.s = settings
        self.team = list(settings.team)
        self.timeouts = Timeouts(settings.timeout_s)
        self.layouts = layouts
        self.obs_dims = [layout.obs_dim for layout in layouts]  # checked against every message: computed once
        self.action_dims = [layout.ext_action_dim for layout in layouts]
        self.obs_storage = [stored_parts(layout.obs_parts, segments)
                            for layout, segments in zip(layouts, replay.obs_segments, strict=True)]
        """Per agent, the parts of its observation as the replay stores them (``protocol.trust.stored_problem``)."""
        self.critic = critic
        self.tallies = _Tallies()
        self.frames = ReplayFrames(replay, settings.checkpoint_path)
        self.rounds = UpdateRounds(self, self.team, self.obs_dims, critic, copies, self.frames,
                                   np.random.default_rng(settings.seed), self.timeouts, self.tallies.counters,
                                   self.tallies.means, settings.send_slices, settings.update_wire_dtype,
                                   settings.actor_sync_key_every)
        self.lines = [CriticLine(g, StepAssembler(["outcome", *self.team], anchor=anchor), EpochGate(epoch))
                      for g, (epoch, anchor) in enumerate(starts)]
        self._next_line = 0
        self.credit = UpdateCredit(settings.learning_starts, settings.updates_per_step)
        self.transitions = 0
        self.rounds_left = 0
        self.stored: tuple[CriticLine, int] | None = None
        """The group and step stored last, whose progress is reported once its rounds are done."""
        self.checkpoint_due = False
        """A checkpoint is due once the step stored last is done: saved then, it holds no half-done step."""
        self.finished = False
        self.checkpoint = CheckpointFile(settings.checkpoint_path)
        self.on(OutcomeMessage, self._on_part)
        self.on(ObservationMessage, self._on_part)
        self.on(BatchReply, self._on_reply)
        self.on(WeightsWanted, self._on_weights_wanted)

    # ------------------------------------------------------------ what tests and reports read
    @property
    def replay(self) -> ReplayBuffer:
        return self.frames.replay

    @property
    def counters(self) -> dict[str, int]:
        return self.tallies.counters

    @property
    def copies(self) -> list[ActorCopy]:
        return self.rounds.copies

    @property
    def restarts(self) -> int:
        """Restarts of group 0's simulator seen."""
        return self.lines[0].restarts

    def _head(self) -> RoundHead:
        return RoundHead(self.stored[1] if self.stored else 0, self.lines[0].epochs.epoch or 0)

    def _restarts(self) -> np.ndarray:
        return np.array([line.restarts for line in self.lines])

    # -------------------------------------------------------------- messages
    @staticmethod
    def _repeat(line: CriticLine, step: int, part: str, message: object) -> bool:
        """``message`` is a copy of the part held for ``step`` or of the last step stored (``trust.repeats``)."""
        if line.popped is not None and step == line.popped[0]:
            return repeats(line.popped[1].get(part), message)
        if line.popped is None and step <= line.stored_before_restart:
            return True  # held before the restart (its messages were not kept to compare)
        return repeats(line.assembler.held(step, part), message)

    def _observation_problem(self, message: ObservationMessage) -> Refusal | None:
        i = self.team.index(message.sender)
        if message.observation.size != self.obs_dims[i] or message.previous_action.size not in (0, self.action_dims[i]):
            return Refusal("observation_bad_size", f"{message.observation.size} / {message.previous_action.size}")
        if (problem := bounded_problem("previous action", message.previous_action, "action_out_of_range")) is not None:
            return problem
        # What the replay keeps, as it keeps it: a finite float32 1e30 would be an inf in a float16 column.
        return stored_problem(message.observation, self.obs_storage[i])

    def _on_part(self, message: OutcomeMessage | ObservationMessage, group: int) -> None:
        line = self.lines[group]
        part = "outcome" if isinstance(message, OutcomeMessage) else message.sender
        if part != "outcome" and (part not in self.team or self.refuse(message, self._observation_problem(message))):
            return
        lifetime = line.follow(message, log, "critic")
        if isinstance(lifetime, Refusal):
            self.refuse(message, lifetime)
            return
        if lifetime is Lifetime.RESTARTED:
            line.popped = None
        elif self._repeat(line, message.step, part, message):
            return  # republished by the simulator / resent by an agent: held or stored already
        self.refuse(message, line.take(part, message))

    def _on_reply(self, message: BatchReply, group: int) -> None:
        self.rounds.on_reply(message, self._head())

    def _on_weights_wanted(self, message: WeightsWanted, group: int) -> None:
        self.rounds.on_weights_wanted(message, self._head())

    # ------------------------------------------------------------ step logic
    def advance(self) -> Outgoing:
        """Lockstep: store step t, run its update rounds, then report progress (agents wait for it).
        Otherwise: store and report every step as soon as it is complete, and update in between."""
        while True:
            if self.rounds.round is not None:
                if not self.rounds.finish(self.action_dims, self._head()):
                    break
                continue
            if self.stored is not None and (self.rounds_left == 0 or not self.s.lockstep):
                weights_sent = self.rounds.sync_pending
                if weights_sent:
                    self.rounds.send_weights(self._head())
                self.rounds.copies_observe()
                self._report(*self.stored, urgent=weights_sent)
                self.stored = None
                if self.checkpoint_due:  # once the step is done: its rounds, its sending, what the agents act on
                    self.checkpoint_due = False
                    self.save_checkpoint()
                if self.s.max_transitions and self.transitions >= self.s.max_transitions:
                    self._publish_metrics(0)
                    self.finished = True
                    break
                continue
            if self.rounds_left > 0 and (self.s.lockstep or not any(line.assembler.ready() for line in self.lines)):
                self.rounds_left -= 1
                self.rounds.start(self._head(), self._restarts(), len(self.lines))
                continue
            line, step = self._pop()
            if step is None:
                break
            line.popped = step
            self._store(line, *step)
            if not self.s.lockstep:  # updates slower than the env: do what keeps up, keep every transition
                self.rounds_left = min(self.rounds_left, self.s.max_backlog_rounds)
        return self.take()

    def _pop(self) -> tuple[CriticLine, tuple[int, dict] | None]:
        """The next complete step of some group, taking the groups in turn (one group: its next step)."""
        n = len(self.lines)
        for k in range(n):
            line = self.lines[(self._next_line + k) % n]
            step = line.assembler.pop()
            if step is not None:
                self._next_line = (line.index + 1) % n
                return line, step
        return self.lines[0], None

    def _report(self, line: CriticLine, step: int, urgent: bool = False) -> None:
        """Progress up to ``step``: sent now in lockstep where the agents wait for it (every step of the paper's round;
        with the actors here, the steps weights were sent at, ``urgent``), else batched as when free-running."""
        line.last_progress = CriticProgress(run=self.run, sender="critic", episode=0, step=step,
                                            epoch=line.epochs.epoch or 0,
                                            transitions=self.transitions, updates=self.critic.updates,
                                            gradients=self.rounds.gradients_sent)
        line.unreported += 1
        # With the actors here, an agent waits only at a weight sending or FREE_RUN_LEAD steps behind: a report per
        # step would cost the critic a message and every agent a wake-up per step for nothing.
        waited_for = self.s.lockstep and (not self.copies or urgent)
        if waited_for or line.unreported >= PROGRESS_BATCH_STEPS:
            self._send_progress(line)
        if step % self.s.metrics_every == 0 and line.index == 0:
            self._publish_metrics(step)

    def _send_progress(self, line: CriticLine) -> None:
        """Tell the agents how far group ``line`` is stored, once what it acknowledges is journaled."""
        self.frames.flush(self._counters())
        self.send(keys.CRITIC_PROGRESS, "main", line.last_progress, line.index)
        line.last_progress_sent = time.monotonic()
        line.unreported = 0

    def report_due(self) -> float | None:
        """When the progress held back (free-running: batched) is due to go out (None: nothing held back)."""
        return min((line.last_progress_sent + PROGRESS_BATCH_S for line in self.lines if line.unreported),
                   default=None)

    def send_unreported(self) -> Outgoing:
        """The progress held back, now (caught up with the inbox, or leaving)."""
        for line in self.lines:
            if line.unreported:
                self._send_progress(line)
        return self.take()

    def heartbeat(self) -> Outgoing:
        """While waiting, send again what the agents may have missed (``protocol.faults``): the requests
        of the round in flight to the agents that have not replied, or the last progress."""
        now = time.monotonic()
        if self.rounds.round is not None:
            if now - self.rounds.round.sent > self.timeouts.resend_s:
                self.rounds.resend(now, self._head())
        else:
            for line in self.lines:
                if line.last_progress is not None and now - line.last_progress_sent > self.timeouts.resend_s:
                    self.counters["progress_resent"] += 1
                    self._send_progress(line)
        return self.take()

    def _store(self, line: CriticLine, t: int, parts: dict) -> None:
        """Store group ``line``'s step ``t``: the start of an episode, or the transition into it."""
        g = line.index
        outcome: OutcomeMessage = parts["outcome"]
        observations = [parts[a].observation for a in self.team]
        actions = [parts[a].previous_action for a in self.team]
        replay, tally = self.frames.replay, self.tallies.episodes
        self.stored = (line, t)
        if [o.size for o in observations] != self.obs_dims:
            log.warning("critic: step %d has observation sizes %s, expected %s; skipped", t,
                        [o.size for o in observations], self.obs_dims)
            self.bad.refuse("observation", "bad_size", f"step {t}")
            return
        own = outcome.agent_rewards
        if (replay.agent_rewards is not None and not outcome.episode_start
                and (own is None or own.size != len(self.team))):
            # A critic with a value per agent learns nothing from a team reward alone (the task must pay each its own).
            self.bad.refuse("outcome", "no_agent_rewards",
                            f"step {t}: {len(self.team)} agents' own rewards needed (--sim-reward-split own), got "
                            f"{None if own is None else own.size}")
            replay.end_episode(g)
            line.previous_episode, line.previous_step = outcome.episode, t
            return
        if not all(parts[a].heard_all for a in self.team):
            # A peer's message is missing from o_t (zeros stand in): no transition into or out of it is stored.
            self.counters["unheard_skipped"] += 1
            replay.end_episode(g)
            line.previous_episode, line.previous_step = outcome.episode, t
            return
        if outcome.commands_missing and not outcome.episode_start:
            self.counters["unexecuted_skipped"] += 1  # the simulator hovered instead of the reported action
        continues = transition_continues(
            episode_start=outcome.episode_start, open_episode=replay.open_frame(g) >= 0, step=t,
            previous_step=line.previous_step, episode=outcome.episode, previous_episode=line.previous_episode,
            actions_complete=[a.size for a in actions] == self.action_dims,
            commands_executed=not outcome.commands_missing)
        line.previous_step = t
        ended = outcome.terminated or outcome.truncated
        if outcome.episode_start or not continues:
            if not outcome.episode_start:
                self.counters["episode_breaks"] += 1  # a gap, a restarted peer or an unexecuted action
            replay.start_episode(observations, stream=g)
            self.frames.wrote(g, line.restarts, t, [replay.open_frame(g)])
            tally.start(g)
            if ended:
                tally.step(0.0, True, outcome.success, stream=g)
        else:
            completed = replay.open_frame(g)
            replay.add(actions, outcome.reward, outcome.terminated, observations, stream=g,
                       agent_rewards=own if replay.agent_rewards is not None else None)
            self.transitions += 1
            self.frames.wrote(g, line.restarts, t, [completed, replay.open_frame(g)])
            tally.step(outcome.reward, ended, outcome.success, stream=g)
            self.rounds_left += self.credit.rounds_after(self.transitions)
            self.rounds.sync_pending = bool(self.copies) and sync_due(self.transitions, self.s.learning_starts,
                                                                      self.s.actor_sync_every)
            self.checkpoint_due = bool(self.s.checkpoint_every) and self.transitions % self.s.checkpoint_every == 0
        self.critic.observe([o[None] for o in observations])
        if self.copies and not ended and self.transitions >= self.s.learning_starts:
            self.rounds.acted_on = observations  # the agents act on these next (never on an episode's last one)
        line.previous_episode = outcome.episode

    def _counters(self) -> dict[str, int]:
        """What the replay on disk keeps beside the frames (the newest record wins on restart)."""
        lines = {}
        for line in self.lines:
            lines.update({f"restarts_{line.index}": line.restarts, f"popped_{line.index}": line.assembler.last_popped,
                          f"sim_epoch_{line.index}": line.epochs.epoch or 0})
        return {"written": self.frames.written, "transitions": self.transitions, "batch_id": self.rounds.batch_id,
                "gradients_sent": self.rounds.gradients_sent, **lines}

    # --------------------------------------------------------------- metrics
    def _publish_metrics(self, step: int) -> None:
        t = self.tallies
        values = {f"critic/{k}": v for k, v in t.means.pop().items()}
        values.update({f"critic/{k}": float(v) for k, v in t.counters.items()})
        values["critic/transitions"] = float(self.transitions)
        values["critic/steps_overtaken"] = float(sum(line.assembler.overtaken for line in self.lines))  # given up
        values["critic/replay_size"] = float(len(self.replay))
        values["critic/bad_input"] = float(self.bad.total)
        elapsed = time.monotonic() - t.started
        if elapsed > 0:
            values["train/env_steps_per_s"] = (self.transitions - t.started_transitions) / elapsed
        values.update({f"train/{k}": v for k, v in t.episodes.means().items()})
        self.publish_metrics(step, 0, values)

    # ----------------------------------------------------------- checkpoints
    def _layouts_record(self) -> list[dict]:
        return [layout_record(layout) for layout in self.layouts]

    def save_checkpoint(self) -> None:
        """Critic, counters and the replay's journal, compacted (nothing with no path, or a refused file)."""
        if not self.checkpoint.writable:
            return
        self.frames.compact(self._counters())
        path = self.checkpoint.save({
            "critic": self.critic.state_dict(), "rng": self.rounds.rng.bit_generator.state,
            "transitions": self.transitions, "actor_copies": [copy.state_dict() for copy in self.copies],
            "update_credit": self.credit.credit, "rounds_left": self.rounds_left, "batch_id": self.rounds.batch_id,
            "gradients_sent": self.rounds.gradients_sent,
            "group_restarts": [line.restarts for line in self.lines], "layouts": self._layouts_record()})
        log.info("critic: checkpoint saved to %s (%d transitions, %d in replay)", path, self.transitions,
                 len(self.replay))

    def load_checkpoint(self) -> None:
        """Resume from the checkpoint and the replay on disk, if any; ``CheckpointError`` (naming the file) if
        either cannot be read or was made for other layouts: then neither is loaded nor ever overwritten."""
        state = self.checkpoint.load(self._apply_checkpoint)
        with self.checkpoint.judging():
            counters = self.frames.load(len(self.lines))
        if self.frames.store is not None:  # frames of values that are not finite, dropped on loading
            self.counters["replay_rows_dropped"] = self.frames.store.dropped_rows
        if counters is not None:  # the journal's counters are the newest: the network may be older
            self.transitions = self.tallies.started_transitions = int(counters["transitions"])
            self.rounds.batch_id = max(self.rounds.batch_id, int(counters["batch_id"]))
            self.rounds.gradients_sent = max(self.rounds.gradients_sent, int(counters["gradients_sent"]))
            for line in self.lines:
                line.restarts = int(counters.get(f"restarts_{line.index}", line.restarts))
                if counters.get(f"sim_epoch_{line.index}") == (line.epochs.epoch or 0):  # the same simulator
                    line.stored_before_restart = int(counters[f"popped_{line.index}"])
                    line.assembler.last_popped = max(line.assembler.last_popped, line.stored_before_restart)
                else:  # it restarted while this critic was down: its step ids may start again
                    line.restarts += 1
        if state is not None or counters is not None:
            self.rounds.weights.forget()  # what the agents hold is unknown: the next sendings go whole
            log.info("critic: resumed from %s (%d transitions, %d in replay%s)", self.checkpoint.path,
                     self.transitions, len(self.replay), "" if state is not None else "; no network checkpoint yet")

    def _apply_checkpoint(self, state: dict) -> None:
        problem = checkpoint_problem(state.get("layouts"), self._layouts_record())
        if problem is not None:
            raise ValueError(f"made for other layouts: {problem}")
        if "replay" in state or "replay_increments" in state:
            raise ValueError("its replay was saved by an older learn2comm (whole, or as seg-*.npz); "
                             "start a new run folder")
        self.critic.load_state_dict(state["critic"])
        for copy, copy_state in zip(self.copies, state.get("actor_copies", []), strict=False):
            copy.load_state_dict(copy_state)
        self.rounds.rng.bit_generator.state = state["rng"]
        self.transitions = self.tallies.started_transitions = int(state["transitions"])
        self.credit.credit = float(state["update_credit"])
        self.rounds_left = int(state.get("rounds_left", 0))  # free-running: the rounds owed when it was saved
        self.rounds.batch_id = int(state["batch_id"])
        self.rounds.gradients_sent = int(state["gradients_sent"])
        for line, restarts in zip(self.lines, state["group_restarts"], strict=False):
            line.restarts = int(restarts)
