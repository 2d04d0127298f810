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
from critic.replay import HeldSources, ReplayBuffer, TransitionBatch
from protocol.layout import AgentLayout, age_columns, listeners_of, message_slots


def sample_batch(replay: ReplayBuffer, config: CriticConfig, rng: np.random.Generator,
                 layouts: Sequence[AgentLayout] = ()) -> TransitionBatch:
    """The round's mini-batch: ``config.batch_size`` transitions, ``n_step`` returns at ``gamma``. With
    ``relabel_messages`` also the observations one step before, and, for listeners that hold the last heard message
    (``layouts``' ``message_hold``), where each held message was sent from (``held_sources``)."""
    batch = replay.sample(config.batch_size, rng, config.n_step, config.gamma, previous=config.relabel_messages)
    if config.relabel_messages and any(layout.message_hold for layout in layouts):
        batch.held = held_sources(replay, batch, layouts)
    return batch


def held_sources(replay: ReplayBuffer, batch: TransitionBatch, layouts: Sequence[AgentLayout]
                 ) -> dict[int, HeldSources]:
    """For every message slot of a listener that holds (``AgentLayout.message_hold``), in o and o': the speaker's
    stored observation from which the held message was sent.

    A held slot (age > 0, not zeros) holds the message heard at the latest earlier frame of the episode where the
    slot's age was 0, so it was sent from the speaker's observation of the frame before that one: the replay's
    ``previous`` links reach it however old the message is (the age itself saturates at A, so it could not say how
    far back). Where the chain is broken (the frames overwritten since) or the message found is not the one held
    (a node restarted mid-episode and its memory with it) the slot is left as stored."""
    out: dict[int, HeldSources] = {}
    for s, ((j, i, start, size), column) in enumerate(zip(message_slots(layouts), age_columns(layouts), strict=True)):
        if not layouts[i].message_hold or column is None:
            continue
        slot, next_slot = batch.obs[i][:, start:start + size], batch.next_obs[i][:, start:start + size]
        age, next_age = batch.obs[i][:, column], batch.next_obs[i][:, column]
        held = (age > 0) & np.any(slot != 0, axis=1)
        heard_at = np.full(len(batch.index), -1, np.int64)
        heard_at[held] = replay.last_frame_where(batch.index[held], i, column, 0.0)
        # o' is the frame after o (one-step transitions): a slot held there was last fresh at o, or where o's was.
        next_held = (next_age > 0) & np.any(next_slot != 0, axis=1)
        next_heard_at = np.where(next_held, np.where(age == 0, batch.index, heard_at), -1)
        parts = []
        for at, stored in ((heard_at, slot), (next_heard_at, next_slot)):
            there = replay.agent_obs(i, np.maximum(at, 0))[:, start:start + size]
            sent_from = np.where(at >= 0, replay.previous(np.maximum(at, 0)), -1)
            has = (sent_from >= 0) & np.all(there == stored, axis=1)
            obs = np.where(has[:, None], replay.agent_obs(j, np.maximum(sent_from, 0)), 0.0).astype(np.float32)
            parts += [obs, has]
        out[s] = HeldSources(obs=parts[0], has_obs=parts[1], next_obs=parts[2], has_next=parts[3])
    return out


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

    message_code_given: bool
    """Whether its actor step reads its listeners' own observations (``AgentConfig.message_code_given_listeners``)."""

    def own_observation(self, obs: torch.Tensor) -> torch.Tensor: ...

    def apply_q_gradient(self, obs: torch.Tensor, dq_da: torch.Tensor,
                         given: torch.Tensor | None = None) -> dict[str, float]: ...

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
    given = listeners_observations(copies, obs)
    return metrics, [copy.apply_q_gradient(o, g, h) for copy, o, g, h in zip(copies, obs, grads, given, strict=True)]


def listeners_observations(copies: Sequence[ActorCopy], obs: Sequence[torch.Tensor]) -> list[torch.Tensor | None]:
    """For each copy whose message decoder reads its listeners' own observations (``message_code_given``): those of
    the same batch rows, normalised as each listener's actor sees them, side by side in team order
    (``protocol.layout.listeners_of``); None for the others. Taken before any actor steps."""
    if not any(copy.message_code_given for copy in copies):
        return [None] * len(copies)
    layouts = [copy.spec for copy in copies]
    own: dict[int, torch.Tensor] = {}
    out: list[torch.Tensor | None] = []
    for j, copy in enumerate(copies):
        if not copy.message_code_given:
            out.append(None)
            continue
        listeners = listeners_of(layouts, j)
        for i in listeners:
            if i not in own:
                own[i] = copies[i].own_observation(obs[i])
        out.append(torch.cat([own[i] for i in listeners], 1))
    return out


def relabel_messages(batch: TransitionBatch, copies: Sequence[ActorCopy]) -> TransitionBatch:
    """``batch`` with every message as the copies' current actors would send it (``CriticConfig.relabel_messages``):
    speaker j's in its stored action and in each listener's o' is the message part of mu_j(o_j), and in each
    listener's o the message part of mu_j at j's observation one step before (``batch.previous_obs``). A slot that
    heard nothing keeps what it holds, zeros: at an episode's first step, and where the link lost the message
    (``agents.link``; a lost message is stored as exactly zeros, ``fresh_rows``). One-step transitions.

    A listener that holds the last heard message (``AgentLayout.message_hold``) has in a lost message's slot an older
    message: it is relabelled as mu_j at the observation it was sent from (``batch.held``, ``held_sources``), so the
    held slot speaks the same current code as the fresh slot it was heard in; where that observation is no longer
    stored the slot keeps the message as heard."""
    layouts = [copy.spec for copy in copies]
    slots = message_slots(layouts)
    columns = age_columns(layouts)
    obs, next_obs = [o.copy() for o in batch.obs], [o.copy() for o in batch.next_obs]
    actions = [a.copy() for a in batch.actions]
    heard_before = batch.has_previous[:, None]
    held = batch.held or {}
    for j in sorted({speaker for speaker, *_ in slots}):
        k = copies[j].spec.action_dim

        def speak(o: np.ndarray, speaker: int = j, k: int = k) -> np.ndarray:
            with torch.no_grad():
                return copies[speaker].differentiable_actions(torch.from_numpy(o))[:, k:].cpu().numpy()

        now, before = speak(batch.obs[j]), speak(batch.previous_obs[j])
        actions[j][:, k:] = now
        for s, (speaker, i, start, size) in enumerate(slots):
            if speaker != j:
                continue
            cut = slice(start, start + size)
            hold_column = columns[s] if layouts[i].message_hold else None
            stored_next, stored = next_obs[i][:, cut], obs[i][:, cut]
            next_obs[i][:, cut] = np.where(fresh_rows(next_obs[i], cut, hold_column), now, stored_next)
            obs[i][:, cut] = np.where(heard_before & fresh_rows(obs[i], cut, hold_column), before, stored)
            if s in held:
                for rows, sources, has in ((obs[i], held[s].obs, held[s].has_obs),
                                           (next_obs[i], held[s].next_obs, held[s].has_next)):
                    if has.any():
                        rows[has, cut] = speak(sources[has])
    return dataclasses.replace(batch, obs=obs, next_obs=next_obs, actions=actions)


def fresh_rows(obs: np.ndarray, cut: slice, age_column: int | None = None) -> np.ndarray:
    """(M, 1): which rows of listeners' observations ``obs`` heard a message at this step in the slot ``cut``. One
    that heard nothing (an episode's start, a message the link lost) holds exactly zeros, which a tanh message never
    is in every entry at once; for a listener that holds the last heard message (``age_column``: where that slot's
    age is) a lost message's slot holds an older one, and only an age of 0 says the message is fresh."""
    if age_column is not None:
        return obs[:, age_column:age_column + 1] == 0
    return np.any(obs[:, cut] != 0, axis=1, keepdims=True)


def listener_message_gradients(critic: CentralCritic, batch: TransitionBatch, copies: Sequence[ActorCopy],
                               policy_actions: Sequence[torch.Tensor]) -> dict[int, torch.Tensor]:
    """For each speaker j: d/dm_j of discount * Q_1(o', mu(o')) at m_j = the message part of mu_j(o_j), where m_j
    stands in every listener's o' for the message it heard (``protocol.layout.message_slots``) and the listeners
    act on it with their current actors; each (M, message_dim_j).

    A message acts on nothing but what the listeners hear next (the simulator never sees it and the reward does not
    depend on it), so Q(o, a) = r + discount * Q(o', mu(o')) depends on m_j through o' alone: this is the derivative
    dQ/dm_j that the critic's own gradient estimates, with the critic's guess at the channel replaced by the
    channel, so a speaker learns from its listeners' response from the first round (the channel is known, as in
    DIAL, Foerster et al. 2016). A listener that heard nothing at o' (the link lost the message: ``fresh_rows``) keeps
    what its slot holds (zeros, or a held older message), so m_j acts on it not at all there. Needs one-step
    transitions: o' is the step after o."""
    layouts = [copy.spec for copy in copies]
    slots = message_slots(layouts)
    columns = age_columns(layouts)
    discount = torch.from_numpy(batch.discount).to(critic.device).float()
    next_obs = [torch.from_numpy(x).to(critic.device).float() for x in batch.next_obs]
    with torch.no_grad():
        next_actions = [copy.differentiable_actions(o) for copy, o in zip(copies, next_obs, strict=True)]
    out: dict[int, torch.Tensor] = {}
    for j in sorted({speaker for speaker, *_ in slots}):
        k = copies[j].spec.action_dim
        message = policy_actions[j][:, k:].detach().to(critic.device).float().clone().requires_grad_(True)
        heard_obs, heard_actions = list(next_obs), list(next_actions)
        for s, (speaker, i, start, size) in enumerate(slots):
            if speaker == j:
                stored = heard_obs[i][:, start:start + size]
                fresh = fresh_rows(batch.next_obs[i], slice(start, start + size),
                                   columns[s] if layouts[i].message_hold else None)
                heard = torch.from_numpy(fresh).to(critic.device)
                heard_obs[i] = torch.cat([heard_obs[i][:, :start], torch.where(heard, message, stored),
                                          heard_obs[i][:, start + size:]], 1)
                heard_actions[i] = copies[i].differentiable_actions(heard_obs[i])
        q = critic.q_values(heard_obs, heard_actions)[0]
        if q.dim() == 2:  # a value per agent: the message is worth what it is to its listeners, every other agent
            q = q[:, [h for h in range(q.shape[1]) if h != j]].sum(1)
        (g,) = torch.autograd.grad((discount * q).sum(), message)
        out[j] = g.detach().cpu()
    return out
