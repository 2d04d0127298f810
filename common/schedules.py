"""The decaying step size of every learner (critic epsilon_1, actors epsilon_2, encoders epsilon_3)."""

from __future__ import annotations


def step_size_factor(t: int, decay_steps: int, power: float) -> float:
    """Multiplier of the initial step size after t updates: (1 + t/T)^-p.

    With p in (0.5, 1] this satisfies the Robbins-Monro conditions; a larger p for a slower
    component makes eps_slow(t)/eps_fast(t) -> 0, the multi-time-scale requirement.
    """
    return (1.0 + t / decay_steps) ** (-power)
