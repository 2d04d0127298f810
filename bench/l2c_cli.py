"""The CLI a user runs, from a bench: ``python -m deploy.cli ARGS`` of this checkout, in a subprocess, its output
appended to a log file, a failure ending the bench with the log's name. The subprocess dies with the bench (a
bench killed mid-run must not leave a trainer behind that goes on writing into the run folder it resumes)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.orchestrate.supervisor import die_with_parent  # noqa: E402


def run_l2c(*args: str, log: Path) -> list[str]:
    """Run ``l2c ARGS`` with its stderr and then its stdout appended to ``log``; returns the stdout lines."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as err:
        err.write(f"\n$ l2c {' '.join(args)}\n")
        err.flush()
        done = subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=err, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                              preexec_fn=die_with_parent)
    with log.open("a") as out:
        out.write(done.stdout)
    if done.returncode != 0:
        raise SystemExit(f"l2c {' '.join(args)} failed ({done.returncode}); see {log}")
    return done.stdout.splitlines()
