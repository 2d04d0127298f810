"""The run folder of ``l2c train``, laid out as ``l2c up`` lays its own: config.toml, report/summary.json
(with finished / interrupted / failed) and report/learning_curve.png, next to metrics.csv, tb/ and
checkpoint.pt."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path
from typing import Any


def tensorboard_note(run_dir: Path) -> str:
    if importlib.util.find_spec("tensorboard") is None:
        return ("TensorBoard events are off: the tensorboard package is not installed "
                "(pip install tensorboard); metrics.csv has every scalar")
    return f"TensorBoard events in {run_dir / 'tb'} (tensorboard --logdir {run_dir / 'tb'})"


def _curves(metrics_csv: Path) -> dict[str, list[tuple[int, float]]]:
    curves: dict[str, list[tuple[int, float]]] = {}
    if not metrics_csv.exists():
        return curves
    with open(metrics_csv) as f:
        for row in csv.DictReader(f):
            curves.setdefault(row["name"], []).append((int(row["step"]), float(row["value"])))
    return curves


def evaluations(metrics_csv: Path) -> list[dict[str, Any]]:
    """The evaluation history (one dict per evaluation step) from metrics.csv."""
    by_step: dict[int, dict[str, Any]] = {}
    for name, points in _curves(metrics_csv).items():
        if name.startswith("eval"):
            for step, value in points:
                by_step.setdefault(step, {"env_step": step})[name] = value
    return [by_step[s] for s in sorted(by_step)]


def write_report(run_dir: Path, status: str, env_steps: int, episodes: int, seconds: float) -> dict[str, Any]:
    """report/summary.json and report/learning_curve.png; returns the summary."""
    from deploy.report.curves import plot_learning_curve

    report = run_dir / "report"
    report.mkdir(parents=True, exist_ok=True)
    history = evaluations(run_dir / "metrics.csv")
    episodes_csv = run_dir / "episodes.csv"   # one row per training episode (deploy.report.metrics.EpisodeLog)
    if episodes_csv.exists():
        plot_learning_curve(episodes_csv, report / "learning_curve.png", evaluations=history)
    summary = {"command": "train", "status": status, "env_steps": env_steps, "episodes": episodes,
               "env_steps_per_s": round(env_steps / max(seconds, 1e-9), 2), "run_dir": str(run_dir),
               "final_eval": history[-1] if history else None, "eval": history}
    (report / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
