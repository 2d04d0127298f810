"""The agent process: wires topics to one ``AgentLearner`` (see ``protocol.keys`` for the contract).

One event loop, one inbox: the simulator's state/image/outcome for this agent,
the other agents' messages, and the critic's batch requests, Q-gradients and
progress all arrive in one queue, so the critic's requests are handled in the
order it sent them and nothing is ever waited for inside a Zenoh callback.

Per step ``t``: observe (abstract observation o_i(t), sent to the critic with
the action that led to it) -> in lockstep mode, serve the critic's update
round until its progress reaches ``t`` -> encoder update on its cadence ->
act (command on the onboard link, message to the others), unless ``t`` is
the last step of its episode. The numbers all come from pure calls the serial
trainer makes too: ``AgentLearner.round_actions`` / ``apply_q_gradient`` for the
update round and ``agents.messages`` for what the agent hears; this node only
moves messages.

Rollout groups (``groups`` > 1): the one agent process serves every group's simulator, one actor
for all (as in the paper). Everything of the lockstep is kept per group (``_Group``: the step
being assembled, the phase, the messages heard, the critic's progress, the epoch), the learner,
the update round and the store of what it sent (by ``protocol.keys.frame_key``) are shared,
and the groups that are ready to act together act in one batched forward pass.

What it believes follows ``protocol.trust``: messages of another epoch, step ids outside
the window, slices, images and gradients of the wrong shape, gradients that are not finite
or longer than ``max_q_gradient_norm``, and critic progress beyond what this agent has
observed are refused and counted (``node.bad``) and change nothing; a copy of what it holds
or handled lately (the simulator republishing the step it waits on, a peer resending its
message: ``protocol.faults``) is no refusal, and a republished step it has handled makes it
resend what it sent for it. A checkpoint that cannot be read or was made for other spaces is
refused with ``CheckpointError`` naming the file: the role exits (code 78, no restart) and
never overwrites it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
import torch

from agents.learner import AgentLearner
from agents.messages import peers_of, received_messages
from agents.sent_observations import SentObservations
from common.checkpoint import CheckpointError, checkpoint_problem, layout_record, restore, save_checkpoint
from common.schedules import ACTOR_HOMES, sync_due
from common.tally import MetricMeans
from protocol import keys
from protocol.bus import ask, serve
from protocol.codec import wire_floats
from protocol.faults import FREE_RUN_LEAD, GradientCount, Timeouts
from protocol.keys import Role
from protocol.layout import IMAGE, STATE
from protocol.lockstep import StepAssembler
from protocol.node import NodeRuntime
from protocol.schemas import (
    ActorWeights,
    AgentMessage,
    AgentSpecMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    ImageMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
)
from protocol.trust import (
    MAX_WAITING_REQUESTS,
    EpochGate,
    Refusal,
    batch_request_problem,
    gradient_problem,
    in_window,
    repeats,
    weights_problem,
)

log = logging.getLogger("l2c.agent")

OUTCOME = "outcome"
"""The step assembler's name for the simulator's outcome of a step (beside ``STATE`` and ``IMAGE``)."""


@dataclass
class AgentNodeSettings:
    """What the agent node needs besides its learner (filled in by ``l2c agent``)."""

    agent_id: str
    team: list[str]
    """Every agent of the team in a fixed order; received messages are concatenated in it."""
    lockstep: bool = True
    """Wait for the critic's progress before acting (deterministic, same as the serial trainer)."""
    learning_starts: int = 2_000
    """Random actions until this many transitions were made."""
    encoder_every: int = 0
    """Encoder update every k transitions (0: none after the pre-training burst)."""
    timeout_s: float = 30.0
    """The run's one timeout (``protocol.faults.Timeouts``): a peer's message is given up after a quarter of
    it (zeros, the observation marked unheard), the critic's progress (lockstep) after half of it."""
    checkpoint_path: str = ""
    """Where the learner and counters are saved (on exit and every ``checkpoint_every``)."""
    checkpoint_every: int = 0
    """Save every this many transitions (0: only on exit)."""
    metrics_every: int = 100
    """Publish metrics every this many steps."""
    max_q_gradient_norm: float = 1e3
    """Refuse a Q-gradient with a per-sample norm above this (a forged or broken one)."""
    update_wire_dtype: str = "float32"
    """How the batch replies' actions travel (``TrainConfig.update_wire_dtype``): float32 or float16."""

    groups: int = 1
    """Rollout groups (simulators) this agent serves, each with its own lockstep; one learner for all."""
    actors_learn_at: str = "agents"
    """``TrainConfig.actors_learn_at``: agents (this agent serves the update rounds and steps its actor down the
    Q-gradients) or critic (it acts with the weights the critic sends, and refuses update-round traffic). With the
    actors at the critic the lockstep waits for the critic only at the steps whose weights are due
    (``common.schedules.sync_due``), and otherwise only while it is more than ``FREE_RUN_LEAD`` steps behind: nothing
    the critic does in between changes the actions, so the simulator and the agents step on while the critic stores
    and learns, and the run stays exactly the serial trainer's."""
    actor_sync_every: int = 1_000
    """``TrainConfig.actor_sync_every`` (with the actors at the critic)."""

    def __post_init__(self) -> None:
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if self.actors_learn_at not in ACTOR_HOMES:
            raise ValueError(f"actors_learn_at must be one of {ACTOR_HOMES}, got {self.actors_learn_at!r}")


MAX_BATCHES = 16
"""Batches kept for their Q-gradient (the newest ones, in order of arrival)."""


class Phase(Enum):
    OBSERVE = "observe"
    WAIT_CRITIC = "wait_critic"
    ACT = "act"


@dataclass
class _Group:
    """What the agent keeps of one rollout group's lockstep (see the module's docstring)."""

    index: int
    command_pub: Any
    message_pub: Any
    observation_pub: Any
    assembler: StepAssembler | None = None
    epochs: EpochGate = field(default_factory=EpochGate)
    """The lifetime of this group's simulator that the agent follows (from its spaces, then its messages)."""
    phase: Phase = Phase.OBSERVE
    step: tuple[int, dict] | None = None
    count: int = 0
    """The agent's transition count (all groups) when this group's step was observed: the schedules' clock."""
    previous_action: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    observation: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    peer_messages: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    progress_step: int = -1
    progress_gradients: int = 0
    progress_at: float = 0.0
    waiting_since: float = 0.0
    heard_all: bool = True
    recent_actions: list[CommandMessage | AgentMessage] = field(default_factory=list)
    """What the agent sent lately in this group, sent again when a peer shows it missed it (protocol.faults)."""
    observation_message: ObservationMessage | None = None
    last_resend: float = 0.0
    handled: dict[int, OutcomeMessage] = field(default_factory=dict)
    """The outcomes of the last steps taken from the assembler: the simulator republishing one of
    them (the very same outcome) is a step heard again, answered by resending, not a stale or hostile input."""


class AgentNode:
    """One agent's process logic around an ``AgentLearner``."""

    def __init__(self, node: NodeRuntime, settings: AgentNodeSettings,
                 make_learner: Callable[[SpacesMessage], AgentLearner],
                 make_store: Callable[[AgentLearner], SentObservations] | None = None) -> None:
        self.node = node
        self.s = settings
        self.me = settings.agent_id
        self.peers = peers_of(settings.team, self.me)
        self.make_learner = make_learner
        self.make_store = make_store
        # Built by run() once the simulator has told this agent's spaces (the sizes depend on them).
        self.learner: AgentLearner | None = None
        self.sent: SentObservations | None = None
        self.has_camera = False
        self.transitions = 0
        """Transitions of every group (the schedules and the warm-up count them all, as the critic does)."""
        self.resumed_behind = False
        """Resumed from a checkpoint and not yet heard the critic's count (``_catch_up``)."""
        self.batches: dict[int, torch.Tensor] = {}
        # Q-gradients applied; compared with the critic's counts, since Zenoh keeps order per key only.
        self.gradients = GradientCount()
        self.timeouts = Timeouts(settings.timeout_s)
        self.waiting_requests: list[tuple[float, BatchRequest]] = []
        self.counters = {"message_timeouts": 0, "critic_timeouts": 0, "unknown_batches": 0, "store_misses": 0,
                         "replies_resent": 0, "resends": 0}
        # What this agent sent lately, sent again when a peer shows it missed it (protocol.faults).
        self.replies: dict[int, BatchReply] = {}
        self.last_give_up = 0.0
        self.checkpoint_refused = False
        """The checkpoint on disk cannot be used here (unreadable, or made for other spaces): it is neither
        loaded nor overwritten (the role exits with ``CheckpointError``)."""
        self.means = MetricMeans()
        # Topics: subscribed before run() announces this node.
        self.inbox = node.inbox(keys.STATE, self.me, (keys.IMAGE, self.me), (keys.OUTCOME, keys.ENV_ID),
                                (keys.MESSAGE, "*"), (keys.BATCH_REQUEST, self.me), (keys.Q_GRADIENT, self.me),
                                (keys.ACTOR_WEIGHTS, self.me), (keys.CRITIC_PROGRESS, "main"),
                                groups=range(settings.groups))
        self.weights_heard: ActorWeights | None = None
        """The last actor weights applied (actors trained at the critic)."""
        self.groups = [_Group(g, node.publisher(keys.COMMAND, self.me, group=g),
                              node.publisher(keys.MESSAGE, self.me, group=g),
                              node.publisher(keys.OBSERVATION, self.me, group=g)) for g in range(settings.groups)]
        self.reply_pub = node.publisher(keys.BATCH_REPLY, self.me)
        self.metrics_pub = node.publisher(keys.AGENT_METRICS, self.me, must_arrive=False)

    # ------------------------------------------------- group 0 (a one-group run's lockstep)
    @property
    def assembler(self) -> StepAssembler | None:
        return self.groups[0].assembler

    @property
    def step(self) -> tuple[int, dict] | None:
        return self.groups[0].step

    @property
    def peer_messages(self) -> dict[tuple[str, int], np.ndarray]:
        return self.groups[0].peer_messages

    @property
    def progress_step(self) -> int:
        return self.groups[0].progress_step

    @property
    def progress_gradients(self) -> int:
        return self.groups[0].progress_gradients

    @property
    def epochs(self) -> EpochGate:
        """Group 0's simulator lifetime: the epoch of the run's update round (batch requests, Q-gradients)."""
        return self.groups[0].epochs

    # ----------------------------------------------------------------- set-up
    def _learn_spaces(self) -> list[SpacesMessage] | None:
        """Every group's simulator's description of this agent's spaces (the same sizes in all groups)."""
        found: list[SpacesMessage] = []
        while not self.node.stopping and len(found) < len(self.groups):
            key = keys.data_key(self.node.run, keys.SPACES, self.me, len(found))
            spaces = ask(self.node.session, key, SpacesMessage, self.node.bad, self.node.run, timeout=2.0)
            if spaces is not None:
                found.append(spaces)
            else:
                log.info("%s: waiting for the simulator to describe my spaces (%s)", self.me, key)
        return found if len(found) == len(self.groups) else None

    def _build(self, spaces: SpacesMessage, *more: SpacesMessage) -> None:
        """The learner from group 0's ``spaces``; each group's lockstep from its own (``more``: groups 1 ..)."""
        every = [spaces, *more]
        sizes = {(s.vector_dim, tuple(s.image_shape), s.action_dim) for s in every}
        if len(sizes) > 1:
            raise ValueError(f"{self.me}: the groups' simulators describe different spaces {sorted(sizes)}: "
                             "every group must run the same task")
        self.learner = self.make_learner(spaces)
        self.sent = self.make_store(self.learner) if self.make_store else None
        self.has_camera = self.learner.spec.image_shape is not None
        for g, group_spaces in zip(self.groups, every, strict=False):
            g.assembler = StepAssembler([STATE, OUTCOME] + ([IMAGE] if self.has_camera else []),
                                        anchor=group_spaces.step)
            g.epochs = EpochGate(group_spaces.epoch)
        self._load_checkpoint()  # CheckpointError: the role exits (code 78) and never overwrites the file

    def _spec(self) -> AgentSpecMessage:
        # Epoch and current step (group 0's) tell a (re)starting critic where the run is.
        return dataclasses.replace(self.learner.spec.spec_message(self.node.run), epoch=self.epochs.epoch or 0,
                                   step=max(self.assembler.current or 0, 0))

    def _refuse(self, message: object, refusal: Refusal | str | None, detail: str = "") -> bool:
        """Count a refused message (True) or do nothing (None: accepted, False)."""
        if refusal is None:
            return False
        if isinstance(refusal, str):
            refusal = Refusal(refusal, detail)
        self.node.bad.refuse(getattr(message, "TYPE", "?"), refusal.reason, refusal.detail)
        return True

    def _part_problem(self, part: str, message: object) -> Refusal | None:
        spec = self.learner.spec
        if part == STATE and message.vector.shape != (spec.vector_dim,):
            return Refusal("state_bad_shape", f"{message.vector.shape}, expected ({spec.vector_dim},)")
        if part == IMAGE and message.image.shape != tuple(spec.image_shape):
            return Refusal("image_bad_shape", f"{message.image.shape}, expected {tuple(spec.image_shape)}")
        return None

    def _heard_again(self, g: _Group, part: str, message: object) -> bool:
        """A part of a step this agent took from the assembler lately, republished by the simulator while it
        waits on that step: its outcome must be the very one handled (anything else is stale, and refused)."""
        return part != OUTCOME or repeats(g.handled[message.step], message)

    def _same_epoch(self, message: object, g: _Group | None = None) -> bool:
        """``message`` is of the epoch followed in group ``g`` (default group 0's: the update round's)."""
        epochs = (g or self.groups[0]).epochs
        if epochs.check(message.epoch) == "same":
            return True
        self._refuse(message, "other_epoch", f"epoch {message.epoch}, following {epochs.epoch}")
        return False

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        if not self.node.wait_for({(Role.SIM, keys.instance_id(keys.ENV_ID, g.index)) for g in self.groups}):
            return 0
        spaces = self._learn_spaces()
        if spaces is None:
            return 0
        self._build(*spaces)
        with contextlib.ExitStack() as stack:
            queryable = serve(self.node.session, keys.data_key(self.node.run, keys.AGENT_SPEC, self.me), self._spec)
            stack.callback(queryable.undeclare)
            if self.s.lockstep and not self.node.wait_for({(Role.CRITIC, "main")}):
                return 0
            stack.callback(self._save_checkpoint)  # runs before the queryable goes
            # Only now may the simulator start stepping: everything this agent needs is subscribed.
            self.node.announce()
            log.info("%s: ready (obs %d, action %d, message %d, camera %s, lockstep %s, groups %d)", self.me,
                     self.learner.spec.obs_dim, self.learner.spec.action_dim, self.learner.spec.message_dim,
                     self.has_camera, self.s.lockstep, len(self.groups))
            while not self.node.stopping:
                received = self.inbox.get(timeout=0.2)
                if received is not None:
                    self._dispatch(received.message, received.group)
                # With nothing queued (a queued gradient is not lost), or at least every resend interval: a flood
                # keeps the inbox full, and giving up a gradient that then comes is corrected by the next request.
                if received is None or time.monotonic() - self.last_give_up > self.timeouts.resend_s:
                    self.last_give_up = time.monotonic()
                    self._give_up_lost_gradients()
                self._advance()
        return 0

    # -------------------------------------------------------------- messages
    def _dispatch(self, message: object, group: int = 0) -> None:
        """Handle one message of rollout ``group`` (the group its key names; ungrouped streams: 0)."""
        g = self.groups[group]
        if isinstance(message, StateMessage | ImageMessage | OutcomeMessage):
            part = {StateMessage: STATE, ImageMessage: IMAGE, OutcomeMessage: OUTCOME}[type(message)]
            if part == IMAGE and not self.has_camera:
                return
            verdict = g.epochs.check(message.epoch)
            if verdict == "old":  # a replayed capture of an older simulator: no false restart
                self._refuse(message, "old_epoch", f"epoch {message.epoch} < {g.epochs.epoch}")
                return
            if self._refuse(message, self._part_problem(part, message)):
                return
            if verdict == "new":
                log.warning("%s: simulator%s restarted (epoch %d, step ids from %d)", self.me,
                            f" of group {group}" if group else "", message.epoch, message.step)
                g.epochs.adopt(message.epoch)
                g.assembler.restart_from(message.step)
                if self.sent is not None:
                    self.sent.clear_group(group, len(self.groups))  # its step ids will be reused
                g.phase, g.step = Phase.OBSERVE, None
                g.progress_step = -1
                g.handled.clear()
            elif message.step in g.handled and self._heard_again(g, part, message):
                if part == OUTCOME:  # the simulator waits on a step this agent has handled: something got lost
                    self._resend(g, message.step)
                return
            elif repeats(g.assembler.held(message.step, part), message):
                return  # republished while the step waits for its other parts: held already
            self._refuse(message, g.assembler.add(message.step, part, message), f"step {message.step}")
        elif isinstance(message, AgentMessage):
            current = g.assembler.current or 0
            key = (message.sender, message.step)
            if message.sender not in self.peers or not self._same_epoch(message, g):
                return
            if message.message.shape != (self.learner.spec.message_dim,):
                self._refuse(message, "message_bad_size", f"{message.message.shape}")
            elif not in_window(message.step, current, g.assembler.window, behind=2):
                self._refuse(message, "message_outside_window", f"step {message.step}, now {current}")
            elif key in g.peer_messages:
                if not np.array_equal(g.peer_messages[key], message.message):  # else: resent, already heard
                    self._refuse(message, "duplicate_message", f"step {message.step}")
            else:
                g.peer_messages[key] = message.message
        elif isinstance(message, BatchRequest | QGradient) and self.s.actors_learn_at == "critic":
            self._refuse(message, "update_round_unexpected", "this run's actors learn at the critic")
        elif isinstance(message, ActorWeights):
            if self._same_epoch(message):
                self._apply_weights(message)
        elif isinstance(message, BatchRequest):
            if not self._same_epoch(message) or self._refuse(message, batch_request_problem(
                    message.steps, message.next_steps, message.observations, message.next_observations,
                    self.learner.spec.obs_dim)):
                return
            # A count ahead of ours waits (bounded) and is adopted after a resend interval: never refused, or a
            # burst of lost gradients (a flood fills the inbox) would leave every later request refused for ever.
            self.gradients.on_request(message.gradients_before)  # first contact, or a lower count: adopted
            if message.batch_id in self.replies:  # asked again: the reply was lost
                self.counters["replies_resent"] += 1
                self.reply_pub.put(self.replies[message.batch_id])
                return
            if any(r.batch_id == message.batch_id for _, r in self.waiting_requests):
                pass  # asked again while it waits: it is answered once
            elif len(self.waiting_requests) >= MAX_WAITING_REQUESTS:
                self._refuse(message, "requests_full", f"{len(self.waiting_requests)} waiting")
            else:
                self.waiting_requests.append((time.monotonic(), message))
            self._answer_ready_requests()
        elif isinstance(message, QGradient):
            if self._same_epoch(message):
                self._apply(message)
                self._answer_ready_requests()
        elif isinstance(message, CriticProgress):
            if not self._same_epoch(message, g):
                return
            if g.assembler.last_popped < 0:
                return  # heard before this agent observed anything (it has just started): nothing to judge it by
            if message.step > g.assembler.last_popped:  # the critic cannot be past what I observed
                self._refuse(message, "progress_ahead", f"step {message.step}, observed {g.assembler.last_popped}")
                return
            self.gradients.on_count(message.gradients)  # first contact (or after a restart): adopt its count
            self._catch_up(message)
            if message.step >= g.progress_step:
                if (message.step, message.gradients) != (g.progress_step, g.progress_gradients):
                    g.progress_at = time.monotonic()
                g.progress_step, g.progress_gradients = message.step, message.gradients

    def _catch_up(self, progress: CriticProgress) -> None:
        """Resumed from a checkpoint, this agent's transition count lags the run's by what it counted since (up to
        ``checkpoint_every``); the critic's count, kept exactly across any restart, is the run's. Adopt it once,
        if it is ahead by no more than that lag can be, so that schedules (noise, learning start, the encoder's
        pre-training burst) go on in step with the peers'."""
        if not self.resumed_behind:
            return
        self.resumed_behind = False
        lag = progress.transitions - self.transitions
        if 0 < lag <= self.s.checkpoint_every + FREE_RUN_LEAD * len(self.groups):
            log.info("%s: %d transitions behind the critic after resuming; counting from its %d", self.me, lag,
                     progress.transitions)
            self.transitions = progress.transitions
            for g in self.groups:
                g.count = self.transitions

    @property
    def gradients_applied(self) -> int | None:
        return self.gradients.applied

    def _give_up_lost_gradients(self) -> None:
        """A Q-gradient that a waiting request or the critic's progress counts has not come a resend interval
        after them, with nothing else queued: it was lost; adopt the critic's count (``GradientCount``)."""
        now = time.monotonic()
        for since, request in self.waiting_requests:
            if not self.gradients.ready(request.gradients_before) and now - since > self.timeouts.resend_s:
                log.warning("%s: Q-gradients before batch %d never came; counted lost", self.me, request.batch_id)
                self.gradients.give_up(request.gradients_before)
        for g in self.groups:
            if g.phase is Phase.WAIT_CRITIC and g.step is not None and g.progress_step >= g.step[0] \
                    and now - g.progress_at > self.timeouts.resend_s:
                self.gradients.give_up(g.progress_gradients)
        self._answer_ready_requests()

    def _answer_ready_requests(self) -> None:
        ready = [(t, r) for t, r in self.waiting_requests if self.gradients.ready(r.gradients_before)]
        for item in sorted(ready, key=lambda item: item[1].batch_id):
            self.waiting_requests.remove(item)
            self._answer(item[1])

    def _resend(self, g: _Group, step: int) -> None:
        """A peer missed what this agent sent (group ``g``'s simulator republished ``step``, which this agent has
        handled): send again its command for it, its messages of it and of the step before (what the peers need
        to observe it) and, while it waits for the critic, its observation of it."""
        now = time.monotonic()
        if now - g.last_resend < self.timeouts.resend_s / 2:
            return
        g.last_resend = now
        self.counters["resends"] += 1
        for sent in g.recent_actions:
            if isinstance(sent, CommandMessage) and sent.step == step:
                g.command_pub.put(sent)
            elif isinstance(sent, AgentMessage) and sent.step >= step - 1:
                g.message_pub.put(sent)
        if g.phase is Phase.WAIT_CRITIC and g.observation_message is not None:
            g.observation_pub.put(g.observation_message)

    def _answer(self, request: BatchRequest) -> None:
        """Reply mu'_i(o'_i) (and mu_i(o_i) when an actor round follows) for the critic's batch."""
        m = len(request.steps)
        if request.next_observations.shape[0] == m:
            obs, next_obs = request.observations, request.next_observations
        else:  # asked by step id: look up what this agent sent
            next_obs = self.sent.get(request.next_steps) if self.sent else None
            obs = self.sent.get(request.steps) if self.sent and request.want_policy_actions else None
            if next_obs is None or (request.want_policy_actions and obs is None):
                self.counters["store_misses"] += 1  # e.g. after a restart: the critic resends the slices
                obs = next_obs = None
        k = self.learner.spec.ext_action_dim
        actions = target_actions = np.zeros((0, k), np.float32)
        if next_obs is not None:
            batch = torch.from_numpy(obs) if request.want_policy_actions else None
            target, policy = self.learner.round_actions(torch.from_numpy(next_obs), batch)
            target_actions = target.numpy()
            if policy is not None:
                self.batches[request.batch_id] = batch
                actions = policy.numpy()
        wire = self.s.update_wire_dtype  # the critic decodes float32 whatever travels
        actions, target_actions = wire_floats(actions, wire), wire_floats(target_actions, wire)
        while len(self.batches) > MAX_BATCHES:  # the oldest arrival goes (batch ids may be forged)
            del self.batches[next(iter(self.batches))]
        reply = BatchReply(run=self.node.run, sender=self.me, episode=request.episode, step=request.step,
                           epoch=request.epoch, batch_id=request.batch_id, actions=actions,
                           target_actions=target_actions)
        if next_obs is not None:  # kept, in case the critic asks again (its copy was lost)
            self.replies[request.batch_id] = reply
            while len(self.replies) > MAX_BATCHES:  # the oldest arrival goes, as for the batches
                del self.replies[next(iter(self.replies))]
        self.reply_pub.put(reply)

    def _apply(self, gradient: QGradient) -> None:
        obs = self.batches.get(gradient.batch_id)
        # Checked even for a batch this agent no longer holds: only a gradient the critic could have sent may move
        # the count (a forged one would inflate it).
        rows = obs.shape[0] if obs is not None else (len(gradient.dq_da) if gradient.dq_da.ndim else 0)
        if self._refuse(gradient, gradient_problem(gradient.dq_da, rows, self.learner.spec.ext_action_dim,
                                                   self.s.max_q_gradient_norm)):
            return  # a held batch stays: the critic's real gradient may still come
        if obs is None:
            self.counters["unknown_batches"] += 1
        else:
            del self.batches[gradient.batch_id]
            self.replies.pop(gradient.batch_id, None)
            self.means.add(self.learner.apply_q_gradient(obs, torch.from_numpy(gradient.dq_da)))
        self.gradients.on_gradient()  # applied, or counted by the critic for a batch gone here: stay in step

    def _apply_weights(self, message: ActorWeights) -> None:
        """Act with the critic's weights from now on: only a newer sending, of this actor's size, finite."""
        if self.s.actors_learn_at != "critic":
            self._refuse(message, "weights_unexpected", "this run's actors learn at the agents")
            return
        last = self.weights_heard
        if last is not None and message.version <= last.version:
            if not (message.version == last.version and repeats(last, message)):  # else: sent again, applied
                self._refuse(message, "weights_old", f"version {message.version}, applied {last.version}")
            return
        if self._refuse(message, weights_problem(message.weights, self.learner.actor_weights_size())):
            return
        try:
            self.learner.load_actor_weights(message.weights)
        except ValueError as err:
            self._refuse(message, "weights_bad_values", str(err))
            return
        self.weights_heard = message
        self.gradients.on_numbered(message.version)

    # ------------------------------------------------------------ step logic
    def _advance(self) -> None:
        """Move every group through observe -> wait for the critic -> act as far as the data allows; the groups
        that are ready to act together act in one batched forward pass."""
        while True:
            ready = [g for g in self.groups if self._until_act(g)]
            if not ready:
                return
            self._act(ready)

    def _until_act(self, g: _Group) -> bool:
        """Advance group ``g`` up to acting; True when it is ready to act."""
        if g.phase is Phase.OBSERVE:
            if not self._observe(g):
                return False
            g.phase = Phase.WAIT_CRITIC
        if g.phase is Phase.WAIT_CRITIC:
            if self._critic_behind(g):
                if time.monotonic() - g.waiting_since < self.timeouts.critic_s:
                    return False
                self.counters["critic_timeouts"] += 1
                log.warning("%s: no critic progress for step %d; acting without it", self.me, g.step[0])
            g.phase = Phase.ACT
        return True

    def _critic_behind(self, g: _Group) -> bool:
        """Whether group ``g``'s step waits for the critic: in lockstep until it has done this step's update
        round; free-running only while a critic it has heard is more than ``FREE_RUN_LEAD`` steps behind
        (bounded staleness; a run without a critic is not held back)."""
        t = g.step[0]
        if self.s.lockstep and self.s.actors_learn_at == "critic" and not sync_due(
                g.count, self.s.learning_starts, self.s.actor_sync_every):
            # No weights are due for this step, so the critic's progress cannot change the action: wait only to
            # stay within FREE_RUN_LEAD of it (the critic's step window, its bounded backlog), and until it has
            # reported at all (a critic still starting up would otherwise be left hundreds of steps behind).
            return g.progress_step < 0 or t - g.progress_step > FREE_RUN_LEAD
        if self.s.lockstep:
            return g.progress_step < t or (self.gradients_applied or 0) < g.progress_gradients
        return g.progress_step >= 0 and t - g.progress_step > FREE_RUN_LEAD

    def _observe(self, g: _Group) -> bool:
        if g.step is None:
            g.step = g.assembler.pop()
            if g.step is None:
                return False
            g.handled[g.step[0]] = g.step[1][OUTCOME]
            for old in sorted(g.handled)[:-2]:  # the step in flight and the one before it
                del g.handled[old]
            g.waiting_since = time.monotonic()
        t, parts = g.step
        outcome: OutcomeMessage = parts[OUTCOME]
        received = self._received(g, t, outcome.episode_start)
        if received is None:
            return False
        image = parts[IMAGE].image if self.has_camera else None
        if image is not None:
            self.learner.observe_image(image)
        g.observation = self.learner.abstract_observation(parts[STATE].vector, image, received)
        if self.sent is not None:
            self.sent.put(keys.frame_key(g.index, t, len(self.groups)), g.observation)
        if outcome.episode_start:
            g.previous_action = np.zeros(0, np.float32)
        else:
            self.transitions += 1
        g.count = self.transitions
        g.observation_message = ObservationMessage(
            run=self.node.run, sender=self.me, episode=outcome.episode, step=t, epoch=outcome.epoch,
            observation=g.observation.astype(np.float32), previous_action=g.previous_action,
            heard_all=g.heard_all)
        g.observation_pub.put(g.observation_message)
        for key in [k for k in g.peer_messages if k[1] < t]:
            del g.peer_messages[key]
        return True

    def _received(self, g: _Group, t: int, episode_start: bool) -> np.ndarray | None:
        """The other agents' messages of step t-1 in group ``g`` (``agents.messages``); None while still waiting."""
        size = self.learner.spec.message_dim
        g.heard_all = True
        if episode_start or size == 0:
            return received_messages(self.peers, {}, size)
        heard = {p: g.peer_messages[(p, t - 1)] for p in self.peers if (p, t - 1) in g.peer_messages}
        missing = [p for p in self.peers if p not in heard]
        if missing:
            if time.monotonic() - g.waiting_since < self.timeouts.message_s:
                return None
            self.counters["message_timeouts"] += 1
            g.heard_all = False  # the critic stores no transition through this observation
            log.warning("%s: no message of step %d from %s; using zeros (marked unheard)", self.me, t - 1, missing)
        return received_messages(self.peers, heard, size)

    def _act(self, ready: list[_Group]) -> None:
        """Act in every group of ``ready`` (each has observed its step and may act on it)."""
        acting: list[_Group] = []
        for g in ready:
            t, parts = g.step
            outcome: OutcomeMessage = parts[OUTCOME]
            g.phase = Phase.OBSERVE
            if not outcome.episode_start:
                self.means.add(self.learner.scheduled_encoder_steps(g.count, self.s.encoder_every))
            if self.s.checkpoint_every and not outcome.episode_start and g.count % self.s.checkpoint_every == 0:
                self._save_checkpoint()
            if t % self.s.metrics_every == 0 and g.index == 0:
                self._publish_metrics(t, outcome.episode)
            if not (outcome.terminated or outcome.truncated):  # never act on an episode's last observation
                acting.append(g)
        learned = [g for g in acting if g.count >= self.s.learning_starts]
        actions = {}
        if len(learned) > 1:  # one forward pass for the groups acting together
            batch = self.learner.act_batch(np.stack([g.observation for g in learned]), [g.count for g in learned],
                                           explore=True)
            actions = {g.index: a for g, a in zip(learned, batch, strict=True)}
        for g in acting:
            if g.count < self.s.learning_starts:
                action = self.learner.random_action()
            elif g.index in actions:
                action = actions[g.index]
            else:
                action = self.learner.act(g.observation, g.count, explore=True)
            self._send_action(g, action)
        for g in ready:
            g.step = None

    def _send_action(self, g: _Group, action: np.ndarray) -> None:
        t, parts = g.step
        outcome: OutcomeMessage = parts[OUTCOME]
        g.previous_action = action.astype(np.float32)
        k = self.learner.spec.action_dim
        head = {"run": self.node.run, "sender": self.me, "episode": outcome.episode, "step": t,
                "epoch": outcome.epoch}
        sent: list[CommandMessage | AgentMessage] = []
        if k:
            sent.append(CommandMessage(command=g.previous_action[:k], **head))
            g.command_pub.put(sent[-1])
        if self.learner.spec.message_dim:
            sent.append(AgentMessage(message=g.previous_action[k:], **head))
            g.message_pub.put(sent[-1])
        g.recent_actions = (g.recent_actions + sent)[-2 * len(sent):] if sent else g.recent_actions

    # --------------------------------------------------------------- metrics
    def _publish_metrics(self, step: int, episode: int) -> None:
        values = {f"agent/{self.me}/{k}": v for k, v in self.means.pop().items()}
        values.update({f"agent/{self.me}/{k}": float(v) for k, v in self.counters.items()})
        values[f"agent/{self.me}/transitions"] = float(self.transitions)
        values[f"agent/{self.me}/steps_overtaken"] = float(sum(g.assembler.overtaken for g in self.groups))
        values[f"agent/{self.me}/bad_input"] = float(self.node.bad.total)
        self.node.publish_metrics(self.metrics_pub, step, episode, values)

    # ----------------------------------------------------------- checkpoints
    def _layout(self) -> dict:
        return layout_record(self.learner.spec)

    def _save_checkpoint(self) -> None:
        if not self.s.checkpoint_path or self.learner is None or self.checkpoint_refused:
            return
        path = save_checkpoint(self.s.checkpoint_path, {"learner": self.learner.state_dict(),
                                                        "transitions": self.transitions,
                                                        "gradients_applied": self.gradients.applied,
                                                        "layout": self._layout()})
        log.info("%s: checkpoint saved to %s (%d transitions)", self.me, path, self.transitions)

    def _load_checkpoint(self) -> None:
        """Resume from the checkpoint if there is one; ``CheckpointError`` (naming the file) if it cannot be read
        or was made for other spaces: then it is neither loaded nor ever overwritten by this node."""
        def apply(state: dict) -> None:
            problem = checkpoint_problem(state.get("layout"), self._layout())
            if problem is not None:
                raise ValueError(f"made for other spaces: {problem}")
            self.learner.load_state_dict(state["learner"])
            self.transitions = int(state["transitions"])
            self.resumed_behind = True

        try:
            state = restore(self.s.checkpoint_path, apply)
        except CheckpointError:
            self.checkpoint_refused = True
            raise
        if state is None:
            return
        log.info("%s: resumed from %s (%d transitions)", self.me, self.s.checkpoint_path, self.transitions)
