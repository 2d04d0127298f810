"""Resident memory as the benches and tests read it (common.memory), and bench/replay_memory.py at any capacity."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.replay_memory import measure
from common.memory import MemorySampler, descendants, rss_mb


def test_rss_follows_what_a_process_touches_and_names_the_processes_of_a_tree():
    # In a fresh process: this one, after other tests, may reuse pages it already holds for a new array.
    touch = ("from common.memory import rss_mb; import numpy as np; before = rss_mb(); "
             "held = np.ones(64 * 2**20, np.uint8); print(before, rss_mb())")  # 64 MB, every page touched
    out = subprocess.run([sys.executable, "-c", touch], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}).stdout
    before, grown = (float(x) for x in out.split())
    assert grown - before > 60, (before, grown)
    assert rss_mb() is not None
    assert rss_mb(2**22 + 12345) is None  # no such process (above Linux's largest pid)
    child = subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(48 * 2**20); time.sleep(30)"])
    try:
        assert child.pid in descendants(os.getpid())
        sampler = MemorySampler(os.getpid(), lambda pid: "child" if pid == child.pid else "me", period_s=0.05,
                                apart=("child",), keep_timeline=True)
        sampler.start()
        deadline = time.monotonic() + 20
        while sampler.max_per_role.get("child", 0.0) < 48 and time.monotonic() < deadline:
            time.sleep(0.05)
        sampler.stop()
        assert sampler.max_per_role["child"] >= 48
        assert sampler.total_max >= sampler.max_per_role["child"] + sampler.max_per_role["me"] - 1
        assert sampler.total_without_apart_max < sampler.total_max  # the child is set apart
        assert sampler.samples == len(sampler.timeline) > 0
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize("capacity", [1, 2, 299, 4_999])
def test_replay_memory_bench_runs_at_any_capacity(capacity):
    """Below one checkpoint increment (5,000 frames) it used to index past the buffer; now it holds at least the
    transitions asked for and journals and saves a buffer of any size."""
    out = measure(capacity, verbose=False)
    assert out["transitions_held"] >= capacity and out["frames"] > capacity
    assert out["checkpoint_increment_frames"] == min(5_000, out["frames"])
    assert out["checkpoint_increments_full_buffer"] >= 1 and out["checkpoint_bytes_on_disk"] > 0
    with pytest.raises(ValueError, match="capacity"):
        measure(0, verbose=False)


def _peak_growth_mb(work) -> float:
    """How far this process's RSS rose above its start while ``work`` ran (sampled every millisecond)."""
    import threading

    from common.memory import release_freed_memory

    release_freed_memory()
    start = rss_mb()
    peak, done = [start], threading.Event()

    def sample() -> None:
        while not done.wait(0.001):
            peak[0] = max(peak[0], rss_mb())

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        work()
    finally:
        done.set()
        sampler.join()
    return peak[0] - start


def test_checkpoint_saves_and_loads_a_large_array_without_copies_of_it(tmp_path):
    """A 32 MB array goes to the file and back as a tensor's storage: torch.save pickling it took ~6 times its size
    in memory while saving and ~5 while loading. Small arrays are pickled as before; both come back as arrays."""
    import torch

    from common.checkpoint import safe_load, save_checkpoint

    images = np.random.default_rng(0).integers(0, 256, (1_000, 3, 96, 116), dtype=np.uint8)  # 33 MB
    state = {"buffer": {"images": images, "head": 3}, "small": np.arange(5, dtype=np.float32), "rng": [images[:2]]}
    saved = _peak_growth_mb(lambda: save_checkpoint(tmp_path / "a.pt", state))
    assert saved < 0.5 * images.nbytes / 2**20, saved
    loaded: dict = {}
    growth = _peak_growth_mb(lambda: loaded.update(safe_load(tmp_path / "a.pt")))
    assert growth < 1.5 * images.nbytes / 2**20, growth  # the array itself, once
    assert isinstance(loaded["buffer"]["images"], np.ndarray) and np.array_equal(loaded["buffer"]["images"], images)
    assert loaded["buffer"]["head"] == 3 and np.array_equal(loaded["small"], state["small"])
    assert np.array_equal(loaded["rng"][0], images[:2])
    torch.save(state, tmp_path / "old.pt")  # a checkpoint of before: its arrays pickled
    assert np.array_equal(safe_load(tmp_path / "old.pt")["buffer"]["images"], images)
