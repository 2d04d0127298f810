"""bench/headline.py's reading of a run folder: when a seed's training is done."""

from __future__ import annotations

import json
from pathlib import Path

from bench.headline import training_done


def run_folder(folder: Path, status: str, budget: int, counted: int) -> Path:
    (folder / "report").mkdir(parents=True)
    (folder / "config.toml").write_text(f'run = "seed0"\nsteps = {budget}\n')
    (folder / "report" / "summary.json").write_text(json.dumps({"status": status, "env_steps": counted}))
    return folder


def test_a_finished_run_is_done_though_the_supervisor_counted_fewer_steps(tmp_path: Path) -> None:
    assert training_done(run_folder(tmp_path, "finished", 100_000, 99_814), 100_000)


def test_a_run_finished_with_a_smaller_budget_or_interrupted_is_not_done(tmp_path: Path) -> None:
    assert not training_done(run_folder(tmp_path / "a", "finished", 60_000, 60_000), 100_000)
    assert not training_done(run_folder(tmp_path / "b", "interrupted", 100_000, 100_000), 100_000)
    assert not training_done(tmp_path / "none", 100_000)


def test_a_resumed_seeds_rate_is_its_longest_sittings() -> None:
    from bench.headline import longest_sitting

    parts = [{"start_unix": 0.0, "end_unix": 5000.0, "summary": {"env_steps_per_s": 11.4}},
             {"start_unix": 6000.0, "end_unix": None},  # killed: no summary of its own
             {"start_unix": 7000.0, "end_unix": 7300.0, "summary": {"env_steps_per_s": 0.11}}]
    assert longest_sitting(parts, {"env_steps_per_s": 0.11}) == 11.4
    assert longest_sitting([], {"env_steps_per_s": 3.0}) == 3.0
