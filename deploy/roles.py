"""How each role builds its learner from the run's ``TrainConfig``.

The serial trainer and the distributed roles must build the same networks from
the same seeds (the equivalence test relies on it), so both follow the rules
here: agent ``i`` of the team gets seed ``seed * 1000 + 17 * i + 1``, the
critic ``seed * 1000 + 999``, replay sampling ``seed``. Training episodes are reset
with even seeds and evaluation episodes with odd ones, so no evaluation episode is
ever a training episode, whatever the seeds of the two runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from agents.learner import AgentLearner, AgentSpec
from agents.sent_observations import SentObservations, observation_segments
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer

if TYPE_CHECKING:  # the serial trainer imports the rules below: no import cycle at run time
    from deploy.serial_trainer import TrainConfig
    from protocol.schemas import AgentSpecMessage, SpacesMessage


def agent_seed(seed: int, index: int) -> int:
    """Seed of the learner of the team's ``index``-th agent."""
    return seed * 1000 + 17 * index + 1


def critic_seed(seed: int) -> int:
    return seed * 1000 + 999


def training_episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of a run seeded ``seed``: always even
    (``simulator.node.episode_seed`` is the same function, on the simulator's side of the imports)."""
    return 2 * (seed * 1_000_003 + episode)


def evaluation_episode_seed(eval_seed: int, index: int) -> int:
    """Reset seed of the ``index``-th evaluation episode of the set starting at ``eval_seed``: always odd,
    so disjoint from every training episode by construction."""
    return 2 * (eval_seed + index) + 1


def make_agent_learner(config: TrainConfig, team: list[str], agent_id: str, spaces: SpacesMessage) -> AgentLearner:
    """Agent ``agent_id``'s learner for the sizes the simulator announced."""
    message = config.agent.message_size
    image_shape = tuple(int(d) for d in spaces.image_shape) if len(spaces.image_shape) == 3 else None
    spec = AgentSpec(name=agent_id, vector_dim=spaces.vector_dim, image_shape=image_shape,  # type: ignore[arg-type]
                     action_dim=spaces.action_dim, received_dim=message * (len(team) - 1), message_dim=message,
                     feature_dim=config.agent.feature_dim)
    return AgentLearner(spec, config.agent, seed=agent_seed(config.seed, team.index(agent_id)))


def replay_layout(feature_dtype: str, dims: Sequence[tuple[int, int, int]]
                  ) -> tuple[list[list[tuple[int, str]]], np.ndarray]:
    """Replay segments (compact dtypes) per agent, from its (vector, feature, received) sizes,
    and the mask of the vector inputs the critic normalises."""
    segments, mask = [], []
    for vector_dim, feature_dim, received_dim in dims:
        segments.append(observation_segments(vector_dim, feature_dim, received_dim, feature_dtype))
        mask += [True] * vector_dim + [False] * (feature_dim + received_dim)
    return segments, np.array(mask, bool)


def make_sent_store(config: TrainConfig, learner: AgentLearner) -> SentObservations:
    """The agent's store of what it sent, laid out like the critic's replay (a little longer than it)."""
    spec = learner.spec
    segments = observation_segments(spec.vector_dim, spec.image_feature_dim, spec.received_dim, config.feature_dtype)
    return SentObservations(config.critic.replay_capacity + 4096, segments)


def make_critic(config: TrainConfig, specs: list[AgentSpecMessage]) -> tuple[CentralCritic, ReplayBuffer]:
    """The central critic and its replay buffer for the agents' announced layouts."""
    segments, mask = replay_layout(config.feature_dtype, [(s.vector_dim, s.feature_dim, s.received_dim)
                                                          for s in specs])
    action_dims = [s.action_dim + s.message_dim for s in specs]
    replay = ReplayBuffer(config.critic.replay_capacity, segments, action_dims)
    critic = CentralCritic([s.vector_dim + s.feature_dim + s.received_dim for s in specs], action_dims, config.critic,
                           seed=critic_seed(config.seed), norm_mask=mask)
    return critic, replay
