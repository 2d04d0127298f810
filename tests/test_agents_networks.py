"""Agent side: encoder/decoder shapes, autoencoder learning, actor heads, noise, config."""

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec, ConvDecoder, ConvEncoder, ImageBuffer
from agents.schedules import linear_decay, step_size_factor

torch.set_num_threads(1)


@pytest.mark.parametrize("shape", [(3, 100, 200), (3, 64, 64), (1, 9, 17)])
def test_encoder_features_have_configured_dimension_and_decoder_restores_shape(shape):
    enc = ConvEncoder(shape, feature_dim=24, channels=8, layers=4)
    dec = ConvDecoder(enc, shape[0])
    x = torch.randint(0, 256, (2, *shape), dtype=torch.uint8)
    f = enc(x)
    assert f.shape == (2, 24)
    assert torch.all(f.abs() <= 1)
    assert dec(f).shape == (2, *shape)


def _fixed_images(n=64, shape=(3, 32, 32), seed=0):
    rng = np.random.default_rng(seed)
    imgs = np.zeros((n, *shape), np.uint8)
    for k in range(n):  # a bright square at a random place on a dark background
        r, c = rng.integers(0, shape[1] - 8, 2)
        imgs[k, :, r:r + 8, c:c + 8] = 255
    return imgs


def test_autoencoder_loss_falls_on_a_fixed_image_set():
    cfg = AgentConfig(feature_dim=16, conv_channels=16, conv_layers=3, encoder_lr=2e-3,
                      encoder_batch=32, image_buffer_size=64)
    spec = AgentSpec("cam", vector_dim=0, image_shape=(3, 32, 32), action_dim=2, received_dim=0,
                     message_dim=0, feature_dim=16)
    ag = AgentLearner(spec, cfg, seed=0)
    imgs = _fixed_images()
    for im in imgs:
        ag.observe_image(im)
    t = torch.as_tensor(imgs)
    with torch.no_grad():
        ag.encoder.eval()
        ag.decoder.eval()
        before = float(ag.reconstruction_loss(t))
    for _ in range(150):
        m = ag.encoder_step()
    with torch.no_grad():
        after = float(ag.reconstruction_loss(t))
    assert m["ae_loss"] > 0 and ag.encoder_updates == 150
    assert after < 0.5 * before, (before, after)
    assert ag.encode(imgs[:5]).shape == (5, 16)


def test_abstract_observation_is_vector_features_messages():
    cfg = AgentConfig(feature_dim=8, conv_channels=4, conv_layers=2, message_size=3)
    spec = AgentSpec("a", vector_dim=5, image_shape=(1, 16, 16), action_dim=2, received_dim=6,
                     message_dim=3, feature_dim=8)
    ag = AgentLearner(spec, cfg)
    vec, msgs = np.arange(5, dtype=np.float32), np.full(6, 0.5, np.float32)
    img = np.zeros((1, 16, 16), np.uint8)
    o = ag.abstract_observation(vec, img, msgs)
    assert o.shape == (spec.obs_dim,) == (19,)
    np.testing.assert_array_equal(o[:5], vec)
    np.testing.assert_allclose(o[5:13], ag.encode(img[None])[0])
    np.testing.assert_array_equal(o[13:], msgs)


def test_heads_are_bounded_and_speaker_only_and_silent_agents_work():
    cfg = AgentConfig(message_size=2, hidden=16)
    speaker = AgentLearner(AgentSpec("s", 3, None, 0, 2, 2), cfg)
    a = speaker.act(np.ones(5, np.float32) * 100, env_step=0, explore=True)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)
    assert speaker.policy_actions(torch.randn(7, 5)).shape == (7, 2)
    silent = AgentLearner(AgentSpec("x", 3, None, 0, 0, 0), AgentConfig(message_size=0))
    assert silent.actor is None and silent.act(np.zeros(3)).shape == (0,)
    assert silent.policy_actions(torch.zeros(4, 3)).shape == (4, 0)
    assert silent.policy_gradient_step(torch.zeros(4, 3), torch.zeros(4, 0)) == {}
    mover = AgentLearner(AgentSpec("m", 3, None, 2, 0, 0), AgentConfig(message_size=0))
    assert mover.act(np.zeros(3), explore=False).shape == (2,)


def test_exploration_noise_decays_and_deterministic_act_has_none():
    cfg = AgentConfig(noise_std=0.4, noise_std_final=0.1, message_noise_std=0.2,
                      message_noise_std_final=0.0, noise_decay_steps=100)
    ag = AgentLearner(AgentSpec("m", 2, None, 2, 0, 2), cfg)
    assert ag.noise_std(0) == pytest.approx((0.4, 0.2))
    assert ag.noise_std(50) == pytest.approx((0.25, 0.1))
    assert ag.noise_std(10_000) == pytest.approx((0.1, 0.0))
    o = np.zeros(2, np.float32)
    det = ag.act(o, explore=False)
    np.testing.assert_array_equal(det, ag.act(o, explore=False))
    noisy = np.stack([ag.act(o, env_step=0) for _ in range(400)])
    assert noisy[:, :2].std() == pytest.approx(0.4, rel=0.2)
    late = np.stack([ag.act(o, env_step=100) for _ in range(400)])
    assert late[:, 2:].std(axis=0).max() < 1e-6 and late[:, :2].std() == pytest.approx(0.1, rel=0.25)


def test_target_soft_update_formula():
    cfg = AgentConfig(tau=0.25, hidden=8)
    ag = AgentLearner(AgentSpec("m", 2, None, 1, 0, 0), cfg)
    with torch.no_grad():
        for p in ag.actor.parameters():
            p.add_(1.0)
    before = [p.clone() for p in ag.target_actor.parameters()]
    ag.soft_update_target()
    for tp, p, b in zip(ag.target_actor.parameters(), ag.actor.parameters(), before, strict=True):
        torch.testing.assert_close(tp, 0.25 * p + 0.75 * b)


def test_step_size_schedules_decay_as_specified():
    assert step_size_factor(0, 100, 0.5) == 1.0
    assert step_size_factor(300, 100, 0.5) == pytest.approx(0.5)
    assert linear_decay(5, 1.0, 0.0, 10) == pytest.approx(0.5)
    cfg = AgentConfig(actor_lr=1e-3, actor_lr_power=1.0, lr_decay_steps=10, hidden=8)
    ag = AgentLearner(AgentSpec("m", 2, None, 1, 0, 0), cfg)
    lrs = [ag.policy_gradient_step(torch.randn(4, 2), torch.randn(4, 1))["actor_lr"]
           for _ in range(11)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[10] == pytest.approx(1e-3 / 2)


def test_image_buffer_is_fifo_and_round_trips():
    buf = ImageBuffer(3, (1, 2, 2))
    for k in range(5):
        buf.add(np.full((1, 2, 2), k, np.uint8))
    assert len(buf) == 3 and sorted(buf.images[:, 0, 0, 0]) == [2, 3, 4]
    other = ImageBuffer(3, (1, 2, 2))
    other.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(other.images, buf.images)
    assert set(buf.sample(50, np.random.default_rng(0))[:, 0, 0, 0]) == {2, 3, 4}


@pytest.mark.parametrize("field,value", [("message_size", -1), ("tau", 0.0), ("actor_lr", 0.0),
                                         ("conv_layers", 9), ("noise_std", -0.1)])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        AgentConfig(**{field: value})


def test_agent_state_round_trip():
    cfg = AgentConfig(feature_dim=4, conv_channels=4, conv_layers=2, hidden=8)
    spec = AgentSpec("c", 2, (1, 8, 8), 1, 1, 1, feature_dim=4)
    a, b = AgentLearner(spec, cfg, seed=1), AgentLearner(spec, cfg, seed=2)
    a.observe_image(np.ones((1, 8, 8), np.uint8))
    a.encoder_step()
    a.policy_gradient_step(torch.randn(3, spec.obs_dim), torch.randn(3, 2))
    b.load_state_dict(a.state_dict())
    o = torch.randn(5, spec.obs_dim)
    torch.testing.assert_close(a.policy_actions(o), b.policy_actions(o))
    torch.testing.assert_close(a.target_actions(o), b.target_actions(o))
    assert b.actor_updates == 1 and b.encoder_updates == 1
