"""A sweep's runs, one after the other and resumably: a run whose summary says finished is skipped, an interrupted
one resumes from its checkpoint (its SerialConfig has ``resume``), so running the same sweep again continues it."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

from deploy.serial.config import SerialConfig


def finished(run_dir: Path, total_steps: int) -> bool:
    """Whether the run in ``run_dir`` finished with at least ``total_steps`` env steps (its report says so)."""
    path = run_dir / "report" / "summary.json"
    if not path.exists():
        return False
    s = json.loads(path.read_text())
    return s.get("status") == "finished" and s.get("env_steps", 0) >= total_steps


def train_each(runs: Iterable[tuple[str, int, SerialConfig]], train: Callable[[SerialConfig], int],
               after_each: Callable[[], object]) -> int:
    """Train every (preset, seed, config) of ``runs`` not finished yet with ``train`` (``l2c train``'s run), calling
    ``after_each`` after each one trained (the aggregate, so far) and after one that failed; returns 0, or the exit
    status of the run that failed (the runs after it wait for the next attempt)."""
    for name, seed, cfg in runs:
        if finished(Path(cfg.run_dir), cfg.total_steps):
            print(f"sweep: {name} seed {seed}: finished already ({cfg.run_dir})")
            continue
        print(f"sweep: {name} seed {seed}: training {cfg.total_steps:,} env steps in {cfg.run_dir}", flush=True)
        code = train(cfg)
        if code != 0:
            print(f"sweep: stopped ({name} seed {seed} exited {code}); run the same command to resume it")
            after_each()
            return code
        after_each()
    return 0
