"""``l2c sweep``: seeds x presets with the serial trainer, resumably, and the curves with their bands.

Each (preset, seed) trains in ``<out>/runs/<preset>_s<seed>/`` (an ``l2c train`` run folder); a run
whose summary says finished is skipped, an interrupted one resumes from its checkpoint, so running
the same command again continues the sweep. Each run trains on the task and budget of the serial run's flags
(``--env-kwargs``, ``--total-steps``, ``--eval-*``, as ``l2c train``'s); fields of ``--train-*`` that differ from the
defaults override every preset. The aggregate (written after every run and with ``--aggregate-only``): per
preset, the evaluation success curve as the mean over seeds with a 95% percentile-bootstrap band
(messages live and zeroed), and the final success per seed, its mean with a bootstrap interval and
the pooled Wilson interval over all final evaluation episodes; as ``<name>.png``, ``<name>.md`` and
``<name>.json`` under ``--results-dir``. Where the env reports no success, mean return takes its place.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.build import presets
from deploy.build.learn_config import LearnConfig
from deploy.cli.command import Command
from deploy.config import build
from deploy.report.stats import bootstrap_mean_ci, wilson_interval
from deploy.report.train import evaluations
from deploy.serial.config import SerialConfig, SerialRun


@dataclass
class SweepConfig(SerialRun):
    """Seeds x presets with the serial trainer (resumable), aggregated with 95% intervals. The serial run's fields
    (env, total_steps, eval_*, ...) are every run's."""

    preset: list[str] = field(default_factory=lambda: ["paper_td3", "paper"])
    """Presets to compare (deploy/build/presets/NAME.toml)."""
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


def run_config(config: SweepConfig, name: str, seed: int) -> SerialConfig:
    learning = {**_merge(presets.values(name), learn_overrides(config)), "seed": seed}
    run = {f.name: getattr(config, f.name) for f in dataclasses.fields(SerialRun)}
    return build(SerialConfig, {**run, "run_dir": str(Path(config.out) / "runs" / f"{name}_s{seed}"), "resume": True,
                                "progress": False, "train": learning})


def _finished(run_dir: Path, total_steps: int) -> bool:
    path = run_dir / "report" / "summary.json"
    if not path.exists():
        return False
    s = json.loads(path.read_text())
    return s.get("status") == "finished" and s.get("env_steps", 0) >= total_steps


def run(config: SweepConfig) -> int:
    from deploy.cli import train as train_command

    if not config.aggregate_only:
        for name in config.preset:
            for seed in config.seeds:
                cfg = run_config(config, name, seed)
                if _finished(Path(cfg.run_dir), cfg.total_steps):
                    print(f"sweep: {name} seed {seed}: finished already ({cfg.run_dir})")
                    continue
                print(f"sweep: {name} seed {seed}: training {cfg.total_steps:,} env steps in {cfg.run_dir}", flush=True)
                code = train_command.run(cfg)
                if code != 0:
                    print(f"sweep: stopped ({name} seed {seed} exited {code}); run the same command to resume it")
                    aggregate(config)
                    return code
                aggregate(config)
    result = aggregate(config)
    print(json.dumps({"command": "sweep", **{k: v for k, v in result.items() if k != "configs"},
                      "final": {n: c.get("final") for n, c in result["configs"].items()}}))
    return 0


def _curve(entries: list[dict[str, Any]], key: str) -> dict[int, float]:
    return {int(e["env_step"]): float(e[key]) for e in entries if key in e}


def aggregate(config: SweepConfig) -> dict[str, Any]:
    """Read every run's evaluations and write <name>.png / .md / .json."""
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for name in config.preset:
        for seed in config.seeds:
            metrics = Path(config.out) / "runs" / f"{name}_s{seed}" / "metrics.csv"
            if metrics.exists():
                runs.setdefault(name, {})[seed] = evaluations(metrics)
    every = [e for by_seed in runs.values() for es in by_seed.values() for e in es]
    metric = "success_rate" if every and all("eval/success_rate" in e for e in every) else "mean_return"
    configs: dict[str, Any] = {}
    for name, by_seed in runs.items():
        seeds = sorted(by_seed)
        entry: dict[str, Any] = {"seeds": seeds}
        for prefix in ("eval", "eval_zero_messages"):
            curves = [_curve(by_seed[s], f"{prefix}/{metric}") for s in seeds]
            steps = sorted({t for c in curves for t in c})
            if not steps:
                continue
            matrix = np.array([[c.get(t, math.nan) for t in steps] for c in curves])
            mean, low, high = bootstrap_mean_ci(matrix)
            entry[prefix] = {"steps": steps, "mean": mean.tolist(), "ci95_low": low.tolist(),
                             "ci95_high": high.tolist(), "per_seed": matrix.tolist()}
            finals = [by_seed[s][-1].get(f"{prefix}/{metric}") for s in seeds if by_seed[s]]
            finals = [f for f in finals if f is not None]
            if finals:
                fm, fl, fh = bootstrap_mean_ci(np.array(finals))
                final = {"per_seed": finals, "mean": float(fm), "ci95_low": float(fl), "ci95_high": float(fh),
                         "env_step": [int(by_seed[s][-1]["env_step"]) for s in seeds if by_seed[s]]}
                if metric == "success_rate":
                    n = config.eval_episodes
                    k = int(round(sum(f * n for f in finals)))
                    final["pooled_episodes"] = n * len(finals)
                    final["pooled_wilson_ci95"] = list(wilson_interval(k, n * len(finals)))
                entry["final" if prefix == "eval" else "final_zero_messages"] = final
        configs[name] = entry
    result = {"name": config.name, "metric": metric, "presets": config.preset, "seeds": config.seeds,
              "train_overrides": overrides(config), "configs": configs}
    out = Path(config.results_dir or config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{config.name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"{config.name}.md").write_text(_markdown(result))
    _plot(result, out / f"{config.name}.png")
    return result


def _fmt(x: float | None, metric: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{100 * x:.0f}%" if metric == "success_rate" else f"{x:.2f}"


def _markdown(result: dict[str, Any]) -> str:
    metric = result["metric"]
    lines = [f"# {result['name']}: final evaluation {metric.replace('_', ' ')} per preset", "",
             f"Seeds {result['seeds']}; overrides of every preset: `{json.dumps(result['train_overrides'])}`.",
             "Mean over seeds with a 95% bootstrap interval; pooled: Wilson interval over every final episode.", "",
             "| preset | per seed | mean [95% bootstrap] | pooled Wilson 95% | messages zeroed (mean) |",
             "|---|---|---|---|---|"]
    for name, c in result["configs"].items():
        f = c.get("final")
        if not f:
            continue
        z = c.get("final_zero_messages", {})
        pooled = f.get("pooled_wilson_ci95")
        pooled_text = f"{_fmt(pooled[0], metric)}-{_fmt(pooled[1], metric)}" if pooled else "-"
        lines.append(f"| {name} | {', '.join(_fmt(x, metric) for x in f['per_seed'])} | {_fmt(f['mean'], metric)} "
                     f"[{_fmt(f['ci95_low'], metric)}-{_fmt(f['ci95_high'], metric)}] | {pooled_text} | "
                     f"{_fmt(z.get('mean'), metric)} |")
    return "\n".join(lines) + "\n"


def _plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (name, c) in enumerate(result["configs"].items()):
        for prefix, style, suffix in (("eval", "-", ""), ("eval_zero_messages", ":", ", messages zeroed")):
            if prefix not in c:
                continue
            d = c[prefix]
            ax.plot(d["steps"], d["mean"], style, color=f"C{i}", label=f"{name}{suffix} (n={len(c['seeds'])})")
            if prefix == "eval":
                ax.fill_between(d["steps"], d["ci95_low"], d["ci95_high"], color=f"C{i}", alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"evaluation {result['metric'].replace('_', ' ')}")
    ax.set_title(f"{result['name']}: mean over seeds, 95% bootstrap band")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


COMMAND = Command(config=SweepConfig, run=run)
"""What `l2c sweep` is to the CLI."""
