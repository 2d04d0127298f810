"""Resident memory as the benches and tests read it (common.memory), and bench/replay_memory.py at any capacity."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from bench.replay_memory import measure
from common.memory import MemorySampler, descendants, rss_mb


def test_rss_follows_what_a_process_touches_and_names_the_processes_of_a_tree():
    before = rss_mb()
    held = np.ones(64 * 2**20, np.uint8)  # 64 MB, every page touched
    grown = rss_mb()
    assert before is not None and grown is not None and grown - before > 60, (before, grown)
    del held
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
