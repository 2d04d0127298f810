"""The critic's update rounds, as messages (pure: no bus; sends go through the critic's ``ProtocolState``).

The paper's round (actors at the agents): a batch request to every agent, their replies with mu_i(o_i) and
mu'_i(o'_i), one critic step (``critic.rounds.critic_round``) and, on the policy-delay cadence, the Q-gradients
back. With the actors at the critic (``actors_learn_at = "critic"``) the whole round runs here with the copies of
the actors (``critic.rounds.local_round``) and each agent gets its copy's weights when they are due, as a lossless
delta against the sending before (``protocol.weights_delta.WeightsSender``; whole to an agent that asks). The numbers
are those the serial trainer computes: this class keeps only the round's messages and counts.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch

from common.tally import MetricMeans
from critic.frames import ReplayFrames
from critic.learner import CentralCritic
from critic.replay import TransitionBatch
from critic.rounds import ActorCopy, critic_round, local_round, sample_batch
from protocol import keys
from protocol.codec import wire_floats, wire_ids
from protocol.faults import Timeouts
from protocol.outbox import ProtocolState
from protocol.schemas import ActorWeights, BatchReply, BatchRequest, QGradient, WeightsWanted
from protocol.trust import actions_problem, repeats
from protocol.weights_delta import KEY_EVERY, WeightsSender

log = logging.getLogger("l2c.critic")


@dataclass
class _Round:
    batch_id: int
    batch: TransitionBatch
    started: float
    replies: dict[str, BatchReply]
    want_policy_actions: bool
    steps: np.ndarray
    """The batch's frames as the wire names them (``ReplayFrames.frame_keys``), the same in every agent's request."""
    next_steps: np.ndarray
    sent: float = 0.0
    """When the requests were last sent (they are sent again to the agents that have not replied)."""
    with_slices: frozenset[str] = frozenset()
    """Agents asked with the observations themselves (so an empty reply makes it send them once per round)."""


@dataclass
class RoundHead:
    """What the round's messages carry of where the run is: the step stored last and group 0's epoch."""

    step: int
    epoch: int


class UpdateRounds:
    """The round in flight and the counts the agents keep in step with (batch ids, Q-gradients or weights sent)."""

    def __init__(self, state: ProtocolState, team: list[str], obs_dims: list[int], critic: CentralCritic,
                 copies: list[ActorCopy], frames: ReplayFrames, rng: np.random.Generator, timeouts: Timeouts,
                 counters: dict[str, int], means: MetricMeans, send_slices: bool, wire_dtype: str,
                 key_every: int = KEY_EVERY) -> None:
        self.state = state
        self.team = team
        self.obs_dims = obs_dims
        self.critic = critic
        self.copies = copies
        self.frames = frames
        self.rng = rng
        self.timeouts = timeouts
        self.counters = counters
        self.means = means
        self.send_slices = send_slices
        self.wire_dtype = wire_dtype
        self.round: _Round | None = None
        self.batch_id = 0
        self.gradients_sent = 0
        """Q-gradient sendings (or, with the actors here, weight sendings): the count the agents keep in step with."""
        self.sync_pending = False
        """The actors' weights are due once the rounds of the step stored last are done."""
        self.acted_on: list[np.ndarray] | None = None
        """Observations of the step being stored that the agents will act on (``copies_observe``)."""
        self.weights = WeightsSender(key_every, timeouts.resend_s)
        """Each agent's last sending of weights (the next one's base); keys when due or asked for."""
        for agent, copy in zip(team, copies, strict=True) if copies else ():  # from the agent's seed, as its actor
            self.weights.start(agent, wire_floats(copy.actor_weights(), wire_dtype))

    def start(self, head: RoundHead, restarts: np.ndarray, groups: int) -> None:
        """One round: over the bus to the agents, or here with the copies of the actors."""
        batch = sample_batch(self.frames.replay, self.critic.config, self.rng, [copy.spec for copy in self.copies])
        if self.copies:
            metrics, actor_metrics = local_round(self.critic, batch, self.copies)
            for agent, m in zip(self.team, actor_metrics, strict=True):
                metrics.update({f"{agent}/{k}": v for k, v in m.items()})
            self.means.add(metrics)
            return
        self.batch_id += 1
        self.round = _Round(self.batch_id, batch, time.monotonic(), {}, self.critic.next_update_has_actor_round(),
                            steps=wire_ids(self.frames.frame_keys(batch.index, groups)),
                            next_steps=wire_ids(self.frames.frame_keys(batch.next_index, groups)),
                            sent=time.monotonic())
        stale = self.frames.stale(batch, restarts)
        for agent in self.team:
            self._request(agent, self.send_slices or bool(stale), head)

    def copies_observe(self) -> None:
        """The actor copies take into their running statistics what the agents act on, after the step's rounds and
        weight sending, as an agent's own actor does when it acts next: the copies then learn exactly what the
        agents' actors would (with weights every transition as float32, the paper's round, bit for bit)."""
        if self.acted_on is not None:
            for copy, o in zip(self.copies, self.acted_on, strict=True):
                copy.observe_for_norm(o)
            self.acted_on = None

    def send_weights(self, head: RoundHead) -> None:
        """Each agent its copy's weights, as the wire carries them; counted where Q-gradients are counted."""
        self.sync_pending = False
        self.gradients_sent += 1
        self.counters.setdefault("weights_keys_asked", 0)  # in the metrics of a run that sends weights
        for agent, copy in zip(self.team, self.copies, strict=True):
            values = wire_floats(copy.actor_weights(), self.wire_dtype)
            self.state.send(keys.ACTOR_WEIGHTS, agent, ActorWeights(
                run=self.state.run, sender="critic", episode=0, step=head.step, epoch=head.epoch,
                **self.weights.fields(agent, self.gradients_sent, values)))

    def on_weights_wanted(self, message: WeightsWanted, head: RoundHead) -> None:
        """An agent could not decode a delta (it lacks the base): its last sending again, whole, at once (the agent
        waits for it in lockstep, so it acts with the very weights it would have)."""
        if message.sender not in self.team or not self.copies:
            self.state.refuse(message, "weights_wanted_unexpected", f"from {message.sender!r}")
            return
        fields = self.weights.key_for(message.sender, message.wanted, time.monotonic())
        if fields is not None:
            self.counters["weights_keys_asked"] += 1
            log.info("critic: %s holds weights %d, could not decode %d: sending %d whole", message.sender,
                     message.held, message.wanted, fields["version"])
            self.state.send(keys.ACTOR_WEIGHTS, message.sender, ActorWeights(
                run=self.state.run, sender="critic", episode=0, step=head.step, epoch=head.epoch, **fields))

    def _request(self, agent: str, with_slices: bool, head: RoundHead) -> None:
        r, i = self.round, self.team.index(agent)
        m = len(r.batch.index)
        none = np.zeros((0, self.obs_dims[i]), np.float32)
        wire = self.wire_dtype  # the agent decodes float32 / int64 whatever travels
        self.state.send(keys.BATCH_REQUEST, agent, BatchRequest(
            run=self.state.run, sender="critic", episode=0, step=head.step, batch_id=r.batch_id,
            epoch=head.epoch, gradients_before=self.gradients_sent,
            steps=r.steps, next_steps=r.next_steps,
            observations=wire_floats(r.batch.obs[i] if with_slices else none, wire),
            next_observations=wire_floats(r.batch.next_obs[i] if with_slices else none, wire),
            want_policy_actions=r.want_policy_actions))
        if with_slices and m:
            self.counters["slices_sent"] += 1
            r.with_slices = r.with_slices | {agent}

    def on_reply(self, message: BatchReply, head: RoundHead) -> None:
        r = self.round
        if r is None or message.batch_id != r.batch_id or message.sender not in self.team:
            return
        empty = message.target_actions.shape[0] == 0 and len(r.batch.index) > 0
        if message.sender in r.replies:
            if not repeats(r.replies[message.sender], message):  # else: the same reply, sent again
                self.state.refuse(message, "duplicate_reply", f"batch {message.batch_id}")
        elif empty:
            if message.sender not in r.with_slices:
                self._request(message.sender, True, head)  # it no longer holds them: send them
            # else: once per agent and round (an answer to a request sent again, or a forgery)
        else:
            r.replies[message.sender] = message

    def finish(self, action_dims: list[int], head: RoundHead) -> bool:
        """The round in flight is done (True): complete and stepped on, refused, or abandoned after its timeout."""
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
                    for rep, d in zip(replies, action_dims, strict=True)
                    for name, actions, rows in (("actions", rep.actions, want),
                                                ("target_actions", rep.target_actions, m))]
        if any(problems):
            self.state.refuse("batch_reply", next(p for p in problems if p is not None))
            self.counters["rounds_abandoned"] += 1
            return True
        target_actions = [torch.from_numpy(rep.target_actions) for rep in replies]
        policy_actions = [torch.from_numpy(rep.actions) for rep in replies] if r.want_policy_actions else None
        metrics, grads = critic_round(self.critic, r.batch, target_actions, policy_actions)
        self.means.add(metrics)
        if grads is not None:
            for agent, grad in zip(self.team, grads, strict=True):
                self.state.send(keys.Q_GRADIENT, agent, QGradient(
                    run=self.state.run, sender="critic", episode=0, step=head.step, epoch=head.epoch,
                    batch_id=r.batch_id, dq_da=wire_floats(grad.numpy(), self.wire_dtype)))
            self.gradients_sent += 1
        return True

    def resend(self, now: float, head: RoundHead) -> None:
        """The requests of the round in flight, again, to the agents that have not replied (``protocol.faults``)."""
        r = self.round
        for agent in self.team:
            if agent not in r.replies:
                self.counters["requests_resent"] += 1
                self._request(agent, agent in r.with_slices, head)
        r.sent = now
