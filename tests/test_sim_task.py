"""The task is solvable: a policy that knows where the person is reaches it from random starts."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from simulator import parallel_env  # noqa: E402
from simulator.oracle import greedy_action  # noqa: E402


def test_greedy_oracle_reaches_the_person_from_random_starts():
    env = parallel_env(observation="ground_truth")
    outcomes, returns = [], []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        total = 0.0
        while env.agents:
            action = greedy_action(obs["uav1"][-12:], obs["uav2"][:2])
            obs, rewards, _, _, infos = env.step({"uav1": action})
            total += rewards["uav1"]
        outcomes.append(infos["uav1"]["reason"])
        returns.append(total)
    assert outcomes.count("success") >= 36, outcomes  # straight lines are mostly clear
    successes = [r for r, o in zip(returns, outcomes, strict=True) if o == "success"]
    assert min(successes) > 100  # +100 plus progress, minus a few time penalties


def test_hovering_never_succeeds():
    env = parallel_env(observation="ground_truth", max_episode_steps=20)
    for seed in range(5):
        env.reset(seed=seed)
        while env.agents:
            _, _, _, _, infos = env.step({"uav1": np.zeros(2, np.float32)})
        assert infos["uav1"]["reason"] == "time_limit"
