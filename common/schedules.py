"""The decaying step size of every learner (critic epsilon_1, actors epsilon_2, encoders epsilon_3), and when the
critic sends the actors' weights (actors trained at the critic)."""

from __future__ import annotations


def step_size_factor(t: int, decay_steps: int, power: float) -> float:
    """Multiplier of the initial step size after t updates: (1 + t/T)^-p.

    With p in (0.5, 1] this satisfies the Robbins-Monro conditions; a larger p for a slower
    component makes eps_slow(t)/eps_fast(t) -> 0, the multi-time-scale requirement.
    """
    return (1.0 + t / decay_steps) ** (-power)


ACTOR_HOMES = ("agents", "critic")
"""Where the actors can learn (``LearnConfig.actors_learn_at``, and the node settings that carry it)."""


def sync_due(transitions: int, learning_starts: int, every: int) -> bool:
    """Whether the critic's copies' weights go to the agents once ``transitions`` transitions are stored and their
    rounds done: at ``learning_starts`` (the agents stop acting at random right after it) and every ``every`` after.
    The critic, the agents (which wait for them only then) and the serial trainer all ask this."""
    return transitions >= learning_starts and (transitions - learning_starts) % every == 0
