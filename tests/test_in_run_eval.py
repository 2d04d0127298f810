"""In-run evaluation of ``l2c up``: a resumed run goes on from its earlier parts' evaluations."""

from __future__ import annotations

import json
from pathlib import Path

from deploy.orchestrate.in_run_eval import UpEvaluator


def write_eval(folder: Path, index: int, env_steps: int, live: float, zero: float) -> None:
    """An evaluation file as ``l2c eval --json-out`` writes it (the fields the run reads)."""
    by_messages = {mode: {"success_rate": rate, "success_rate_ci95_low": 0.0, "success_rate_ci95_high": 1.0,
                          "mean_return": 1.0, "mean_final_distance": 2.0, "mean_length": 3.0, "collision_rate": 0.0}
                   for mode, rate in (("live", live), ("zero", zero))}
    (folder / "eval").mkdir(parents=True, exist_ok=True)
    (folder / "eval" / f"eval-{index:04d}.json").write_text(json.dumps(
        {"env_steps": env_steps, "episodes": 20, "by_messages": by_messages}))


def test_a_fresh_run_starts_with_no_history(tmp_path: Path) -> None:
    evaluator = UpEvaluator(tmp_path, ["uav1", "uav2"], every=5000, episodes=20, seed=1)
    assert evaluator.history == [] and evaluator.next_due == 5000 and evaluator.launched == 0


def test_a_resumed_run_keeps_its_earlier_evaluations_and_numbers_the_next_file_after_them(tmp_path: Path) -> None:
    write_eval(tmp_path, 2, 10_000, 0.5, 0.2)
    write_eval(tmp_path, 1, 5_000, 0.25, 0.1)
    write_eval(tmp_path, 3, 10_000, 0.5, 0.2)  # the same checkpoints evaluated again: one entry
    (tmp_path / "eval" / "eval-0004.json").write_text('{"env_st')  # cut off when its part was killed
    evaluator = UpEvaluator(tmp_path, ["uav1", "uav2"], every=5000, episodes=20, seed=1)
    assert [e["env_step"] for e in evaluator.history] == [5_000, 10_000]
    assert evaluator.history[0]["eval/success_rate"] == 0.25
    assert evaluator.history[1]["eval_zero_messages/success_rate"] == 0.2
    assert evaluator.next_due == 15_000  # not 5,000 again
    assert evaluator.launched == 4  # the next evaluation writes eval-0005.json, overwriting none
