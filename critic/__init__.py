"""Critic side of learn2comm: central critic, TD targets, replay buffer, schedules.

Pure modules (no bus import); a critic node wires bus topics to ``CentralCritic`` and
``ReplayBuffer``.

The names below load on first use, so that a process that reads only ``critic.config`` does not import torch.
"""

from __future__ import annotations

from common.lazy import lazy_names

_HOMES = {"CriticConfig": "critic.config", "CentralCritic": "critic.learner", "ReplayBuffer": "critic.replay",
          "TransitionBatch": "critic.replay"}

__all__ = sorted(_HOMES)

__getattr__ = lazy_names(__name__, _HOMES)
