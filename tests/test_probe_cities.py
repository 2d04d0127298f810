"""bench/probe_features.py on a tiny set, in CI time: random training cities and held-out evaluation cities."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_probe_reports_the_persons_error_on_held_out_cities_beside_the_home_test() -> None:
    command = [sys.executable, str(ROOT / "bench" / "probe_features.py"), "--images", "48", "--train-images", "32",
               "--updates", "2", "--drift-updates", "0", "--episode-steps", "8", "--torch-threads", "1",
               "--options", "keypoints_foreground", "keypoints_rare", "--random-cities",
               "--heldout-cities", "1-2", "--heldout-images", "8", "--skip-front"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert line["bench"] == "probe_features" and line["random_cities"] is True
    assert line["heldout_cities"] == [1, 2] and line["heldout_images_per_city"] == 8
    for option in ("keypoints_foreground", "keypoints_rare"):
        figures = line["per_option"][option]
        assert set(figures["heldout_person_error_m_by_city"]) == {"1", "2"}
        assert 0 <= figures["heldout_person_error_m"] < 100 and 0 <= figures["person_error_m"] < 100
    default = line["per_option"]["keypoints_foreground"]["heldout_person_error_m"]  # the default's, rounded there
    assert line["heldout_person_error_m"] == pytest.approx(default, abs=1e-4)
