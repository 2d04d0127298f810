"""Are two `l2c up` runs the same run? Compares two run folders tensor by tensor and array by array.

A run in lockstep is reproducible while no timeout fires, so two checkouts of the code that learn the same way
leave identical checkpoints after the same command (give it a `--timeout-s` long enough that no fallback fires,
e.g. 1200 on 2 cores, where the encoders' pre-training burst takes 50-150 s). This is how a refactoring shows
that it left the learning unchanged:

    (cd OLD && .venv/bin/l2c up --run cmp-old --runs-dir /tmp/cmp --steps 2500 --eval-every 0 --timeout-s 1200 \\
        --port 7601) & \\
    (cd NEW && .venv/bin/l2c up --run cmp-new --runs-dir /tmp/cmp --steps 2500 --eval-every 0 --timeout-s 1200 \\
        --port 7602); wait
    .venv/bin/python bench/compare_runs.py /tmp/cmp/cmp-old /tmp/cmp/cmp-new

Compared: every tensor of every `checkpoints/*.pt` (both runs must hold the same, and some), `episodes.csv` byte for
byte, and the critic's replay as its files hold it (increments and journal: every array and counter but the
simulator's epoch, its start time). Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.checkpoint import safe_load  # noqa: E402
from critic.replay_journal import read_replay_folder  # noqa: E402

NOT_COMPARED_COUNTERS = ("sim_epoch",)
"""Replay counters that differ between any two runs: the simulator's epoch is its start time."""


def leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(path, value) of every leaf of a nested checkpoint."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield from leaves(value, f"{prefix}/{key}")
    elif isinstance(obj, list | tuple):
        for i, value in enumerate(obj):
            yield from leaves(value, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b)
    return type(a) is type(b) and bool(a == b)


def compare_checkpoint(a: Path, b: Path) -> dict[str, Any]:
    left = dict(leaves(safe_load(a)))
    right = dict(leaves(safe_load(b)))
    tensors = [k for k, v in left.items() if isinstance(v, torch.Tensor)]
    differing = sorted(k for k in set(left) | set(right)
                       if k not in left or k not in right or not same(left[k], right[k]))
    return {"tensors": len(tensors), "tensors_identical": sum(k not in differing for k in tensors),
            "differing": differing[:10]}


def compare_replay(a: Path, b: Path) -> dict[str, Any]:
    """The two replays as the files hold them, increments and journal (``critic.replay_journal``)."""
    (left, left_counters), (right, right_counters) = read_replay_folder(a), read_replay_folder(b)
    differing = sorted(k for k in set(left) | set(right)
                       if k not in left or k not in right or not same(left[k], right[k]))
    left_counters, right_counters = left_counters or {}, right_counters or {}
    counters = {k for k in set(left_counters) | set(right_counters) if not k.startswith(NOT_COMPARED_COUNTERS)}
    differing += sorted(f"counter {k}" for k in counters if left_counters.get(k) != right_counters.get(k))
    return {"arrays": len(left), "differing": differing}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path, help="one l2c up run folder")
    parser.add_argument("run_b", type=Path, help="the other")
    args = parser.parse_args()
    names = {p.name for p in (args.run_a / "checkpoints").glob("*.pt")}
    if not names or names != {p.name for p in (args.run_b / "checkpoints").glob("*.pt")}:
        parser.exit(2, f"compare_runs: the runs hold different checkpoints, or none: {sorted(names)} against "
                       f"{sorted(p.name for p in (args.run_b / 'checkpoints').glob('*.pt'))}\n")
    checkpoints = {name: compare_checkpoint(args.run_a / "checkpoints" / name, args.run_b / "checkpoints" / name)
                   for name in sorted(names)}
    replay = compare_replay(args.run_a / "checkpoints" / "critic.replay", args.run_b / "checkpoints" / "critic.replay")
    episodes_same = (args.run_a / "episodes.csv").read_bytes() == (args.run_b / "episodes.csv").read_bytes()
    for name, result in checkpoints.items():
        print(f"{name}: {result['tensors_identical']}/{result['tensors']} tensors identical"
              + (f"; differing {result['differing']}" if result["differing"] else ""))
    print(f"replay: {replay['arrays']} arrays, differing {replay['differing'] or 'none'}; "
          f"episodes.csv {'identical' if episodes_same else 'differs'}")
    identical = episodes_same and not replay["differing"] and all(not r["differing"] for r in checkpoints.values())
    print(json.dumps({"bench": "compare_runs", "identical": identical, "episodes_csv_identical": episodes_same,
                      "checkpoint_tensors": sum(r["tensors"] for r in checkpoints.values()),
                      "checkpoint_tensors_identical": sum(r["tensors_identical"] for r in checkpoints.values()),
                      "replay_arrays_differing": len(replay["differing"])}))


if __name__ == "__main__":
    main()
