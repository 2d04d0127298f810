"""The critic process: wires topics to the ``CentralCritic`` and its ``ReplayBuffer``.

One event loop, one inbox (every agent's observations and batch replies, the
simulator's outcomes). Per step ``t`` it stores the start of an episode or the
transition into ``t``, runs its update rounds (each: a batch request to every
agent, their replies with mu_i(o_i) and mu'_i(o'_i), one critic step, and on
the policy-delay cadence the Q-gradients back), then publishes its progress,
which agents in lockstep mode wait for before acting. The round itself, the
update-to-data credit and the episode figures are the pure ``critic.rounds`` and
``common.tally``, the very calls the serial trainer makes: this node only moves messages.

Actors trained at the critic (``actors_learn_at = "critic"``): the round is ``critic.rounds.local_round`` with
the critic's copies of the actors, run here in place of the requests and replies, and every ``actor_sync_every``
transitions (``common.schedules.sync_due``) each agent gets its copy's weights (``ActorWeights``) before the progress
that reports the step; the progress counts them where it counts Q-gradients otherwise, so an agent in lockstep
acts on a step only with the weights sent for it.

Rollout groups (``groups`` > 1): one critic, one replay, one update round for every group; each
group's steps are assembled, stored and reported on their own (``_Line``: its assembler, epoch,
continuity and progress), the replay keeps each group's episodes apart (one stream per group),
and the update-to-data credit counts every group's transitions.

What it believes follows ``protocol.trust``: messages of an older epoch (replays), step ids
outside the window, observations and replies of the wrong size, actions outside [-1, 1] and
second, different replies to one request are refused and counted (``node.bad``) and change
nothing; a copy of what it holds already (the simulator's republished step, an agent's resent
observation or reply: ``protocol.faults``) is no refusal. A checkpoint that cannot be read or
was made for other layouts is refused with ``CheckpointError`` naming the file: the role exits
(code 78, no restart) and never overwrites it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.checkpoint import CheckpointError, checkpoint_problem, layout_record, restore, save_checkpoint
from common.schedules import ACTOR_HOMES, sync_due
from common.tally import EpisodeTally, MetricMeans
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer, TransitionBatch
from critic.replay_journal import ReplayFolderError, ReplayStore
from critic.rounds import ActorCopy, UpdateCredit, critic_round, local_round, sample_batch
from protocol import keys
from protocol.bus import ask
from protocol.codec import wire_floats, wire_ids
from protocol.faults import PROGRESS_BATCH_S, PROGRESS_BATCH_STEPS, Timeouts, transition_continues
from protocol.keys import Role
from protocol.layout import AgentLayout
from protocol.lockstep import StepAssembler
from protocol.node import NodeRuntime
from protocol.schemas import (
    ActorWeights,
    AgentSpecMessage,
    BatchReply,
    BatchRequest,
    CriticProgress,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
)
from protocol.trust import EpochGate, Refusal, actions_problem, repeats

log = logging.getLogger("l2c.critic")

INBOX_BATCH = 32
"""Messages taken from the inbox at most before the steps they complete are stored (a step is three or more)."""


@dataclass
class CriticNodeSettings:
    """What the critic node needs besides its learner (filled in by ``l2c critic``)."""

    team: list[str]
    """Every agent of the team, in the order of the critic's inputs."""
    seed: int = 0
    """Seed of the replay sampling (``deploy.build.seeds.sampling_seed``)."""
    learning_starts: int = 2_000
    """No updates until this many transitions were stored."""
    updates_per_step: float = 1.0
    """Update rounds per transition (update-to-data ratio)."""
    timeout_s: float = 30.0
    """The run's one timeout (``protocol.faults.Timeouts``): a round whose replies have not all come after a
    quarter of it is abandoned; requests and progress are sent again every ``resend_s`` meanwhile."""
    lockstep: bool = True
    """Agents wait for each step's update rounds; otherwise every step is stored as it comes and updates fit in."""
    max_backlog_rounds: int = 2
    """Without lockstep: update rounds owed at most (the rest of the update-to-data credit is dropped)."""
    send_slices: bool = False
    """Send the sampled observations themselves instead of their step ids (agents then keep nothing)."""
    update_wire_dtype: str = "float32"
    """How Q-gradients and observation slices travel (``TrainConfig.update_wire_dtype``): float32 or float16."""
    checkpoint_path: str = ""
    """Critic and counters are saved here on exit and every ``checkpoint_every`` transitions, once that step is done
    (its rounds in lockstep, its weights sent, the copies' statistics updated); the replay goes
    beside it (``<path>.replay/``, ``critic.replay_journal``): journaled before each progress report, compacted at
    each checkpoint, so a killed critic loses only the steps it had not yet reported."""
    checkpoint_every: int = 0
    metrics_every: int = 100
    max_transitions: int = 0
    """Finish (checkpoint and exit) once this many transitions are stored and updated on (0: never)."""
    groups: int = 1
    """Rollout groups feeding this critic (simulators 0 .. groups - 1); their transitions share the replay."""
    actors_learn_at: str = "agents"
    """``TrainConfig.actors_learn_at``: agents (update rounds over the bus) or critic (its copies of the actors learn
    here; their weights go to the agents every ``actor_sync_every`` transitions)."""
    actor_sync_every: int = 1_000
    """``TrainConfig.actor_sync_every``."""

    def __post_init__(self) -> None:
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if self.actors_learn_at not in ACTOR_HOMES:
            raise ValueError(f"actors_learn_at must be one of {ACTOR_HOMES}, got {self.actors_learn_at!r}")
        if self.actor_sync_every < 1:
            raise ValueError(f"actor_sync_every must be >= 1, got {self.actor_sync_every}")


@dataclass
class _Round:
    batch_id: int
    batch: TransitionBatch
    started: float
    replies: dict[str, BatchReply]
    want_policy_actions: bool
    sent: float = 0.0
    """When the requests were last sent (they are sent again to the agents that have not replied)."""
    with_slices: frozenset[str] = frozenset()
    """Agents asked with the observations themselves (so an empty reply makes it send them once per round)."""


@dataclass
class _Line:
    """One rollout group's lockstep, as the critic follows it."""

    index: int
    assembler: StepAssembler
    progress_pub: Any
    epochs: EpochGate = field(default_factory=EpochGate)
    """The group's simulator lifetime on the wire (``protocol.trust``)."""
    restarts: int = 0
    """Restarts of the group's simulator seen (frames of an older one are always sent as slices)."""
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


class CriticNode:
    """The critic's process logic around ``CentralCritic`` and ``ReplayBuffer``; the maths is ``critic.rounds``."""

    def __init__(self, node: NodeRuntime, settings: CriticNodeSettings,
                 make_learner: Callable[[list[AgentLayout]], tuple[CentralCritic, ReplayBuffer]],
                 make_copies: Callable[[list[AgentLayout]], list[ActorCopy]] | None = None) -> None:
        """``make_copies``: the copies of the agents' actors, with ``actors_learn_at = "critic"``."""
        self.node = node
        self.s = settings
        self.team = list(settings.team)
        self.make_learner = make_learner
        if settings.actors_learn_at == "critic" and make_copies is None:
            raise ValueError("actors_learn_at = critic needs make_copies")
        self.make_copies = make_copies if settings.actors_learn_at == "critic" else None
        self.copies: list[ActorCopy] = []
        self.sync_pending = False
        """The actors' weights are due once the rounds of the step stored last are done."""
        self.acted_on: list[np.ndarray] | None = None
        """Observations of the step being stored that the agents will act on (``_copies_observe``)."""
        self.checkpoint_due = False
        """A checkpoint is due once the step stored last is done: saved then, it holds no half-done step."""
        self.rng = np.random.default_rng(settings.seed)
        self.credit = UpdateCredit(settings.learning_starts, settings.updates_per_step)
        self.transitions = 0
        self.batch_id = 0
        self.gradients_sent = 0
        self.round: _Round | None = None
        self.rounds_left = 0
        self.current_step: int | None = None
        self.current_group = 0
        """The group of ``current_step``: the step stored last, whose progress is reported next."""
        self.timeouts = Timeouts(settings.timeout_s)
        self.means = MetricMeans()
        self.counters = {"rounds_abandoned": 0, "episode_breaks": 0, "slices_sent": 0, "requests_resent": 0,
                         "progress_resent": 0, "unexecuted_skipped": 0, "unheard_skipped": 0}
        self.tally = EpisodeTally()
        self.started = time.monotonic()
        self.started_transitions = 0
        self.finished = False
        self.progress_pub = node.publisher(keys.CRITIC_PROGRESS, "main")
        self.lines = [_Line(g, StepAssembler(["outcome", *self.team]),
                            node.publisher(keys.CRITIC_PROGRESS, "main", group=g) if g else self.progress_pub)
                      for g in range(settings.groups)]
        self._next_line = 0
        self.checkpoint_refused = False
        """The checkpoint on disk cannot be used here (unreadable, other layouts): never overwritten."""
        # Built by run() once every agent has told its layout (the learner's sizes depend on them).
        self.layouts: list[AgentLayout] = []
        self.obs_dims: list[int] = []
        self.action_dims: list[int] = []
        self.critic: CentralCritic | None = None
        self.replay: ReplayBuffer | None = None
        self.frames_written = 0  # frames ever written to the replay
        self.store: ReplayStore | None = None  # the replay on disk (with a checkpoint path)
        self.frame_steps = np.zeros(0, np.int64)  # step id of each replay frame
        self.frame_epochs = np.zeros(0, np.int32)  # its group's simulator restarts when it was stored
        self.frame_groups = np.zeros(0, np.int64)  # its rollout group
        # Topics: subscribed before run() announces this node.
        self.inbox = node.inbox(keys.OBSERVATION, "*", (keys.OUTCOME, keys.ENV_ID), (keys.BATCH_REPLY, "*"),
                                groups=range(settings.groups), pull=True)
        self.request_pubs = {a: node.publisher(keys.BATCH_REQUEST, a) for a in self.team}
        self.gradient_pubs = {a: node.publisher(keys.Q_GRADIENT, a) for a in self.team}
        self.weights_pubs = ({a: node.publisher(keys.ACTOR_WEIGHTS, a) for a in self.team}
                             if self.make_copies is not None else {})
        self.metrics_pub = node.publisher(keys.CRITIC_METRICS, "main", must_arrive=False)

    # ------------------------------------------------- group 0 (a one-group run's lockstep)
    @property
    def assembler(self) -> StepAssembler:
        return self.lines[0].assembler

    @property
    def epochs(self) -> EpochGate:
        """Group 0's simulator lifetime: the epoch of the update round's messages (requests, Q-gradients)."""
        return self.lines[0].epochs

    @epochs.setter
    def epochs(self, gate: EpochGate) -> None:
        self.lines[0].epochs = gate

    @property
    def epoch(self) -> int:
        """Restarts of group 0's simulator seen."""
        return self.lines[0].restarts


    # ----------------------------------------------------------------- set-up
    def _ask_layouts(self) -> list[AgentLayout] | None:
        specs: dict[str, AgentSpecMessage] = {}
        while not self.node.stopping and len(specs) < len(self.team):
            for agent in self.team:
                if agent not in specs:
                    key = keys.data_key(self.node.run, keys.AGENT_SPEC, agent)
                    spec = ask(self.node.session, key, AgentSpecMessage, self.node.bad, self.node.run, timeout=2.0)
                    if spec is not None:
                        specs[agent] = spec
            if len(specs) < len(self.team):
                log.info("critic: waiting for the specs of %s", sorted(set(self.team) - set(specs)))
        if len(specs) < len(self.team):
            return None
        # Where the run is (the agents heard it from the simulator): the epoch and the step window's anchor.
        self.epochs = EpochGate(max(spec.epoch for spec in specs.values()))
        self.assembler.anchor = max(spec.step for spec in specs.values())
        for line in self.lines[1:]:  # the other groups': asked of their simulators (the specs tell group 0's)
            key = keys.data_key(self.node.run, keys.SPACES, self.team[0], line.index)
            spaces = None
            while spaces is None and not self.node.stopping:
                spaces = ask(self.node.session, key, SpacesMessage, self.node.bad, self.node.run, timeout=2.0)
            if spaces is None:
                return None
            line.epochs, line.assembler.anchor = EpochGate(spaces.epoch), spaces.step
        return [dataclasses.replace(AgentLayout.from_spec_message(specs[a]), name=a) for a in self.team]

    def _build(self, layouts: list[AgentLayout]) -> None:
        self.layouts = layouts
        self.obs_dims = [layout.obs_dim for layout in layouts]  # checked against every message: computed once
        self.action_dims = [layout.ext_action_dim for layout in layouts]
        self.critic, self.replay = self.make_learner(layouts)
        self.copies = self.make_copies(layouts) if self.make_copies is not None else []
        self.frame_steps = np.full(self.replay.capacity, -1, np.int64)
        self.frame_epochs = np.zeros(self.replay.capacity, np.int32)
        self.frame_groups = np.zeros(self.replay.capacity, np.int64)
        if self.s.checkpoint_path:
            self.store = ReplayStore(Path(self.s.checkpoint_path).with_suffix(".replay"), self.replay,
                                     {"step": self.frame_steps, "epoch": self.frame_epochs, "group": self.frame_groups})
        self._load_checkpoint()  # CheckpointError: the role exits (code 78) and never overwrites the file

    def run(self) -> int:
        self.node.announce()  # after subscribing: agents wait for this token before they start
        sims = {(Role.SIM, keys.instance_id(keys.ENV_ID, line.index)) for line in self.lines}
        if not self.node.wait_for({(Role.AGENT, a) for a in self.team} | sims):
            return 0
        layouts = self._ask_layouts()
        if layouts is None:
            return 0
        self._build(layouts)
        log.info("critic: ready (team %s, obs %s, actions %s, replay %d frames)", self.team, self.obs_dims,
                 self.action_dims, self.replay.capacity)
        with contextlib.ExitStack() as stack:
            stack.callback(self._save_checkpoint)
            while not self.node.stopping and not self.finished:
                due = min((line.last_progress_sent + PROGRESS_BATCH_S for line in self.lines if line.unreported),
                          default=None)
                received = self.inbox.get(timeout=0.2 if due is None else max(0.0, due - time.monotonic()))
                if received is not None:
                    self._dispatch(received.message, received.group)
                    for more in self.inbox.drain(limit=INBOX_BATCH - 1):  # what else waits: one _advance for all
                        self._dispatch(more.message, more.group)
                elif due is not None:
                    self._send_unreported()  # caught up with the inbox: where it stands, in one message
                self._advance()
                self._heartbeat()
            self._send_unreported()
        if self.finished:
            log.info("critic: finished after %d transitions", self.transitions)
        return 0

    # -------------------------------------------------------------- messages
    def _refuse(self, message: object, refusal: Refusal | str | None, detail: str = "") -> bool:
        """Count a refused message (True) or do nothing (None: accepted, False)."""
        if refusal is None:
            return False
        if isinstance(refusal, str):
            refusal = Refusal(refusal, detail)
        self.node.bad.refuse(message if isinstance(message, str) else message.TYPE, refusal.reason, refusal.detail)
        return True

    @staticmethod
    def _repeat(line: _Line, step: int, part: str, message: object) -> bool:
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
        if message.previous_action.size and float(abs(message.previous_action).max()) > 1.0 + 1e-4:
            return Refusal("action_out_of_range", "previous action outside [-1, 1]")
        return None

    def _dispatch(self, message: object, group: int = 0) -> None:
        """Handle one message of rollout ``group`` (the group its key names; batch replies: 0)."""
        if isinstance(message, OutcomeMessage | ObservationMessage):
            line = self.lines[group]
            part = "outcome" if isinstance(message, OutcomeMessage) else message.sender
            if part != "outcome" and (part not in self.team
                                      or self._refuse(message, self._observation_problem(message))):
                return
            verdict = line.epochs.check(message.epoch)
            if verdict == "old":  # a replayed capture of an older simulator: no false restart
                self._refuse(message, "old_epoch", f"epoch {message.epoch} < {line.epochs.epoch}")
                return
            if verdict == "new":
                log.warning("critic: simulator%s restarted (epoch %d, step ids from %d)",
                            f" of group {group}" if group else "", message.epoch, message.step)
                line.epochs.adopt(message.epoch)
                line.assembler.restart_from(message.step)
                line.restarts += 1
                line.popped = None
            elif self._repeat(line, message.step, part, message):
                return  # republished by the simulator / resent by an agent: held or stored already
            self._refuse(message, line.assembler.add(message.step, part, message), f"step {message.step}")
        elif isinstance(message, BatchReply):
            if self.round is not None and message.batch_id == self.round.batch_id and message.sender in self.team:
                r = self.round
                empty = message.target_actions.shape[0] == 0 and len(r.batch.index) > 0
                if message.sender in r.replies:
                    if not repeats(r.replies[message.sender], message):  # else: the same reply, sent again
                        self._refuse(message, "duplicate_reply", f"batch {message.batch_id}")
                elif empty:
                    if message.sender not in r.with_slices:
                        self._request(message.sender, with_slices=True)  # it no longer holds them: send them
                    # else: once per agent and round (an answer to a request sent again, or a forgery)
                else:
                    self.round.replies[message.sender] = message

    # ------------------------------------------------------------ step logic
    def _advance(self) -> None:
        """Lockstep: store step t, run its update rounds, then report progress (agents wait for it).
        Otherwise: store and report every step as soon as it is complete, and update in between."""
        while True:
            if self.round is not None:
                if not self._finish_round():
                    return
                continue
            if self.current_step is not None and (self.rounds_left == 0 or not self.s.lockstep):
                weights_sent = self.sync_pending
                if weights_sent:
                    self._send_weights()
                self._copies_observe()
                self._report(self.lines[self.current_group], self.current_step, urgent=weights_sent)
                self.current_step = None
                if self.checkpoint_due:  # once the step is done: its rounds, its sending, what the agents act on
                    self.checkpoint_due = False
                    self._save_checkpoint()
                if self.s.max_transitions and self.transitions >= self.s.max_transitions:
                    self._publish_metrics(0)
                    self.finished = True
                    return
                continue
            if self.rounds_left > 0 and (self.s.lockstep or not any(line.assembler.ready() for line in self.lines)):
                self.rounds_left -= 1
                if self.copies:
                    self._local_round()
                else:
                    self._start_round()
                continue
            line, step = self._pop()
            if step is None:
                return
            line.popped = step
            self._store(line, *step)
            if not self.s.lockstep:  # updates slower than the env: do what keeps up, keep every transition
                self.rounds_left = min(self.rounds_left, self.s.max_backlog_rounds)

    def _pop(self) -> tuple[_Line, tuple[int, dict] | None]:
        """The next complete step of some group, taking the groups in turn (one group: its next step)."""
        n = len(self.lines)
        for k in range(n):
            line = self.lines[(self._next_line + k) % n]
            step = line.assembler.pop()
            if step is not None:
                self._next_line = (line.index + 1) % n
                return line, step
        return self.lines[0], None

    def _report(self, line: _Line, step: int, urgent: bool = False) -> None:
        """Progress up to ``step``: sent now in lockstep where the agents wait for it (every step of the paper's round;
        with the actors here, the steps weights were sent at, ``urgent``), else batched as when free-running."""
        line.last_progress = CriticProgress(run=self.node.run, sender="critic", episode=0, step=step,
                                            epoch=line.epochs.epoch or 0,
                                            transitions=self.transitions, updates=self.critic.updates,
                                            gradients=self.gradients_sent)
        line.unreported += 1
        # With the actors here, an agent waits only at a weight sending or FREE_RUN_LEAD steps behind: a report per
        # step would cost the critic a message and every agent a wake-up per step for nothing.
        waited_for = self.s.lockstep and (not self.copies or urgent)
        if waited_for or line.unreported >= PROGRESS_BATCH_STEPS:
            self._send_progress(line)
        if step % self.s.metrics_every == 0 and line.index == 0:
            self._publish_metrics(step)

    def _send_progress(self, line: _Line) -> None:
        """Tell the agents how far group ``line`` is stored, once what it acknowledges is journaled."""
        if self.store is not None:
            self.store.flush(self._counters())
        line.progress_pub.put(line.last_progress)
        line.last_progress_sent = time.monotonic()
        line.unreported = 0

    def _send_unreported(self) -> None:
        for line in self.lines:
            if line.unreported:
                self._send_progress(line)

    def _heartbeat(self) -> None:
        """While waiting, send again what the agents may have missed (``protocol.faults``): the requests
        of the round in flight to the agents that have not replied, or the last progress."""
        now = time.monotonic()
        if self.round is not None:
            r = self.round
            if now - r.sent > self.timeouts.resend_s:
                for agent in self.team:
                    if agent not in r.replies:
                        self.counters["requests_resent"] += 1
                        self._request(agent, with_slices=agent in r.with_slices)
                r.sent = now
        else:
            for line in self.lines:
                if line.last_progress is not None and now - line.last_progress_sent > self.timeouts.resend_s:
                    self.counters["progress_resent"] += 1
                    self._send_progress(line)

    def _store(self, line: _Line, t: int, parts: dict) -> None:
        """Store group ``line``'s step ``t``: the start of an episode, or the transition into it."""
        g = line.index
        self.current_group = g
        outcome: OutcomeMessage = parts["outcome"]
        observations = [parts[a].observation for a in self.team]
        actions = [parts[a].previous_action for a in self.team]
        if [o.size for o in observations] != self.obs_dims:
            log.warning("critic: step %d has observation sizes %s, expected %s; skipped", t,
                        [o.size for o in observations], self.obs_dims)
            self.node.bad.refuse("observation", "bad_size", f"step {t}")
            self.current_step = t
            return
        if not all(parts[a].heard_all for a in self.team):
            # A peer's message is missing from o_t (zeros stand in): no transition into or out of it is stored.
            self.counters["unheard_skipped"] += 1
            self.replay.end_episode(g)
            line.previous_episode, line.previous_step, self.current_step = outcome.episode, t, t
            return
        if outcome.commands_missing and not outcome.episode_start:
            self.counters["unexecuted_skipped"] += 1  # the simulator hovered instead of the reported action
        continues = transition_continues(
            episode_start=outcome.episode_start, open_episode=self.replay.open_frame(g) >= 0, step=t,
            previous_step=line.previous_step, episode=outcome.episode, previous_episode=line.previous_episode,
            actions_complete=[a.size for a in actions] == self.action_dims,
            commands_executed=not outcome.commands_missing)
        line.previous_step = t
        ended = outcome.terminated or outcome.truncated
        if outcome.episode_start or not continues:
            if not outcome.episode_start:
                self.counters["episode_breaks"] += 1  # a gap, a restarted peer or an unexecuted action
            self.replay.start_episode(observations, stream=g)
            self._frame_written(line, t, [self.replay.open_frame(g)])
            self.tally.start(g)
            if ended:
                self.tally.step(0.0, True, outcome.success, stream=g)
        else:
            completed = self.replay.open_frame(g)
            self.replay.add(actions, outcome.reward, outcome.terminated, observations, stream=g)
            self.transitions += 1
            self._frame_written(line, t, [completed, self.replay.open_frame(g)])
            self.tally.step(outcome.reward, ended, outcome.success, stream=g)
            self.rounds_left += self.credit.rounds_after(self.transitions)
            self.sync_pending = bool(self.copies) and sync_due(self.transitions, self.s.learning_starts,
                                                               self.s.actor_sync_every)
            self.checkpoint_due = bool(self.s.checkpoint_every) and self.transitions % self.s.checkpoint_every == 0
        self.critic.observe([o[None] for o in observations])
        if self.copies and not ended and self.transitions >= self.s.learning_starts:
            self.acted_on = observations  # the agents act on these next (never on an episode's last observation)
        line.previous_episode = outcome.episode
        self.current_step = t

    def _copies_observe(self) -> None:
        """The actor copies take into their running statistics what the agents act on, after the step's rounds and
        weight sending, as an agent's own actor does when it acts next: the copies then learn exactly what the
        agents' actors would (with weights every transition as float32, the paper's round, bit for bit)."""
        if self.acted_on is not None:
            for copy, o in zip(self.copies, self.acted_on, strict=True):
                copy.observe_for_norm(o)
            self.acted_on = None

    def _frame_written(self, line: _Line, t: int, changed: list[int]) -> None:
        """Note the frame just written for group ``line``'s step ``t`` and journal the ``changed`` slots."""
        k = self.replay.open_frame(line.index)
        self.frames_written += 1
        self.frame_steps[k], self.frame_epochs[k], self.frame_groups[k] = t, line.restarts, line.index
        if self.store is not None:
            self.store.mark(changed)  # journaled before the step is acknowledged (``_send_progress``)

    def _counters(self) -> dict[str, int]:
        """What the replay on disk keeps beside the frames (the newest record wins on restart)."""
        lines = {}
        for line in self.lines:
            lines.update({f"restarts_{line.index}": line.restarts, f"popped_{line.index}": line.assembler.last_popped,
                          f"sim_epoch_{line.index}": line.epochs.epoch or 0})
        return {"written": self.frames_written, "transitions": self.transitions, "batch_id": self.batch_id,
                "gradients_sent": self.gradients_sent, **lines}

    # ---------------------------------------------------------- update round
    def _start_round(self) -> None:
        batch = sample_batch(self.replay, self.critic.config, self.rng)
        self.batch_id += 1
        self.round = _Round(self.batch_id, batch, time.monotonic(), {}, self.critic.next_update_has_actor_round(),
                            sent=time.monotonic())
        restarts = np.array([line.restarts for line in self.lines])
        stale = any((self.frame_epochs[i] != restarts[self.frame_groups[i]]).any()
                    for i in (batch.index, batch.next_index))
        for agent in self.team:
            self._request(agent, with_slices=self.s.send_slices or bool(stale))

    def _local_round(self) -> None:
        """The whole round here, with the copies of the actors (``critic.rounds.local_round``)."""
        metrics, actor_metrics = local_round(self.critic, sample_batch(self.replay, self.critic.config, self.rng),
                                             self.copies)
        for agent, m in zip(self.team, actor_metrics, strict=True):
            metrics.update({f"{agent}/{k}": v for k, v in m.items()})
        self.means.add(metrics)

    def _send_weights(self) -> None:
        """Each agent its copy's weights, as the wire carries them; counted where Q-gradients are counted."""
        self.sync_pending = False
        self.gradients_sent += 1
        for agent, copy in zip(self.team, self.copies, strict=True):
            self.weights_pubs[agent].put(ActorWeights(
                run=self.node.run, sender="critic", episode=0, step=self.current_step or 0,
                epoch=self.epochs.epoch or 0, version=self.gradients_sent,
                weights=wire_floats(copy.actor_weights(), self.s.update_wire_dtype)))

    def _request(self, agent: str, with_slices: bool) -> None:
        r, i = self.round, self.team.index(agent)
        m = len(r.batch.index)
        none = np.zeros((0, self.obs_dims[i]), np.float32)
        wire = self.s.update_wire_dtype  # the agent decodes float32 / int64 whatever travels
        self.request_pubs[agent].put(BatchRequest(
            run=self.node.run, sender="critic", episode=0, step=self.current_step or 0, batch_id=r.batch_id,
            epoch=self.epochs.epoch or 0, gradients_before=self.gradients_sent,
            steps=wire_ids(self._frame_keys(r.batch.index)), next_steps=wire_ids(self._frame_keys(r.batch.next_index)),
            observations=wire_floats(r.batch.obs[i] if with_slices else none, wire),
            next_observations=wire_floats(r.batch.next_obs[i] if with_slices else none, wire),
            want_policy_actions=r.want_policy_actions))
        if with_slices and m:
            self.counters["slices_sent"] += 1
            r.with_slices = r.with_slices | {agent}

    def _frame_keys(self, frames: np.ndarray) -> np.ndarray:
        """How the agents know these replay frames (``protocol.keys.frame_key``: the step ids, with one group)."""
        return keys.frame_key(self.frame_groups[frames], self.frame_steps[frames], len(self.lines))

    def _finish_round(self) -> bool:
        r = self.round
        if len(r.replies) < len(self.team):
            if time.monotonic() - r.started > self.timeouts.reply_s:
                log.warning("critic: no reply to batch %d from %s; round abandoned", r.batch_id,
                            sorted(set(self.team) - set(r.replies)))
                self.counters["rounds_abandoned"] += 1
                self.round = None
                return True
            return False
        self.round = None
        m = len(r.batch.index)
        replies = [r.replies[a] for a in self.team]
        want = (m if r.want_policy_actions else 0)
        problems = [actions_problem(name, actions, rows, d)
                    for rep, d in zip(replies, self.action_dims, strict=True)
                    for name, actions, rows in (("actions", rep.actions, want),
                                                ("target_actions", rep.target_actions, m))]
        if any(problems):
            self._refuse("batch_reply", next(p for p in problems if p is not None))
            self.counters["rounds_abandoned"] += 1
            return True
        target_actions = [torch.from_numpy(rep.target_actions) for rep in replies]
        policy_actions = [torch.from_numpy(rep.actions) for rep in replies] if r.want_policy_actions else None
        metrics, grads = critic_round(self.critic, r.batch, target_actions, policy_actions)
        self.means.add(metrics)
        if grads is not None:
            for agent, grad in zip(self.team, grads, strict=True):
                self.gradient_pubs[agent].put(QGradient(
                    run=self.node.run, sender="critic", episode=0, step=self.current_step or 0,
                    epoch=self.epochs.epoch or 0, batch_id=r.batch_id,
                    dq_da=wire_floats(grad.numpy(), self.s.update_wire_dtype)))
            self.gradients_sent += 1
        return True

    # --------------------------------------------------------------- metrics
    def _publish_metrics(self, step: int) -> None:
        values = {f"critic/{k}": v for k, v in self.means.pop().items()}
        values.update({f"critic/{k}": float(v) for k, v in self.counters.items()})
        values["critic/transitions"] = float(self.transitions)
        values["critic/steps_overtaken"] = float(sum(line.assembler.overtaken for line in self.lines))  # given up
        values["critic/replay_size"] = float(len(self.replay))
        values["critic/bad_input"] = float(self.node.bad.total)
        elapsed = time.monotonic() - self.started
        if elapsed > 0:
            values["train/env_steps_per_s"] = (self.transitions - self.started_transitions) / elapsed
        values.update({f"train/{k}": v for k, v in self.tally.means().items()})
        self.node.publish_metrics(self.metrics_pub, step, 0, values)

    # ----------------------------------------------------------- checkpoints
    def _layouts_record(self) -> list[dict]:
        return [layout_record(layout) for layout in self.layouts]

    def _save_checkpoint(self) -> None:
        if not self.s.checkpoint_path or self.critic is None or self.checkpoint_refused:
            return
        if self.store is not None:
            self.store.compact(self._counters())  # the steps journaled since the last checkpoint, as one increment
        path = save_checkpoint(self.s.checkpoint_path, {
            "critic": self.critic.state_dict(), "rng": self.rng.bit_generator.state, "transitions": self.transitions,
            "actor_copies": [copy.state_dict() for copy in self.copies],
            "update_credit": self.credit.credit, "rounds_left": self.rounds_left, "batch_id": self.batch_id,
            "gradients_sent": self.gradients_sent,
            "group_restarts": [line.restarts for line in self.lines], "layouts": self._layouts_record()})
        log.info("critic: checkpoint saved to %s (%d transitions, %d in replay)", path, self.transitions,
                 len(self.replay))

    def _load_checkpoint(self) -> None:
        """Resume from the checkpoint and the replay on disk, if any; ``CheckpointError`` (naming the file) if
        either cannot be read or was made for other layouts: then neither is loaded nor ever overwritten."""
        try:
            state = restore(self.s.checkpoint_path, self._apply_checkpoint)
            try:
                counters = self.store.load() if self.store is not None else None
            except ReplayFolderError as err:
                raise CheckpointError(str(err)) from err
        except CheckpointError:
            self.checkpoint_refused = True
            raise
        if counters is not None:  # the journal's counters are the newest: the network may be older
            self.frames_written = int(counters["written"])
            self.transitions = self.started_transitions = int(counters["transitions"])
            self.batch_id = max(self.batch_id, int(counters["batch_id"]))
            self.gradients_sent = max(self.gradients_sent, int(counters["gradients_sent"]))
            for line in self.lines:
                line.restarts = int(counters.get(f"restarts_{line.index}", line.restarts))
                if counters.get(f"sim_epoch_{line.index}") == (line.epochs.epoch or 0):  # the same simulator
                    line.stored_before_restart = int(counters[f"popped_{line.index}"])
                    line.assembler.last_popped = max(line.assembler.last_popped, line.stored_before_restart)
                else:  # it restarted while this critic was down: its step ids may start again
                    line.restarts += 1
            unknown = self.frame_groups >= len(self.lines)  # of a group this run no longer has: sent as slices
            self.frame_epochs[unknown], self.frame_groups[unknown] = -1, 0
        if state is not None or counters is not None:
            log.info("critic: resumed from %s (%d transitions, %d in replay%s)", self.s.checkpoint_path,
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
        self.rng.bit_generator.state = state["rng"]
        self.transitions = self.started_transitions = int(state["transitions"])
        self.credit.credit = float(state["update_credit"])
        self.rounds_left = int(state.get("rounds_left", 0))  # free-running: the rounds owed when it was saved
        self.batch_id = int(state["batch_id"])
        self.gradients_sent = int(state["gradients_sent"])
        for line, restarts in zip(self.lines, state["group_restarts"], strict=False):
            line.restarts = int(restarts)
