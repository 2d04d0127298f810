"""Encoder options: keypoint (spatial softmax) autoencoder, cheaper decoder, norms, the
foreground-weighted loss, the pre-training schedule and the feature drift figure."""

import numpy as np
import pytest
import torch

from agents import AgentConfig, AgentLearner, AgentSpec
from agents.networks import ConvDecoder, ConvEncoder, KeypointDecoder, KeypointEncoder
from agents.reconstruction import foreground_weighted_mean, rare_colour_weighted_mean, rare_pixels

torch.set_num_threads(1)


def _blob_images(n, rng, shape=(3, 32, 32), size=4):
    """A magenta square at a random place on one fixed textured background."""
    background = np.random.default_rng(7).integers(0, 120, shape).astype(np.uint8)
    images = np.repeat(background[None], n, 0)
    where = rng.integers(0, shape[1] - size, (n, 2))
    for k, (r, c) in enumerate(where):
        images[k, :, r:r + size, c:c + size] = np.array([255, 0, 255], np.uint8)[:, None, None]
    return images, where + size / 2


def _learner(shape=(3, 32, 32), feature_dim=8, **kw):
    kw = {"encoder_lr": 2e-3, "encoder_pretrain_lag": 0, **kw}  # the burst at once (on a thread: test_pretraining)
    config = AgentConfig(feature_dim=feature_dim, conv_channels=16, conv_layers=3,
                         image_buffer_size=512, **kw)
    spec = AgentSpec("cam", 0, shape, 0, 0, 0, feature_dim)
    return AgentLearner(spec, config, seed=0)


@pytest.mark.parametrize("shape", [(3, 96, 96), (3, 48, 96), (1, 9, 17)])
def test_keypoint_features_are_coordinates_and_decoder_works_at_half_resolution(shape):
    enc = KeypointEncoder(shape, feature_dim=16, channels=8, layers=3)
    dec = KeypointDecoder(enc, shape, channels=8)
    x = torch.randint(0, 256, (2, *shape), dtype=torch.uint8)
    f = enc(x)
    assert f.shape == (2, 16) and torch.all(f.abs() <= 1)
    half = ((shape[1] + 1) // 2, (shape[2] + 1) // 2)
    assert dec(f).shape == (2, shape[0], *half) == dec.target(x).shape
    with pytest.raises(ValueError, match="even"):
        KeypointEncoder(shape, feature_dim=15, channels=8, layers=3)


@pytest.mark.parametrize("norm", ["batch", "group", "none"])
def test_upsample_decoder_restores_the_image_shape_with_every_norm(norm):
    enc = ConvEncoder((3, 48, 96), 32, 8, 4, norm=norm)
    dec = ConvDecoder(enc, 3, kind="upsample")
    assert dec(enc(torch.zeros(2, 3, 48, 96))).shape == (2, 3, 48, 96)
    assert not any(isinstance(m, torch.nn.ConvTranspose2d) for m in dec.modules())


def test_keypoints_track_a_small_target_that_the_plain_autoencoder_loses():
    rng = np.random.default_rng(0)
    train, train_xy = _blob_images(512, rng)
    test, test_xy = _blob_images(256, rng)
    errors = {}
    for name, option in {"keypoints": dict(encoder="keypoints", encoder_norm="group",
                                           reconstruction="foreground"),
                         "conv": dict(encoder="conv", reconstruction="mse")}.items():
        learner = _learner(**option)
        for image in train:
            learner.observe_image(image)
        for _ in range(200):
            learner.encoder_step()
        f, g = learner.encode(train), learner.encode(test)
        w = np.linalg.lstsq(np.c_[f, np.ones(len(f))], train_xy, rcond=None)[0]
        errors[name] = np.median(np.linalg.norm(np.c_[g, np.ones(len(g))] @ w - test_xy, axis=1))
    guess = np.median(np.linalg.norm(test_xy - train_xy.mean(0), axis=1))
    assert errors["keypoints"] < 1.5 < errors["conv"] < guess, (errors, guess)


def test_foreground_loss_weighs_what_differs_from_the_mean_image():
    background = torch.full((3, 8, 8), 0.2)
    target = background.repeat(4, 1, 1, 1)
    target[:, :, 2:4, 2:4] = 1.0                     # a 2x2 "person" on every image
    on_person = torch.zeros_like(target)
    on_person[:, :, 2:4, 2:4] = 1.0                  # an error only where the person is
    off_person = torch.zeros_like(target)
    off_person[:, :, 5:7, 5:7] = 1.0                 # the same error on the background
    w = 20.0
    weighted = foreground_weighted_mean(on_person, target, background, w)
    assert float(weighted) == pytest.approx(float(on_person.mean()) * (1 + w) / (1 + w * 4 / 64))
    assert float(foreground_weighted_mean(off_person, target, background, w)) < float(off_person.mean())
    learner = _learner(encoder="keypoints", encoder_norm="group", reconstruction="foreground")
    images, _ = _blob_images(8, np.random.default_rng(1))
    with torch.no_grad():   # until a background mean exists the loss is the plain mean
        t = torch.as_tensor(images)
        plain = torch.nn.functional.mse_loss(learner.decoder(learner.encoder(t)),
                                             learner.decoder.target(t))
        assert float(learner.reconstruction_loss(t)) == pytest.approx(float(plain), rel=1e-5)


def _city(rng: np.random.Generator, size: int = 32) -> torch.Tensor:
    """A (3, size, size) image in [0, 1] of four 'roofs' of random colours, one per quarter: a city."""
    image = torch.empty(3, size, size)
    half = size // 2
    for r in (0, half):
        for c in (0, half):
            image[:, r:r + half, c:c + half] = torch.as_tensor(rng.uniform(0.0, 0.8, 3), dtype=torch.float32)[:, None,
                                                                                                           None]
    return image


def test_rare_pixels_are_the_small_target_in_any_city_and_weigh_more():
    rng = np.random.default_rng(3)
    cities = torch.stack([_city(rng) for _ in range(4)])    # four cities no image of which was seen before
    cities[:, :, 10:12, 20:22] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]  # the magenta person, 4 of 1,024 px
    rare = rare_pixels(cities, rare_share=0.005)
    expected = torch.zeros_like(rare)
    expected[:, :, 10:12, 20:22] = True
    assert torch.equal(rare, expected)
    assert not rare_pixels(cities, rare_share=0.003).any()   # 4 px is 0.39% of an image: not rarer than 0.3%
    on_person = torch.zeros_like(cities)
    on_person[:, :, 10:12, 20:22] = 1.0
    off_person = torch.zeros_like(cities)
    off_person[:, :, 0:2, 0:2] = 1.0
    w = 20.0
    assert float(rare_colour_weighted_mean(on_person, cities, w, 0.005)) == pytest.approx(
        float(on_person.mean()) * (1 + w) / (1 + w * 4 / 1024))
    assert float(rare_colour_weighted_mean(off_person, cities, w, 0.005)) < float(off_person.mean())
    learner = _learner(encoder="keypoints", encoder_norm="group", reconstruction="rare", subtract_mean_image=False)
    t = torch.as_tensor(_blob_images(8, rng)[0])
    assert float(learner.reconstruction_loss(t)) > 0


def test_pretraining_burst_then_one_update_every_k_steps():
    learner = _learner(encoder="keypoints", encoder_norm="group", encoder_pretrain_updates=5,
                       encoder_pretrain_step=10)
    images, _ = _blob_images(16, np.random.default_rng(2))
    for image in images:
        learner.observe_image(image)
    calls = [learner.scheduled_encoder_steps(step, every=4) for step in range(1, 21)]
    assert all(c == {} for c in calls[:9])                       # nothing before step 10
    assert set(calls[9]) == {"pretrain_ae_loss", "pretrain_encoder_lr"}
    assert learner.encoder_updates == 5 + 3                      # then steps 12 and 16 and 20
    plain = _learner(encoder_pretrain_updates=0)   # the paper's schedule: from the first step on
    for image in images:
        plain.observe_image(image)
    for step in range(1, 9):
        plain.scheduled_encoder_steps(step, every=4)
    assert plain.encoder_updates == 2
    frozen = _learner(encoder="keypoints", encoder_norm="group", encoder_pretrain_updates=5, encoder_pretrain_step=10)
    for image in images:
        frozen.observe_image(image)
    for step in range(1, 200):
        frozen.scheduled_encoder_steps(step, every=0)   # frozen after its burst
    assert frozen.encoder_updates == 5
    caught_up = _learner(encoder="keypoints", encoder_norm="group", encoder_pretrain_updates=5,
                         encoder_pretrain_step=10)
    for image in images:
        caught_up.observe_image(image)
    for step in (8, 9, 13, 14):  # a resumed agent adopting the critic's count jumps past step 10
        caught_up.scheduled_encoder_steps(step, every=0)
    assert caught_up.encoder_updates == 5  # its burst came at 13, once


def test_a_frozen_encoder_needs_its_pretraining_burst():
    from agents.config import AgentConfig
    from deploy.build.learn_config import LearnConfig

    assert LearnConfig(encoder_every=0).encoder_every == 0
    with pytest.raises(ValueError, match="would never learn"):
        LearnConfig(encoder_every=0, agent=AgentConfig(encoder_pretrain_updates=0))


def test_feature_drift_is_zero_without_updates_and_positive_after():
    learner = _learner(encoder="keypoints", encoder_norm="group")
    images, _ = _blob_images(64, np.random.default_rng(3))
    for image in images:
        learner.observe_image(image)
    assert "feature_drift" not in learner.feature_drift()
    assert learner.feature_drift()["feature_drift"] == 0.0
    for _ in range(5):
        learner.encoder_step()
    assert learner.feature_drift()["feature_drift"] > 0.0


def test_group_norm_features_do_not_move_without_an_update_but_batch_norm_ones_do():
    """BatchNorm's running statistics move on every training pass whatever the step size."""
    images, _ = _blob_images(64, np.random.default_rng(4))
    moved = {}
    for norm in ("batch", "group"):
        learner = _learner(encoder="conv", encoder_norm=norm, encoder_lr=1e-12)
        for image in images:
            learner.observe_image(image)
        before = learner.encode(images[:8])
        for _ in range(3):
            learner.encoder_step()
        moved[norm] = float(np.abs(learner.encode(images[:8]) - before).max())
    assert moved["group"] < 1e-5 < moved["batch"], moved


def test_encoder_options_are_checked_by_name():
    with pytest.raises(ValueError, match="AgentConfig.encoder="):
        AgentConfig(encoder="vit")
    with pytest.raises(ValueError, match="AgentConfig.feature_dim="):
        AgentConfig(encoder="keypoints", feature_dim=31)
    with pytest.raises(ValueError, match="AgentConfig.reconstruction="):
        AgentConfig(reconstruction="l1")


def test_state_dict_round_trip_keeps_the_background_mean():
    learner = _learner(encoder="keypoints", encoder_norm="group", reconstruction="foreground")
    images, _ = _blob_images(32, np.random.default_rng(5))
    for image in images:
        learner.observe_image(image)
    learner.encoder_step()
    other = _learner(encoder="keypoints", encoder_norm="group", reconstruction="foreground")
    other.load_state_dict(learner.state_dict())
    torch.testing.assert_close(other.target_mean, learner.target_mean)
    np.testing.assert_array_equal(other.encode(images[:4]), learner.encode(images[:4]))


def test_keypoint_input_mean_follows_the_images_unless_switched_off():
    images, _ = _blob_images(32, np.random.default_rng(6))
    for subtract in (True, False):
        learner = _learner(encoder="keypoints", encoder_norm="group", subtract_mean_image=subtract)
        for image in images:
            learner.observe_image(image)
        learner.encoder_step()
        mean = learner.encoder.input_mean
        if subtract:   # after one batch: that batch's mean image, in [0, 1]
            assert 0.05 < float(mean.mean()) < 0.9
        else:
            assert float(mean.abs().max()) == 0.0


def test_random_shift_moves_each_image_by_its_offset_and_repeats_the_edges():
    from agents.networks import random_shift
    images = torch.arange(2 * 1 * 4 * 4, dtype=torch.uint8).reshape(2, 1, 4, 4)
    offsets = torch.tensor([[1, 1], [0, 2]])        # (rows, columns) in [0, 2 * pad]; pad itself is no shift
    out = random_shift(images, offsets, pad=1)
    assert out.dtype == torch.uint8 and out.shape == images.shape
    assert torch.equal(out[0], images[0])
    # offset (0, 2): content moves one row down (the top row repeated) and one column left (the right one repeated)
    expected = torch.cat([images[1, :, :1], images[1, :, :3]], 1)
    expected = torch.cat([expected[:, :, 1:], expected[:, :, 3:]], 2)
    assert torch.equal(out[1], expected)
    one = random_shift(images[0].float(), offsets, pad=1)  # one image (a mean image) for every offset
    assert one.shape == (2, 1, 4, 4) and torch.equal(one[0], images[0].float())
    assert random_shift(images, offsets, pad=0) is images


def test_unshifted_augmentation_is_the_plain_loss_and_shifted_keypoints_still_track_the_target():
    rng = np.random.default_rng(0)
    train, train_xy = _blob_images(512, rng)
    test, test_xy = _blob_images(256, rng)
    option = dict(encoder="keypoints", encoder_norm="group", reconstruction="foreground")
    plain, shifted = _learner(**option), _learner(augment_shift=3, **option)
    for image in train:
        plain.observe_image(image)
        shifted.observe_image(image)
    first = torch.as_tensor(train[:32])
    for learner in (plain, shifted):  # the same weights (seed) and now the same mean images, no step taken
        learner.reconstruction_loss(first, track_background=True)
    batch = torch.as_tensor(train[32:64])
    none = torch.full((32, 2), 3)        # offset = pad: no shift
    assert torch.allclose(shifted.reconstruction_loss(batch, shifts=none), plain.reconstruction_loss(batch),
                          rtol=1e-6, atol=0)
    moved = torch.full((32, 2), 0)
    assert not torch.allclose(shifted.reconstruction_loss(batch, shifts=moved), plain.reconstruction_loss(batch),
                              rtol=1e-3, atol=0)
    # Shifted inputs take longer to learn from, and how long depends on the CPU's float paths: on an AMD EPYC the
    # error was 8.5 / 9.0 / 7.9 after 200 / 300 / 400 steps and 0.69 / 0.65 / 0.68 after 600 / 800 / 1,000.
    for _ in range(800):
        shifted.encoder_step()
    f, g = shifted.encode(train), shifted.encode(test)
    w = np.linalg.lstsq(np.c_[f, np.ones(len(f))], train_xy, rcond=None)[0]
    error = np.median(np.linalg.norm(np.c_[g, np.ones(len(g))] @ w - test_xy, axis=1))
    assert error < 1.5, error


def test_ema_feature_encoder_follows_the_encoder_at_its_rate_and_is_what_acts_and_is_saved():
    rng = np.random.default_rng(0)
    images, _ = _blob_images(64, rng)
    learner, again = _learner(encoder_ema=0.1), _learner(encoder_ema=0.1)
    assert learner.feature_encoder is not learner.encoder
    start = [p.clone() for p in learner.feature_encoder.parameters()]
    learner.encoder_step(images[:32])
    for first, ema, now in zip(start, learner.feature_encoder.parameters(), learner.encoder.parameters(),
                               strict=True):
        assert not ema.requires_grad
        assert torch.allclose(ema, 0.9 * first + 0.1 * now, atol=1e-6)
    assert torch.equal(learner.feature_encoder.input_mean, learner.encoder.input_mean)  # buffers copied
    with torch.no_grad():
        online = learner.encoder(torch.as_tensor(images)).numpy()
    assert not np.allclose(learner.encode(images), online)         # the features are the average's
    again.load_state_dict(learner.state_dict())
    assert np.array_equal(again.encode(images), learner.encode(images))
    plain = _learner()
    assert plain.feature_encoder is plain.encoder and "feature_encoder" not in plain.state_dict()
    with pytest.raises(ValueError, match="encoder_ema"):
        AgentConfig(encoder_ema=1.5)
    with pytest.raises(ValueError, match="augment_shift"):
        AgentConfig(augment_shift=-1)


@pytest.mark.parametrize("option", [
    dict(encoder="keypoints", encoder_norm="group", reconstruction="foreground"),
    dict(encoder="keypoints", encoder_norm="group", reconstruction="foreground", augment_shift=2),
    dict(encoder="keypoints", encoder_norm="none", reconstruction="rare"),
    dict(encoder="conv", encoder_norm="group", reconstruction="mse"),
], ids=["keypoints-foreground", "keypoints-shifted", "keypoints-rare", "conv-mse"])
def test_micro_batched_update_is_the_whole_batch_update(option):
    """Parts of 3 of a batch of 8 (3 + 3 + 2): the same loss, gradients and running means as the batch at once,
    up to float rounding, and so the same weights after a few updates; the whole batch (0) is one pass."""
    images, _ = _blob_images(64, np.random.default_rng(1))
    whole, parts = _learner(encoder_batch=8, encoder_micro_batch=0, **option), \
        _learner(encoder_batch=8, encoder_micro_batch=3, **option)
    for learner in (whole, parts):
        for image in images:
            learner.observe_image(image)
    losses = {}
    for name, learner in (("whole", whole), ("parts", parts)):
        grads = []
        for _ in range(4):  # the same draws from each learner's generator: the same batches and shifts
            losses.setdefault(name, []).append(learner.encoder_step()["ae_loss"])
            params = [*learner.encoder.parameters(), *learner.decoder.parameters()]
            grads.append([p.grad.clone() for p in params if p.grad is not None])
        losses[name + "_grads"] = grads
    assert losses["whole"] == pytest.approx(losses["parts"], rel=1e-5)
    for whole_grads, part_grads in zip(losses["whole_grads"], losses["parts_grads"], strict=True):
        assert len(whole_grads) == len(part_grads) > 0
        a, b = torch.cat([g.flatten() for g in whole_grads]), torch.cat([g.flatten() for g in part_grads])
        # Relative to the whole gradient: a conv bias before a group norm has a gradient of float noise only.
        assert float((a - b).norm()) <= 1e-4 * float(a.norm()), float((a - b).norm() / a.norm())
    # Adam moves a weight with a noise-only gradient by up to its step size (2e-3) either way: far less here.
    for a, b in zip(whole.encoder.state_dict().values(), parts.encoder.state_dict().values(), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)
    assert torch.allclose(whole.target_mean, parts.target_mean, atol=1e-7)
    batch = torch.as_tensor(images[:8])
    with torch.no_grad():
        one = whole.reconstruction_loss(batch)
    assert torch.equal(whole.reconstruction_loss(batch, micro_batch=8).detach(), one.detach())  # M >= B: at once
    with pytest.raises(ValueError, match="encoder_micro_batch"):
        AgentConfig(encoder_micro_batch=-1)


def test_batch_norm_encoder_goes_through_at_once():
    """Batch normalisation's statistics are the whole batch's: a micro batch does not split its update."""
    option = dict(encoder="conv", encoder_norm="batch", reconstruction="mse", encoder_batch=8)
    images, _ = _blob_images(16, np.random.default_rng(2))
    learners = [_learner(encoder_micro_batch=m, **option) for m in (0, 3)]
    for learner in learners:
        for image in images:
            learner.observe_image(image)
        learner.encoder_step()
    for a, b in zip(*(learner.encoder.state_dict().values() for learner in learners), strict=True):
        assert torch.equal(a, b)
