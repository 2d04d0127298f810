"""An agent's side of the update round, as messages (pure: no bus; sends go through its ``ProtocolState``).

The critic's batch requests are answered with mu'_i(o'_i) (and mu_i(o_i) when an actor round follows) once every
Q-gradient sent before them was applied (``protocol.faults.GradientCount``); a Q-gradient steps the actor down
dQ/da_i for the batch it belongs to. With the actors at the critic, the critic's weights replace the actor's: each
sending a lossless delta against the one this agent holds (``protocol.weights_delta.WeightsReceiver``); one it cannot
decode (it restarted, or missed the base) leaves the actor as it is, and this agent asks for it whole.
The numbers are ``AgentLearner.round_actions`` / ``apply_q_gradient``, the serial trainer's calls.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from agents.learner import AgentLearner
from agents.sent_observations import SentObservations
from common.tally import MetricMeans
from protocol import keys
from protocol.codec import wire_floats
from protocol.faults import GradientCount, Timeouts
from protocol.outbox import ProtocolState
from protocol.schemas import ActorWeights, BatchReply, BatchRequest, QGradient, WeightsWanted
from protocol.trust import MAX_WAITING_REQUESTS, batch_request_problem, gradient_problem, weights_problem
from protocol.weights_delta import LACKING_BASE, WeightsPayloadError, WeightsReceiver

log = logging.getLogger("l2c.agent")

MAX_BATCHES = 16
"""Batches kept for their Q-gradient (the newest ones, in order of arrival)."""


class RoundServer:
    """The batches this agent answered, the requests that wait for earlier Q-gradients, and the count of applied
    gradients kept in step with the critic's."""

    def __init__(self, state: ProtocolState, me: str, learner: AgentLearner, sent: SentObservations | None,
                 timeouts: Timeouts, counters: dict[str, int], means: MetricMeans, max_q_gradient_norm: float,
                 wire_dtype: str) -> None:
        self.state = state
        self.me = me
        self.learner = learner
        self.sent = sent
        self.timeouts = timeouts
        self.counters = counters
        self.means = means
        self.max_q_gradient_norm = max_q_gradient_norm
        self.wire_dtype = wire_dtype
        self.batches: dict[int, torch.Tensor] = {}
        self.gradients = GradientCount()
        """Q-gradients applied; compared with the critic's counts, since Zenoh keeps order per key only."""
        self.waiting_requests: list[tuple[float, BatchRequest]] = []
        self.replies: dict[int, BatchReply] = {}
        """What this agent replied lately, sent again when the critic shows it missed it (protocol.faults)."""
        self.weights_heard: ActorWeights | None = None
        """The last actor weights applied (actors trained at the critic)."""
        self.weights = WeightsReceiver(wire_floats(learner.actor_weights(), wire_dtype))
        """The sending this agent holds, the base of the next delta: at first its actor as built (sending 0, which the
        critic's copy of it starts from too)."""
        self.undecodable_logged = False
        self.asked: tuple[float, WeightsWanted] | None = None
        """The last request for a sending whole, and when it went (asked again every resend interval until a
        sending as new comes: the request or its answer may be lost)."""

    def on_request(self, message: BatchRequest) -> None:
        if self.state.refuse(message, batch_request_problem(
                message.steps, message.next_steps, message.observations, message.next_observations,
                self.learner.spec.obs_dim)):
            return
        # A count ahead of ours waits (bounded) and is adopted after a resend interval: never refused, or a
        # burst of lost gradients (a flood fills the inbox) would leave every later request refused for ever.
        self.gradients.on_request(message.gradients_before)  # first contact, or a lower count: adopted
        if message.batch_id in self.replies:  # asked again: the reply was lost
            self.counters["replies_resent"] += 1
            self.state.send(keys.BATCH_REPLY, self.me, self.replies[message.batch_id])
            return
        if any(r.batch_id == message.batch_id for _, r in self.waiting_requests):
            pass  # asked again while it waits: it is answered once
        elif len(self.waiting_requests) >= MAX_WAITING_REQUESTS:
            self.state.refuse(message, "requests_full", f"{len(self.waiting_requests)} waiting")
        else:
            self.waiting_requests.append((time.monotonic(), message))
        self.answer_ready_requests()

    def give_up_waiting(self, now: float) -> None:
        """Q-gradients that a waiting request counts and that have not come a resend interval after it: lost. (And
        a request for a sending whole that has not been answered within a resend interval: sent again.)"""
        if self.asked is not None:
            since, request = self.asked
            if self.weights.held_version >= request.wanted:
                self.asked = None
            elif now - since > self.timeouts.resend_s:
                self.asked = (now, request)
                self.state.send(keys.WEIGHTS_WANTED, self.me, request)
        for since, request in self.waiting_requests:
            if not self.gradients.ready(request.gradients_before) and now - since > self.timeouts.resend_s:
                log.warning("%s: Q-gradients before batch %d never came; counted lost", self.me, request.batch_id)
                self.gradients.give_up(request.gradients_before)

    def answer_ready_requests(self) -> None:
        ready = [(t, r) for t, r in self.waiting_requests if self.gradients.ready(r.gradients_before)]
        for item in sorted(ready, key=lambda item: item[1].batch_id):
            self.waiting_requests.remove(item)
            self._answer(item[1])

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
        wire = self.wire_dtype  # the critic decodes float32 whatever travels
        actions, target_actions = wire_floats(actions, wire), wire_floats(target_actions, wire)
        while len(self.batches) > MAX_BATCHES:  # the oldest arrival goes (batch ids may be forged)
            del self.batches[next(iter(self.batches))]
        reply = BatchReply(run=self.state.run, sender=self.me, episode=request.episode, step=request.step,
                           epoch=request.epoch, batch_id=request.batch_id, actions=actions,
                           target_actions=target_actions)
        if next_obs is not None:  # kept, in case the critic asks again (its copy was lost)
            self.replies[request.batch_id] = reply
            while len(self.replies) > MAX_BATCHES:  # the oldest arrival goes, as for the batches
                del self.replies[next(iter(self.replies))]
        self.state.send(keys.BATCH_REPLY, self.me, reply)

    def on_gradient(self, gradient: QGradient) -> None:
        obs = self.batches.get(gradient.batch_id)
        # Checked even for a batch this agent no longer holds: only a gradient the critic could have sent may move
        # the count (a forged one would inflate it).
        rows = obs.shape[0] if obs is not None else (len(gradient.dq_da) if gradient.dq_da.ndim else 0)
        if not self.state.refuse(gradient, gradient_problem(gradient.dq_da, rows, self.learner.spec.ext_action_dim,
                                                            self.max_q_gradient_norm)):
            if obs is None:
                self.counters["unknown_batches"] += 1
            else:
                del self.batches[gradient.batch_id]
                self.replies.pop(gradient.batch_id, None)
                self.means.add(self.learner.apply_q_gradient(obs, torch.from_numpy(gradient.dq_da)))
            self.gradients.on_gradient()  # applied, or counted by the critic for a batch gone here: stay in step
        # else: a held batch stays, the critic's real gradient may still come
        self.answer_ready_requests()

    def on_weights(self, message: ActorWeights) -> None:
        """Act with the critic's weights from now on: only a newer sending, of this actor's size, that decodes
        against the sending held to values that match its checksum and that an actor can have."""
        self.counters.setdefault("weights_undecodable", 0)  # in the metrics of a run that sends weights
        last = self.weights_heard
        if last is not None and message.version <= last.version:
            if not (message.version == last.version and message.checksum == last.checksum):
                self.state.refuse(message, "weights_old", f"version {message.version}, applied {last.version}")
            return  # else: sent again (or whole, as asked, after this agent had decoded the delta): applied
        if self.state.refuse(message, weights_problem(message.count, self.learner.actor_weights_size())):
            return
        try:
            values = self.weights.decode(message.version, message.base, message.count, message.checksum,
                                         message.payload.tobytes())
        except WeightsPayloadError as err:
            if err.reason in LACKING_BASE:
                self._ask_whole(message, err)
            else:
                self.state.refuse(message, err.reason, err.detail)
            return
        try:
            self.learner.load_actor_weights(values.astype(np.float32))
        except ValueError as err:
            self.state.refuse(message, "weights_bad_values", str(err))
            return
        self.weights.hold(message.version, values, message.checksum)
        self.weights_heard = message
        self.asked = None  # the critic's sendings decode again (a request for a forged number is asked no more)
        self.gradients.on_numbered(message.version)

    def _ask_whole(self, message: ActorWeights, err: WeightsPayloadError) -> None:
        """A delta on a sending this agent does not hold: act on with the weights it has and ask for it whole (the
        critic answers at once; in lockstep this agent waits for it as for any sending, so it acts as it would
        have)."""
        self.counters["weights_undecodable"] += 1
        if not self.undecodable_logged:
            self.undecodable_logged = True
            log.warning("%s: cannot decode actor weights (%s); asking the critic for them whole (counted as "
                        "weights_undecodable, logged once)", self.me, err)
        request = WeightsWanted(run=self.state.run, sender=self.me, episode=message.episode, step=message.step,
                                epoch=message.epoch, held=self.weights.held_version, wanted=message.version)
        self.asked = (time.monotonic(), request)
        self.state.send(keys.WEIGHTS_WANTED, self.me, request)
