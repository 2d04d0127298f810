"""Agent side of learn2comm: actor-encoders, autoencoder, image buffer, exploration.

Pure modules (no bus import); an agent node wires bus topics to ``AgentLearner``.

The names below load on first use, so that a process that reads only ``agents.config`` (the supervisor of
``l2c up``, a CLI's --help) does not import torch.
"""

from __future__ import annotations

from common.lazy import lazy_names

_HOMES = {"AgentConfig": "agents.config", "ImageBuffer": "agents.image_buffer", "AgentLearner": "agents.learner",
          "AgentSpec": "agents.learner", "ActorHead": "agents.networks", "ConvDecoder": "agents.networks",
          "ConvEncoder": "agents.networks"}

__all__ = sorted(_HOMES)

__getattr__ = lazy_names(__name__, _HOMES)
