"""Critic side of learn2comm: central critic, TD targets, replay buffer, schedules.

Pure modules (no bus import); a critic node wires bus topics to ``CentralCritic`` and
``ReplayBuffer``.
"""

from critic.config import CriticConfig
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer, TransitionBatch

__all__ = ["CentralCritic", "CriticConfig", "ReplayBuffer", "TransitionBatch"]
