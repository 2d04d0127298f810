"""l2c eval: Wilson intervals, disjoint seed sets, both checkpoint layouts, the video writer, l2c train's folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deploy.build.policies import export_policy
from deploy.build.seeds import episode_seed, evaluation_episode_seed
from deploy.cli import main
from deploy.config import build
from deploy.report import evaluation
from deploy.report.stats import bootstrap_mean_ci, wilson_interval
from deploy.report.video import (
    BAR_HALF_HEIGHT,
    BAR_WIDTH,
    NEGATIVE,
    POSITIVE,
    H264Writer,
    bar_origin,
    compose,
    read_frames,
)
from deploy.serial.config import SerialConfig
from deploy.serial.trainer import SerialTrainer
from protocol.ports import free_port

torch.set_num_threads(1)

TINY = ["--env", "envs.speaker_listener:parallel_env", "--env-kwargs", '{"speaker_image": true}', "--total-steps",
        "120", "--train-learning-starts", "30", "--eval-every", "60", "--eval-episodes", "3", "--no-progress",
        "--checkpoint-every", "0", "--train-agent-message-size", "2", "--train-agent-hidden", "16",
        "--train-agent-feature-dim", "6", "--train-agent-conv-channels", "4", "--train-agent-conv-layers", "2",
        "--train-agent-encoder-batch", "8", "--train-critic-hidden", "16", "--train-critic-batch-size", "16",
        "--train-critic-replay-capacity", "500"]


def last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ statistics
def test_wilson_interval_known_values_and_edges() -> None:
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-4) and high == pytest.approx(0.7634, abs=1e-4)
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)   # not empty at 0 successes
    low, high = wilson_interval(10, 10)
    assert high == 1.0 and low == pytest.approx(0.7225, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for k in range(0, 101, 7):
        lo, hi = wilson_interval(k, 100)
        assert 0.0 <= lo <= k / 100 <= hi <= 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_band_contains_the_mean_and_shrinks_with_agreement() -> None:
    x = np.array([[0.1, 0.5], [0.3, 0.5], [0.2, 0.5]])
    mean, low, high = bootstrap_mean_ci(x)
    np.testing.assert_allclose(mean, [0.2, 0.5])
    assert low[0] < 0.2 < high[0] and low[1] == high[1] == 0.5


# ------------------------------------------------------------------------------ seeds
def test_evaluation_seeds_are_disjoint_from_training_seeds() -> None:
    training = {episode_seed(s, e) for s in range(20) for e in range(5000)}
    for first in (0, 1, 1_000_000):
        evaluating = {evaluation_episode_seed(first, k) for k in range(1000)}
        assert not training & evaluating
    # The old scheme: training seed 1 met 97 of the 100 default evaluation episodes (1_000_003 + e).
    assert not {episode_seed(1, e) for e in range(10_000)} & set(evaluation.evaluation_seeds(1_000_000, 100))
    # The simulator node seeds its training episodes exactly as the serial trainer does.


# ------------------------------------------------------------------------------ l2c eval
@pytest.fixture(scope="module")
def train_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("train")
    assert main(["train", *TINY, "--run-dir", str(run_dir)]) == 0
    return run_dir


def test_train_run_folder_has_config_report_and_tensorboard(train_run: Path) -> None:
    for name in ("config.toml", "metrics.csv", "checkpoint.pt", "report/summary.json", "report/learning_curve.png"):
        assert (train_run / name).exists(), name
    assert list((train_run / "tb").glob("events.out.tfevents.*"))
    summary = json.loads((train_run / "report" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["env_steps"] == 120
    assert [e["env_step"] for e in summary["eval"]] == [60, 120]
    assert "eval/success_rate_ci95_high" in summary["final_eval"]


def test_eval_of_a_train_checkpoint_matches_the_trainers_own_evaluation(train_run: Path, capsys) -> None:
    assert main(["eval", str(train_run / "checkpoint.pt"), "--episodes", "12", "--messages", "live,zero,shuffle"]) == 0
    out = last_json(capsys.readouterr().out)
    assert out["source"] == "train" and out["episodes"] == 12 and out["messages"] == "live"
    assert out["success_rate_ci95_low"] <= out["success_rate"] <= out["success_rate_ci95_high"]
    assert set(out["by_messages"]) == {"live", "zero", "shuffle"}
    with SerialTrainer(build(SerialConfig, _config_of(train_run))) as trainer:
        trainer.load_checkpoint(train_run / "checkpoint.pt")
        for mode, zero in (("live", False), ("zero", True)):
            ref = trainer.evaluate(episodes=12, zero_messages=zero)
            assert out["by_messages"][mode]["mean_return"] == pytest.approx(ref["mean_return"], abs=1e-6)
            assert out["by_messages"][mode]["success_rate"] == ref["success_rate"]


def test_an_exported_policy_evaluates_like_its_checkpoint(train_run: Path, tmp_path: Path, capsys) -> None:
    policy = export_policy(train_run / "checkpoint.pt", tmp_path / "policy.pt")
    assert policy.stat().st_size < (train_run / "checkpoint.pt").stat().st_size / 3
    outs = []
    for path in (train_run / "checkpoint.pt", policy):
        assert main(["eval", str(path), "--episodes", "6"]) == 0
        outs.append(last_json(capsys.readouterr().out))
    assert outs[0]["mean_return"] == outs[1]["mean_return"] and outs[0]["env_steps"] == outs[1]["env_steps"]


def test_a_policy_exported_before_the_config_split_still_evaluates(train_run: Path, tmp_path: Path, capsys) -> None:
    # Policies written before the split embed one flat TrainConfig dict: the serial run's and the learning fields
    state = torch.load(export_policy(train_run / "checkpoint.pt", tmp_path / "new.pt"), weights_only=False)
    nested = state["config"]
    from deploy.build.learn_config import SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT  # no policy of then has them

    flat = {**{k: v for k, v in nested.items() if k != "train" and k not in SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT},
            **nested["train"]}
    assert "agent" in flat and "total_steps" in flat and "train" not in flat
    torch.save({**state, "config": flat}, tmp_path / "old.pt")
    outs = []
    for path in (tmp_path / "new.pt", tmp_path / "old.pt"):
        assert main(["eval", str(path), "--episodes", "4"]) == 0
        outs.append(last_json(capsys.readouterr().out))
    assert outs[0]["mean_return"] == outs[1]["mean_return"]


def test_eval_closes_the_env_it_evaluated_in(train_run: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    import envs.speaker_listener as task

    closed = []
    make = task.parallel_env

    def recorded(**kwargs: object) -> object:
        env = make(**kwargs)
        close = env.close
        env.close = lambda: (closed.append(env), close())[1]
        return env

    monkeypatch.setattr(task, "parallel_env", recorded)
    assert main(["eval", str(train_run), "--episodes", "2"]) == 0
    assert len(closed) == 2  # the one load_team reads the spaces of, and the one the episodes ran in


def _config_of(run_dir: Path) -> dict:
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    c = dict(state["config"])
    return {**c, "progress": False}


def test_eval_refuses_a_folder_without_checkpoints(tmp_path: Path, capsys) -> None:
    assert main(["eval", str(tmp_path), "--episodes", "1"]) == 2
    assert "neither an l2c up run folder" in capsys.readouterr().err


def test_success_rate_only_where_the_env_reports_success() -> None:
    results = [evaluation.EpisodeResult(1, 2.0, 5, None, None, None, None)]
    summary = evaluation.summarize(results)
    assert "success_rate" not in summary and summary["mean_return"] == 2.0


def test_train_refuses_a_discrete_action_space_in_one_line(tmp_path: Path, capsys) -> None:
    assert main(["train", "--env", "envs.discrete:parallel_env", "--run-dir", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("l2c train: error:") and "Discrete" in err and "\n" not in err


# ------------------------------------------------------------------------------ video
def test_video_is_h264_and_its_frames_show_the_message_bars(tmp_path: Path) -> None:
    panels = [np.full((240, 320, 3), 60, np.uint8), np.full((48, 96), 128, np.uint8)]
    messages = [("uav1", np.array([1.0, -1.0])), ("uav2", np.array([0.0, 1.0, -1.0]))]
    path = tmp_path / "v.mp4"
    with H264Writer(path) as writer:
        for step in range(5):
            writer.write(compose(panels, f"step {step}", messages))
    frames = read_frames(path)
    assert len(frames) == 5
    frame = frames[2].astype(float)

    def bar(agent: int, component: int, up: bool) -> np.ndarray:
        x, base = bar_origin(frame.shape[1], agent, [2, 3])
        x += component * (BAR_WIDTH + 4)
        rows = slice(base - BAR_HALF_HEIGHT + 4, base - 3) if up else slice(base + 4, base + BAR_HALF_HEIGHT - 3)
        return frame[rows, x + 3: x + BAR_WIDTH - 3].reshape(-1, 3).mean(0)

    assert np.abs(bar(0, 0, True) - POSITIVE).max() < 40
    assert np.abs(bar(0, 1, False) - NEGATIVE).max() < 40
    assert np.abs(bar(1, 1, True) - POSITIVE).max() < 40
    assert bar(1, 0, True).max() < 40 and bar(1, 0, False).max() < 40    # a zero component has no bar
    probe = subprocess.run([_ffmpeg(), "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    assert "h264" in probe.stderr and "yuv420p" in probe.stderr


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


# ------------------------------------------------------------------------------ l2c up
def test_up_evaluates_into_summary_and_l2c_eval_films_its_checkpoints(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "ev", "--runs-dir", str(tmp_path), "--port",
               str(free_port()), "--sim-observation", "ground_truth", "--sim-max-episode-steps", "12",
               "--train-learning-starts", "10", "--train-critic-batch-size", "8", "--train-critic-replay-capacity",
               "500", "--train-agent-hidden", "16", "--train-critic-hidden", "16", "--checkpoint-every", "10",
               "--status-every-s", "5", "--steps", "30", "--eval-every", "10", "--eval-episodes", "3"]
    up = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert up.returncode == 0, up.stderr[-3000:]
    folder = tmp_path / "ev"
    summary = json.loads((folder / "report" / "summary.json").read_text())
    assert summary["status"] == "finished"
    eval_log = (folder / "logs" / "eval.log").read_text() if (folder / "logs" / "eval.log").exists() else ""
    assert summary["final_eval"] is not None, (up.stdout[-2000:], eval_log[-3000:])
    assert summary["final_eval"]["env_step"] >= 30 and summary["final_eval"]["episodes"] == 3
    for key in ("eval/success_rate", "eval/success_rate_ci95_low", "eval_zero_messages/success_rate"):
        assert key in summary["final_eval"], key
    metrics = (folder / "metrics.csv").read_text()
    assert ",eval,eval/success_rate," in metrics
    assert (folder / "report" / "learning_curve.png").exists()

    video = tmp_path / "video"
    run = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", str(folder), "--episodes", "2", "--video",
                          str(video), "--analyse-messages"], capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    out = last_json(run.stdout)
    assert out["source"] == "up" and out["env_steps"] >= 30 and out["episodes"] == 2
    assert 0.0 <= out["success_rate_ci95_low"] <= out["success_rate"] <= out["success_rate_ci95_high"] <= 1.0
    assert "mean_final_distance" in out and "collisions" in out and "mean_length" in out
    assert "probe_error_m_live" in out and Path(out["message_analysis_png"]).exists()
    frames = read_frames(out["videos"][0])
    assert len(frames) == 13  # the reset and 12 steps
