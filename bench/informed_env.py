"""The vector task with UAV 1 told where the person is: what perfect messages could give at best.

``parallel_env(**kwargs)`` is ``simulator.parallel_env`` with observation="ground_truth", except that UAV 1's
observation is its 36-dim stacked state followed by the person's x, y (world frame, metres), as UAV 2 sees them.
``bench/learn_vector.py --informed`` trains on it: if the learner does not meet the bar even so, what fails is the
control, not the communication.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from simulator import parallel_env as urban_env


class InformedUAV1:
    """A PettingZoo ParallelEnv wrapper: UAV 1 also observes the person's position."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.possible_agents = env.possible_agents
        self.metadata = env.metadata
        dim = int(np.prod(env.observation_space("uav1").shape)) + 2
        self._uav1_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> spaces.Space:
        return self._uav1_space if agent == "uav1" else self.env.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self.env.action_space(agent)

    def _inform(self, obs: dict) -> dict:
        if "uav1" in obs:
            person = np.asarray(self.env.world.person_xy, np.float32)
            obs = {**obs, "uav1": np.concatenate([obs["uav1"], person]).astype(np.float32)}
        return obs

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._inform(obs), info

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        obs, *rest = self.env.step(actions)
        return (self._inform(obs), *rest)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


def parallel_env(**kwargs: Any) -> InformedUAV1:
    if kwargs.setdefault("observation", "ground_truth") != "ground_truth":
        raise ValueError("the informed task is the ground-truth one (observation='ground_truth')")
    return InformedUAV1(urban_env(**kwargs))
