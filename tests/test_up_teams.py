"""Teams of any size in the system: l2c up's team from the simulator, the bandwidth report's cameras, and a team of two
seekers and two observers through ``l2c up`` on loopback and ``l2c eval`` (ground truth: cheap)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from older_files import written_before_the_later_task_fields

from critic.replay_journal import read_replay_folder
from deploy.build.policies import load_team
from deploy.config import load_toml
from deploy.report.bandwidth import (
    PAPER_IMAGE_SIZES,
    PAPER_RAW_IMAGE_BYTES_PER_STEP,
    image_pixel_bytes,
    run_camera_counts,
    run_image_sizes,
    sizes_text,
)
from deploy.report.video import PANEL_HEIGHT, read_frames
from protocol.ports import free_port

TEAM = ["uav1", "uav2", "uav3", "uav4"]
STEPS = 300


def test_up_takes_its_team_from_the_simulator_and_refuses_another() -> None:
    from deploy.orchestrate.up_config import UpConfig
    from simulator.config import SimConfig

    assert UpConfig(run="r").team == ["uav1", "uav2"]
    assert UpConfig(run="r", sim=SimConfig(seekers=2, observers=2)).team == TEAM
    assert UpConfig(run="r", sim=SimConfig(seekers=1, observers=2), team=["uav3", "uav1", "uav2"]).team[0] == "uav3"
    with pytest.raises(ValueError, match="must list the simulator's agents"):
        UpConfig(run="r", sim=SimConfig(seekers=2, observers=2), team=["uav1", "uav2"])


def test_the_raw_images_ratio_counts_every_camera_of_the_team() -> None:
    sim = {"seekers": 2, "observers": 2}
    counts = run_camera_counts(sim)
    assert counts == {"front": 2, "top": 2}
    sizes = run_image_sizes(sim)
    assert sizes_text(sizes, counts) == "2 x front 3x48x96 + 2 x top 3x96x96"
    assert sizes_text(sizes, run_camera_counts({})) == "front 3x48x96 + top 3x96x96"
    assert sizes_text(sizes, run_camera_counts({"observers": 0})) == "front 3x48x96"
    assert image_pixel_bytes(PAPER_IMAGE_SIZES, counts) == 2 * PAPER_RAW_IMAGE_BYTES_PER_STEP


def last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


def test_each_agents_own_reward_crosses_the_bus_into_the_critics_replay(tmp_path: Path) -> None:
    steps = 120
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "own", "--runs-dir", str(tmp_path), "--port",
               str(free_port()), "--sim-seekers", "2", "--sim-observers", "2", "--sim-observation", "ground_truth",
               "--sim-reward-split", "own", "--train-critic-per-agent-rewards", "--sim-max-episode-steps", "40",
               "--train-learning-starts", "50", "--train-critic-batch-size", "16", "--train-critic-replay-capacity",
               "1000", "--train-agent-hidden", "16", "--train-critic-hidden", "16", "--train-actor-sync-every", "50",
               "--status-every-s", "5", "--steps", str(steps), "--eval-every", "0", "--eval-episodes", "1"]
    up = subprocess.run(command, capture_output=True, text=True, timeout=400)
    assert up.returncode == 0, up.stderr[-3000:]
    arrays, counters = read_replay_folder(tmp_path / "own" / "checkpoints" / "critic.replay")
    n = counters["filled"]
    valid, own, team = arrays["valid"][:n], arrays["agent_rewards"][:n], arrays["reward"][:n]
    assert valid.sum() >= steps // 2
    own, team = own[valid], team[valid]
    assert (own[:, 2:] == team[:, None]).all()  # the observers earn the team reward
    assert (own[:, 0] != own[:, 1]).mean() > 0.5  # each seeker its own approach


def test_two_seekers_and_two_observers_learn_through_up_and_are_evaluated_and_filmed(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "teams", "--runs-dir", str(tmp_path), "--port",
               str(free_port()), "--sim-seekers", "2", "--sim-observers", "2", "--sim-observation", "ground_truth",
               "--sim-max-episode-steps", "40", "--train-learning-starts", "50", "--train-critic-batch-size", "16",
               "--train-critic-replay-capacity", "1000", "--train-agent-hidden", "16", "--train-critic-hidden", "16",
               "--train-actor-sync-every", "50", "--checkpoint-every", "100", "--status-every-s", "5",
               "--steps", str(STEPS), "--eval-every", str(STEPS), "--eval-episodes", "2"]
    up = subprocess.run(command, capture_output=True, text=True, timeout=400)
    assert up.returncode == 0, up.stderr[-3000:]
    folder = tmp_path / "teams"
    assert load_toml(folder / "config.toml")["team"] == TEAM  # from --sim-seekers and --sim-observers
    summary = json.loads((folder / "report" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["env_steps"] >= STEPS
    assert summary["final_eval"] is not None and summary["final_eval"]["episodes"] == 2
    assert "eval_zero_messages/success_rate" in summary["final_eval"]
    for agent in TEAM:
        state = torch.load(folder / "checkpoints" / f"agent-{agent}.pt", weights_only=False)
        assert int(state["transitions"]) >= STEPS // 2, agent
    # Every agent speaks on the network, and hears the three others: (N - 1) x the message size.
    topics = json.loads((folder / "report" / "bandwidth.json").read_text())["topics"]
    for agent in TEAM:
        assert topics[f"l2c/teams/agent/{agent}/message"]["messages"] >= STEPS, agent
    for seeker in ("uav1", "uav2"):
        assert topics[f"l2c/teams/agent/{seeker}/command"]["messages"] >= STEPS, seeker
    assert not any(key.endswith(("uav3/command", "uav4/command")) for key in topics)  # observers only speak
    team = load_team(folder)
    assert team.policy.names == TEAM
    for spec in team.policy.specs:
        assert spec.received_dim == (len(TEAM) - 1) * spec.message_dim > 0, spec
    assert [spec.action_dim for spec in team.policy.specs] == [2, 2, 0, 0]
    # A seeker's stacked states and the other seeker's x, y relative to it; an observer's (2 + 2K) vector.
    assert [spec.vector_dim for spec in team.policy.specs] == [36 + 2, 36 + 2, 2 + 2 * 2, 2 + 2 * 2]

    video = tmp_path / "video"
    run = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", str(folder), "--episodes", "2", "--video",
                          str(video), "--messages", "live,zero", "--analyse-messages"], capture_output=True, text=True,
                         timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    out = last_json(run.stdout)
    assert out["source"] == "up" and out["episodes"] == 2 and set(out["by_messages"]) == {"live", "zero"}
    # The message probe follows every seeker, each from its own position (the top level is UAV 1's).
    per_seeker = out["probe_per_seeker"]
    assert set(per_seeker) == {"uav1", "uav2"} and per_seeker["uav1"]["probe_error_m_live"] == out["probe_error_m_live"]
    assert per_seeker["uav1"]["probe_error_m_mean_guess"] != per_seeker["uav2"]["probe_error_m_mean_guess"]
    assert "offset from uav2" in run.stdout and Path(out["message_analysis_png"]).exists()
    assert out["probe_person_in_world"]["probe_test_samples"] == per_seeker["uav1"]["probe_test_samples"]
    assert set(out["probe_seekers_in_world"]) == {"uav1", "uav2"}
    assert 0.0 <= out["success_rate"] <= 1.0
    frames = read_frames(out["videos"][0])
    assert len(frames) >= 2
    # The third-person view, two front cameras (1:2) and two top cameras (1:1), one row at PANEL_HEIGHT.
    assert frames[0].shape[1] >= PANEL_HEIGHT * (4 / 3 + 2 * 2 + 2 * 1)

    # Another team shape is refused by name, before any episode runs.
    other = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", str(folder), "--episodes", "1",
                            "--sim-seekers", "1"], capture_output=True, text=True, timeout=240)
    assert other.returncode == 2 and "team shape it was trained with" in other.stderr, other.stderr[-2000:]

    # The run's saved task is read as written: without the two fields of ef0bf78 it is the older task (36 state
    # numbers a seeker), which this run's checkpoints (38) do not fit.
    saved = (folder / "config.toml").read_text()
    older = written_before_the_later_task_fields(saved)
    assert older != saved
    (folder / "config.toml").write_text(older)
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_team(folder)
