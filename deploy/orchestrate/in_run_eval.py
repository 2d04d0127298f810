"""Evaluation inside ``l2c up``: the supervisor runs ``l2c eval`` on the run's latest agent checkpoints.

Design: the learning roles are left alone (no role pauses, nothing new crosses the bus). Every
``eval_every`` env steps, once every agent has saved a checkpoint past that point, the supervisor
starts ``l2c eval RUN_DIR --messages live,zero`` as a child process on the fixed evaluation set
(odd seeds, disjoint from training) and reads its JSON when it ends; at the end of the run it
evaluates the final checkpoints the roles saved on exit. So evaluations happen at checkpoint steps:
choose ``--checkpoint-every`` dividing ``--eval-every``. A checkpoint set whose agents saved after
different update rounds is refused by the loader and retried when the files change.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from deploy.orchestrate.supervisor import ROLE_ENV

log = logging.getLogger("l2c.up")

KEYS = ("success_rate", "success_rate_ci95_low", "success_rate_ci95_high", "mean_return", "mean_final_distance",
        "mean_length", "collision_rate")


def entry_of(result: dict[str, Any]) -> dict[str, Any]:
    """The figures of one evaluation as they go into status, metrics.csv and summary.json."""
    out: dict[str, Any] = {"env_step": int(result["env_steps"]), "episodes": int(result["episodes"])}
    for mode, summary in result.get("by_messages", {}).items():
        prefix = "eval" if mode == "live" else f"eval_{mode}_messages"
        for k in KEYS:
            if k in summary:
                out[f"{prefix}/{k}"] = float(summary[k])
    return out


def _index(path: Path) -> int:
    try:
        return int(path.stem.removeprefix("eval-"))
    except ValueError:
        return 0


def earlier_evaluations(paths: list[Path]) -> list[dict[str, Any]]:
    """The entries of the evaluation files an earlier part of the run left (one that cannot be read is skipped: a
    part killed while an evaluation wrote it), in the order of their env steps, each step once."""
    entries: dict[int, dict[str, Any]] = {}
    for path in paths:
        try:
            entry = entry_of(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError):
            log.warning("evaluation file %s cannot be read; left out of the run's history", path)
            continue
        entries[entry["env_step"]] = entry
    return [entries[step] for step in sorted(entries)]


class UpEvaluator:
    """Starts evaluations of the run folder's checkpoints as child processes and collects their results."""

    def __init__(self, folder: Path, team: list[str], every: int, episodes: int, seed: int,
                 record_every: int = 0) -> None:
        self.folder, self.team = folder, team
        self.every, self.episodes, self.seed, self.record_every = every, episodes, seed, record_every
        (folder / "eval").mkdir(parents=True, exist_ok=True)
        (folder / "logs").mkdir(parents=True, exist_ok=True)
        # A resumed run goes on from its earlier parts' evaluations: its report covers the whole run, and the
        # next evaluation neither repeats a step evaluated already nor overwrites an earlier part's file.
        earlier = sorted(folder.glob("eval/eval-*.json"))
        self.history: list[dict[str, Any]] = earlier_evaluations(earlier)
        self.process: subprocess.Popen | None = None
        self._json: Path | None = None
        self._seen: tuple[float, ...] = ()
        self._last_poll = 0.0
        self.launched = max((_index(path) for path in earlier), default=0)
        """Evaluations started in this run folder so far (its files are eval/eval-<n>.json)."""

    @property
    def next_due(self) -> int:
        """The env step the next evaluation waits for: ``every`` after the last one evaluated."""
        return (self.history[-1]["env_step"] if self.history else 0) + self.every

    def _mtimes(self) -> tuple[float, ...] | None:
        try:
            return tuple((self.folder / "checkpoints" / f"agent-{a}.pt").stat().st_mtime for a in self.team)
        except FileNotFoundError:
            return None

    def _launch(self) -> None:
        self.launched += 1
        self._json = self.folder / "eval" / f"eval-{self.launched:04d}.json"
        command = [sys.executable, "-m", "deploy.cli", "eval", str(self.folder), "--episodes", str(self.episodes),
                   "--seed", str(self.seed), "--messages", "live,zero", "--json-out", str(self._json)]
        if self.record_every and len(self.history) % self.record_every == 0:
            command += ["--video", str(self.folder / "videos"), "--record", "1"]
        env = {**os.environ, **ROLE_ENV}
        with open(self.folder / "logs" / "eval.log", "a") as logfile:
            self.process = subprocess.Popen(command, stdout=logfile, stderr=subprocess.STDOUT, env=env)

    def _collect(self) -> dict[str, Any] | None:
        assert self.process is not None
        code = self.process.returncode
        self.process = None
        if code != 0 or self._json is None or not self._json.exists():
            log.info("evaluation did not run (exit %s; see logs/eval.log); retrying on the next checkpoint", code)
            return None
        entry = entry_of(json.loads(self._json.read_text()))
        if self.history and entry["env_step"] <= self.history[-1]["env_step"]:
            return None  # the same checkpoints again
        self.history.append(entry)
        return entry

    def poll(self, env_steps: int) -> dict[str, Any] | None:
        """Call often: returns a finished evaluation's entry, else None (never blocks)."""
        if self.process is not None:
            if self.process.poll() is None:
                return None
            return self._collect()
        now = time.monotonic()
        if env_steps < self.next_due or now - self._last_poll < 1.0:
            return None
        self._last_poll = now
        mtimes = self._mtimes()
        if mtimes is None or mtimes == self._seen:
            return None
        self._seen = mtimes
        self._launch()
        return None

    def _wait(self, timeout_s: float) -> dict[str, Any] | None:
        assert self.process is not None
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        return self._collect()

    def final(self, timeout_s: float = 900.0) -> list[dict[str, Any]]:
        """Finish a running evaluation, then evaluate the checkpoints the roles saved on exit (if new).
        Returns the entries added."""
        added = []
        if self.process is not None and (entry := self._wait(timeout_s)) is not None:
            added.append(entry)
        mtimes = self._mtimes()
        if mtimes is not None and mtimes != self._seen:
            self._seen = mtimes
            self._launch()
            if (entry := self._wait(timeout_s)) is not None:
                added.append(entry)
        return added

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)
        self.process = None
