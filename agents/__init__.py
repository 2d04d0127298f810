"""Agent side of learn2comm: actor-encoders, autoencoder, image buffer, exploration.

Pure modules (no bus import); an agent node wires bus topics to ``AgentLearner``.
"""

from agents.config import AgentConfig
from agents.image_buffer import ImageBuffer
from agents.learner import AgentLearner, AgentSpec
from agents.networks import ActorHead, ConvDecoder, ConvEncoder

__all__ = ["AgentConfig", "AgentLearner", "AgentSpec", "ActorHead", "ConvDecoder", "ConvEncoder",
           "ImageBuffer"]
