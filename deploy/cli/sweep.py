"""``l2c sweep``: seeds x presets with the serial trainer, resumably, and the curves with their bands.

Each (preset, seed) trains in ``<out>/runs/<preset>_s<seed>/`` (an ``l2c train`` run folder); a run
whose summary says finished is skipped, an interrupted one resumes from its checkpoint, so running
the same command again continues the sweep. Each run trains on the task and budget of the serial run's flags
(``--env-kwargs``, ``--total-steps``, ``--eval-*``, as ``l2c train``'s); fields of ``--train-*`` that differ from the
defaults override every preset. The aggregate (``deploy.report.sweep``, written after every run and with
``--aggregate-only``): per preset, the evaluation curve with a 95% bootstrap band and the final success with its
intervals, as ``<name>.png``, ``<name>.md`` and ``<name>.json`` under ``--results-dir``. This module is the
SweepConfig and the wiring; the runs one after the other are ``deploy.serial.sweep``'s.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from deploy.build import presets
from deploy.build.learn_config import LearnConfig
from deploy.cli.command import Command
from deploy.config import build
from deploy.report.sweep import aggregate as aggregate_runs
from deploy.report.sweep import sweep_run_dir
from deploy.serial.config import SerialConfig, SerialRun
from deploy.serial.sweep import train_each


@dataclass
class SweepConfig(SerialRun):
    """Seeds x presets with the serial trainer (resumable), aggregated with 95% intervals. The serial run's fields
    (env, total_steps, eval_*, ...) are every run's."""

    preset: list[str] = field(default_factory=lambda: ["paper_td3", "paper"])
    """The presets to compare, one after the other: each is a whole learning config (deploy/build/presets/NAME.toml)
    that its runs train with, the --train-* flags changed from the defaults on top. Unlike l2c train's and l2c up's
    --preset, this is a list of the runs' configs, not the base of the --train-* values."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Training seeds of every preset."""
    out: str = "runs/sweep"
    """Folder of the runs (<out>/runs/<preset>_s<seed>/)."""
    results_dir: str = ""
    """Where <name>.png, .md and .json go (empty: --out)."""
    name: str = "sweep"
    """File stem of the aggregate results."""
    aggregate_only: bool = False
    """Only aggregate the runs already there (train nothing)."""
    train: LearnConfig = field(default_factory=LearnConfig)
    """Learning settings of every run; fields changed from the defaults override each preset (train.seed is
    --seeds')."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.preset:
            raise ValueError("preset must name at least one preset")
        for name in self.preset:
            presets.values(name)  # raises for an unknown one
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and not empty, got {self.seeds}")


def _diff(value: dict[str, Any], default: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in value.items():
        if isinstance(v, dict):
            sub = _diff(v, default.get(k, {}))
            if sub:
                out[k] = sub
        elif default.get(k) != v:
            out[k] = v
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def learn_overrides(config: SweepConfig) -> dict[str, Any]:
    """The --train-* values that differ from LearnConfig's defaults (they override every preset)."""
    diff = _diff(dataclasses.asdict(config.train), dataclasses.asdict(LearnConfig()))
    return {k: v for k, v in diff.items() if k != "seed"}


def overrides(config: SweepConfig) -> dict[str, Any]:
    """What every run of the sweep sets apart from the presets' and the defaults' values: the serial run's fields
    and the --train-* ones that differ from the defaults (in one table, as the aggregate records them)."""
    run = {f.name: getattr(config, f.name) for f in dataclasses.fields(SerialRun)}
    return {**_diff(run, dataclasses.asdict(SerialRun())), **learn_overrides(config)}


def seed_run_config(config: SweepConfig, name: str, seed: int) -> SerialConfig:
    """The l2c train config of preset ``name`` and ``seed`` in the sweep: the preset with the sweep's overrides, in
    its own run folder, resuming whatever is there."""
    learning = {**_merge(presets.values(name), learn_overrides(config)), "seed": seed}
    run = {f.name: getattr(config, f.name) for f in dataclasses.fields(SerialRun)}
    return build(SerialConfig, {**run, "run_dir": str(sweep_run_dir(config.out, name, seed)), "resume": True,
                                "progress": False, "train": learning})


def aggregate(config: SweepConfig) -> dict[str, Any]:
    """The sweep's aggregate of the runs there are so far (``deploy.report.sweep``), written under --results-dir."""
    return aggregate_runs(config.out, config.preset, config.seeds, config.eval_episodes, config.name,
                          config.results_dir, overrides(config))


def run(config: SweepConfig) -> int:
    from deploy.cli import train as train_command  # here: `l2c sweep --help` loads no trainer

    if not config.aggregate_only:
        runs = ((name, seed, seed_run_config(config, name, seed)) for name in config.preset for seed in config.seeds)
        code = train_each(runs, train_command.run, lambda: aggregate(config))
        if code != 0:
            return code
    result = aggregate(config)
    print(json.dumps({"command": "sweep", **{k: v for k, v in result.items() if k != "configs"},
                      "final": {n: c.get("final") for n, c in result["configs"].items()}}))
    return 0


COMMAND = Command(config=SweepConfig, run=run)
"""What `l2c sweep` is to the CLI."""
