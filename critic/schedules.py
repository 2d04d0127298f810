"""Decaying step size of the critic (epsilon_1), same law as the agents' schedules."""

from __future__ import annotations


def step_size_factor(t: int, decay_steps: int, power: float) -> float:
    """Multiplier of the initial step size after t updates: (1 + t/T)^-p."""
    return (1.0 + t / decay_steps) ** (-power)
