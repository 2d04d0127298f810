"""Resident memory of a full 10^6-transition replay buffer for the urban task's default sizes.

Builds the critic's ReplayBuffer exactly as the serial trainer does for the simulator's
camera observations (UAV 1: 36-dim state + encoded front stack + received message; UAV 2:
encoded top view + received message; extended actions (2+K) and K), fills every frame (so
all pages are resident) and reports the growth of the process's resident set size.
Compared with storing the raw images instead (uint8, once per frame, at the paper's
3x100x200 + 3x200x200 and at the default preset's sizes) and with the paper's 480 GB note.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from agents.config import AgentConfig  # noqa: E402
from common.memory import rss_mb  # noqa: E402
from critic.config import CriticConfig  # noqa: E402
from critic.replay import ReplayBuffer  # noqa: E402

PAPER_RAW_BYTES = 480e9  # the paper's footnote: 10^6 colour 200x200 images


def rss_bytes() -> int:
    mb = rss_mb()
    if mb is None:
        raise RuntimeError("no VmRSS in /proc/self/status")
    return int(mb * 1024) * 1024


def task_shapes() -> dict:
    """Spaces of the simulator's camera observations (default preset), if it imports."""
    try:
        from simulator import parallel_env

        env = parallel_env(observation="camera")
        s1, s2 = env.observation_space("uav1"), env.observation_space("uav2")
        out = {"uav1_state": int(np.prod(s1["state"].shape)),
               "uav1_image": tuple(s1["image"].shape), "uav2_image": tuple(s2["image"].shape),
               "uav1_action": int(np.prod(env.action_space("uav1").shape)),
               "uav2_action": int(np.prod(env.action_space("uav2").shape)), "source": "simulator"}
        env.close()
        return out
    except Exception as e:  # noqa: BLE001 - fall back to the documented defaults
        return {"uav1_state": 36, "uav1_image": (3, 48, 96), "uav2_image": (3, 96, 96),
                "uav1_action": 2, "uav2_action": 0, "source": f"documented defaults ({e})"}


INCREMENT = 5_000
"""Frames per checkpoint increment: l2c up's default --checkpoint-every."""


def checkpoint_timing(buf: ReplayBuffer) -> dict:
    """What the replay on disk costs the critic on a full buffer (``critic.replay_journal``, with the critic's
    per-frame arrays): journaling one stored step, one checkpoint's increment (whatever the buffer's size) and
    a restart's rebuild from every increment."""
    from critic.replay_journal import ReplayStore

    frames = buf.capacity
    increment = min(INCREMENT, frames)  # a buffer smaller than one increment: it is one
    meta = {"step": np.arange(frames, dtype=np.int64), "epoch": np.zeros(frames, np.int32),
            "group": np.zeros(frames, np.int64)}
    with tempfile.TemporaryDirectory() as folder:
        store = ReplayStore(folder, buf, meta)
        for written in range(increment, frames + 1, increment):  # the increments a run would have left
            store.changed[written - increment:written] = True
            store.compact({"written": written})
        written = frames
        t0 = time.perf_counter()
        for k in range(increment):  # a checkpoint interval of steps, each journaled as lockstep does (a write each)
            store.mark([(k - 1) % frames, k])  # the step's frame and its predecessor's, wrapping as the ring does
            store.flush({"written": written + k + 1})
        journal_step_s = (time.perf_counter() - t0) / increment
        t0 = time.perf_counter()
        store.compact({"written": written + increment})  # the checkpoint's increment, on the full (wrapped) buffer
        increment_s = time.perf_counter() - t0
        files = list(Path(folder).glob("inc-*.npz"))
        on_disk = sum(f.stat().st_size for f in files)
        t0 = time.perf_counter()
        ReplayStore(folder, buf, meta).load()
        load_s = time.perf_counter() - t0
    return {"journal_step_s": journal_step_s, "increment_save_s": increment_s, "load_s": load_s,
            "increment_frames": increment, "increments": len(files), "bytes_on_disk": on_disk}


def measure(capacity: int = 1_000_000, verbose: bool = True) -> dict:
    """Fill a replay of ``capacity`` transitions (any >= 1) and measure it; the JSON line's fields."""
    if capacity < 1:
        raise ValueError(f"capacity={capacity!r}: must be >= 1 transition")
    a, c = AgentConfig(), CriticConfig()
    sh = task_shapes()
    k, d = a.message_size, a.feature_dim
    feat = "float16"
    segs = [[(sh["uav1_state"], "float32"), (d, feat), (k, feat)], [(d, feat), (k, feat)]]
    acts = [sh["uav1_action"] + k, sh["uav2_action"] + k]
    # frames = transitions + one final o' per episode; size the buffer so that it holds
    # `capacity` transitions even if every episode were as short as 10 steps (and at least one episode's o')
    frames = capacity + max(1, capacity // 10)
    before = rss_bytes()
    t0 = time.time()
    buf = ReplayBuffer(frames, segs, acts)
    rng = np.random.default_rng(0)
    o = [rng.standard_normal(sum(s for s, _ in sg)).astype(np.float32) for sg in segs]
    av = [rng.uniform(-1, 1, n).astype(np.float32) for n in acts]
    # fill: episodes of 300 steps (the task's time limit, or as many as a smaller buffer holds) until `capacity`
    # transitions
    chunk = min(300, frames - 1)
    # write through the public API for the first episodes, then bulk-fill the arrays (the
    # per-step Python call would take minutes for 10^6 frames; memory is what is measured)
    buf.start_episode(o)
    for _ in range(chunk):
        buf.add(av, 1.0, False, o)
    for arrs in buf.obs:
        for arr in arrs:
            arr[:] = rng.standard_normal(arr.shape[1]).astype(arr.dtype)
    for arr in buf.actions:
        arr[:] = 0.5
    buf.reward[:] = 1.0
    buf.valid[:] = True
    buf.valid[chunk::chunk + 1] = False       # final frame of each 300-step episode
    buf.num_valid = int(buf.valid.sum())
    buf.filled, buf.head = frames, 0
    resident = rss_bytes() - before
    held = buf.nbytes()
    transitions = len(buf)
    sample = buf.sample(c.batch_size, rng)
    assert sample.obs[0].shape == (c.batch_size, sh["uav1_state"] + d + k)
    c1, h1, w1 = sh["uav1_image"]
    c2, h2, w2 = sh["uav2_image"]
    raw_default = capacity * (c1 * h1 * w1 + c2 * h2 * w2)
    raw_paper = capacity * (3 * 100 * 200 + 3 * 200 * 200)
    per_transition = held / frames
    fill_s = time.time() - t0
    timing = checkpoint_timing(buf)
    if verbose:
        print(f"shapes: {sh}")
        print(f"features D={d} ({feat}), message K={k} ({feat}), state float32, actions float32")
        print(f"frames allocated:            {frames:,} (holds {transitions:,} transitions "
              f"with 300-step episodes)")
        print(f"bytes per frame:             {per_transition:.1f}")
        print(f"array bytes held:            {held / 1e6:,.1f} MB")
        print(f"resident set growth:         {resident / 1e6:,.1f} MB")
        print(f"raw uint8 images instead:    {raw_default / 1e9:,.1f} GB (default preset), "
              f"{raw_paper / 1e9:,.1f} GB (paper sizes), paper's note: {PAPER_RAW_BYTES / 1e9:.0f} GB")
        print(f"fill took {fill_s:.1f} s")
        print(f"journaling one stored step (lockstep: one write per step): {timing['journal_step_s'] * 1e6:.0f} us; "
              f"checkpoint increment of {timing['increment_frames']:,} frames on the full buffer: "
              f"{timing['increment_save_s']:.3f} s; "
              f"rebuilding the full buffer from its {timing['increments']} increments: {timing['load_s']:.1f} s")
    out = {"bench": "replay_memory", "capacity_transitions": capacity, "frames": frames,
           "transitions_held": transitions, "resident_bytes": resident, "array_bytes": held,
           "bytes_per_frame": round(per_transition, 1),
           "raw_images_uint8_bytes_default_preset": raw_default,
           "raw_images_uint8_bytes_paper_sizes": raw_paper,
           "ratio_to_raw_images": round(raw_paper / max(resident, 1), 1),
           "ratio_to_paper_480GB": round(PAPER_RAW_BYTES / max(resident, 1), 1),
           "under_1GB": resident < 1e9, "shapes_source": sh["source"],
           "journal_step_us": round(timing["journal_step_s"] * 1e6, 1),
           "checkpoint_increment_frames": timing["increment_frames"],
           "checkpoint_increment_save_s": round(timing["increment_save_s"], 3),
           "checkpoint_increments_full_buffer": timing["increments"],
           "checkpoint_full_load_s": round(timing["load_s"], 2),
           "checkpoint_bytes_on_disk": timing["bytes_on_disk"]}
    return out


def main() -> None:
    capacity = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    print(json.dumps(measure(capacity)))


if __name__ == "__main__":
    main()
