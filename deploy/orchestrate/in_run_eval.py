"""Evaluation inside ``l2c up``: the supervisor runs ``l2c eval`` on the run's latest agent checkpoints.

Design: the learning roles are left alone (no role pauses, nothing new crosses the bus). Every
``eval_every`` env steps, once every agent has kept a save of one step N at or past that point
(``checkpoints/agent-<id>@<N>.pt``, ``common.checkpoint.kept_path``), the supervisor hard-links that set and
the run's config into ``eval/team-<N>/`` (an up run folder of its own, which the agents' pruning of their older
saves never touches) and starts ``l2c eval eval/team-<N> --messages live,zero`` on it as a child process on the
fixed evaluation set (odd seeds, disjoint from training); it reads its JSON when it ends and removes the folder.
So the evaluation at step N evaluates the agents' checkpoints of step N, however far apart in time the agents
saved them: choose ``--checkpoint-every`` dividing ``--eval-every``. At the end of the run it evaluates the
newest set of one update round the roles left (``deploy.build.policies.team_checkpoints``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.checkpoint import kept_checkpoints, link_or_copy
from deploy.orchestrate.supervisor import ROLE_ENV, die_with_parent
from protocol.bus import exec_follows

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
        for left in folder.glob("eval/team-*"):  # a set held by an evaluation that a kill of l2c up cut off
            shutil.rmtree(left, ignore_errors=True)
        # A resumed run goes on from its earlier parts' evaluations: its report covers the whole run, and the
        # next evaluation neither repeats a step evaluated already nor overwrites an earlier part's file.
        earlier = sorted(folder.glob("eval/eval-*.json"))
        self.history: list[dict[str, Any]] = earlier_evaluations(earlier)
        self.process: subprocess.Popen | None = None
        self._json: Path | None = None
        self._held: Path | None = None
        """The set the running evaluation reads (eval/team-<N>), removed once it has ended."""
        self._tried = 0
        """The newest step whose set an evaluation was started on (each set is evaluated once)."""
        self._seen: tuple[float, ...] = ()
        self._last_poll = 0.0
        self.launched = max((_index(path) for path in earlier), default=0)
        """Evaluations started in this run folder so far (its files are eval/eval-<n>.json)."""

    @property
    def next_due(self) -> int:
        """The env step the next evaluation waits for: the multiple of ``every`` after the last one evaluated. On the
        grid, not ``every`` after it: one late evaluation (a resumed run's first set past its due step) would
        otherwise shift every later one off it."""
        last = self.history[-1]["env_step"] if self.history else 0
        return (last // self.every + 1) * self.every

    def _checkpoint(self, agent: str) -> Path:
        return self.folder / "checkpoints" / f"agent-{agent}.pt"

    def _mtimes(self) -> tuple[float, ...] | None:
        try:
            return tuple(self._checkpoint(a).stat().st_mtime for a in self.team)
        except FileNotFoundError:
            return None

    def due_step(self) -> int | None:
        """The first step at or past ``next_due`` (and past the last one tried) of which every agent has kept a
        save, or None: the step of the next evaluation."""
        kept = [kept_checkpoints(self._checkpoint(a)) for a in self.team]
        steps = set.intersection(*(set(k) for k in kept)) if kept else set()
        return min((s for s in steps if s >= self.next_due and s > self._tried), default=None)

    def _hold(self, step: int) -> Path | None:
        """Hard-link every agent's save of ``step`` (as it is named and as its newest checkpoint) and copy the run's
        config into eval/team-<step>/; None if a save went meanwhile (its agent pruned it: a later step is due)."""
        held = self.folder / "eval" / f"team-{step}"
        shutil.rmtree(held, ignore_errors=True)
        (held / "checkpoints").mkdir(parents=True)
        try:
            shutil.copyfile(self.folder / "config.toml", held / "config.toml")
            for agent in self.team:
                source = kept_checkpoints(self._checkpoint(agent)).get(step)
                if source is None:
                    raise FileNotFoundError(f"agent {agent}'s checkpoint of step {step}")
                for name in (source.name, self._checkpoint(agent).name):
                    link_or_copy(source, held / "checkpoints" / name)
        except FileNotFoundError as err:
            log.info("evaluation of step %d not started: %s went meanwhile", step, err.filename or err)
            shutil.rmtree(held, ignore_errors=True)
            return None
        return held

    def _launch(self, target: Path) -> None:
        self.launched += 1
        self._json = self.folder / "eval" / f"eval-{self.launched:04d}.json"
        command = [sys.executable, "-m", "deploy.cli", "eval", str(target), "--episodes", str(self.episodes),
                   "--seed", str(self.seed), "--messages", "live,zero", "--json-out", str(self._json)]
        if self.record_every and len(self.history) % self.record_every == 0:
            command += ["--video", str(self.folder / "videos"), "--record", "1"]
        env = {**os.environ, **ROLE_ENV}
        # It dies with the supervisor (PR_SET_PDEATHSIG), like the roles: a supervisor that exits mid-evaluation
        # (a second stop signal, its grace spent) once left this child running on its own.
        with open(self.folder / "logs" / "eval.log", "a") as logfile, exec_follows():
            self.process = subprocess.Popen(command, stdout=logfile, stderr=subprocess.STDOUT, env=env,
                                            preexec_fn=die_with_parent)

    def _release(self) -> None:
        if self._held is not None:
            shutil.rmtree(self._held, ignore_errors=True)
            self._held = None

    def _collect(self) -> dict[str, Any] | None:
        assert self.process is not None
        code = self.process.returncode
        self.process = None
        self._release()
        if code != 0 or self._json is None or not self._json.exists():
            log.info("evaluation did not run (exit %s; see logs/eval.log); going on with the next checkpoints",
                     code)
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
        step = self.due_step()
        if step is None:
            return None
        self._tried = step
        self._held = self._hold(step)
        if self._held is not None:
            self._seen = self._mtimes() or ()
            self._launch(self._held)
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
        """Finish a running evaluation, then evaluate the newest set of one update round the roles left (if they
        saved since the last evaluation started). Returns the entries added."""
        added = []
        if self.process is not None and (entry := self._wait(timeout_s)) is not None:
            added.append(entry)
        mtimes = self._mtimes()
        if mtimes is not None and mtimes != self._seen:
            self._seen = mtimes
            self._launch(self.folder)
            if (entry := self._wait(timeout_s)) is not None:
                added.append(entry)
        return added

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)
        self.process = None
        self._release()
