"""Decaying schedules of the agent side: step sizes (epsilon_2, epsilon_3) and noise std."""

from __future__ import annotations


def step_size_factor(t: int, decay_steps: int, power: float) -> float:
    """Multiplier of the initial step size after t updates: (1 + t/T)^-p.

    With p in (0.5, 1] this satisfies the Robbins-Monro conditions; a larger p for a slower
    component makes eps_slow(t)/eps_fast(t) -> 0, the multi-time-scale requirement.
    """
    return (1.0 + t / decay_steps) ** (-power)


def linear_decay(t: int, start: float, end: float, steps: int) -> float:
    """Linear interpolation from ``start`` (t=0) to ``end`` (t>=steps)."""
    frac = min(max(t, 0) / steps, 1.0)
    return start + (end - start) * frac
