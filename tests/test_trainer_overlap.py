"""Overlapped learning in the serial trainer: the update rounds on a worker thread beside the next env step, its
rendering and encoding, give the run that runs them one after the other, number for number."""

import csv
import json
import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest
import torch

from deploy.serial.config import serial_preset
from deploy.serial.trainer import OVERLAP_DEPTH, SerialTrainer

CAMERA = {"observation": "camera", "reward": "shaped", "max_episode_steps": 25, "success_radius_m": 9.0,
          "min_start_distance_m": 9.5, "front_height": 24, "front_width": 48, "top_height": 32, "top_width": 32}
"""Small images and short episodes: the run crosses episode ends (a first frame stored beside the rounds)."""


def _camera_run(tmp_path, overlap: bool, **learning):
    """The commands' default preset at tiny sizes: the pre-training burst on its thread from step 30 (in use at
    40), learning from 50, the actors' weights sent every 37 transitions (50, 87, 124, ...), a log row every 45."""
    settings = dict(learning_starts=50, actor_sync_every=37,
                    agent=dict(hidden=16, hidden_layers=1, feature_dim=6, conv_channels=4, conv_layers=2,
                               encoder_batch=8, encoder_pretrain_updates=3, encoder_pretrain_step=30,
                               encoder_pretrain_lag=10),
                    critic=dict(hidden=16, hidden_layers=1, batch_size=16, replay_capacity=500))
    settings.update(learning)
    return serial_preset("default", env_kwargs=json.dumps(CAMERA), total_steps=160, eval_every=0,
                         checkpoint_every=0, log_every=45, progress=False, overlap_learning=overlap,
                         run_dir=str(tmp_path), **settings)


def _assert_equal_states(mine, theirs, where: str = "") -> None:
    if isinstance(mine, dict):
        assert mine.keys() == theirs.keys(), where
        for k in mine:
            _assert_equal_states(mine[k], theirs[k], f"{where}.{k}")
    elif isinstance(mine, list | tuple):
        assert len(mine) == len(theirs), where
        for i, (a, b) in enumerate(zip(mine, theirs, strict=True)):
            _assert_equal_states(a, b, f"{where}[{i}]")
    elif isinstance(mine, torch.Tensor):
        assert torch.equal(mine, theirs), where
    elif isinstance(mine, np.ndarray):
        np.testing.assert_array_equal(mine, theirs, err_msg=where)
    else:
        assert mine == theirs, where


TIMINGS = ("train/env_steps_per_s", "/pretrain_s", "/pretrain_wait_s")
"""Figures of metrics.csv that are wall-clock seconds (the speed, how long the burst ran and was waited for)."""


def _rows(path) -> list[dict[str, str]]:
    """The csv's rows but the clock and the timings."""
    with open(path) as f:
        return [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)
                if not row.get("name", "").endswith(TIMINGS)]


@pytest.mark.parametrize("learning", [{}, dict(encoder_every=8, agent_lag=0)], ids=["default", "encoder-updates"])
def test_overlapped_learning_gives_the_sequential_runs_numbers(tmp_path, learning):
    """The default (frozen encoder, its burst on a thread) and encoder updates every 8 steps (with the burst at once),
    which run on this thread while the rounds run on the worker: same weights, optimisers, replay, statistics and
    generators, same metrics and episodes; and the rounds did run on the worker."""
    learning = dict(learning)
    if learning.pop("agent_lag", None) is not None:
        learning["agent"] = dict(hidden=16, hidden_layers=1, feature_dim=6, conv_channels=4, conv_layers=2,
                                 encoder_batch=8, encoder_pretrain_updates=3, encoder_pretrain_step=30,
                                 encoder_pretrain_lag=0)
    runs = {}
    for overlap in (True, False):
        with SerialTrainer(_camera_run(tmp_path / str(overlap), overlap, **learning)) as trainer:
            assert trainer.overlaps is overlap
            threads: list[str] = []
            depths: list[int] = []
            update_round, finished = trainer.update_round, trainer._finished

            def spied(update_round=update_round, threads=threads):
                threads.append(threading.current_thread().name)
                if threads[-1].startswith("l2c-update"):
                    time.sleep(0.02)  # slower than the env steps: they run ahead, several steps queued
                return update_round()

            def queued(depth, finished=finished, trainer=trainer, depths=depths):
                depths.append(len(trainer._backlog.steps))
                return finished(depth)

            trainer.update_round, trainer._finished = spied, queued
            trainer.train()
            runs[overlap] = trainer.state_dict(), threads, depths
    (overlapped, on_threads, depths), (sequential, sequential_threads, _) = runs[True], runs[False]
    assert len(on_threads) == len(sequential_threads) == 160 - 50
    worker = [name for name in on_threads if name.startswith("l2c-update")]
    assert len(worker) > 80 and not any(name.startswith("l2c-update") for name in sequential_threads)
    assert max(depths) == OVERLAP_DEPTH + 1  # the steps ran ahead of the rounds as far as they may
    assert overlapped["agents"][0]["encoder_updates"] > 0
    for config in (overlapped["config"], sequential["config"]):  # all but the switch and the folder
        del config["overlap_learning"], config["run_dir"]
    _assert_equal_states(overlapped, sequential)
    assert _rows(tmp_path / "True" / "metrics.csv") == _rows(tmp_path / "False" / "metrics.csv")
    assert _rows(tmp_path / "True" / "episodes.csv") == _rows(tmp_path / "False" / "episodes.csv")


def test_overlap_is_only_where_the_acting_weights_wait_for_a_sending_and_there_are_images(tmp_path):
    """Actors trained at the agents (every actor round changes what the next step acts with) or a vector task (no
    render to hide): the steps run one after the other."""
    camera, vector = json.dumps(CAMERA), json.dumps({"observation": "ground_truth"})
    common = dict(run_dir=str(tmp_path), progress=False)
    assert SerialTrainer(serial_preset("default", env_kwargs=camera, **common)).overlaps
    assert not SerialTrainer(serial_preset("default", env_kwargs=camera, overlap_learning=False, **common)).overlaps
    assert not SerialTrainer(serial_preset("paper_td3", env_kwargs=camera, **common)).overlaps
    assert not SerialTrainer(serial_preset("default", env_kwargs=vector, **common)).overlaps


class _Stop(Exception):
    pass


def test_an_interrupt_while_waiting_for_the_rounds_leaves_the_state_of_whole_steps(tmp_path, monkeypatch):
    """An interrupt of the loop's wait for the worker (at step 90, a log row: steps 88 and 89 were queued, step 90
    collected) still lets the queued steps' critic side run and stores step 90: the trainer is where the plain loop is
    when interrupted before step 90's learning, so the checkpoint that ``l2c train`` saves on an interrupt holds whole
    steps."""
    interrupt_next_wait = []
    result = Future.result

    def interruptible(self, timeout=None):
        if interrupt_next_wait:
            interrupt_next_wait.clear()
            raise _Stop  # as KeyboardInterrupt would, with the rounds still running
        return result(self, timeout)

    monkeypatch.setattr(Future, "result", interruptible)
    states = {}
    for overlap in (True, False):
        with SerialTrainer(_camera_run(tmp_path / str(overlap), overlap)) as trainer:
            if overlap:
                step, calls = trainer.env.step, []

                def stepping(actions, step=step, calls=calls):
                    calls.append(1)
                    if len(calls) == 90:
                        interrupt_next_wait.append(1)
                    return step(actions)

                trainer.env.step = stepping
            else:
                learn = trainer._learn

                def learning(step, rounds, learn=learn):
                    if step == 90:
                        raise _Stop
                    return learn(step, rounds)

                trainer._learn = learning
            with pytest.raises(_Stop):
                trainer.train()
            assert trainer.env_step == 90
            states[overlap] = trainer.state_dict()
    for state in states.values():
        del state["config"]["overlap_learning"], state["config"]["run_dir"]
    _assert_equal_states(states[True], states[False])
