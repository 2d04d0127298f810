"""bench/team_collisions.py --hold: one seeker of a team held still, the others flying as their actors say."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.team_collisions import HeldSeeker  # noqa: E402
from simulator import parallel_env  # noqa: E402


def _fly(rule: str, seed: int) -> tuple[int, list[float], np.ndarray, np.ndarray]:
    """Reset, command every seeker full speed ahead for a few steps; which seeker was held, the start distances,
    and the seekers' start and end positions."""
    env = HeldSeeker(parallel_env(observation="ground_truth", seekers=2, observers=2), rule)
    env.reset(seed=seed)
    distances = env.world.distances()
    start = np.array([env.world.uav_xy(i) for i in range(2)])
    forward = {a: np.array([1.0, 0.0], np.float32) for a in env.config.seeker_names}
    observers = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.config.observer_names}
    for _ in range(8):
        if not env.agents:
            break
        env.step({**forward, **observers})
    end = np.array([env.world.uav_xy(i) for i in range(2)])
    held = env.config.seeker_names.index(env.held)
    env.close()
    return held, distances, start, end


@pytest.mark.parametrize("rule", ["closest", "farthest"])
def test_the_named_seeker_hovers_and_the_other_flies(rule):
    held, distances, start, end = _fly(rule, seed=11)
    assert held == int(np.argmin(distances) if rule == "closest" else np.argmax(distances))
    moved = np.linalg.norm(end - start, axis=1)
    assert moved[held] < 0.05, moved
    assert moved[1 - held] > 0.5, moved  # full speed ahead, from hover


def test_an_unknown_rule_is_refused_by_name():
    with pytest.raises(ValueError, match="hold='middle'"):
        HeldSeeker(parallel_env(observation="ground_truth", seekers=2), "middle")


def test_the_two_rules_hold_different_seekers_of_the_same_episode():
    assert _fly("closest", seed=11)[0] != _fly("farthest", seed=11)[0]
