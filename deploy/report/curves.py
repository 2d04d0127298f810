"""The learning curve of a run (``l2c up``'s and ``l2c train``'s report/learning_curve.png)."""

from __future__ import annotations

import csv
from pathlib import Path


def plot_learning_curve(episodes_csv: Path, path: Path, window: int = 20,
                        evaluations: list[dict] | None = None) -> None:
    """Success rate and return per episode (moving average) against env steps, with the evaluations
    (deterministic policy, fixed seeds; 95% Wilson intervals) where there are any."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(episodes_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = [int(r["env_step"]) for r in rows]
    returns = [float(r["return"]) for r in rows]
    success = [float(r["success"]) for r in rows]

    def moving(xs: list[float]) -> list[float]:
        return [sum(xs[max(0, i - window + 1): i + 1]) / (i + 1 - max(0, i - window + 1)) for i in range(len(xs))]

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax1.plot(steps, moving(success), label=f"training episodes (last {window})")
    ax1.set_ylabel("success")
    ax1.set_ylim(-0.05, 1.05)
    ax2.plot(steps, moving(returns), label=f"training episodes (last {window})")
    _plot_evaluations(ax1, ax2, evaluations or [])
    ax2.set_ylabel("episode return")
    ax2.set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_evaluations(ax1: object, ax2: object, evaluations: list[dict]) -> None:
    if not evaluations:
        return
    x = [e["env_step"] for e in evaluations]
    for prefix, colour, label in (("eval", "C1", "evaluation"),
                                  ("eval_zero_messages", "C2", "evaluation, messages zeroed")):
        rate = [e.get(f"{prefix}/success_rate") for e in evaluations]
        if all(r is not None for r in rate):
            low = [r - e[f"{prefix}/success_rate_ci95_low"] for r, e in zip(rate, evaluations, strict=True)]
            high = [e[f"{prefix}/success_rate_ci95_high"] - r for r, e in zip(rate, evaluations, strict=True)]
            ax1.errorbar(x, rate, yerr=[low, high], fmt="o-", color=colour, ms=4, capsize=3, label=label)
        ret = [e.get(f"{prefix}/mean_return") for e in evaluations]
        if all(r is not None for r in ret):
            ax2.plot(x, ret, "o-", color=colour, ms=4, label=label)
    ax1.legend(fontsize=8)
    ax2.legend(fontsize=8)
