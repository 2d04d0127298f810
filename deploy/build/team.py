"""A team's actors and encoders with the message channel between them: ``TeamPolicy`` and ``TeamChannel``.

The message part of agent j's extended action at step t is what every other agent hears at t+1 (zeros at an
episode start; ``agents.messages``), unless the link loses it (``agents.link``: the task's message loss and
outage, the training's message dropout; a listener with ``AgentConfig.message_hold`` then keeps the last one
heard). The serial trainer collects and trains with it, and evaluation (``deploy.report.evaluation``) runs its
episodes with it, so both hear the same channel; the agent node applies the same pure pieces to what comes over the
bus (``agents.protocol``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.learner import AgentLearner
from agents.link import DEFAULT_HORIZON, EpisodeLink, Link
from agents.messages import Hearing, peers_of, received_messages


def env_horizon(env: Any) -> int:
    """The env's episode time limit in steps, where it says one (the urban task's ``max_episode_steps``)."""
    limit = getattr(getattr(env, "config", None), "max_episode_steps", None)
    return int(limit) if isinstance(limit, int) and limit >= 1 else DEFAULT_HORIZON


def task_link(env: Any) -> Link:
    """The link the env's task sets (``SimConfig.message_loss`` / ``message_outage``; lossless for an env without
    them), with outages placed within its time limit."""
    config = getattr(env, "config", None)
    return Link(loss=float(getattr(config, "message_loss", 0.0)), outage=int(getattr(config, "message_outage", 0)),
                horizon=env_horizon(env))


class TeamChannel:
    """The channel of one episode: what each agent hears at each step, through the episode's link."""

    def __init__(self, names: Sequence[str], specs: Sequence[Any], age_steps: Sequence[int], link: EpisodeLink,
                 hold: Sequence[bool] = ()) -> None:
        """``hold``: per agent, whether it holds the last heard message (``AgentConfig.message_hold``; none: no)."""
        self.names = list(names)
        self.link = link
        holds = list(hold) or [False] * len(self.names)
        self.hearings = [Hearing(peers_of(self.names, s.name), s.message_dim, a, h)
                         for s, a, h in zip(specs, age_steps, holds, strict=True)]
        self.step = 0
        self.messages_due = 0
        """Messages the listeners would have heard this episode (before the link)."""
        self.messages_lost = 0
        """Of them, those the link lost."""

    def start(self) -> list[np.ndarray]:
        """What each agent hears at the episode's first step: nothing yet."""
        self.step = 0
        return [h.start() for h in self.hearings]

    def hear(self, messages: Sequence[np.ndarray], zero: bool = False) -> list[np.ndarray]:
        """What each agent hears at the next step of the episode: the messages sent at this one (all zeros with
        ``zero``), less what the link loses."""
        self.step += 1
        sent = dict(zip(self.names, [np.zeros_like(m) for m in messages] if zero else messages, strict=True))
        out = []
        for name, hearing in zip(self.names, self.hearings, strict=True):
            heard = {p: sent[p] for p in hearing.peers} if hearing.size else {}
            delivered = self.link.delivered(name, self.step, heard)
            self.messages_due += len(heard)
            self.messages_lost += len(heard) - len(delivered)
            out.append(hearing.hear(self.step, delivered))
        return out


class TeamPolicy:
    """The agents' actors and encoders with the message channel between them (deterministic)."""

    def __init__(self, io: Sequence[Any], learners: Sequence[AgentLearner]) -> None:
        self.io = list(io)                 # deploy.build.env_adapter.AgentIO per agent (split, scale)
        self.learners = list(learners)
        self.names = [x.name for x in self.io]
        self.specs = [ag.spec for ag in self.learners]

    def initial_messages(self) -> list[np.ndarray]:
        return [np.zeros(s.message_dim, np.float32) for s in self.specs]

    def channel(self, seed: int = 0, links: Sequence[Link] = ()) -> TeamChannel:
        """The channel of an episode reset with ``seed`` through ``links`` (none: every message arrives)."""
        ages = [ag.config.message_age_steps if ag.spec.age_dim else 0 for ag in self.learners]
        hold = [ag.spec.message_hold for ag in self.learners]  # the layout decided it (roles.agent_layout)
        return TeamChannel(self.names, self.specs, ages, EpisodeLink(links, seed), hold)

    def received(self, messages: Sequence[np.ndarray], zero: bool = False) -> list[np.ndarray]:
        """What each agent of a team without message ages hears, every message arriving: the others' messages in
        team order (all zeros with ``zero``). A channel (``channel``) also applies a link and the ages."""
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
