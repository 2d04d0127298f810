"""The agent's protocol state machine (pure: no bus): messages in, what to send out (``protocol.outbox``).

Per step ``t`` of each rollout group: observe (abstract observation o_i(t), sent to the critic with the action
that led to it) -> in lockstep mode, wait until the critic's progress reaches ``t`` -> encoder update on its
cadence -> act (command on the onboard link, message to the others), unless ``t`` is the last step of its
episode. Everything of the lockstep is kept per group (``AgentLine``); the learner, the update round
(``agents.update_round``) and the store of what it sent are shared, and the groups that are ready to act together
act in one batched forward pass. What it believes follows ``protocol.trust`` (see ``agents.node``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from agents.learner import AgentLearner
from agents.lines import OUTCOME, PART_OF, AgentLine, Phase
from agents.link import DEFAULT_HORIZON, EpisodeLink, Link, dropout
from agents.messages import Hearing, peers_of
from agents.sent_observations import SentObservations
from agents.update_round import RoundServer
from common.checkpoint import KEPT_SAVES, CheckpointFile, checkpoint_problem, layout_record
from common.schedules import sync_due
from common.tally import MetricMeans
from protocol import keys
from protocol.errors import RefusalKind
from protocol.faults import FREE_RUN_LEAD, Timeouts, peer_message_lost
from protocol.follower import Lifetime
from protocol.layout import IMAGE, STATE
from protocol.lockstep import StepAssembler
from protocol.outbox import Outgoing, ProtocolState
from protocol.schemas import (
    ActorWeights,
    AgentMessage,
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
from protocol.trust import BadInputLog, EpochGate, Refusal, bounded_problem, in_window, repeats

if TYPE_CHECKING:
    from agents.node import AgentNodeSettings

log = logging.getLogger("l2c.agent")

OUT_OF_RANGE = RefusalKind.MESSAGE_OUT_OF_RANGE.value


class AgentProtocol(ProtocolState):
    """One agent's lockstep in every group around its ``AgentLearner``."""

    def __init__(self, settings: AgentNodeSettings, run: str, bad: BadInputLog, learner: AgentLearner,
                 sent: SentObservations | None, spaces: Sequence[SpacesMessage],
                 reset_seed: Callable[[int, int, int], int] | None = None) -> None:
        """``spaces``: each group's simulator's description of this agent's spaces (where its run stands) and of the
        task's link. ``reset_seed``: (simulator seed, episode, group) -> that episode's reset seed (the run's rule,
        ``deploy.build.seeds.episode_seed``), from which the link's draws follow; needed only with a lossy link or
        message dropout (ValueError without it then)."""
        super().__init__(run, bad)
        self.s = settings
        self.me = settings.agent_id
        self.peers = peers_of(settings.team, self.me)
        self.learner = learner
        self.sent = sent
        self.has_camera = learner.spec.image_shape is not None
        self.timeouts = Timeouts(settings.timeout_s)
        self.counters = {"message_timeouts": 0, "critic_timeouts": 0, "unknown_batches": 0, "store_misses": 0,
                         "replies_resent": 0, "resends": 0, "link_lost": 0}
        self.means = MetricMeans()
        self.rounds = RoundServer(self, self.me, learner, sent, self.timeouts, self.counters, self.means,
                                  settings.max_q_gradient_norm, settings.update_wire_dtype)
        parts = [STATE, OUTCOME] + ([IMAGE] if self.has_camera else [])
        self.groups = [AgentLine(g, StepAssembler(parts, anchor=s.step), EpochGate(s.epoch))
                       for g, s in enumerate(spaces)]
        spec = learner.spec
        aged = bool(spec.age_dim)
        for g in self.groups:
            g.hearing = Hearing(self.peers, spec.message_dim, learner.config.message_age_steps if aged else 0,
                                spec.message_hold)
        self.links, self.sim_seed = self._links(spaces, settings.message_dropout)
        self.reset_seed = reset_seed
        if self.links and reset_seed is None:
            raise ValueError(f"{self.me}: a lossy link or message dropout needs the run's episode seeds (reset_seed)")
        self.transitions = 0
        """Transitions of every group (the schedules and the warm-up count them all, as the critic does)."""
        self.resumed_behind = False
        """Resumed from a checkpoint and not yet heard the critic's count (``_catch_up``)."""
        # Its last saves stay, by transitions, so that the team's set of one step exists (deploy.build.policies).
        self.checkpoint = CheckpointFile(settings.checkpoint_path, keep=KEPT_SAVES)
        for part in (StateMessage, ImageMessage, OutcomeMessage):
            self.on(part, self._on_part)
        self.on(AgentMessage, self._on_peer_message)
        self.on(CriticProgress, self._on_progress)
        self.on(ActorWeights, self._on_weights)
        self.on(BatchRequest, self._on_request)
        self.on(QGradient, self._on_gradient)

    def _links(self, spaces: Sequence[SpacesMessage], dropout_probability: float) -> tuple[list[Link], int]:
        """What loses this agent's received messages: the task's link as the simulators describe it (the same in
        every group) and the training's message dropout; and the simulators' seed."""
        links = {(s.message_loss, s.message_outage, s.episode_steps, s.seed) for s in spaces}
        if len(links) > 1:
            raise ValueError(f"{self.me}: the groups' simulators describe different links or seeds {sorted(links)}")
        if not spaces:
            return [], 0
        first = spaces[0]
        horizon = first.episode_steps or DEFAULT_HORIZON
        task = Link(loss=first.message_loss, outage=first.message_outage, horizon=horizon)  # ValueError if out of range
        return [link for link in (task, dropout(dropout_probability, horizon)) if not link.lossless], first.seed

    # ------------------------------------------------- group 0 (a one-group run's lockstep)
    @property
    def assembler(self) -> StepAssembler:
        return self.groups[0].assembler

    @property
    def epochs(self) -> EpochGate:
        """Group 0's simulator lifetime: the epoch of the run's update round (batch requests, Q-gradients)."""
        return self.groups[0].epochs

    @property
    def gradients_applied(self) -> int | None:
        return self.rounds.gradients.applied

    # -------------------------------------------------------------- messages
    def _part_problem(self, part: str, message: StateMessage | ImageMessage | OutcomeMessage) -> Refusal | None:
        spec = self.learner.spec
        if part == STATE and message.vector.shape != (spec.vector_dim,):
            return Refusal("state_bad_shape", f"{message.vector.shape}, expected ({spec.vector_dim},)")
        if part == IMAGE and message.image.shape != tuple(spec.image_shape):
            return Refusal("image_bad_shape", f"{message.image.shape}, expected {tuple(spec.image_shape)}")
        return None

    def _on_part(self, message: StateMessage | ImageMessage | OutcomeMessage, group: int) -> None:
        g = self.groups[group]
        part = PART_OF[type(message)]
        if part == IMAGE and not self.has_camera:
            return
        lifetime = g.follow(message, log, self.me, self._part_problem(part, message))
        if isinstance(lifetime, Refusal):
            self.refuse(message, lifetime)
            return
        if lifetime is Lifetime.RESTARTED:
            if self.sent is not None:
                self.sent.clear_group(group, len(self.groups))  # its step ids will be reused
            g.phase, g.step = Phase.OBSERVE, None
            g.progress_step = -1
            g.handled.clear()
        elif message.step in g.handled and (part != OUTCOME or repeats(g.handled[message.step], message)):
            # A part of a step taken lately, republished by the simulator while it waits on that step (an outcome
            # must be the very one handled: anything else is stale, and refused below).
            if part == OUTCOME:  # the simulator waits on a step this agent has handled: something got lost
                self._resend(g, message.step)
            return
        elif repeats(g.assembler.held(message.step, part), message):
            return  # republished while the step waits for its other parts: held already
        self.refuse(message, g.take(part, message))

    def _on_peer_message(self, message: AgentMessage, group: int) -> None:
        g = self.groups[group]
        current = g.assembler.current or 0
        key = (message.sender, message.step)
        if message.sender not in self.peers or self.refuse(message, g.other_epoch(message)):
            return
        if message.message.shape != (self.learner.spec.message_dim,):
            self.refuse(message, "message_bad_size", f"{message.message.shape}")
        elif (problem := bounded_problem("message", message.message, OUT_OF_RANGE)) is not None:
            self.refuse(message, problem)  # a peer's tanh output is in [-1, 1]: beyond it, it would poison o_i
        elif not in_window(message.step, current, g.assembler.window, behind=2):
            self.refuse(message, "message_outside_window", f"step {message.step}, now {current}")
        elif key in g.peer_messages:
            if not np.array_equal(g.peer_messages[key], message.message):  # else: resent, already heard
                self.refuse(message, "duplicate_message", f"step {message.step}")
        else:
            g.peer_messages[key] = message.message

    def _round_allowed(self, message: BatchRequest | QGradient) -> bool:
        """A message of the update round is taken only where this agent's actor learns, and of group 0's epoch."""
        if self.s.actors_learn_at == "critic":
            self.refuse(message, "update_round_unexpected", "this run's actors learn at the critic")
            return False
        return not self.refuse(message, self.groups[0].other_epoch(message))  # the round follows group 0's epoch

    def _on_request(self, request: BatchRequest, group: int) -> None:
        if self._round_allowed(request):
            self.rounds.on_request(request)

    def _on_gradient(self, gradient: QGradient, group: int) -> None:
        if self._round_allowed(gradient):
            self.rounds.on_gradient(gradient)

    def _on_weights(self, message: ActorWeights, group: int) -> None:
        if self.refuse(message, self.groups[0].other_epoch(message)):
            return
        if self.s.actors_learn_at != "critic":
            self.refuse(message, "weights_unexpected", "this run's actors learn at the agents")
            return
        self.rounds.on_weights(message)

    def _on_progress(self, message: CriticProgress, group: int) -> None:
        g = self.groups[group]
        if self.refuse(message, g.other_epoch(message)):
            return
        if g.assembler.last_popped < 0:
            return  # heard before this agent observed anything (it has just started): nothing to judge it by
        if message.step > g.assembler.last_popped:  # the critic cannot be past what I observed
            self.refuse(message, "progress_ahead", f"step {message.step}, observed {g.assembler.last_popped}")
            return
        self.rounds.gradients.on_count(message.gradients)  # first contact (or after a restart): adopt its count
        self._catch_up(message)
        if message.step >= g.progress_step:
            if (message.step, message.gradients) != (g.progress_step, g.progress_gradients):
                g.progress_at = time.monotonic()
            g.progress_step, g.progress_gradients = message.step, message.gradients

    def _catch_up(self, progress: CriticProgress) -> None:
        """Resumed from a checkpoint, this agent's transition count lags the run's by what it counted since (up to
        ``checkpoint_every``), or leads it by the steps it observed and the critic did not store before both
        stopped; the critic's count, kept exactly across any restart, is the run's. Adopt it once, if it is that
        close, so that schedules (noise, learning start, the encoder's pre-training burst) and the kept saves go on
        in step with the peers' (one agent a step ahead saved every later set one weight sending early, and no
        set of the team was of one round)."""
        if not self.resumed_behind:
            return
        self.resumed_behind = False
        lag = progress.transitions - self.transitions
        if lag != 0 and abs(lag) <= self.s.checkpoint_every + FREE_RUN_LEAD * len(self.groups):
            log.info("%s: %d transitions %s the critic after resuming; counting from its %d", self.me, abs(lag),
                     "behind" if lag > 0 else "ahead of", progress.transitions)
            self.transitions = progress.transitions
            for g in self.groups:
                g.count = self.transitions

    def give_up_lost_gradients(self, now: float | None = None) -> Outgoing:
        """A Q-gradient that a waiting request or the critic's progress counts has not come a resend interval
        after them, with nothing else queued: it was lost; adopt the critic's count (``GradientCount``)."""
        now = time.monotonic() if now is None else now
        self.rounds.give_up_waiting(now)
        for g in self.groups:
            if g.phase is Phase.WAIT_CRITIC and g.step is not None and g.progress_step >= g.step[0] \
                    and now - g.progress_at > self.timeouts.resend_s:
                self.rounds.gradients.give_up(g.progress_gradients)
        self.rounds.answer_ready_requests()
        return self.take()

    def _resend(self, g: AgentLine, step: int) -> None:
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
                self.send(keys.COMMAND, self.me, sent, g.index)
            elif isinstance(sent, AgentMessage) and sent.step >= step - 1:
                self.send(keys.MESSAGE, self.me, sent, g.index)
        if g.phase is Phase.WAIT_CRITIC and g.observation_message is not None:
            self.send(keys.OBSERVATION, self.me, g.observation_message, g.index)

    # ------------------------------------------------------------ step logic
    def advance(self) -> Outgoing:
        """Move every group through observe -> wait for the critic -> act as far as the data allows; the groups
        that are ready to act together act in one batched forward pass."""
        while True:
            ready = [g for g in self.groups if self._until_act(g)]
            if not ready:
                return self.take()
            self._act(ready)

    def _until_act(self, g: AgentLine) -> bool:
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

    def _critic_behind(self, g: AgentLine) -> bool:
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

    def _observe(self, g: AgentLine) -> bool:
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
        received = self._received(g, t, outcome)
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
            run=self.run, sender=self.me, episode=outcome.episode, step=t, epoch=outcome.epoch,
            observation=self.learner.spec.as_stored(g.observation, self.s.feature_dtype),
            previous_action=g.previous_action,
            heard_all=g.heard_all)
        self.send(keys.OBSERVATION, self.me, g.observation_message, g.index)
        for key in [k for k in g.peer_messages if k[1] < t]:
            del g.peer_messages[key]
        return True

    def _open_episode(self, g: AgentLine, episode: int, first_step: int) -> None:
        """Group ``g``'s channel for ``episode``, whose first observation was step ``first_step``."""
        g.link_episode, g.episode_first_step = episode, first_step
        g.link = EpisodeLink(self.links, self.reset_seed(self.sim_seed, episode, g.index) if self.links else 0)
        g.hearing.start()

    def _received(self, g: AgentLine, t: int, outcome: OutcomeMessage) -> np.ndarray | None:
        """What this agent hears at step t in group ``g``: the other agents' messages of step t-1 less what the link
        loses, then their ages if it observes them (``agents.messages``, ``agents.link``); None while still waiting."""
        size = self.learner.spec.message_dim
        g.heard_all = True
        if outcome.episode_start:
            self._open_episode(g, outcome.episode, t)
            return g.hearing.start()
        if g.link_episode != outcome.episode:
            # Joined mid-episode (a restart): the episode's steps are counted from here.
            self._open_episode(g, outcome.episode, t - 1)
        step = t - g.episode_first_step
        if size == 0:
            return g.hearing.hear(step, {})
        heard = {p: g.peer_messages[(p, t - 1)] for p in self.peers if (p, t - 1) in g.peer_messages}
        missing = [p for p in self.peers if p not in heard]
        if missing:
            # A message a later one of the same peer overtook never comes (protocol.faults.peer_message_lost).
            lost = all(peer_message_lost(t - 1, [s for q, s in g.peer_messages if q == p]) for p in missing)
            if not lost and time.monotonic() - g.waiting_since < self.timeouts.message_s:
                return None
            self.counters["message_timeouts"] += 1
            g.heard_all = False  # the critic stores no transition through this observation
            log.warning("%s: no message of step %d from %s; using zeros or the held message "
                        "(marked unheard)", self.me, t - 1, missing)
        # A message the link loses is zeros too, but the observation stays a heard one: the critic stores it.
        delivered = g.link.delivered(self.me, step, heard)
        self.counters["link_lost"] += len(heard) - len(delivered)
        return g.hearing.hear(step, delivered)

    def _act(self, ready: list[AgentLine]) -> None:
        """Act in every group of ``ready`` (each has observed its step and may act on it)."""
        acting: list[AgentLine] = []
        for g in ready:
            t, parts = g.step
            outcome: OutcomeMessage = parts[OUTCOME]
            g.phase = Phase.OBSERVE
            if not outcome.episode_start:
                self.means.add(self.learner.scheduled_encoder_steps(g.count, self.s.encoder_every))
            if self.s.checkpoint_every and not outcome.episode_start and g.count % self.s.checkpoint_every == 0:
                self.save_checkpoint()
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

    def _send_action(self, g: AgentLine, action: np.ndarray) -> None:
        t, parts = g.step
        outcome: OutcomeMessage = parts[OUTCOME]
        g.previous_action = action.astype(np.float32)
        k = self.learner.spec.action_dim
        head = {"run": self.run, "sender": self.me, "episode": outcome.episode, "step": t, "epoch": outcome.epoch}
        sent: list[CommandMessage | AgentMessage] = []
        if k:
            sent.append(CommandMessage(command=g.previous_action[:k], **head))
            self.send(keys.COMMAND, self.me, sent[-1], g.index)
        if self.learner.spec.message_dim:
            sent.append(AgentMessage(message=g.previous_action[k:], **head))
            self.send(keys.MESSAGE, self.me, sent[-1], g.index)
        g.recent_actions = (g.recent_actions + sent)[-2 * len(sent):] if sent else g.recent_actions

    # --------------------------------------------------------------- metrics
    def _publish_metrics(self, step: int, episode: int) -> None:
        values = {f"agent/{self.me}/{k}": v for k, v in self.means.pop().items()}
        values.update({f"agent/{self.me}/{k}": float(v) for k, v in self.counters.items()})
        values[f"agent/{self.me}/transitions"] = float(self.transitions)
        values[f"agent/{self.me}/steps_overtaken"] = float(sum(g.assembler.overtaken for g in self.groups))
        values[f"agent/{self.me}/bad_input"] = float(self.bad.total)
        self.publish_metrics(step, episode, values)

    # ----------------------------------------------------------- checkpoints
    def save_checkpoint(self) -> None:
        """The learner and the counters (nothing with no path, or a refused file)."""
        if not self.checkpoint.writable:
            return
        path = self.checkpoint.save({"learner": self.learner.state_dict(), "transitions": self.transitions,
                                     "gradients_applied": self.gradients_applied,
                                     "layout": layout_record(self.learner.spec)})
        log.info("%s: checkpoint saved to %s (%d transitions)", self.me, path, self.transitions)

    def load_checkpoint(self) -> None:
        """Resume from the checkpoint if there is one; ``CheckpointError`` (naming the file) if it cannot be read
        or was made for other spaces: then it is neither loaded nor ever overwritten."""
        def apply(state: dict) -> None:
            problem = checkpoint_problem(state.get("layout"), layout_record(self.learner.spec))
            if problem is not None:
                raise ValueError(f"made for other spaces: {problem}")
            self.learner.load_state_dict(state["learner"])
            self.transitions = int(state["transitions"])
            self.resumed_behind = True

        if self.checkpoint.load(apply) is not None:
            log.info("%s: resumed from %s (%d transitions)", self.me, self.checkpoint.path, self.transitions)
