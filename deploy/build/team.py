"""A team's actors and encoders with the message channel between them: ``TeamPolicy``.

The message part of agent j's extended action at step t is what every other agent hears at t+1 (zeros at an
episode start; ``agents.messages``). The serial trainer collects and trains with it, and evaluation
(``deploy.report.evaluation``) runs its episodes with it, so both hear the same channel.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.learner import AgentLearner
from agents.messages import peers_of, received_messages


class TeamPolicy:
    """The agents' actors and encoders with the message channel between them (deterministic)."""

    def __init__(self, io: Sequence[Any], learners: Sequence[AgentLearner]) -> None:
        self.io = list(io)                 # deploy.build.env_adapter.AgentIO per agent (split, scale)
        self.learners = list(learners)
        self.names = [x.name for x in self.io]
        self.specs = [ag.spec for ag in self.learners]

    def initial_messages(self) -> list[np.ndarray]:
        return [np.zeros(s.message_dim, np.float32) for s in self.specs]

    def received(self, messages: Sequence[np.ndarray], zero: bool = False) -> list[np.ndarray]:
        """What each agent hears: the others' messages in team order (all zeros with ``zero``)."""
        heard = {} if zero else dict(zip(self.names, messages, strict=True))
        return [received_messages(peers_of(self.names, s.name), heard, s.message_dim) for s in self.specs]

    def observe(self, raw: dict, received: Sequence[np.ndarray], prev: list[np.ndarray] | None = None,
                store_images: bool = False) -> list[np.ndarray]:
        """Each agent's abstract observation; ``store_images`` also keeps the images in the agents'
        local buffers (training does, evaluation does not)."""
        obs = []
        for i, (io, ag) in enumerate(zip(self.io, self.learners, strict=True)):
            if io.name not in raw:      # agent left the env: keep its last observation
                obs.append(prev[i] if prev is not None else np.zeros(ag.spec.obs_dim, np.float32))
                continue
            vec, img = io.split(raw[io.name])
            if store_images and img is not None:
                ag.observe_image(img)
            obs.append(ag.abstract_observation(vec, img, received[i]))
        return obs

    def act(self, obs: Sequence[np.ndarray]) -> list[np.ndarray]:
        return [ag.act(o, explore=False) for ag, o in zip(self.learners, obs, strict=True)]

    def split(self, actions: Sequence[np.ndarray], live_agents: Sequence[str]
              ) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        """Extended actions -> (the env's actions for the agents still in it, each agent's message)."""
        env_actions, messages = {}, []
        for i, a in enumerate(actions):
            k = self.specs[i].action_dim
            if self.names[i] in live_agents:
                env_actions[self.names[i]] = self.io[i].scale(a[:k])
            messages.append(np.asarray(a[k:], np.float32))
        return env_actions, messages
