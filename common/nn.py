"""Torch pieces shared by the actor and the critic: running normalisation and soft updates."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class RunningNorm(nn.Module):
    """Per-dimension running mean/std normalisation (buffers, not parameters).

    With ``mask`` only the selected dimensions are normalised, the others pass unchanged.
    Statistics change only in ``update`` (called on acting / observing), never inside a
    gradient step, so an update is a pure function of its batch.
    """

    def __init__(self, dim: int, clip: float = 10.0, mask: torch.Tensor | None = None) -> None:
        super().__init__()
        if mask is not None:
            if mask.numel() != dim:
                raise ValueError(f"mask has {mask.numel()} entries, expected {dim}")
            self.register_buffer("mask", mask.bool().clone())
        else:
            self.mask = None
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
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

    @torch.no_grad()
    def update_rows(self, rows: np.ndarray) -> None:
        """``update`` with each row of ``rows`` (N, dim) in turn, bit for bit, in numpy: one torch call per row
        cost more than the rest of storing a transition (the critic folds its queued observations so)."""
        mean, var = self.mean.cpu().numpy().copy(), self.var.cpu().numpy().copy()
        count = np.float32(self.count.item())
        one = np.float32(1)
        for x in np.asarray(rows, np.float32).reshape(-1, mean.size):
            # update() with b = 1: batch mean = x and batch variance 0, so its terms "* b" and "+ b_var * b" are
            # exact no-ops; what is left are the same float32 operations in the same order.
            tot = count + one
            delta = x - mean
            mean = mean + delta / tot
            var = (var * count + delta * delta * count / tot) / tot
            count = tot
        self.mean.copy_(torch.from_numpy(mean))
        self.var.copy_(torch.from_numpy(var))
        self.count.fill_(float(count))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = ((x - self.mean) / torch.sqrt(self.var + 1e-6)).clamp(-self.clip, self.clip)
        return z if self.mask is None else torch.where(self.mask, z, x)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau*theta + (1-tau)*theta' for parameters; buffers (running norms) are copied."""
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), source.parameters(), strict=True):
            tp.mul_(1.0 - tau).add_(sp, alpha=tau)
        for tb, sb in zip(target.buffers(), source.buffers(), strict=True):
            tb.copy_(sb)


def flat_weights(module: nn.Module) -> np.ndarray:
    """Every parameter and buffer of ``module`` (its ``state_dict`` order) as one float32 vector: what an actor's
    weights are on the wire (``load_flat_weights`` reads it back into a module of the same shape)."""
    return torch.cat([t.detach().reshape(-1).float().cpu() for t in module.state_dict().values()]).numpy()


def flat_size(module: nn.Module) -> int:
    """Length of ``flat_weights(module)``."""
    return sum(t.numel() for t in module.state_dict().values())


@torch.no_grad()
def load_flat_weights(module: nn.Module, flat: np.ndarray) -> None:
    """Copy ``flat`` (``flat_weights`` of a module of the same shape) into ``module``; ValueError on another size."""
    flat = np.asarray(flat, np.float32).reshape(-1)
    if flat.size != flat_size(module):
        raise ValueError(f"{flat.size} weights for a module of {flat_size(module)}")
    at = 0
    for t in module.state_dict().values():  # state_dict tensors share storage with the module's
        t.copy_(torch.from_numpy(flat[at:at + t.numel()]).reshape(t.shape).to(t.dtype))
        at += t.numel()
