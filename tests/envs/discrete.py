"""A one-agent env with a Discrete action space: l2c train must refuse it in one line."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class DiscreteEnv(ParallelEnv):
    metadata = {"name": "discrete_v0"}

    def __init__(self) -> None:
        self.possible_agents = ["a"]
        self.agents: list[str] = []
        self._obs = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._act = spaces.Discrete(3)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs

    def action_space(self, agent: str) -> spaces.Space:
        return self._act

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.agents = ["a"]
        return {"a": np.zeros(2, np.float32)}, {"a": {}}

    def step(self, actions: dict):
        self.agents = []
        return {"a": np.zeros(2, np.float32)}, {"a": 0.0}, {"a": True}, {"a": False}, {"a": {}}


def parallel_env(**kwargs) -> DiscreteEnv:
    return DiscreteEnv(**kwargs)
