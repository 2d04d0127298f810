"""The bandwidth report names the image sizes its raw-images ratio holds at, and gives the ratio at the paper's sizes
(the run's network bytes per step against the paper's raw image bytes per step); so does l2c up's summary."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from deploy.orchestrate.run_report import write_run_report
from deploy.report.bandwidth import (
    PAPER_IMAGE_SIZES,
    PAPER_RAW_IMAGE_BYTES_PER_STEP,
    report_figures,
    run_image_sizes,
    saved_run_cameras,
    write_report,
)
from protocol.meter import BandwidthMeter

RUN = "r"
DEFAULT_SIZES = {"front": (3, 48, 96), "top": (3, 96, 96)}


def _meter(steps: int = 100, image_bytes: int = 3 * 48 * 96 + 3 * 96 * 96, network_per_step: int = 700
           ) -> BandwidthMeter:
    """A run's totals: one image of each camera and ``network_per_step`` network bytes per step."""
    return BandwidthMeter.from_totals({
        f"l2c/{RUN}/sim/uav1/image": (steps * 3 * 48 * 96, steps),
        f"l2c/{RUN}/sim/uav2/image": (steps * (image_bytes - 3 * 48 * 96), steps),
        f"l2c/{RUN}/agent/uav1/observation": (steps * (network_per_step - 100), steps),
        f"l2c/{RUN}/sim/env/outcome": (steps * 100, steps),
        f"l2c/{RUN}/sim/uav1/state": (steps * 170, steps),  # onboard: no part of either ratio
    }, steps)


def test_the_paper_sizes_are_the_papers() -> None:
    assert PAPER_IMAGE_SIZES == {"front": (3, 100, 200), "top": (3, 200, 200)}
    assert PAPER_RAW_IMAGE_BYTES_PER_STEP == 180_000


def test_the_camera_sizes_are_the_simulators() -> None:
    from simulator.config import SimConfig
    from simulator.env import UrbanSearchEnv

    for preset in ("default", "paper"):
        env = UrbanSearchEnv(SimConfig(preset=preset))
        try:
            shapes = {camera: env.observation_space(agent)["image"].shape
                      for camera, agent in (("front", "uav1"), ("top", "uav2"))}
        finally:
            env.close()
        assert run_image_sizes({"preset": preset}) == shapes


def test_run_image_sizes_from_a_saved_config() -> None:
    assert run_image_sizes({"preset": "default"}) == DEFAULT_SIZES
    assert run_image_sizes({"preset": "paper", "front_height": 64}) == {"front": (3, 64, 200), "top": (3, 200, 200)}
    assert run_image_sizes({"preset": "paper", "observation": "ground_truth"}) is None


def test_the_ratio_says_its_image_sizes_and_what_it_would_be_at_the_papers() -> None:
    figures = report_figures(_meter(), DEFAULT_SIZES)
    assert figures["image_sizes"] == "front 3x48x96 + top 3x96x96"
    assert figures["paper_image_sizes"] == "front 3x100x200 + top 3x200x200"
    assert figures["network_bytes_per_step"] == 700
    assert figures["raw_images_to_network_ratio"] == pytest.approx((3 * 48 * 96 + 3 * 96 * 96) / 700)
    assert figures["raw_images_to_network_ratio_at_paper_sizes"] == pytest.approx(180_000 / 700)
    # Without cameras there is nothing to compare: no ratio at the paper's sizes either.
    blind = BandwidthMeter.from_totals({f"l2c/{RUN}/agent/uav1/observation": (7_000, 10)}, 10)
    figures = report_figures(blind)
    assert figures["image_sizes"] == "none (no camera)"
    assert figures["raw_images_to_network_ratio_at_paper_sizes"] is None
    assert report_figures(_meter())["image_sizes"] == "unknown"  # images, but no sizes given


def test_the_written_report_says_it(tmp_path: Path) -> None:
    figures = write_report(_meter(), tmp_path, image_sizes=DEFAULT_SIZES)
    text = (tmp_path / "bandwidth.txt").read_text()
    assert "at this run's image sizes: front 3x48x96 + top 3x96x96" in text
    assert "at the paper's (front 3x100x200 + top 3x200x200, 180,000 B/step) 257.1x" in text
    saved = json.loads((tmp_path / "bandwidth.json").read_text())
    assert saved["raw_images_to_network_ratio_at_paper_sizes"] == figures["raw_images_to_network_ratio_at_paper_sizes"]


def test_up_s_summary_says_it(tmp_path: Path) -> None:
    (tmp_path / "config.toml").write_text('run = "r"\n[sim]\npreset = "default"\nfront_height = 48\n'
                                          'front_width = 96\ntop_height = 96\ntop_width = 96\n'
                                          'observation = "camera"\n')
    (tmp_path / "episodes.csv").write_text("env_step,episode,return,success\n")
    assert saved_run_cameras(tmp_path) == (DEFAULT_SIZES, {"front": 1, "top": 1})
    assert saved_run_cameras(tmp_path / "missing") == (None, None)
    watcher = SimpleNamespace(meter=_meter, env_steps=100, run_episodes=1, steps_per_s=lambda: 10.0)
    summary = write_run_report(tmp_path, SimpleNamespace(status="done"), watcher, SimpleNamespace(failed=None),
                               [SimpleNamespace(name="sim", restarts=0)], [])
    assert summary["image_sizes"] == "front 3x48x96 + top 3x96x96"
    assert summary["raw_images_to_network_ratio"] == pytest.approx((3 * 48 * 96 + 3 * 96 * 96) / 700, abs=0.01)
    assert summary["raw_images_to_network_ratio_at_paper_sizes"] == pytest.approx(180_000 / 700, abs=0.01)
    assert summary["paper_image_sizes"] == "front 3x100x200 + top 3x200x200"
    assert json.loads((tmp_path / "report" / "summary.json").read_text()) == summary
