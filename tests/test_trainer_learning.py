"""CI learning test: the listener can only succeed through the speaker's message.

With learned messages the serial trainer reaches a high success rate within a couple of
minutes on one CPU thread; with messages disabled (message_size=0) it stays near the blind
baseline (~21% at most), and zeroing the learned messages at evaluation breaks the policy.
"""

import pytest
import torch
from envs.speaker_listener import parallel_env  # tests/ is on sys.path under pytest

from deploy.serial_trainer import SerialTrainer, preset
from deploy.stats import wilson_interval

torch.set_num_threads(1)

STEPS = 8_000


def _train(tmp_path, message_size):
    cfg = preset("default", env="envs.speaker_listener:parallel_env", env_kwargs="{}",
                 total_steps=STEPS, learning_starts=500, eval_every=1_000, eval_episodes=100,
                 run_dir=str(tmp_path / f"m{message_size}"), progress=False,
                 checkpoint_every=0, seed=0,
                 agent=dict(message_size=message_size, hidden=64, noise_decay_steps=STEPS),
                 critic=dict(hidden=64, batch_size=128, replay_capacity=20_000))
    return SerialTrainer(cfg, env_fn=parallel_env).train()


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_listener_learns_through_messages_and_not_without(tmp_path):
    with_msgs = _train(tmp_path, 1)
    best = max(h["eval/success_rate"] for h in with_msgs[-3:])
    # 100 episodes of one seed: "reaches 90%" means not significantly below it (95% Wilson interval),
    # e.g. 89/100 passes, 80/100 does not; the blind baseline is ~21%.
    assert wilson_interval(round(100 * best), 100)[1] >= 0.9, [h["eval/success_rate"] for h in with_msgs]
    # the message carries the information: zeroing it at evaluation breaks the policy
    assert with_msgs[-1]["eval_zero_messages/success_rate"] <= 0.45
    without = _train(tmp_path, 0)
    assert max(h["eval/success_rate"] for h in without) <= 0.45, without
