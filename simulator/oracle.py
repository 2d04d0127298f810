"""A hand-written policy that knows where the person is (pure; for demos, tests, baselines).

It turns toward the person and flies forward once roughly facing it. It
ignores obstacles, so its success rate measures how often the straight line
is clear, not what a learner can reach.
"""

from __future__ import annotations

import math

import numpy as np


def greedy_action(uav_state: np.ndarray, person_xy: np.ndarray) -> np.ndarray:
    """Normalised (forward, yaw rate) action for UAV 1 from its 12-dim state and the person's xy."""
    x, y, yaw = float(uav_state[0]), float(uav_state[1]), float(uav_state[8])
    bearing = math.atan2(float(person_xy[1]) - y, float(person_xy[0]) - x)
    error = (bearing - yaw + math.pi) % (2 * math.pi) - math.pi
    yaw_rate = max(-1.0, min(1.0, 2.0 * error))
    forward = max(0.0, math.cos(error)) ** 4  # slow down while turning
    return np.array([forward, yaw_rate], dtype=np.float32)
