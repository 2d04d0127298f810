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
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np
import torch

from agents.learner import AgentLearner
from agents.messages import peers_of, received_messages
from agents.sent_observations import SentObservations
from common.checkpoint import restore, save_checkpoint
from common.tally import MetricMeans
from protocol import keys
from protocol.bus import ask, serve
from protocol.faults import GradientCount, Timeouts
from protocol.keys import Role
from protocol.layout import IMAGE, STATE
from protocol.lockstep import StepAssembler
from protocol.node import NodeRuntime
from protocol.schemas import (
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
    encoder_every: int = 32
    """Encoder update every k transitions."""
    timeout_s: float = 30.0
    """The run's one timeout (``protocol.faults.Timeouts``): a peer's message is given up after a quarter of
    it (zeros, the observation marked unheard), the critic's progress (lockstep) after half of it."""
    checkpoint_path: str = ""
    """Where the learner and counters are saved (on exit and every ``checkpoint_every``)."""
    checkpoint_every: int = 0
    """Save every this many transitions (0: only on exit)."""
    metrics_every: int = 100
    """Publish metrics every this many steps."""


class Phase(Enum):
    OBSERVE = "observe"
    WAIT_CRITIC = "wait_critic"
    ACT = "act"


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
        self.assembler: StepAssembler | None = None
        self.transitions = 0
        self.phase = Phase.OBSERVE
        self.step: tuple[int, dict] | None = None
        self.previous_action = np.zeros(0, np.float32)
        self.observation = np.zeros(0, np.float32)
        self.batches: dict[int, torch.Tensor] = {}
        self.peer_messages: dict[tuple[str, int], np.ndarray] = {}
        self.progress_step = -1
        self.progress_gradients = 0
        self.progress_at = 0.0
        # Q-gradients applied; compared with the critic's counts, since Zenoh keeps order per key only.
        self.gradients = GradientCount()
        self.timeouts = Timeouts(settings.timeout_s)
        self.waiting_requests: list[tuple[float, BatchRequest]] = []
        self.waiting_since = 0.0
        self.counters = {"message_timeouts": 0, "critic_timeouts": 0, "unknown_batches": 0, "store_misses": 0,
                         "replies_resent": 0, "resends": 0}
        # What this agent sent lately, sent again when a peer shows it missed it (protocol.faults).
        self.replies: dict[int, BatchReply] = {}
        self.recent_actions: list[CommandMessage | AgentMessage] = []
        self.observation_message: ObservationMessage | None = None
        self.last_resend = 0.0
        self.heard_all = True
        self.last_episode: int | None = None
        self.means = MetricMeans()
        # Topics: subscribed before run() announces this node.
        self.inbox = node.inbox(keys.STATE, self.me, (keys.IMAGE, self.me), (keys.OUTCOME, keys.ENV_ID),
                                (keys.MESSAGE, "*"), (keys.BATCH_REQUEST, self.me), (keys.Q_GRADIENT, self.me),
                                (keys.CRITIC_PROGRESS, "main"))
        self.command_pub = node.publisher(keys.COMMAND, self.me)
        self.message_pub = node.publisher(keys.MESSAGE, self.me)
        self.observation_pub = node.publisher(keys.OBSERVATION, self.me)
        self.reply_pub = node.publisher(keys.BATCH_REPLY, self.me)
        self.metrics_pub = node.publisher(keys.AGENT_METRICS, self.me, must_arrive=False)

    # ----------------------------------------------------------------- set-up
    def _learn_spaces(self) -> SpacesMessage | None:
        key = keys.data_key(self.node.run, keys.SPACES, self.me)
        while not self.node.stopping:
            spaces = ask(self.node.session, key, SpacesMessage, self.node.bad, self.node.run, timeout=2.0)
            if spaces is not None:
                return spaces
            log.info("%s: waiting for the simulator to describe my spaces (%s)", self.me, key)
        return None

    def _build(self, spaces: SpacesMessage) -> None:
        self.learner = self.make_learner(spaces)
        self.sent = self.make_store(self.learner) if self.make_store else None
        self.has_camera = self.learner.spec.image_shape is not None
        self.assembler = StepAssembler([STATE, OUTCOME] + ([IMAGE] if self.has_camera else []))
        self._load_checkpoint()

    def _spec(self) -> AgentSpecMessage:
        return self.learner.spec.spec_message(self.node.run)

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        if not self.node.wait_for({(Role.SIM, keys.ENV_ID)}):
            return 0
        spaces = self._learn_spaces()
        if spaces is None:
            return 0
        self._build(spaces)
        with contextlib.ExitStack() as stack:
            queryable = serve(self.node.session, keys.data_key(self.node.run, keys.AGENT_SPEC, self.me), self._spec)
            stack.callback(queryable.undeclare)
            if self.s.lockstep and not self.node.wait_for({(Role.CRITIC, "main")}):
                return 0
            stack.callback(self._save_checkpoint)  # runs before the queryable goes
            # Only now may the simulator start stepping: everything this agent needs is subscribed.
            self.node.announce()
            log.info("%s: ready (obs %d, action %d, message %d, camera %s, lockstep %s)", self.me,
                     self.learner.spec.obs_dim, self.learner.spec.action_dim, self.learner.spec.message_dim,
                     self.has_camera, self.s.lockstep)
            while not self.node.stopping:
                received = self.inbox.get(timeout=0.2)
                if received is not None:
                    self._dispatch(received.message)
                else:
                    self._give_up_lost_gradients()  # only with nothing queued: a gradient in the queue is not lost
                self._advance()
        return 0

    # -------------------------------------------------------------- messages
    def _dispatch(self, message: object) -> None:
        if isinstance(message, StateMessage | ImageMessage | OutcomeMessage):
            part = {StateMessage: STATE, ImageMessage: IMAGE, OutcomeMessage: OUTCOME}[type(message)]
            if part == IMAGE and not self.has_camera:
                return
            if message.step <= self.assembler.last_popped and message.episode == self.last_episode \
                    and message.step >= self.assembler.last_popped - 1:
                self._resend(message.step)  # the simulator waits on a step this agent has handled: something got lost
                return
            if isinstance(message, OutcomeMessage) and message.episode_start \
                    and message.step <= self.assembler.last_popped:
                log.warning("%s: simulator restarted (step ids from %d)", self.me, message.step)
                self.assembler.restart_from(message.step)
                if self.sent is not None:
                    self.sent.clear()  # its step ids will be reused
                self.phase, self.step = Phase.OBSERVE, None
                self.progress_step = -1
            self.assembler.add(message.step, part, message)
        elif isinstance(message, AgentMessage):
            if message.sender in self.peers:
                self.peer_messages[(message.sender, message.step)] = message.message
        elif isinstance(message, BatchRequest):
            self.gradients.on_request(message.gradients_before)
            if message.batch_id in self.replies:  # asked again: the reply was lost
                self.counters["replies_resent"] += 1
                self.reply_pub.put(self.replies[message.batch_id])
                return
            if all(r.batch_id != message.batch_id for _, r in self.waiting_requests):
                self.waiting_requests.append((time.monotonic(), message))
            self._answer_ready_requests()
        elif isinstance(message, QGradient):
            self._apply(message)
            self._answer_ready_requests()
        elif isinstance(message, CriticProgress):
            self.gradients.on_count(message.gradients)  # first contact (or after a restart): adopt its count
            if message.step >= self.progress_step:
                if (message.step, message.gradients) != (self.progress_step, self.progress_gradients):
                    self.progress_at = time.monotonic()
                self.progress_step, self.progress_gradients = message.step, message.gradients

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
        if self.phase is Phase.WAIT_CRITIC and self.step is not None and self.progress_step >= self.step[0] \
                and now - self.progress_at > self.timeouts.resend_s:
            self.gradients.give_up(self.progress_gradients)
        self._answer_ready_requests()

    def _answer_ready_requests(self) -> None:
        ready = [(t, r) for t, r in self.waiting_requests if self.gradients.ready(r.gradients_before)]
        for item in sorted(ready, key=lambda item: item[1].batch_id):
            self.waiting_requests.remove(item)
            self._answer(item[1])

    def _resend(self, step: int) -> None:
        """A peer missed what this agent sent (the simulator republished ``step``, which this agent has handled):
        send again its command for it, its messages of it and of the step before (what the peers need to
        observe it) and, while it waits for the critic, its observation of it."""
        now = time.monotonic()
        if now - self.last_resend < self.timeouts.resend_s / 2:
            return
        self.last_resend = now
        self.counters["resends"] += 1
        for sent in self.recent_actions:
            if isinstance(sent, CommandMessage) and sent.step == step:
                self.command_pub.put(sent)
            elif isinstance(sent, AgentMessage) and sent.step >= step - 1:
                self.message_pub.put(sent)
        if self.phase is Phase.WAIT_CRITIC and self.observation_message is not None:
            self.observation_pub.put(self.observation_message)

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
            target_actions = target.numpy().astype(np.float32)
            if policy is not None:
                self.batches[request.batch_id] = batch
                actions = policy.numpy().astype(np.float32)
        for old in [b for b in self.batches if b < request.batch_id - 8]:
            del self.batches[old]
        reply = BatchReply(run=self.node.run, sender=self.me, episode=request.episode, step=request.step,
                           batch_id=request.batch_id, actions=actions, target_actions=target_actions)
        if next_obs is not None:  # kept, in case the critic asks again (its copy was lost)
            self.replies[request.batch_id] = reply
            for old in [b for b in self.replies if b < request.batch_id - 8]:
                del self.replies[old]
        self.reply_pub.put(reply)

    def _apply(self, gradient: QGradient) -> None:
        obs = self.batches.pop(gradient.batch_id, None)
        self.replies.pop(gradient.batch_id, None)
        if obs is None or obs.shape[0] != gradient.dq_da.shape[0]:
            self.counters["unknown_batches"] += 1
            self.gradients.on_gradient()  # the critic counted it: stay in step with its count
            return
        self.means.add(self.learner.apply_q_gradient(obs, torch.from_numpy(gradient.dq_da)))
        self.gradients.on_gradient()

    # ------------------------------------------------------------ step logic
    def _advance(self) -> None:
        """Move through observe -> wait for the critic -> act as far as the data allows."""
        while True:
            if self.phase is Phase.OBSERVE:
                if not self._observe():
                    return
                self.phase = Phase.WAIT_CRITIC if self.s.lockstep else Phase.ACT
            if self.phase is Phase.WAIT_CRITIC:
                if self.progress_step < self.step[0] or (self.gradients_applied or 0) < self.progress_gradients:
                    if time.monotonic() - self.waiting_since < self.timeouts.critic_s:
                        return
                    self.counters["critic_timeouts"] += 1
                    log.warning("%s: no critic progress for step %d; acting without it", self.me, self.step[0])
                self.phase = Phase.ACT
            if self.phase is Phase.ACT:
                self._act()
                self.phase = Phase.OBSERVE

    def _observe(self) -> bool:
        if self.step is None:
            self.step = self.assembler.pop()
            if self.step is None:
                return False
            self.waiting_since = time.monotonic()
        t, parts = self.step
        outcome: OutcomeMessage = parts[OUTCOME]
        received = self._received(t, outcome.episode_start)
        if received is None:
            return False
        image = parts[IMAGE].image if self.has_camera else None
        if image is not None:
            self.learner.observe_image(image)
        self.observation = self.learner.abstract_observation(parts[STATE].vector, image, received)
        if self.sent is not None:
            self.sent.put(t, self.observation)
        if outcome.episode_start:
            self.previous_action = np.zeros(0, np.float32)
        else:
            self.transitions += 1
        self.last_episode = outcome.episode
        self.observation_message = ObservationMessage(
            run=self.node.run, sender=self.me, episode=outcome.episode, step=t,
            observation=self.observation.astype(np.float32), previous_action=self.previous_action,
            heard_all=self.heard_all)
        self.observation_pub.put(self.observation_message)
        for key in [k for k in self.peer_messages if k[1] < t]:
            del self.peer_messages[key]
        return True

    def _received(self, t: int, episode_start: bool) -> np.ndarray | None:
        """The other agents' messages of step t-1 (``agents.messages``); None while still waiting for one."""
        size = self.learner.spec.message_dim
        self.heard_all = True
        if episode_start or size == 0:
            return received_messages(self.peers, {}, size)
        heard = {p: self.peer_messages[(p, t - 1)] for p in self.peers if (p, t - 1) in self.peer_messages}
        missing = [p for p in self.peers if p not in heard]
        if missing:
            if time.monotonic() - self.waiting_since < self.timeouts.message_s:
                return None
            self.counters["message_timeouts"] += 1
            self.heard_all = False  # the critic stores no transition through this observation
            log.warning("%s: no message of step %d from %s; using zeros (marked unheard)", self.me, t - 1, missing)
        return received_messages(self.peers, heard, size)

    def _act(self) -> None:
        t, parts = self.step
        outcome: OutcomeMessage = parts[OUTCOME]
        self.step = None
        if not outcome.episode_start:
            self.means.add(self.learner.scheduled_encoder_steps(self.transitions, self.s.encoder_every))
        if self.s.checkpoint_every and not outcome.episode_start \
                and self.transitions % self.s.checkpoint_every == 0:
            self._save_checkpoint()
        if t % self.s.metrics_every == 0:
            self._publish_metrics(t, outcome.episode)
        if outcome.terminated or outcome.truncated:
            return  # never act on an episode's last observation
        if self.transitions < self.s.learning_starts:
            action = self.learner.random_action()
        else:
            action = self.learner.act(self.observation, self.transitions, explore=True)
        self.previous_action = action.astype(np.float32)
        k = self.learner.spec.action_dim
        head = {"run": self.node.run, "sender": self.me, "episode": outcome.episode, "step": t}
        sent: list[CommandMessage | AgentMessage] = []
        if k:
            sent.append(CommandMessage(command=self.previous_action[:k], **head))
            self.command_pub.put(sent[-1])
        if self.learner.spec.message_dim:
            sent.append(AgentMessage(message=self.previous_action[k:], **head))
            self.message_pub.put(sent[-1])
        self.recent_actions = (self.recent_actions + sent)[-2 * len(sent):] if sent else self.recent_actions

    # --------------------------------------------------------------- metrics
    def _publish_metrics(self, step: int, episode: int) -> None:
        values = {f"agent/{self.me}/{k}": v for k, v in self.means.pop().items()}
        values.update({f"agent/{self.me}/{k}": float(v) for k, v in self.counters.items()})
        values[f"agent/{self.me}/transitions"] = float(self.transitions)
        values[f"agent/{self.me}/steps_overtaken"] = float(self.assembler.overtaken)
        values[f"agent/{self.me}/bad_input"] = float(self.node.bad.total)
        self.node.publish_metrics(self.metrics_pub, step, episode, values)

    # ----------------------------------------------------------- checkpoints
    def _save_checkpoint(self) -> None:
        if not self.s.checkpoint_path or self.learner is None:
            return
        path = save_checkpoint(self.s.checkpoint_path, {"learner": self.learner.state_dict(),
                                                        "transitions": self.transitions,
                                                        "gradients_applied": self.gradients.applied})
        log.info("%s: checkpoint saved to %s (%d transitions)", self.me, path, self.transitions)

    def _load_checkpoint(self) -> None:
        state = restore(self.s.checkpoint_path, lambda state: self.learner.load_state_dict(state["learner"]))
        if state is None:
            return
        self.transitions = int(state["transitions"])
        log.info("%s: resumed from %s (%d transitions)", self.me, self.s.checkpoint_path, self.transitions)
