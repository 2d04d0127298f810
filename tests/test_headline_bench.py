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


def test_a_resumed_seeds_rate_is_its_longest_sittings_that_reported_its_own() -> None:
    from bench.headline import longest_sitting, lost_report

    first = {"status": "interrupted", "env_steps": 209, "env_steps_per_s": 13.9}
    parts = [{"start_unix": 0.0, "end_unix": 15.0, "summary": first},
             {"start_unix": 20.0, "end_unix": 4100.0, "summary": dict(first)},  # no report of its own: the first's
             {"start_unix": 4200.0, "end_unix": 5000.0, "summary": {"env_steps": 100_016, "env_steps_per_s": 25.8}},
             {"start_unix": 5100.0, "end_unix": 5200.0, "summary": {"env_steps": 100_050, "env_steps_per_s": 0.1}}]
    assert longest_sitting(parts, {"env_steps_per_s": 0.1}) == 25.8
    assert lost_report(parts) and not lost_report([parts[0], parts[2], parts[3]])
    assert lost_report([{"start_unix": 0.0, "end_unix": 5891.0, "summary": {"env_steps": None}}, parts[2]])
    assert longest_sitting([], {"env_steps_per_s": 3.0}) == 3.0
