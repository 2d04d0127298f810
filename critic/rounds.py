"""The update round, critic side, as pure functions: the serial trainer and the critic node call these.

One round (agent side in brackets; ``AgentLearner.round_actions`` / ``apply_q_gradient``)::

    batch = sample_batch(replay, config, rng)
    [each agent i: mu'_i(o'_i), and mu_i(o_i) when critic.next_update_has_actor_round()]
    metrics, grads = critic_round(critic, batch, target_actions, policy_actions)
    [when grads is not None, each agent i: apply_q_gradient(o_i, grads[i])]

``UpdateCredit`` decides how many rounds follow each stored transition (the
update-to-data ratio), the same way in one process and on the bus.

With the actors trained at the critic (``LearnConfig.actors_learn_at = "critic"``) the agents' part
of the round is played by the critic's copies of their actors (``ActorCopy``), so no round crosses
the network: ``local_round`` is the whole round, and every ``actor_sync_every`` transitions
(``common.schedules.sync_due``) the copies' weights go to the agents, which act with them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from critic.config import CriticConfig
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer, TransitionBatch
from protocol.layout import AgentLayout, message_slots


def sample_batch(replay: ReplayBuffer, config: CriticConfig, rng: np.random.Generator) -> TransitionBatch:
    """The round's mini-batch: ``config.batch_size`` transitions, ``n_step`` returns at ``gamma``."""
    return replay.sample(config.batch_size, rng, config.n_step, config.gamma, previous=config.relabel_messages)


def critic_round(critic: CentralCritic, batch: TransitionBatch, target_actions: Sequence[torch.Tensor],
                 policy_actions: Sequence[torch.Tensor] | None, observation_gradients: list[torch.Tensor] | None = None
                 ) -> tuple[dict[str, float], list[torch.Tensor] | None]:
    """TD step on ``batch`` with the target actors' mu'(o'); then, on the policy-delay cadence,
    dQ/da_i at (o, mu_i(o_i), a_-i stored) for every agent and the critic's soft target update.

    ``policy_actions`` (mu_i(o_i) per agent) are needed only when an actor round follows
    (``critic.next_update_has_actor_round()`` before the call). Returns the metrics and the
    Q-gradients, or None when no actor round follows. ``observation_gradients``, a list to fill: the TD
    loss's dl/do_i per agent (``CentralCritic.update``).
    """
    obs = [torch.from_numpy(x) for x in batch.obs]
    nxt = [torch.from_numpy(x) for x in batch.next_obs]
    acts = [torch.from_numpy(x) for x in batch.actions]
    metrics = critic.update(obs, acts, torch.from_numpy(batch.reward), torch.from_numpy(batch.discount), nxt,
                            target_actions, observation_gradients)
    if not critic.wants_actor_update():
        return metrics, None
    if policy_actions is None:
        raise ValueError("an actor round follows this update: policy_actions are needed")
    grads, extra = critic.action_gradients(obs, acts, policy_actions)
    metrics.update(extra)
    critic.soft_update_target()
    return metrics, grads


@dataclass
class UpdateCredit:
    """Update rounds owed per stored transition: ``updates_per_step`` of them (fractions carry over),
    once more than ``learning_starts`` transitions are stored."""

    learning_starts: int
    updates_per_step: float
    credit: float = 0.0

    def rounds_after(self, transitions: int) -> int:
        """Rounds to run now that ``transitions`` transitions are stored (call once per transition)."""
        if transitions <= self.learning_starts:
            return 0
        self.credit += self.updates_per_step
        rounds = 0
        while self.credit >= 1.0:
            self.credit -= 1.0
            rounds += 1
        return rounds


# ------------------------------------------------------------- actors trained at the critic
class ActorCopy(Protocol):
    """The critic's copy of one agent's actor (``agents.learner.AgentLearner(actor_only=True)``, built by
    ``deploy.build.roles``: the critic imports no agent code)."""

    spec: AgentLayout

    def differentiable_actions(self, obs: torch.Tensor) -> torch.Tensor: ...

    def round_actions(self, next_obs: torch.Tensor, obs: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor | None]: ...

    def apply_q_gradient(self, obs: torch.Tensor, dq_da: torch.Tensor) -> dict[str, float]: ...

    def observe_for_norm(self, obs: np.ndarray) -> None: ...

    def actor_weights(self) -> np.ndarray: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, s: dict) -> None: ...


def local_round(critic: CentralCritic, batch: TransitionBatch, copies: Sequence[ActorCopy]
                ) -> tuple[dict[str, float], list[dict[str, float]]]:
    """One update round with every actor at the critic: the copies' mu'(o') (and mu(o) when an actor round
    follows), ``critic_round``, then each copy's actor step down its dQ/da. Returns the critic's metrics and each
    copy's (empty without an actor round). The same numbers as the round over the bus with float32 traffic.

    With ``message_gradient = "listeners"`` the message part of each dQ/da is that of ``listener_message_gradients``."""
    if critic.config.relabel_messages:
        batch = relabel_messages(batch, copies)
    want = critic.next_update_has_actor_round()
    obs = [torch.from_numpy(x) for x in batch.obs]
    replies = [copy.round_actions(torch.from_numpy(batch.next_obs[i]), obs[i] if want else None)
               for i, copy in enumerate(copies)]
    policy = [p for _, p in replies] if want else None
    metrics, grads = critic_round(critic, batch, [t for t, _ in replies], policy)
    if grads is None:
        return metrics, [{} for _ in copies]
    if critic.config.message_gradient == "listeners":
        heard = listener_message_gradients(critic, batch, copies, policy)
        for j, g in heard.items():
            k = copies[j].spec.action_dim
            metrics[f"message_gradient_abs_mean/{copies[j].spec.name}"] = float(g.abs().mean())
            metrics[f"critic_message_gradient_abs_mean/{copies[j].spec.name}"] = float(grads[j][:, k:].abs().mean())
            grads[j] = torch.cat([grads[j][:, :k], g], 1)
    return metrics, [copy.apply_q_gradient(o, g) for copy, o, g in zip(copies, obs, grads, strict=True)]


def relabel_messages(batch: TransitionBatch, copies: Sequence[ActorCopy]) -> TransitionBatch:
    """``batch`` with every message as the copies' current actors would send it (``CriticConfig.relabel_messages``):
    speaker j's in its stored action and in each listener's o' is the message part of mu_j(o_j), and in each
    listener's o the message part of mu_j at j's observation one step before (``batch.previous_obs``). A slot that
    heard nothing keeps what it holds, zeros: at an episode's first step, and where the link lost the message
    (``agents.link``; a lost message is stored as exactly zeros, ``heard_slots``). One-step transitions."""
    slots = message_slots([copy.spec for copy in copies])
    obs, next_obs = [o.copy() for o in batch.obs], [o.copy() for o in batch.next_obs]
    actions = [a.copy() for a in batch.actions]
    heard_before = batch.has_previous[:, None]
    for j in sorted({speaker for speaker, *_ in slots}):
        k = copies[j].spec.action_dim
        with torch.no_grad():
            now, before = (copies[j].differentiable_actions(torch.from_numpy(o))[:, k:].cpu().numpy()
                           for o in (batch.obs[j], batch.previous_obs[j]))
        actions[j][:, k:] = now
        for speaker, i, start, size in slots:
            if speaker == j:
                stored_next, stored = next_obs[i][:, start:start + size], obs[i][:, start:start + size]
                next_obs[i][:, start:start + size] = np.where(heard_slots(stored_next), now, stored_next)
                obs[i][:, start:start + size] = np.where(heard_before & heard_slots(stored), before, stored)
    return dataclasses.replace(batch, obs=obs, next_obs=next_obs, actions=actions)


def heard_slots(slot: np.ndarray) -> np.ndarray:
    """(M, 1): which rows of a message slot (M, size) heard a message. One that heard nothing (an episode's start, a
    message the link lost) holds exactly zeros, which a tanh message never is in every entry at once."""
    return np.any(slot != 0, axis=1, keepdims=True)


def listener_message_gradients(critic: CentralCritic, batch: TransitionBatch, copies: Sequence[ActorCopy],
                               policy_actions: Sequence[torch.Tensor]) -> dict[int, torch.Tensor]:
    """For each speaker j: d/dm_j of discount * Q_1(o', mu(o')) at m_j = the message part of mu_j(o_j), where m_j
    stands in every listener's o' for the message it heard (``protocol.layout.message_slots``) and the listeners
    act on it with their current actors; each (M, message_dim_j).

    A message acts on nothing but what the listeners hear next (the simulator never sees it and the reward does not
    depend on it), so Q(o, a) = r + discount * Q(o', mu(o')) depends on m_j through o' alone: this is the derivative
    dQ/dm_j that the critic's own gradient estimates, with the critic's guess at the channel replaced by the
    channel, so a speaker learns from its listeners' response from the first round (the channel is known, as in
    DIAL, Foerster et al. 2016). A listener that heard nothing at o' (the link lost the message: ``heard_slots``) keeps
    its zeros, so m_j acts on it not at all there. Needs one-step transitions: o' is the step after o."""
    slots = message_slots([copy.spec for copy in copies])
    discount = torch.from_numpy(batch.discount).to(critic.device).float()
    next_obs = [torch.from_numpy(x).to(critic.device).float() for x in batch.next_obs]
    with torch.no_grad():
        next_actions = [copy.differentiable_actions(o) for copy, o in zip(copies, next_obs, strict=True)]
    out: dict[int, torch.Tensor] = {}
    for j in sorted({speaker for speaker, *_ in slots}):
        k = copies[j].spec.action_dim
        message = policy_actions[j][:, k:].detach().to(critic.device).float().clone().requires_grad_(True)
        heard_obs, heard_actions = list(next_obs), list(next_actions)
        for speaker, i, start, size in slots:
            if speaker == j:
                stored = heard_obs[i][:, start:start + size]
                heard = torch.from_numpy(heard_slots(batch.next_obs[i][:, start:start + size])).to(critic.device)
                heard_obs[i] = torch.cat([heard_obs[i][:, :start], torch.where(heard, message, stored),
                                          heard_obs[i][:, start + size:]], 1)
                heard_actions[i] = copies[i].differentiable_actions(heard_obs[i])
        q = critic.q_values(heard_obs, heard_actions)[0]
        (g,) = torch.autograd.grad((discount * q).sum(), message)
        out[j] = g.detach().cpu()
    return out
