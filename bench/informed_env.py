"""The vector task with every seeker told where the person is: what perfect messages could give at best.

``parallel_env(**kwargs)`` is ``simulator.parallel_env`` with observation="ground_truth", except that each seeker's
observation (UAV 1's, with one seeker: its 36-dim stacked state) is followed by the person's x, y (world frame,
metres), as the observers see them.
``bench/learn_vector.py --informed`` trains on it: if the learner does not meet the bar even so, what fails is the
control, not the communication. ``hovering_seekers=H`` makes the last H seekers hover whatever their actors say
(they still observe, speak and are learned for): a team with one seeker flying among others that stand still, to
tell a second flying, learning seeker's cost from that of the larger team itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from simulator import parallel_env as urban_env


def hover_actions(env: Any, seekers: list[str]) -> dict[str, np.ndarray]:
    """Actions that hold ``seekers`` still: a seeker's zero action (no forward speed, no yaw rate) hovers in place.
    Given over an actor's own, they keep a seeker put whatever it says."""
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in seekers}


class InformedSeekers:
    """A PettingZoo ParallelEnv wrapper: every seeker also observes the person's position."""

    def __init__(self, env: Any, hovering_seekers: int = 0) -> None:
        self.env = env
        self.possible_agents = env.possible_agents
        self.metadata = env.metadata
        self.seekers = list(env.config.seeker_names)
        if not 0 <= hovering_seekers <= len(self.seekers):
            raise ValueError(f"hovering_seekers={hovering_seekers!r}: between 0 and the {len(self.seekers)} seekers")
        self.hovering = self.seekers[len(self.seekers) - hovering_seekers:]
        self._spaces = {a: spaces.Box(-np.inf, np.inf, shape=(int(np.prod(env.observation_space(a).shape)) + 2,),
                                      dtype=np.float32) for a in self.seekers}

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> spaces.Space:
        return self._spaces[agent] if agent in self._spaces else self.env.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self.env.action_space(agent)

    def _inform(self, obs: dict) -> dict:
        person = np.asarray(self.env.world.person_xy, np.float32)
        return {a: np.concatenate([o, person]).astype(np.float32) if a in self._spaces else o for a, o in obs.items()}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._inform(obs), info

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        obs, *rest = self.env.step({**actions, **hover_actions(self.env, self.hovering)})
        return (self._inform(obs), *rest)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


def parallel_env(hovering_seekers: int = 0, **kwargs: Any) -> InformedSeekers:
    if kwargs.setdefault("observation", "ground_truth") != "ground_truth":
        raise ValueError("the informed task is the ground-truth one (observation='ground_truth')")
    return InformedSeekers(urban_env(**kwargs), hovering_seekers)
