"""Every seed of a run, derived from its one seed (no imports: the simulator process loads no torch)."""

from __future__ import annotations


def agent_seed(seed: int, index: int) -> int:
    """Seed of the learner of the team's ``index``-th agent."""
    return seed * 1000 + 17 * index + 1


def critic_seed(seed: int) -> int:
    return seed * 1000 + 999


def sampling_seed(seed: int) -> int:
    """Seed of the replay sampling (the critic's generator)."""
    return seed


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of the ``episode``-th training episode, always even: the simulator node and the
    serial trainer both use it, so a distributed run replays the serial one's episodes exactly."""
    return 2 * (seed * 1_000_003 + episode)


def evaluation_episode_seed(eval_seed: int, index: int) -> int:
    """Reset seed of the ``index``-th evaluation episode of the set starting at ``eval_seed``:
    always odd, so disjoint from every training episode by construction."""
    return 2 * (eval_seed + index) + 1
