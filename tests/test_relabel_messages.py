"""CriticConfig.relabel_messages: a sampled batch speaks the speakers' current code."""

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from critic.config import CriticConfig
from critic.replay import ReplayBuffer
from critic.rounds import relabel_messages
from deploy.build.learn_config import LearnConfig

torch.set_num_threads(1)

# The vector task's two UAVs: uav1 moves, both speak, each hears the other.
SPECS = [AgentSpec("uav1", vector_dim=6, image_shape=None, action_dim=2, received_dim=3, message_dim=4,
                   feature_dim=0),
         AgentSpec("uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=4, message_dim=3,
                   feature_dim=0)]


def _episodes(speakers, length: int = 6, episodes: int = 3, seed: int = 0, loss: float = 0.0):
    """A replay of episodes whose messages were sent by ``speakers`` (their actors when they spoke); what
    each agent heard at step t is the other's message of step t-1, zeros at an episode's first step and where the
    link lost it (with probability ``loss``, the same steps for the same ``seed``)."""
    rng = np.random.default_rng(seed)
    replay = ReplayBuffer(100, [[(s.obs_dim, "float32")] for s in SPECS], [s.ext_action_dim for s in SPECS])
    for _ in range(episodes):
        heard = [np.zeros(s.received_dim, np.float32) for s in SPECS]
        actions: list[np.ndarray] = []
        for t in range(length):
            obs = [np.concatenate([rng.normal(size=s.vector_dim).astype(np.float32), heard[i]])
                   for i, s in enumerate(SPECS)]
            if t == 0:
                replay.start_episode(obs)
            else:
                replay.add(actions, 0.0, t == length - 1, obs)
            actions = [speakers[i].act(obs[i], explore=False) for i in range(2)]
            heard = [actions[1][SPECS[1].action_dim:], actions[0][SPECS[0].action_dim:]]
            heard = [np.zeros_like(h) if rng.random() < loss else h for h in heard]
    return replay


@pytest.mark.parametrize("loss", [0.0, 0.4])
def test_a_relabelled_batch_holds_the_messages_the_current_speakers_would_have_sent(loss: float) -> None:
    """With a lossy link, a slot that heard nothing keeps its zeros: the listener heard no message there, whoever
    spoke."""
    config = AgentConfig(hidden=16)
    today = [AgentLearner(s, config, seed=i, actor_only=True) for i, s in enumerate(SPECS)]
    yesterday = [AgentLearner(s, config, seed=10 + i) for i, s in enumerate(SPECS)]
    with torch.no_grad():
        for learner in today + yesterday:
            learner.actor.out.weight.mul_(300.0)  # messages of order one, not the fresh head's 1e-3
        for learner in today:
            # Deaf to what they hear: relabelling computes a message from the speaker's stored observation, which
            # holds the old code's messages, so only then does it match speakers that spoke today's code all along.
            learner.actor.body[0].weight[:, learner.spec.vector_dim:] = 0.0
    replay = _episodes(yesterday, loss=loss)
    reference = _episodes(today, loss=loss)  # the same steps, had today's actors spoken all along
    frames = np.flatnonzero(replay.valid)
    stale = replay.gather(frames, previous=True)
    fixed = relabel_messages(stale, today)
    truth = reference.gather(frames, previous=True)
    for i, spec in enumerate(SPECS):
        k = spec.action_dim
        np.testing.assert_allclose(fixed.actions[i][:, k:], truth.actions[i][:, k:], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(fixed.actions[i][:, :k], stale.actions[i][:, :k])  # actuators as they were
        np.testing.assert_allclose(fixed.next_obs[i], truth.next_obs[i], rtol=1e-6, atol=1e-6)
        # o: what was heard one step before, from the previous frame; the first step heard nothing
        np.testing.assert_allclose(fixed.obs[i], truth.obs[i], rtol=1e-6, atol=1e-6)
        assert not np.allclose(stale.next_obs[i][:, spec.vector_dim:], truth.next_obs[i][:, spec.vector_dim:])
    silent = np.all(fixed.next_obs[0][:, 6:] == 0, axis=1)
    assert silent.any() == (loss > 0) and not silent.all()
    assert (~stale.has_previous).sum() == 3  # each episode's first step
    np.testing.assert_array_equal(fixed.obs[0][~stale.has_previous, 6:], 0.0)


def test_relabelling_is_refused_where_it_cannot_be_done() -> None:
    with pytest.raises(ValueError, match="relabel_messages"):
        CriticConfig(relabel_messages=True, n_step=3)
    with pytest.raises(ValueError, match="relabel_messages"):
        LearnConfig(critic=CriticConfig(relabel_messages=True), actors_learn_at="agents")
