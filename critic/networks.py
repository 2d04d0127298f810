"""Networks of the central critic: Q(o, a_1..a_N) on concatenated observations and actions.

Its input normalisation is ``common.nn.RunningNorm`` with a mask (only vector inputs).
"""

from __future__ import annotations

import torch
from torch import nn


class QNetwork(nn.Module):
    """MLP on concat(o_1..o_N, a_1..a_N) -> scalar Q (shape (M,)); ``layer_norm``: a LayerNorm after each hidden
    Linear, before its ReLU."""

    def __init__(self, in_dim: int, hidden: int, layers: int, layer_norm: bool = False) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        d = in_dim
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), *([nn.LayerNorm(hidden)] if layer_norm else []), nn.ReLU()]
            d = hidden
        mods.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)
