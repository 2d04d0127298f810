"""Features shaped by the task (issue 8): the critic's dl_TD/do, and an encoder step down it (pure modules)."""

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from agents import AgentConfig, AgentLearner, AgentSpec
from critic import CentralCritic, CriticConfig

torch.set_num_threads(1)


def _batch(rng, m, obs_dims, act_dims):
    obs = [torch.as_tensor(rng.normal(size=(m, d)), dtype=torch.float32) for d in obs_dims]
    nxt = [torch.as_tensor(rng.normal(size=(m, d)), dtype=torch.float32) for d in obs_dims]
    acts = [torch.as_tensor(rng.uniform(-1, 1, (m, d)), dtype=torch.float32) for d in act_dims]
    targets = [torch.as_tensor(rng.uniform(-1, 1, (m, d)), dtype=torch.float32) for d in act_dims]
    return obs, acts, torch.as_tensor(rng.normal(size=m), dtype=torch.float32), torch.full((m,), 0.9), nxt, targets


def _td_loss(critic, obs, acts, reward, discount, nxt, targets):
    y = critic.td_target(reward, discount, nxt, targets)
    return sum(F.mse_loss(q, y) for q in critic.q_values(obs, acts))


@pytest.mark.filterwarnings(r"ignore:Seems like `optimizer.step\(\)`")  # the deep copies of the scheduler
def test_observation_gradients_are_the_td_losss_own_and_change_nothing_else():
    rng = np.random.default_rng(0)
    config = CriticConfig(hidden=16, hidden_layers=2, twin_q=True, target_noise_std=0.0)
    critic = CentralCritic([5, 3], [2, 1], config)
    batch = _batch(rng, 8, [5, 3], [2, 1])
    critic.observe([b.numpy() for b in batch[0]])
    before = copy.deepcopy(critic)
    probe = [o.clone().requires_grad_(True) for o in batch[0]]
    expected = torch.autograd.grad(_td_loss(before, probe, *batch[1:]), probe)
    plain = copy.deepcopy(critic)
    got: list[torch.Tensor] = []
    metrics = critic.update(*batch, observation_gradients=got)
    assert [g.shape for g in got] == [(8, 5), (8, 3)]
    for mine, theirs in zip(got, expected, strict=True):
        torch.testing.assert_close(mine, theirs)
    assert metrics == plain.update(*batch)  # the critic's own step is the same with or without them
    for mine, theirs in zip(critic.qs.parameters(), plain.qs.parameters(), strict=True):
        assert torch.equal(mine, theirs)


def test_the_feature_step_is_the_td_losss_gradient_through_the_encoder():
    """Chain rule: the encoder's gradient from the critic's dl/df equals the TD loss differentiated end to end,
    with the features made by the encoder from the images."""
    rng = np.random.default_rng(1)
    shape, d = (3, 16, 16), 8
    spec = AgentSpec("cam", 2, shape, 0, 0, 0, d)
    learner = AgentLearner(spec, AgentConfig(feature_dim=d, conv_channels=8, conv_layers=2, encoder="conv",
                                             encoder_norm="group", image_buffer_size=8), seed=0)
    images = rng.integers(0, 255, (6, *shape), dtype=np.uint8)
    vector = torch.as_tensor(rng.normal(size=(6, 2)), dtype=torch.float32)
    config = CriticConfig(hidden=16, hidden_layers=1, twin_q=False, target_noise_std=0.0, normalize_obs=False)
    critic = CentralCritic([2 + d], [2], config)
    _, acts, reward, discount, _, targets = _batch(rng, 6, [2 + d], [2])
    nxt = [torch.as_tensor(rng.normal(size=(6, 2 + d)), dtype=torch.float32)]
    frozen = copy.deepcopy(critic)
    features = learner.encoder(torch.as_tensor(images))
    loss = _td_loss(frozen, [torch.cat([vector, features], 1)], acts, reward, discount, nxt, targets)
    expected = torch.autograd.grad(loss, list(learner.encoder.parameters()))
    obs = [torch.cat([vector, torch.as_tensor(learner.encode(images))], 1)]
    got: list[torch.Tensor] = []
    critic.update(obs, acts, reward, discount, nxt, targets, observation_gradients=got)
    dl_df = got[0][:, 2:]                                   # the agent's feature part of o
    metrics = learner.feature_gradient_step(images, dl_df, weight=0.5)
    for p, g in zip(learner.encoder.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, 0.5 * g, rtol=1e-4, atol=1e-7)
    assert metrics["feature_gradient_norm"] > 0
    assert all(p.grad is None for p in learner.decoder.parameters())  # reconstruction is not touched


def test_the_serial_trainer_steps_each_camera_encoder_on_the_images_behind_the_sampled_features(tmp_path):
    from envs.speaker_listener import parallel_env  # tests/ is on sys.path under pytest

    from deploy.serial.config import serial_preset
    from deploy.serial.trainer import SerialTrainer

    cfg = serial_preset("paper_td3", env="envs.speaker_listener:parallel_env", env_kwargs='{"speaker_image": "blob"}',
                 total_steps=300, learning_starts=200, eval_every=0, run_dir=str(tmp_path), progress=False,
                 checkpoint_every=0, seed=0, feature_gradient_weight=1.0,
                 agent=dict(message_size=1, hidden=16, encoder="keypoints", encoder_norm="group", conv_channels=4,
                            conv_layers=3, feature_dim=4, encoder_pretrain_updates=5, encoder_pretrain_step=20,
                            encoder_pretrain_lag=20),
                 critic=dict(hidden=16, batch_size=32, replay_capacity=1000))
    trainer = SerialTrainer(cfg, env_fn=lambda: parallel_env(speaker_image="blob"))
    speaker = trainer.agents[0]
    assert speaker.image_buffer is not None
    for _ in range(150):  # past the burst (frozen after it), before any update
        trainer.collect_step()
    frames = np.flatnonzero(trainer.frame_images >= 0)[30:140]  # stored after the burst
    images, held = speaker.image_buffer.by_number(trainer.frame_images[frames])
    assert held.all()
    stored = np.concatenate([segment[frames] for segment in trainer.replay.obs[0]], 1).astype(np.float32)
    d = speaker.spec.vector_dim
    np.testing.assert_allclose(stored[:, d:d + 4], speaker.encode(images), atol=2e-3)  # those images made them
    before = [p.detach().clone() for p in speaker.encoder.parameters()]
    metrics = {}
    while trainer.env_step < 300:
        trainer.collect_step()
        metrics.update(trainer.learn_step(trainer.env_step))
    assert metrics["agent/speaker/feature_gradient_rows"] > 0 and metrics["agent/speaker/feature_gradient_norm"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, speaker.encoder.parameters(), strict=True))


def test_the_bus_roles_refuse_task_shaped_features_by_name():
    from deploy.build.learn_config import LearnConfig
    from deploy.build.role_config import RoleConfig
    from deploy.orchestrate.up_config import UpConfig

    for make in (lambda t: RoleConfig(train=t), lambda t: UpConfig(train=t)):
        with pytest.raises(ValueError, match="feature_gradient_weight=0.5: task-shaped features run in the serial"):
            make(LearnConfig(feature_gradient_weight=0.5))
    with pytest.raises(ValueError, match="feature_gradient_weight"):
        LearnConfig(feature_gradient_weight=-1.0)
