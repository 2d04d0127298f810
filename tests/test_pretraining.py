"""The encoder's pre-training burst on a thread (agents.pretraining): the agent keeps encoding with the encoder
it had until the burst's result is due, the result does not depend on when the thread ran, a checkpoint taken
meanwhile resumes it exactly, and the image buffer is freed when nothing will read it."""

from __future__ import annotations

import time

import numpy as np
import torch

from agents.config import AgentConfig
from agents.learner import AgentLearner
from protocol.layout import AgentLayout

SHAPE = (3, 16, 24)
LAYOUT = AgentLayout(name="uav2", vector_dim=0, image_shape=SHAPE, action_dim=0, received_dim=4, message_dim=4,
                     feature_dim=8)
START, LAG = 12, 5


def _learner(keeps_images: bool = False, lag: int = LAG) -> AgentLearner:
    config = AgentConfig(feature_dim=8, conv_channels=8, conv_layers=2, encoder_batch=4, image_buffer_size=50,
                         encoder_pretrain_updates=6, encoder_pretrain_step=START, encoder_pretrain_lag=lag)
    return AgentLearner(LAYOUT, config, seed=5, keeps_images=keeps_images)


def _images(n: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (n, *SHAPE), dtype=np.uint8)


def _steps(learner: AgentLearner, steps: range, images: np.ndarray, pause_s: float = 0.0) -> dict[str, float]:
    metrics: dict[str, float] = {}
    for step in steps:
        learner.observe_image(images[step])
        metrics.update(learner.scheduled_encoder_steps(step, every=0))
        time.sleep(pause_s)
    return metrics


def _encoder(learner: AgentLearner) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in learner.encoder.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_burst_runs_beside_the_steps_and_is_taken_when_due() -> None:
    images = _images(40)
    learner = _learner()
    before = _encoder(learner)
    assert _steps(learner, range(1, START + LAG), images) == {}  # started at START, not yet due
    assert learner.pretraining is not None and learner.encoder_updates == 0
    assert _same(_encoder(learner), before)  # the agent still encodes with what it had
    metrics = _steps(learner, range(START + LAG, START + LAG + 1), images)
    assert learner.pretraining is None and learner.encoder_updates == 6
    assert not _same(_encoder(learner), before)
    assert {"pretrain_ae_loss", "pretrain_s", "pretrain_wait_s"} <= metrics.keys()


def test_agent_keeps_the_thread_at_a_steady_pace() -> None:
    """n steps into the lag, at least n/lag of the updates are done: the wait is spread over the lag."""
    images = _images(40)
    learner = _learner()
    _steps(learner, range(1, START + 3), images)  # 2 of the 5 steps of the lag
    assert learner.pretraining.updates_done() >= 3  # ceil(2/5 of 6)


def test_result_does_not_depend_on_when_the_thread_ran() -> None:
    images = _images(40)
    quick, slow = _learner(), _learner()
    _steps(quick, range(1, 30), images)
    _steps(slow, range(1, 30), images, pause_s=0.01)  # the thread long done when the result is due
    assert _same(_encoder(quick), _encoder(slow))
    assert torch.equal(quick.target_mean, slow.target_mean)


def test_checkpoint_while_the_thread_runs_resumes_it_exactly() -> None:
    images = _images(40)
    whole = _learner()
    _steps(whole, range(1, 30), images)
    first = _learner()
    _steps(first, range(1, START + 2), images)
    assert first.pretraining is not None
    saved = first.state_dict()
    second = _learner()
    second.load_state_dict(saved)
    assert second.pretraining is not None
    _steps(second, range(START + 2, 30), images)
    assert _same(_encoder(whole), _encoder(second))
    assert whole.rng.bit_generator.state == second.rng.bit_generator.state


def test_image_buffer_freed_when_nothing_reads_it_and_kept_otherwise() -> None:
    images = _images(40)
    frozen, updating = _learner(keeps_images=False), _learner(keeps_images=True)
    for learner in (frozen, updating):
        _steps(learner, range(1, START), images)
        assert len(learner.image_buffer) == START - 1
        _steps(learner, range(START, 30), images)
    assert frozen.image_buffer.closed and len(frozen.image_buffer) == 0 and frozen.image_buffer.images.size == 0
    assert not updating.image_buffer.closed and len(updating.image_buffer) == 29
    assert _same(_encoder(frozen), _encoder(updating))  # both trained on the same warm-up images
    assert "feature_norm" in frozen.feature_drift()  # its fixed drift images were kept


def test_lag_zero_is_the_burst_at_once() -> None:
    images = _images(20)
    learner = _learner(lag=0)
    metrics = _steps(learner, range(1, START + 1), images)
    assert learner.pretraining is None and learner.encoder_updates == 6 and "pretrain_ae_loss" in metrics
