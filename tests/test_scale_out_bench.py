"""bench/scale_out.py end to end at a tiny size, in CI time: it measured nothing for weeks when the critic began to
ask the simulator where the run is and its fake feeder did not answer, and no test ran it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_scale_out_feeds_a_real_critic_over_the_bus_and_times_two_groups(tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "bench" / "scale_out.py"), "--ingest-transitions", "400",
               "--ingest-repeats", "1", "--update-transitions", "5", "--groups", "1", "2", "--steps", "150",
               "--learning-starts", "1000000", "--out", str(tmp_path)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=400,
                          env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert line == json.loads((tmp_path / "scale_out.json").read_text())
    # Stored over the bus (counted from the critic's first progress, at most 48 steps in) and none refused.
    assert line["ingest_bus_transitions_stored"][0] >= 400 - 48 - 2 and line["ingest_bus_refused_messages"] == 0
    assert line["ingest_transitions_per_s"] > 0 and line["ingest_in_process_updates_on_transitions_per_s"] > 0
    rows = line["scale_updates_off"]
    assert [row["groups"] for row in rows] == [1, 2]
    assert all(row["status"] == "finished" and row["restarts"] == 0 and row["env_steps_per_s"] > 0 for row in rows)
