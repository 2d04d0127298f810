"""One builder: how every role, and the serial trainer, makes its pieces from the run's ``TrainConfig``.

The serial trainer and the distributed roles must build the same networks from the same
seeds and see the same episodes (the equivalence test relies on it), so both build here:

- seeds: agent ``i`` of the team ``seed * 1000 + 17 * i + 1``, the critic ``seed * 1000 + 999``,
  replay sampling ``seed``; training episode ``e`` of rollout group ``g`` is reset with the even seed
  ``2 * (seed * 1_000_003 + e + g * 2**40)`` (the simulator node and the serial trainer both use it;
  group 0's are the seeds of a run without groups, and the groups never share an episode) and
  evaluation episode ``k`` with the odd seed ``2 * (eval_seed + k) + 1``, so no evaluation
  episode is ever a training episode, whatever the seeds of the two runs;
- layouts: ``agent_layout`` makes an agent's ``AgentLayout`` from what the env provides;
- replay layout, sent-observation store, agent learners and the critic.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agents.learner import AgentLearner
from agents.sent_observations import SentObservations
from common.memory import check_fits
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer
from deploy.run_config import TrainConfig
from protocol.layout import AgentLayout, image_shape_of
from protocol.schemas import SpacesMessage


# ------------------------------------------------------------------------ seeds
def agent_seed(seed: int, index: int) -> int:
    """Seed of the learner of the team's ``index``-th agent."""
    return seed * 1000 + 17 * index + 1


def critic_seed(seed: int) -> int:
    return seed * 1000 + 999


def sampling_seed(seed: int) -> int:
    """Seed of the replay sampling (the critic's generator)."""
    return seed


GROUP_EPISODE_STRIDE = 2**40
"""Episode seeds of rollout group g start this far (times g) after group 0's: no two groups share an episode."""


def episode_seed(seed: int, episode: int, group: int = 0) -> int:
    """Reset seed of the ``episode``-th training episode of rollout ``group``, always even: the simulator node
    and the serial trainer both use it, so a distributed run replays the serial one's episodes exactly
    (group 0: the seeds of a run without groups)."""
    return 2 * (seed * 1_000_003 + episode + group * GROUP_EPISODE_STRIDE)


def evaluation_episode_seed(eval_seed: int, index: int) -> int:
    """Reset seed of the ``index``-th evaluation episode of the set starting at ``eval_seed``:
    always odd, so disjoint from every training episode by construction."""
    return 2 * (eval_seed + index) + 1


# ------------------------------------------------------------------------ layouts
def agent_layout(config: TrainConfig, team: Sequence[str], agent_id: str, vector_dim: int,
                 image_shape: tuple[int, int, int] | None, action_dim: int) -> AgentLayout:
    """Agent ``agent_id``'s layout from what the env provides it (vector, camera, actuators)."""
    message = config.agent.message_size
    return AgentLayout(name=agent_id, vector_dim=int(vector_dim), image_shape=image_shape, action_dim=int(action_dim),
                       received_dim=message * (len(team) - 1), message_dim=message,
                       feature_dim=config.agent.feature_dim)


def replay_layout(config: TrainConfig, layouts: Sequence[AgentLayout]
                  ) -> tuple[list[list[tuple[int, str]]], np.ndarray]:
    """Replay segments (compact dtypes) per agent and the mask of the inputs the critic normalises."""
    segments = [layout.segments(config.feature_dtype) for layout in layouts]
    mask = np.concatenate([layout.norm_mask() for layout in layouts]) if layouts else np.zeros(0, bool)
    return segments, mask


# ------------------------------------------------------------------------ learners
def agent_learner(config: TrainConfig, team: Sequence[str], layout: AgentLayout) -> AgentLearner:
    """The learner of ``layout``'s agent, once its image buffer is known to fit in memory."""
    if layout.image_shape is not None:
        size = config.agent.image_buffer_size
        check_fits("agent.image_buffer_size", size, size * int(np.prod(layout.image_shape)))
    return AgentLearner(layout, config.agent, seed=agent_seed(config.seed, list(team).index(layout.name)))


def make_agent_learner(config: TrainConfig, team: Sequence[str], agent_id: str, spaces: SpacesMessage) -> AgentLearner:
    """Agent ``agent_id``'s learner for the sizes the simulator announced."""
    layout = agent_layout(config, team, agent_id, spaces.vector_dim, image_shape_of(spaces.image_shape),
                          spaces.action_dim)
    return agent_learner(config, team, layout)


def make_sent_store(config: TrainConfig, learner: AgentLearner, groups: int = 1) -> SentObservations:
    """The agent's store of what it sent, laid out like the critic's replay (a little longer than it; a multiple
    of ``groups``, so that the rollout groups' frames never share a slot: ``agents.sent_observations``)."""
    segments = learner.spec.segments(config.feature_dtype)
    capacity = -(-(config.critic.replay_capacity + 4096) // groups) * groups
    check_fits("critic.replay_capacity", config.critic.replay_capacity,
               capacity * sum(d * np.dtype(t).itemsize for d, t in segments))
    return SentObservations(capacity, segments)


def make_critic(config: TrainConfig, layouts: Sequence[AgentLayout]) -> tuple[CentralCritic, ReplayBuffer]:
    """The central critic and its replay buffer for the agents' layouts (in team order)."""
    segments, mask = replay_layout(config, layouts)
    action_dims = [layout.ext_action_dim for layout in layouts]
    frame = sum(d * np.dtype(t).itemsize for segs in segments for d, t in segs) + 4 * sum(action_dims) + 10
    check_fits("critic.replay_capacity", config.critic.replay_capacity, config.critic.replay_capacity * frame)
    replay = ReplayBuffer(config.critic.replay_capacity, segments, action_dims)
    critic = CentralCritic([layout.obs_dim for layout in layouts], action_dims, config.critic,
                           seed=critic_seed(config.seed), norm_mask=mask)
    return critic, replay
