"""The update round, critic side, as pure functions: the serial trainer and the critic node call these.

One round (agent side in brackets; ``AgentLearner.round_actions`` / ``apply_q_gradient``)::

    batch = sample_batch(replay, config, rng)
    [each agent i: mu'_i(o'_i), and mu_i(o_i) when critic.next_update_has_actor_round()]
    metrics, grads = critic_round(critic, batch, target_actions, policy_actions)
    [when grads is not None, each agent i: apply_q_gradient(o_i, grads[i])]

``UpdateCredit`` decides how many rounds follow each stored transition (the
update-to-data ratio), the same way in one process and on the bus.

With the actors trained at the critic (``TrainConfig.actors_learn_at = "critic"``) the agents' part
of the round is played by the critic's copies of their actors (``ActorCopy``), so no round crosses
the network: ``local_round`` is the whole round, and every ``actor_sync_every`` transitions
(``common.schedules.sync_due``) the copies' weights go to the agents, which act with them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from critic.config import CriticConfig
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer, TransitionBatch


def sample_batch(replay: ReplayBuffer, config: CriticConfig, rng: np.random.Generator) -> TransitionBatch:
    """The round's mini-batch: ``config.batch_size`` transitions, ``n_step`` returns at ``gamma``."""
    return replay.sample(config.batch_size, rng, config.n_step, config.gamma)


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
    ``deploy.roles``: the critic imports no agent code)."""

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
    copy's (empty without an actor round). The same numbers as the round over the bus with float32 traffic."""
    want = critic.next_update_has_actor_round()
    obs = [torch.from_numpy(x) for x in batch.obs]
    replies = [copy.round_actions(torch.from_numpy(batch.next_obs[i]), obs[i] if want else None)
               for i, copy in enumerate(copies)]
    metrics, grads = critic_round(critic, batch, [t for t, _ in replies], [p for _, p in replies] if want else None)
    if grads is None:
        return metrics, [{} for _ in copies]
    return metrics, [copy.apply_q_gradient(o, g) for copy, o, g in zip(copies, obs, grads, strict=True)]
