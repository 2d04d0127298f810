"""Networks of the central critic: Q(o, a_1..a_N) on concatenated observations and actions."""

from __future__ import annotations

import torch
from torch import nn


class QNetwork(nn.Module):
    """MLP on concat(o_1..o_N, a_1..a_N) -> scalar Q (shape (M,))."""

    def __init__(self, in_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        d = in_dim
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        mods.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class MaskedRunningNorm(nn.Module):
    """Running mean/std normalisation of the dimensions selected by ``mask`` (others pass)."""

    def __init__(self, mask: torch.Tensor, clip: float = 10.0) -> None:
        super().__init__()
        d = mask.numel()
        self.register_buffer("mask", mask.bool().clone())
        self.register_buffer("mean", torch.zeros(d))
        self.register_buffer("var", torch.ones(d))
        self.register_buffer("count", torch.tensor(1e-4))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.numel()).float()
        b_mean, b_var, b = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        tot = self.count + b
        delta = b_mean - self.mean
        self.mean += delta * b / tot
        self.var.copy_((self.var * self.count + b_var * b + delta**2 * self.count * b / tot) / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = ((x - self.mean) / torch.sqrt(self.var + 1e-6)).clamp(-self.clip, self.clip)
        return torch.where(self.mask, z, x)
