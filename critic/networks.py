"""Networks of the central critic: Q(o, a_1..a_N) on concatenated observations and actions.

Its input normalisation is ``common.nn.RunningNorm`` with a mask (only vector inputs).
``CriticConfig.form`` picks how the input is read: one MLP on all of it (``QNetwork``, the paper's), a sum of
one MLP per agent on that agent's own observation and action (``SummedQNetwork``), with or without the joint MLP, or
one value per agent from its own and what it attends to of the others' (``AttentionQNetwork``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from critic.config import FORMS


def mlp(in_dim: int, hidden: int, layers: int, layer_norm: bool, outputs: int = 1) -> nn.Sequential:
    """``layers`` hidden Linear(+LayerNorm)+ReLU layers of ``hidden`` units, then a Linear to ``outputs``."""
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), *([nn.LayerNorm(hidden)] if layer_norm else []), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, outputs))
    return nn.Sequential(*mods)


class QNetwork(nn.Module):
    """MLP on concat(o_1..o_N, a_1..a_N) -> scalar Q (shape (M,)), or one per agent (``heads`` > 1: (M, heads));
    ``layer_norm``: a LayerNorm after each hidden Linear, before its ReLU."""

    def __init__(self, in_dim: int, hidden: int, layers: int, layer_norm: bool = False, heads: int = 1) -> None:
        super().__init__()
        self.net = mlp(in_dim, hidden, layers, layer_norm, heads)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q = self.net(x)
        return q.squeeze(-1) if q.shape[-1] == 1 else q


class SummedQNetwork(nn.Module):
    """Q(o, a) = sum_i Q_i(o_i, a_i), one MLP per agent on its own observation (what it heard included) and its own
    action, plus, with ``joint``, the joint MLP on all of it (``QNetwork``).

    A team reward gives every agent the same return, so a joint Q must learn from it which agent's state and action a
    failure came from: one seeker's collision moves the value of the other seeker's actions too, and each actor's
    dQ/da_i carries that noise. In the sum, agent i's dQ/da_i = dQ_i/da_i is learned from what agent i saw and did
    alone, as in value decomposition (VDN, Sunehag et al. 2018). A message's value to its listeners lies in their
    terms, at the next step: ``CriticConfig.message_gradient = "listeners"`` follows it there (with
    ``AgentConfig.message_q_weight`` > 0; the preset ``default`` leaves the messages to their code alone).
    """

    def __init__(self, obs_dims: Sequence[int], action_dims: Sequence[int], hidden: int, layers: int,
                 layer_norm: bool = False, joint: bool = False, heads: int = 1) -> None:
        super().__init__()
        self.obs_dims, self.action_dims = [int(d) for d in obs_dims], [int(d) for d in action_dims]
        self.terms = nn.ModuleList(mlp(o + a, hidden, layers, layer_norm, heads)
                                   for o, a in zip(self.obs_dims, self.action_dims, strict=True))
        self.joint = (mlp(sum(self.obs_dims) + sum(self.action_dims), hidden, layers, layer_norm, heads) if joint
                      else None)
        _register_agent_columns(self, self.obs_dims, self.action_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q = sum(term(x[:, getattr(self, f"columns_{i}")]) for i, term in enumerate(self.terms))
        if self.joint is not None:
            q = q + self.joint(x)
        return q.squeeze(-1) if q.shape[-1] == 1 else q


class AttentionQNetwork(nn.Module):
    """Q_i(o, a) = f_i(e_i, c_i) for every agent i, after the attention critic of MAAC (Iqbal & Sha 2019): e_i =
    g_i(o_i, a_i) embeds agent i's own observation and action, and c_i is what it attends to of the others'
    embeddings (one dot-product attention head shared by all, over every other agent).

    Between ``joint`` and ``sum``: agent i's value is learned from what it saw and did, as in the sum, plus what the
    attention picks out of the others (a seeker's teammate close by, the observer that sees the person), where the
    joint MLP must find that among every input of a team that grows with it. The networks' sizes do not grow with
    the team, only the attention. With a value per agent (``heads`` = N) it returns (M, N); with one on the team
    reward, the mean over the agents' (M,).
    """

    def __init__(self, obs_dims: Sequence[int], action_dims: Sequence[int], hidden: int, layers: int,
                 layer_norm: bool = False, heads: int = 1) -> None:
        super().__init__()
        self.obs_dims, self.action_dims = [int(d) for d in obs_dims], [int(d) for d in action_dims]
        agents = len(self.obs_dims)
        if heads not in (1, agents):
            raise ValueError(f"an attention critic gives one value per agent ({agents}) or one for the team, not "
                             f"{heads}")
        self.mean = heads == 1
        self.embed = nn.ModuleList(mlp(o + a, hidden, 0, False, hidden)
                                   for o, a in zip(self.obs_dims, self.action_dims, strict=True))
        self.embed_norm = nn.LayerNorm(hidden) if layer_norm else nn.Identity()
        self.query = nn.Linear(hidden, hidden, bias=False)
        self.key = nn.Linear(hidden, hidden, bias=False)
        self.value = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU())
        self.values = nn.ModuleList(mlp(2 * hidden, hidden, layers - 1, layer_norm) for _ in range(agents))
        self.scale = float(hidden) ** -0.5
        _register_agent_columns(self, self.obs_dims, self.action_dims)
        self.register_buffer("others", ~torch.eye(agents, dtype=torch.bool), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = torch.stack([torch.relu(self.embed_norm(g(x[:, getattr(self, f"columns_{i}")])))
                         for i, g in enumerate(self.embed)], 1)                       # (M, N, hidden)
        if len(self.embed) > 1:
            scores = (self.query(e) @ self.key(e).transpose(1, 2)) * self.scale      # (M, N, N): i attends to j
            weights = torch.softmax(scores.masked_fill(~self.others, float("-inf")), -1)
            context = weights @ self.value(e)
        else:
            context = torch.zeros_like(e)
        q = torch.cat([f(torch.cat([e[:, i], context[:, i]], 1)) for i, f in enumerate(self.values)], 1)
        return q.mean(1) if self.mean else q


def _register_agent_columns(net: nn.Module, obs_dims: Sequence[int], action_dims: Sequence[int]) -> None:
    """Buffers ``columns_i``: the columns of agent i's observation and action in the critic's input (o_1..o_N,
    a_1..a_N); buffers, so they move with the network to its device once, not on every forward."""
    obs_starts = [sum(obs_dims[:i]) for i in range(len(obs_dims))]
    action_starts = [sum(obs_dims) + sum(action_dims[:i]) for i in range(len(action_dims))]
    for i, (o, do, a, da) in enumerate(zip(obs_starts, obs_dims, action_starts, action_dims, strict=True)):
        net.register_buffer(f"columns_{i}", torch.cat([torch.arange(o, o + do), torch.arange(a, a + da)]),
                            persistent=False)


def q_network(form: str, obs_dims: Sequence[int], action_dims: Sequence[int], hidden: int, layers: int,
              layer_norm: bool, heads: int = 1) -> nn.Module:
    """The Q network of ``CriticConfig.form`` for agents of these observation and action sizes; ``heads`` values
    (``CriticConfig.per_agent_rewards``: one per agent), or one."""
    if form == "joint":
        return QNetwork(sum(obs_dims) + sum(action_dims), hidden, layers, layer_norm, heads)
    if form in ("sum", "joint_and_sum"):
        return SummedQNetwork(obs_dims, action_dims, hidden, layers, layer_norm, joint=form == "joint_and_sum",
                              heads=heads)
    if form == "attention":
        return AttentionQNetwork(obs_dims, action_dims, hidden, layers, layer_norm, heads)
    raise ValueError(f"critic form {form!r}: one of {', '.join(FORMS)}")
