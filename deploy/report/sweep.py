"""A sweep's aggregate: per preset, the evaluation success curve as the mean over seeds with a 95%
percentile-bootstrap band (messages live and zeroed), and the final success per seed, its mean with a bootstrap
interval and the pooled Wilson interval over all final evaluation episodes; as ``<name>.png``, ``<name>.md`` and
``<name>.json``. Where the env reports no success, mean return takes its place. ``l2c sweep`` writes it after every
run and with ``--aggregate-only``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deploy.report.stats import bootstrap_mean_ci, wilson_interval
from deploy.report.train import evaluations


def sweep_run_dir(out: str | Path, preset: str, seed: int) -> Path:
    """The run folder of ``preset`` and ``seed`` in a sweep under ``out`` (an ``l2c train`` run folder)."""
    return Path(out) / "runs" / f"{preset}_s{seed}"


def _curve(entries: list[dict[str, Any]], key: str) -> dict[int, float]:
    return {int(e["env_step"]): float(e[key]) for e in entries if key in e}


def aggregate(out: str | Path, presets: Sequence[str], seeds: Sequence[int], eval_episodes: int, name: str,
              results_dir: str | Path = "", overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Read the evaluations of every run there is under ``out`` (``sweep_run_dir``) and write <name>.png / .md /
    .json under ``results_dir`` (empty: ``out``). ``eval_episodes``: episodes of each evaluation (the pooled Wilson
    interval's count); ``overrides``: what every run set apart from its preset, recorded with the results."""
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for preset in presets:
        for seed in seeds:
            metrics = sweep_run_dir(out, preset, seed) / "metrics.csv"
            if metrics.exists():
                runs.setdefault(preset, {})[seed] = evaluations(metrics)
    every = [e for by_seed in runs.values() for es in by_seed.values() for e in es]
    metric = "success_rate" if every and all("eval/success_rate" in e for e in every) else "mean_return"
    configs: dict[str, Any] = {}
    for preset, by_seed in runs.items():
        ran = sorted(by_seed)
        entry: dict[str, Any] = {"seeds": ran}
        for prefix in ("eval", "eval_zero_messages"):
            curves = [_curve(by_seed[s], f"{prefix}/{metric}") for s in ran]
            steps = sorted({t for c in curves for t in c})
            if not steps:
                continue
            matrix = np.array([[c.get(t, math.nan) for t in steps] for c in curves])
            mean, low, high = bootstrap_mean_ci(matrix)
            entry[prefix] = {"steps": steps, "mean": mean.tolist(), "ci95_low": low.tolist(),
                             "ci95_high": high.tolist(), "per_seed": matrix.tolist()}
            finals = [by_seed[s][-1].get(f"{prefix}/{metric}") for s in ran if by_seed[s]]
            finals = [f for f in finals if f is not None]
            if finals:
                fm, fl, fh = bootstrap_mean_ci(np.array(finals))
                final = {"per_seed": finals, "mean": float(fm), "ci95_low": float(fl), "ci95_high": float(fh),
                         "env_step": [int(by_seed[s][-1]["env_step"]) for s in ran if by_seed[s]]}
                if metric == "success_rate":
                    n = eval_episodes
                    k = int(round(sum(f * n for f in finals)))
                    final["pooled_episodes"] = n * len(finals)
                    final["pooled_wilson_ci95"] = list(wilson_interval(k, n * len(finals)))
                entry["final" if prefix == "eval" else "final_zero_messages"] = final
        configs[preset] = entry
    result = {"name": name, "metric": metric, "presets": list(presets), "seeds": list(seeds),
              "train_overrides": dict(overrides or {}), "configs": configs}
    folder = Path(results_dir or out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (folder / f"{name}.md").write_text(_markdown(result))
    _plot(result, folder / f"{name}.png")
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
