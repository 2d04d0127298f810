"""The end of an ``l2c up`` run: the evaluation of its final checkpoints, and its report (report/summary.json with
the bandwidth per topic, the learning curve, the evaluations)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from deploy.orchestrate.in_run_eval import UpEvaluator
from deploy.orchestrate.supervised_run import RunEnd
from deploy.orchestrate.supervisor import RoleProcess, Supervisor
from deploy.orchestrate.watcher import RunWatcher
from deploy.report.bandwidth import saved_run_cameras, write_report
from deploy.report.curves import plot_learning_curve

log = logging.getLogger("l2c.up")


def final_evaluations(evaluator: UpEvaluator | None, watcher: RunWatcher, end: RunEnd) -> list[dict[str, Any]]:
    """Evaluate the checkpoints the roles saved on exit (unless the run failed or never reached the evaluator's first
    step), stop the evaluator, and return every evaluation of the run."""
    if evaluator is None:
        return []
    if end.status != "failed" and watcher.env_steps >= evaluator.every:
        log.info("evaluating the final checkpoints (%d episodes)", evaluator.episodes)
        for entry in evaluator.final():
            watcher.on_eval(entry)
    evaluator.stop()
    return evaluator.history


def write_run_report(folder: Path, end: RunEnd, watcher: RunWatcher, supervisor: Supervisor,
                     roles: list[RoleProcess], history: list[dict[str, Any]]) -> dict[str, Any]:
    """report/: the bandwidth figures, summary.json and learning_curve.png; returns the summary."""
    image_sizes, camera_counts = saved_run_cameras(folder)
    figures = write_report(watcher.meter(), folder / "report", image_sizes=image_sizes, camera_counts=camera_counts)
    at_paper = figures["raw_images_to_network_ratio_at_paper_sizes"]
    summary: dict[str, Any] = {
        "bench": "up", "status": end.status, "env_steps": watcher.env_steps,
        "episodes": watcher.run_episodes,
        "env_steps_per_s": round(watcher.steps_per_s(), 2),
        "network_bytes_per_step": round(figures["network_bytes_per_step"], 1),
        "raw_images_to_network_ratio": round(figures["raw_images_to_network_ratio"], 2),
        "image_sizes": figures["image_sizes"],
        "raw_images_to_network_ratio_at_paper_sizes": round(at_paper, 2) if at_paper is not None else None,
        "paper_image_sizes": figures["paper_image_sizes"],
        "restarts": {r.name: r.restarts for r in roles}, "run_dir": str(folder),
        "final_eval": history[-1] if history else None, "eval": history}
    if supervisor.failed:
        summary["failure"] = supervisor.failed
    (folder / "report" / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_learning_curve(folder / "episodes.csv", folder / "report" / "learning_curve.png", evaluations=history)
    return summary
