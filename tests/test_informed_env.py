"""bench/informed_env.py: the vector task with every seeker also told where the person is (``learn_vector
--informed``)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.informed_env import parallel_env  # noqa: E402
from deploy.serial.config import serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer  # noqa: E402
from simulator import parallel_env as urban_env  # noqa: E402


def test_uav1_observes_its_state_and_where_the_person_is_and_the_rest_is_the_task():
    informed = parallel_env(reward="paper")
    plain = urban_env(observation="ground_truth", reward="paper")
    obs, _ = informed.reset(seed=5)
    ref, _ = plain.reset(seed=5)
    assert informed.observation_space("uav1").shape == (38,)
    np.testing.assert_array_equal(obs["uav1"][:36], ref["uav1"])
    np.testing.assert_array_equal(obs["uav1"][36:], ref["uav2"][:2])  # UAV 2 sees the person's x, y first
    for _ in range(5):
        step = informed.step({"uav1": np.array([1.0, 0.3], np.float32), "uav2": np.zeros(0, np.float32)})
        ref_step = plain.step({"uav1": np.array([1.0, 0.3], np.float32), "uav2": np.zeros(0, np.float32)})
        np.testing.assert_array_equal(step[0]["uav1"][:36], ref_step[0]["uav1"])
        assert step[1] == ref_step[1]
    with pytest.raises(ValueError, match="ground-truth"):
        parallel_env(observation="camera")


def test_with_two_seekers_each_is_told_and_the_observers_see_what_they_saw():
    informed = parallel_env(seekers=2, observers=2)
    plain = urban_env(observation="ground_truth", seekers=2, observers=2)
    obs, _ = informed.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    person = np.asarray(plain.world.person_xy, np.float32)
    for seeker in ("uav1", "uav2"):
        assert informed.observation_space(seeker).shape == (ref[seeker].size + 2,)
        np.testing.assert_array_equal(obs[seeker], np.concatenate([ref[seeker], person]))
    for observer in ("uav3", "uav4"):
        assert informed.observation_space(observer) == plain.observation_space(observer)
        np.testing.assert_array_equal(obs[observer], ref[observer])


def test_hovering_seekers_stand_still_whatever_they_are_told():
    env = parallel_env(seekers=2, observers=1, hovering_seekers=1)
    env.reset(seed=4)
    start = [np.array(env.world.uav_xy(i)) for i in range(2)]
    for _ in range(10):
        env.step({"uav1": np.array([1.0, 0.0], np.float32), "uav2": np.array([1.0, 0.5], np.float32),
                  "uav3": np.zeros(0, np.float32)})
    assert np.hypot(*(np.array(env.world.uav_xy(0)) - start[0])) > 1.0
    assert np.hypot(*(np.array(env.world.uav_xy(1)) - start[1])) < 0.1
    with pytest.raises(ValueError, match="hovering_seekers"):
        parallel_env(seekers=2, hovering_seekers=3)


def test_the_serial_trainer_trains_on_it():
    cfg = serial_preset("paper_td3", env="bench.informed_env:parallel_env", env_kwargs=json.dumps({"reward": "paper"}),
                 total_steps=60, learning_starts=30, eval_every=0, checkpoint_every=0, progress=False)
    trainer = SerialTrainer(cfg)
    assert trainer.agents[0].spec.vector_dim == 38
    trainer.train()
