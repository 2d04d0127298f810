"""How each role builds its learner from the run's ``TrainConfig``.

The serial trainer and the distributed roles must build the same networks from
the same seeds (the equivalence test relies on it), so both follow the rules
here: agent ``i`` of the team gets seed ``seed * 1000 + 17 * i + 1``, the
critic ``seed * 1000 + 999``, replay sampling ``seed``.
"""

from __future__ import annotations

import numpy as np

from agents.learner import AgentLearner, AgentSpec
from agents.sent_observations import SentObservations, observation_segments
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer
from deploy.serial_trainer import TrainConfig
from protocol.schemas import AgentSpecMessage, SpacesMessage


def agent_seed(config: TrainConfig, index: int) -> int:
    return config.seed * 1000 + 17 * index + 1


def critic_seed(config: TrainConfig) -> int:
    return config.seed * 1000 + 999


def make_agent_learner(config: TrainConfig, team: list[str], agent_id: str, spaces: SpacesMessage) -> AgentLearner:
    """Agent ``agent_id``'s learner for the sizes the simulator announced."""
    message = config.agent.message_size
    image_shape = tuple(int(d) for d in spaces.image_shape) if len(spaces.image_shape) == 3 else None
    spec = AgentSpec(name=agent_id, vector_dim=spaces.vector_dim, image_shape=image_shape,  # type: ignore[arg-type]
                     action_dim=spaces.action_dim, received_dim=message * (len(team) - 1), message_dim=message,
                     feature_dim=config.agent.feature_dim)
    return AgentLearner(spec, config.agent, seed=agent_seed(config, team.index(agent_id)))


def replay_layout(config: TrainConfig, specs: list[AgentSpecMessage]) -> tuple[list[list[tuple[int, str]]], np.ndarray]:
    """Replay segments (compact dtypes) per agent and the mask of vector inputs to normalise."""
    segments, mask = [], []
    for s in specs:
        segments.append(observation_segments(s.vector_dim, s.feature_dim, s.received_dim, config.feature_dtype))
        mask += [True] * s.vector_dim + [False] * (s.feature_dim + s.received_dim)
    return segments, np.array(mask, bool)


def make_sent_store(config: TrainConfig, learner: AgentLearner) -> SentObservations:
    """The agent's store of what it sent, laid out like the critic's replay (a little longer than it)."""
    spec = learner.spec
    segments = observation_segments(spec.vector_dim, spec.image_feature_dim, spec.received_dim, config.feature_dtype)
    return SentObservations(config.critic.replay_capacity + 4096, segments)


def make_critic(config: TrainConfig, specs: list[AgentSpecMessage]) -> tuple[CentralCritic, ReplayBuffer]:
    """The central critic and its replay buffer for the agents' announced layouts."""
    segments, mask = replay_layout(config, specs)
    action_dims = [s.action_dim + s.message_dim for s in specs]
    replay = ReplayBuffer(config.critic.replay_capacity, segments, action_dims)
    critic = CentralCritic([s.vector_dim + s.feature_dim + s.received_dim for s in specs], action_dims, config.critic,
                           seed=critic_seed(config), norm_mask=mask)
    return critic, replay
