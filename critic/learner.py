"""The central critic: Q learning on abstract observations and the actors' Q-gradients.

Plain tensors in and out, so that a critic node can run the same calls with the agents'
tensors arriving over the bus. One update round, as in Algorithm 1 (agent side in brackets):

1. ``batch = replay.sample(M)``; send agent i its slices o_i, o'_i
   [agent i returns mu_i(o_i) and the target mu'_i(o'_i)]
2. ``update(batch tensors, target_actions)``: TD target y = r + discount * Q'(o', mu'(o'))
   (min of twin targets, smoothed target actions if configured), one step on (Q - y)^2
3. if ``wants_actor_update()``: ``action_gradients(o, a_stored, policy_actions)`` returns
   dQ/da_i at (o, mu_i(o_i), a_-i stored) for each i [agent i: ``policy_gradient_step``,
   ``soft_update_target``]; then ``soft_update_target()`` of the critic.

Device: networks, optimiser state and the batch tensors live on ``device`` (``common.device``);
calls take CPU tensors (or tensors on any device) and return CPU ones, ``state_dict`` is all CPU.
The target-smoothing noise is drawn on the CPU, so a seed gives the same noise on every device.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from common.device import CPU, to_cpu
from common.nn import RunningNorm, soft_update
from common.optim import Adam, LambdaSchedule
from common.schedules import step_size_factor
from critic.config import CriticConfig
from critic.networks import q_network

Tensors = Sequence[torch.Tensor]

UNFOLDED_MAX = 256
"""Observations queued at most before they are folded into the input normalisation (bounds the queue)."""


class CentralCritic:
    """Q(o_1..o_N, a_1..a_N; w) (twin if configured), its target, optimiser and schedule."""

    def __init__(self, obs_dims: Sequence[int], action_dims: Sequence[int], config: CriticConfig,
                 seed: int = 0, norm_mask: np.ndarray | None = None, device: torch.device = CPU) -> None:
        self.device = device
        self.obs_dims = [int(d) for d in obs_dims]
        self.action_dims = [int(d) for d in action_dims]
        self.config = config
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        n_q = 2 if config.twin_q else 1
        self.heads = len(self.action_dims) if config.per_agent_rewards else 1
        """Q values per sample: one per agent (agent i's on its own reward), or one on the team reward."""
        self.qs = torch.nn.ModuleList(
            q_network(config.form, self.obs_dims, self.action_dims, config.hidden, config.hidden_layers,
                      config.layer_norm, self.heads) for _ in range(n_q)).to(device)
        self.target_qs = copy.deepcopy(self.qs)
        for p in self.target_qs.parameters():
            p.requires_grad_(False)
        torch.random.set_rng_state(gen_state)
        mask = torch.zeros(sum(self.obs_dims), dtype=torch.bool)
        if norm_mask is not None and config.normalize_obs:
            mask = torch.as_tensor(np.asarray(norm_mask, dtype=bool))
        self.norm = RunningNorm(mask.numel(), mask=mask).to(device)
        self.opt = Adam(self.qs.parameters(), lr=config.critic_lr, foreach=True)
        self.sched = LambdaSchedule(
            self.opt, lambda t: step_size_factor(t, config.lr_decay_steps, config.critic_lr_power))
        self.noise_gen = torch.Generator().manual_seed(seed + 7919)
        self.updates = 0
        self._unfolded: list[np.ndarray] = []
        """Observations not yet folded into ``norm`` (rows of every agent's observation, concatenated)."""
        self._unfolded_rows_count = 0

    # --------------------------------------------------------------- values
    def _inputs(self, obs: Tensors, actions: Tensors) -> torch.Tensor:
        self.fold_observed()
        o = self.norm(torch.cat([x.to(self.device).float() for x in obs], 1))
        return torch.cat([o] + [a.to(self.device).float() for a in actions], 1)

    def q_values(self, obs: Tensors, actions: Tensors, target: bool = False) -> list[torch.Tensor]:
        """[Q_1(o,a), Q_2(o,a)] (one entry without twin), each (M,), or (M, N) with a value per agent."""
        x = self._inputs(obs, actions)
        return [q(x) for q in (self.target_qs if target else self.qs)]

    def observe(self, obs: Sequence[np.ndarray]) -> None:
        """Queue new observations (per agent, (B, obs_dim_i)) for the input normalisation. They are folded in
        before the critic's next use (``fold_observed``), exactly as if each had been folded at once: one torch
        update per stored frame cost more than the rest of storing it."""
        rows = np.concatenate([np.asarray(o, np.float32).reshape(-1, d) for o, d in zip(obs, self.obs_dims,
                                                                                          strict=True)], 1)
        self._unfolded.append(rows)
        self._unfolded_rows_count += len(rows)
        if self._unfolded_rows_count >= UNFOLDED_MAX:
            self.fold_observed()

    @torch.no_grad()
    def fold_observed(self) -> None:
        """Update the input normalisation with the observations queued since the last fold, in order: runs of
        single frames in numpy (``RunningNorm.update_rows``, bit for bit the same), batches as one update."""
        single: list[np.ndarray] = []
        for rows in self._unfolded:
            if len(rows) == 1:
                single.append(rows)
                continue
            if single:
                self.norm.update_rows(np.concatenate(single))
                single = []
            self.norm.update(torch.from_numpy(rows).to(self.device))
        if single:
            self.norm.update_rows(np.concatenate(single))
        self._unfolded, self._unfolded_rows_count = [], 0

    @torch.no_grad()
    def smooth(self, target_actions: Tensors) -> list[torch.Tensor]:
        """TD3 target-policy smoothing: a' + clip(N(0, s^2), -c, c), clamped to [-1, 1]."""
        s, c = self.config.target_noise_std, self.config.target_noise_clip
        if s <= 0:
            return [a.to(self.device).float() for a in target_actions]
        out = []
        for a in target_actions:
            n = (torch.randn(a.shape, generator=self.noise_gen) * s).to(self.device)
            out.append((a.to(self.device).float() + n.clamp(-c, c)).clamp(-1.0, 1.0))
        return out

    @torch.no_grad()
    def td_target(self, reward: torch.Tensor, discount: torch.Tensor, next_obs: Tensors,
                  target_actions: Tensors) -> torch.Tensor:
        """y = r + discount * min_j Q'_j(o', a'), a' = (smoothed) target actors' actions at o'.

        ``discount`` is gamma^k * (1 - terminated) from the replay buffer (k-step returns); with a value per agent,
        ``reward`` (M, N) holds each agent's own return and y is (M, N).
        """
        qs = self.q_values(next_obs, self.smooth(target_actions), target=True)
        q_next = torch.min(torch.stack(qs), 0).values
        discount = discount.to(self.device).float()
        return reward.to(self.device).float() + (discount[:, None] if q_next.dim() == 2 else discount) * q_next

    # -------------------------------------------------------------- updates
    def update(self, obs: Tensors, actions: Tensors, reward: torch.Tensor,
               discount: torch.Tensor, next_obs: Tensors,
               target_actions: Tensors, observation_gradients: list[torch.Tensor] | None = None
               ) -> dict[str, float]:
        """One critic step on l(w) = mean_m sum_j (Q_j(o_m, a_m) - y_m)^2.

        ``observation_gradients``, a list to fill: also dl/do_i for every agent i, each (M, obs_dim_i), from
        the same backward pass (the target y is a constant): how each sample's observation, its image
        features among it, should move to lower the TD error. An agent backpropagates its feature part
        through its encoder (``AgentLearner.feature_gradient_step``): features shaped by the task."""
        y = self.td_target(reward, discount, next_obs, target_actions)
        if observation_gradients is not None:
            obs = [o.detach().to(self.device).float().requires_grad_(True) for o in obs]
        qs = self.q_values(obs, actions)
        loss = sum(F.mse_loss(q, y) for q in qs)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if observation_gradients is not None:
            observation_gradients[:] = [o.grad.detach().cpu() for o in obs]
        if self.config.max_grad_norm > 0:
            gnorm = torch.nn.utils.clip_grad_norm_(self.qs.parameters(), self.config.max_grad_norm)
        else:
            gnorm = torch.sqrt(sum((p.grad**2).sum() for p in self.qs.parameters()))
        lr = self.opt.param_groups[0]["lr"]
        self.opt.step()
        self.sched.step()
        self.updates += 1
        return {"critic_loss": float(loss.detach()) / len(qs),
                "q_mean": float(qs[0].mean().detach()),
                "td_target_mean": float(y.mean()), "critic_grad_norm": float(gnorm.detach()),
                "critic_lr": lr}

    def next_update_has_actor_round(self) -> bool:
        """Whether the coming ``update`` will be followed by an actor round (ask agents for mu)."""
        return (self.updates + 1) % self.config.policy_delay == 0

    def wants_actor_update(self) -> bool:
        """True after every ``policy_delay``-th critic update (TD3 delayed policy updates)."""
        return self.updates % self.config.policy_delay == 0

    def action_gradients(self, obs: Tensors, actions: Tensors,
                         policy_actions: Tensors) -> tuple[list[torch.Tensor], dict[str, float]]:
        """dQ_1/da_i at (o, mu_i(o_i), a_-i stored) for every agent i, each (M, a_i); with a value per agent, of
        agent i's own.

        Per-sample gradients (Q_m depends only on sample m); the agent averages over M.
        """
        grads: list[torch.Tensor] = []
        q_pi = []
        for i, pa in enumerate(policy_actions):
            a_i = pa.detach().to(self.device).float().clone().requires_grad_(True)
            acts = [a_i if j == i else a.to(self.device).float() for j, a in enumerate(actions)]
            q = self.q_values(obs, acts)[0]
            q = q[:, i] if q.dim() == 2 else q
            (g,) = torch.autograd.grad(q.sum(), a_i) if a_i.shape[1] else (torch.zeros_like(a_i),)
            grads.append(g.detach().cpu())
            q_pi.append(float(q.detach().mean()))
        return grads, {"policy_q_mean": float(np.mean(q_pi)) if q_pi else 0.0}

    def soft_update_target(self) -> None:
        """w' <- tau*w + (1-tau)*w'."""
        soft_update(self.target_qs, self.qs, self.config.tau)

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        self.fold_observed()  # bit for bit what folding later would give: a checkpoint changes nothing
        # All CPU (common.device.to_cpu), so a checkpoint made on a GPU loads anywhere.
        return to_cpu({"qs": self.qs.state_dict(), "target_qs": self.target_qs.state_dict(),
                       "norm": self.norm.state_dict(), "opt": self.opt.state_dict(),
                       "sched": self.sched.state_dict(), "noise_gen": self.noise_gen.get_state(),
                       "updates": self.updates})

    def load_state_dict(self, s: dict) -> None:
        self.qs.load_state_dict(s["qs"])
        self.target_qs.load_state_dict(s["target_qs"])
        self.norm.load_state_dict(s["norm"])
        self.opt.load_state_dict(s["opt"])
        self.sched.load_state_dict(s["sched"])
        self.noise_gen.set_state(s["noise_gen"])
        self.updates = int(s["updates"])
        self._unfolded, self._unfolded_rows_count = [], 0
        if len(s.get("unfolded", ())):  # checkpoints of 2026-12-15 saved the queue (single frames) unfolded
            self.norm.update_rows(np.asarray(s["unfolded"], np.float32))
