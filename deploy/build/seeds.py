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


GROUP_EPISODE_STRIDE = 2**40
"""Episode seeds of rollout group g start this far (times g) after group 0's: no two groups share an episode."""


def episode_seed(seed: int, episode: int, group: int = 0) -> int:
    """Reset seed of the ``episode``-th training episode of rollout ``group``, always even: the simulator node
    and the serial trainer both use it, so a distributed run replays the serial one's episodes exactly
    (group 0: the seeds of a run without groups)."""
    return 2 * (seed * 1_000_003 + episode + group * GROUP_EPISODE_STRIDE)


def evaluation_episode_seed(eval_seed: int, index: int) -> int:
    """Reset seed of the ``index``-th evaluation episode of the set starting at ``eval_seed``:
    always odd, so disjoint from every training episode by construction."""
    return 2 * (eval_seed + index) + 1
