"""One builder: how every role, and the serial trainer, makes its pieces from the run's ``LearnConfig``.

The serial trainer and the distributed roles must build the same networks from the same
seeds and see the same episodes (the equivalence test relies on it), so both build here:

- seeds: agent ``i`` of the team ``seed * 1000 + 17 * i + 1``, the critic ``seed * 1000 + 999``,
  replay sampling ``seed``; training episode ``e`` of rollout group ``g`` is reset with the even seed
  ``2 * (seed * 1_000_003 + e + g * 2**40)`` (the simulator node and the serial trainer both use it;
  group 0's are the seeds of a run without groups, and the groups never share an episode) and
  evaluation episode ``k`` with the odd seed ``2 * (eval_seed + k) + 1``, so no evaluation
  episode is ever a training episode, whatever the seeds of the two runs;
- layouts: ``agent_layout`` makes an agent's ``AgentLayout`` from what the env provides;
- replay layout, sent-observation store, agent learners, the critic and (actors trained at the critic)
  its copies of the actors.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from agents.learner import AgentLearner
from agents.messages import age_entries, peers_of
from agents.sent_observations import SentObservations
from common.device import CPU
from common.memory import check_fits
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer
from deploy.build.learn_config import LearnConfig
from deploy.build.seeds import agent_seed, critic_seed
from protocol.layout import AgentLayout, image_shape_of, listeners_of
from protocol.schemas import SpacesMessage

# Seeds live in deploy.build.seeds (no torch: the simulator process needs them).


# ------------------------------------------------------------------------ layouts
def agent_layout(config: LearnConfig, team: Sequence[str], agent_id: str, vector_dim: int,
                 image_shape: tuple[int, int, int] | None, action_dim: int) -> AgentLayout:
    """Agent ``agent_id``'s layout from what the env provides it (vector, camera, actuators)."""
    message = config.agent.message_size
    peers = peers_of(team, agent_id)
    ages = age_entries(peers, message, config.agent.message_age_steps)
    return AgentLayout(name=agent_id, vector_dim=int(vector_dim), image_shape=image_shape, action_dim=int(action_dim),
                       received_dim=message * len(peers), message_dim=message,
                       feature_dim=config.agent.feature_dim, age_dim=ages,
                       message_hold=config.agent.message_hold and ages > 0)


def replay_layout(config: LearnConfig, layouts: Sequence[AgentLayout]
                  ) -> tuple[list[list[tuple[int, str]]], np.ndarray]:
    """Replay segments (compact dtypes) per agent and the mask of the inputs the critic normalises."""
    segments = [layout.segments(config.feature_dtype) for layout in layouts]
    mask = np.concatenate([layout.norm_mask() for layout in layouts]) if layouts else np.zeros(0, bool)
    return segments, mask


# ------------------------------------------------------------------------ learners
def agent_learner(config: LearnConfig, team: Sequence[str], layout: AgentLayout,
                  device: torch.device = CPU) -> AgentLearner:
    """The learner of ``layout``'s agent on ``device``, once its image buffer is known to fit in memory.

    The device is the caller's (resolved from its own --device), not ``config.device``: a run trained on
    a GPU is evaluated on whatever machine evaluates it."""
    if layout.image_shape is not None:
        size = config.agent.image_buffer_size
        check_fits("agent.image_buffer_size", size, size * int(np.prod(layout.image_shape)))
    return AgentLearner(layout, config.agent, seed=agent_seed(config.seed, list(team).index(layout.name)),
                        device=device, keeps_images=images_read_after_pretraining(config))


def images_read_after_pretraining(config: LearnConfig) -> bool:
    """Whether anything reads an agent's images after its encoder's pre-training burst: the encoder's own
    updates (``encoder_every``) or its steps down the critic's loss (``feature_gradient_weight``). Not with a
    frozen encoder, the default: then the image buffer is freed when the burst starts."""
    return (config.agent.encoder_pretrain_updates == 0 or config.encoder_every > 0
            or config.feature_gradient_weight > 0)


def actor_copies(config: LearnConfig, team: Sequence[str], layouts: Sequence[AgentLayout],
                 device: torch.device = CPU) -> list[AgentLearner]:
    """The critic's copies of the agents' actors (``actors_learn_at = "critic"``), in team order: each starts
    from its agent's initial weights (the same seed); no autoencoder, no images. Each knows its listeners' own
    observation sizes (``AgentConfig.message_code_given_listeners``: its message decoder reads them)."""
    given = config.agent.message_code_given_listeners  # only then the whole team's layouts are needed

    def listener_dims(j: int) -> list[int] | None:
        return [layouts[i].own_obs_dim for i in listeners_of(layouts, j)] if given else None

    return [AgentLearner(layout, config.agent, seed=agent_seed(config.seed, list(team).index(layout.name)),
                         device=device, actor_only=True, listener_obs_dims=listener_dims(j))
            for j, layout in enumerate(layouts)]


def make_agent_learner(config: LearnConfig, team: Sequence[str], agent_id: str, spaces: SpacesMessage,
                       device: torch.device = CPU) -> AgentLearner:
    """Agent ``agent_id``'s learner on ``device`` for the sizes the simulator announced."""
    layout = agent_layout(config, team, agent_id, spaces.vector_dim, image_shape_of(spaces.image_shape),
                          spaces.action_dim)
    return agent_learner(config, team, layout, device)


def make_sent_store(config: LearnConfig, learner: AgentLearner, groups: int = 1) -> SentObservations:
    """The agent's store of what it sent, laid out like the critic's replay (a little longer than it; a multiple
    of ``groups``, so that the rollout groups' frames never share a slot: ``agents.sent_observations``)."""
    segments = learner.spec.segments(config.feature_dtype)
    capacity = -(-(config.critic.replay_capacity + 4096) // groups) * groups
    check_fits("critic.replay_capacity", config.critic.replay_capacity,
               capacity * sum(d * np.dtype(t).itemsize for d, t in segments))
    return SentObservations(capacity, segments)


def make_critic(config: LearnConfig, layouts: Sequence[AgentLayout], device: torch.device = CPU
                ) -> tuple[CentralCritic, ReplayBuffer]:
    """The central critic on ``device`` and its replay buffer (CPU numpy) for the agents' layouts (in team order)."""
    segments, mask = replay_layout(config, layouts)
    action_dims = [layout.ext_action_dim for layout in layouts]
    own = config.critic.per_agent_rewards
    frame = (sum(d * np.dtype(t).itemsize for segs in segments for d, t in segs) + 4 * sum(action_dims) + 14
             + (4 * len(layouts) if own else 0))
    check_fits("critic.replay_capacity", config.critic.replay_capacity, config.critic.replay_capacity * frame)
    replay = ReplayBuffer(config.critic.replay_capacity, segments, action_dims, agent_rewards=own)
    critic = CentralCritic([layout.obs_dim for layout in layouts], action_dims, config.critic,
                           seed=critic_seed(config.seed), norm_mask=mask, device=device)
    return critic, replay
