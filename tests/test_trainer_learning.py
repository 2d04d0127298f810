"""CI learning test: the listener can only succeed through the speaker's message.

With learned messages the serial trainer reaches a high success rate within a couple of
minutes on one CPU thread; with messages disabled (message_size=0) it stays near the blind
baseline (~21% at most), and zeroing the learned messages at evaluation breaks the policy.
"""

import pytest
import torch
from envs.speaker_listener import parallel_env  # tests/ is on sys.path under pytest

from deploy.serial.config import serial_preset
from deploy.serial.trainer import SerialTrainer

torch.set_num_threads(1)

STEPS = 10_000


def _train(tmp_path, message_size):
    cfg = serial_preset("paper_td3", env="envs.speaker_listener:parallel_env", env_kwargs="{}",
                 total_steps=STEPS, learning_starts=500, eval_every=1_000, eval_episodes=100,
                 run_dir=str(tmp_path / f"m{message_size}"), progress=False,
                 checkpoint_every=0, seed=0,
                 agent=dict(message_size=message_size, hidden=64, noise_decay_steps=STEPS),
                 critic=dict(hidden=64, batch_size=128, replay_capacity=20_000))
    return SerialTrainer(cfg, env_fn=parallel_env).train()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_listener_learns_through_messages_and_not_without(tmp_path):
    with_msgs = _train(tmp_path, 1)
    best = max(h["eval/success_rate"] for h in with_msgs[-3:])
    assert best >= 0.9, [h["eval/success_rate"] for h in with_msgs]
    # the message carries the information: zeroing it at evaluation breaks the policy
    assert with_msgs[-1]["eval_zero_messages/success_rate"] <= 0.45
    without = _train(tmp_path, 0)
    assert max(h["eval/success_rate"] for h in without) <= 0.45, without


@pytest.mark.slow
@pytest.mark.timeout(500)
def test_listener_learns_from_what_the_speaker_sees_in_its_image(tmp_path):
    """The goal is only in the speaker's image, as a 3x3 magenta square on a textured
    background: success needs the keypoint encoder to find it, the speaker to say it and the
    listener to act on it. Zeroing the messages at evaluation must break the policy. After its
    pre-training burst the encoder learns every 8 steps at the default (slow) step size; at
    lr 1e-3 its features drifted enough to hold the listener at 0.55 after 10k steps.

    With the default preset, every command's default: the speaker's message a code of its keypoints, relabelled in
    the replay. On an AMD EPYC it succeeded 0.89 at 5k and 1.00 from 8k; the paper_td3 preset's learner, which this
    test ran until it failed on that CPU, ended at 0.71 / 0.28 / 0.94 / 0.45 after 10k / 12k / 14k / 18k steps."""
    steps = 10_000
    cfg = serial_preset("default", env="envs.speaker_listener:parallel_env",
                 env_kwargs='{"speaker_image": "blob"}', total_steps=steps, learning_starts=500,
                 eval_every=1_000, eval_episodes=100, run_dir=str(tmp_path / "image"),
                 progress=False, checkpoint_every=0, seed=0, encoder_every=8,
                 agent=dict(message_size=1, hidden=64, noise_decay_steps=steps,
                            encoder="keypoints", encoder_norm="group", conv_channels=16,
                            conv_layers=3, feature_dim=8, reconstruction="foreground",
                            encoder_pretrain_updates=150,
                            encoder_pretrain_step=400, encoder_pretrain_lag=0),
                 critic=dict(hidden=64, batch_size=128, replay_capacity=20_000))
    trainer = SerialTrainer(cfg, env_fn=lambda: parallel_env(speaker_image="blob"))
    history = trainer.train()
    speaker = trainer.agents[0]
    assert speaker.encoder_updates == 150 + (steps - 400) // 8
    best = max(h["eval/success_rate"] for h in history[-3:])
    assert best >= 0.8, [h["eval/success_rate"] for h in history]
    assert history[-1]["eval_zero_messages/success_rate"] <= 0.45
