"""Decaying schedules of the agent side: step sizes (epsilon_2, epsilon_3) and noise std."""

from __future__ import annotations

from common.schedules import step_size_factor  # one law for every learner (re-exported)

__all__ = ["linear_decay", "step_size_factor"]


def linear_decay(t: int, start: float, end: float, steps: int) -> float:
    """Linear interpolation from ``start`` (t=0) to ``end`` (t>=steps)."""
    frac = min(max(t, 0) / steps, 1.0)
    return start + (end - start) * frac
