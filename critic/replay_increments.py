"""The replay buffer checkpointed in increments: each save writes only the frames written since the last one.

A replay of 10^6 transitions is ~370 MB; saving it whole would stall the critic for seconds
at every checkpoint. Here a checkpoint is a small file per increment (``seg-<first write>.npz``,
the ring slots of the frames written since the previous increment, plus the older slots whose
transitions the new frames completed: the slot before them, and with several streams (rollout
groups) each stream's open frame of the last save) and the counters, which go into the critic's
own checkpoint. Loading applies the increments in order; increments whose frames have all been
overwritten since are deleted. A critic killed between increments loses only the frames since
the last one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from critic.replay import ReplayBuffer


def _arrays(replay: ReplayBuffer) -> dict[str, np.ndarray]:
    out = {"reward": replay.reward, "terminated": replay.terminated, "valid": replay.valid, "next": replay.next}
    for i, segs in enumerate(replay.obs):
        for j, a in enumerate(segs):
            out[f"obs_{i}_{j}"] = a
    for i, a in enumerate(replay.actions):
        out[f"act_{i}"] = a
    return out


def save_increment(replay: ReplayBuffer, folder: str | Path, written: int, saved: int) -> dict[str, int]:
    """Write the frames ``saved .. written`` (counts of frames ever written) to ``folder``; returns the
    counters to keep with the critic's checkpoint (``load_increments`` needs them)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    first = max(0, saved - 1, written - replay.capacity)
    if written > first:
        slots = np.arange(first, written) % replay.capacity
        new = np.zeros(replay.capacity, bool)
        new[slots] = True
        completed = np.flatnonzero(replay.valid & new[replay.next] & ~new)  # older frames the new ones continue
        slots = np.concatenate([completed, slots])
        tmp = folder / f"seg-{first:012d}.tmp.npz"
        np.savez(tmp, slots=slots, **{k: a[slots] for k, a in _arrays(replay).items()})
        tmp.replace(folder / f"seg-{first:012d}.npz")
    paths = sorted(folder.glob("seg-*.npz"))
    for path, after in zip(paths, paths[1:], strict=False):  # increments whose every frame was overwritten since
        if int(after.name[4:16]) <= written - replay.capacity:
            path.unlink()
    return {"written": written, "head": replay.head, "filled": replay.filled, "num_valid": replay.num_valid}


def load_increments(replay: ReplayBuffer, folder: str | Path, counters: dict[str, int]) -> int:
    """Rebuild ``replay`` from the increments in ``folder`` up to ``counters`` (from ``save_increment``);
    returns the number of frames ever written. The episode in flight is not continued."""
    arrays = _arrays(replay)
    for a in arrays.values():
        a[:] = 0
    replay.next[:] = (np.arange(replay.capacity) + 1) % replay.capacity
    written = int(counters["written"])
    for path in sorted(Path(folder).glob("seg-*.npz")):
        if int(path.name[4:16]) >= written:
            path.unlink()  # written after the checkpoint it belongs to was lost
            continue
        with np.load(path) as seg:
            slots = seg["slots"]
            for key, a in arrays.items():
                if key == "next" and key not in seg:  # an increment of before rollout groups: one stream
                    a[slots] = (slots + 1) % replay.capacity
                else:
                    a[slots] = seg[key]
    replay.head, replay.filled = int(counters["head"]), int(counters["filled"])
    replay.num_valid = int(replay.valid[:replay.filled].sum())
    replay.open = {}  # no stream's episode in flight is continued
    return written
