"""Learning bench: the urban task from the cameras in cities that training never drew (issue 26).

Each configuration x seed trains with ``l2c train`` on randomised cities (``--sim-random-cities``: every training
episode in city 1000 + its reset seed), and every ``--eval-every`` env steps evaluates the deterministic policy on
``--eval-episodes`` fixed episodes spread over the held-out cities ``--heldout`` (layout seeds 0-999, which
training never draws; ``l2c train --eval-cities``), messages live and zeroed. At the end ``l2c eval --cities``
evaluates the final team on ``--final-episodes`` episodes spread over ``--final-cities`` (live and zeroed, each
city's figures and the pool's Wilson interval), and the same for the committed single-city team (``--baseline``),
the reference this work must beat.

Every step goes through the CLI a user runs (``l2c train``, ``l2c eval``), in subprocesses. The bench is resumable:
each run resumes from its checkpoint under ``--runs-dir``; a finished run, a done final evaluation and the
baseline's are read back from ``bench/results/archive/learn_cities_*.json``. The best seed's acting part (actors
and encoders) becomes ``bench/results/policies/cities.pt``.

    .venv/bin/python bench/learn_cities.py --seeds 0 1 2
    .venv/bin/python bench/learn_cities.py --aggregate

Targets (every seed): >= 90% success on held-out cities within 100k env steps; messages zeroed at least 40 points
lower.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from bench.l2c_cli import run_l2c  # noqa: E402
from deploy.report.evaluation import parse_cities  # noqa: E402
from deploy.report.stats import nan_to_none, wilson_interval  # noqa: E402

RESULTS = ROOT / "bench" / "results"
BASELINE_POLICY = "bench/results/policies/pixels_keypoints_frozen_s1.pt"
"""The committed single-city camera team (200k env steps in city 0): 98% at home."""

# Every configuration is the commands' default preset from the cameras on randomised cities; they differ in the
# encoder's reconstruction target (bench/probe_features.py measures each one's person error on held-out cities).
RARE_W200 = ["--train-agent-reconstruction", "rare", "--train-agent-foreground-weight", "200",
             "--no-train-agent-subtract-mean-image"]
"""The rare-colour encoder option (probe: 0.42 m on held-out cities); every rare_w200 config starts from it."""

CONFIGS: dict[str, list[str]] = {
    # The default encoder as shipped: its reconstruction is the image minus the buffer's mean image, one city's
    # background (probe: 4.1 m person error on held-out cities).
    "default": [],
    # Reconstruction weighted on the rare pixels of each image (agents/reconstruction.py), no mean image
    # subtracted: nothing in it is one city's (probe: 0.42 m on held-out cities, 0.34 m at home).
    "rare_w200": [*RARE_W200],
    # The same, with the critic's dQ/dm moving the messages beside their code of what UAV 2 sees: trained on
    # random cities, rare_w200's messages coded UAV 1's position, which UAV 1 knows (learn_cities.md).
    "rare_w200_q1": [*RARE_W200, "--train-agent-message-q-weight", "1"],
    # The messages moved by the task's dQ/dm alone, no code: with the code's loss at 10, q-weight 1 still coded UAV 1.
    "rare_w200_qonly": [*RARE_W200, "--train-agent-message-q-weight", "1",
                        "--train-agent-message-reconstruction", "0"],
    # The same, with the message a code of what UAV 2 sees beyond what UAV 1 already knows (its own observation):
    # coding UAV 1's position buys the message nothing (AgentConfig.message_code_given_listeners).
    "rare_w200_given": [*RARE_W200, "--train-agent-message-code-given-listeners"],
    # rare_w200 with a longer message: its 4 numbers coded UAV 1's position (2 of them would do) and none of the
    # person's, so room for both may leave the person in the code.
    "rare_w200_m8": [*RARE_W200, "--train-agent-message-size", "8"],
    "rare_w200_m16": [*RARE_W200, "--train-agent-message-size", "16"],
}


def train_args(name: str, seed: int, args: argparse.Namespace) -> list[str]:
    return ["train", "--run-dir", str(Path(args.runs_dir) / f"{name}_s{seed}"), "--resume",
            "--total-steps", str(args.steps), "--eval-every", str(args.eval_every),
            "--eval-episodes", str(args.eval_episodes), "--eval-cities", args.heldout,
            "--checkpoint-every", str(args.eval_every), "--env-kwargs", '{"random_cities": true}',
            "--train-seed", str(seed), "--no-progress", *CONFIGS[name]]


def eval_args(target: str, args: argparse.Namespace, out: Path) -> list[str]:
    cities = parse_cities(args.final_cities)
    per_city = max(1, args.final_episodes // len(cities))
    return ["eval", target, "--cities", args.final_cities, "--episodes", str(per_city),
            "--messages", "live,zero", "--json-out", str(out)]


def curve_of(run_dir: Path) -> list[dict]:
    """The in-run evaluations of a run folder's metrics.csv: one dict per evaluation step."""
    by_step: dict[int, dict] = {}
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        for row in csv.DictReader(f):
            if row["name"].startswith(("eval/", "eval_zero_messages/")):
                step = int(float(row["step"]))
                by_step.setdefault(step, {"env_step": step})[row["name"]] = float(row["value"])
                by_step[step]["wall_time"] = float(row["wall_time"])
    return [by_step[s] for s in sorted(by_step)]


def first_step(curve: list[dict], key: str, level: float) -> int | None:
    return next((int(h["env_step"]) for h in curve if h.get(key, -math.inf) >= level), None)


def run_one(name: str, seed: int, args: argparse.Namespace) -> dict:
    out = Path(args.out) / "archive" / f"learn_cities_{name}_s{seed}.json"
    if out.exists() and json.loads(out.read_text()).get("finished"):
        return json.loads(out.read_text())
    run_dir = Path(args.runs_dir) / f"{name}_s{seed}"
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log = Path(args.runs_dir) / f"{name}_s{seed}.log"
    started = time.time()
    train = train_args(name, seed, args)
    print(f"[{name} s{seed}] l2c {' '.join(train)}", flush=True)
    run_l2c(*train, log=log)
    final_json = Path(args.runs_dir) / f"{name}_s{seed}_final.json"
    evaluate = eval_args(str(run_dir), args, final_json)
    print(f"[{name} s{seed}] l2c {' '.join(evaluate)}", flush=True)
    run_l2c(*evaluate, log=log)
    curve = curve_of(run_dir)
    result = {"config": name, "seed": seed, "finished": True, "train_command": "l2c " + " ".join(train),
              "eval_command": "l2c " + " ".join(evaluate), "train_flags": CONFIGS[name], "curve": curve,
              "final": json.loads(final_json.read_text()), "wall_s_this_sitting": time.time() - started}
    out.write_text(json.dumps(nan_to_none(result), indent=1))
    return result


def baseline(args: argparse.Namespace) -> dict:
    out = Path(args.out) / "archive" / "learn_cities_baseline.json"
    if out.exists():
        return json.loads(out.read_text())
    log = Path(args.runs_dir) / "baseline.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    final_json = Path(args.runs_dir) / "baseline_final.json"
    evaluate = eval_args(args.baseline, args, final_json)
    print(f"[baseline] l2c {' '.join(evaluate)}", flush=True)
    run_l2c(*evaluate, log=log)
    result = {"policy": args.baseline, "eval_command": "l2c " + " ".join(evaluate),
              "final": json.loads(final_json.read_text())}
    out.write_text(json.dumps(result, indent=1))
    return result


def _figures(final: dict) -> dict:
    """Pooled and per-city success, live and zeroed, from an ``l2c eval --cities`` JSON."""
    live, zero = final["by_messages"]["live"], final["by_messages"]["zero"]
    return {"success_rate": live["success_rate"], "successes": live["successes"], "episodes": live["episodes"],
            "success_rate_ci95": [live["success_rate_ci95_low"], live["success_rate_ci95_high"]],
            "success_rate_zero_messages": zero["success_rate"],
            "success_rate_by_city": {c: v["success_rate"] for c, v in live["by_city"].items()},
            "success_rate_zero_messages_by_city": {c: v["success_rate"] for c, v in zero["by_city"].items()},
            "env_steps": final.get("env_steps")}


def aggregate(args: argparse.Namespace) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = Path(args.out)
    # Only the bench's own finished records: other runs' records share the archive (e.g. the home-city run's).
    runs = [r for p in sorted((results / "archive").glob("learn_cities_*_s*.json"))
            if (r := json.loads(p.read_text())).get("finished") and "final" in r]
    base_path = results / "archive" / "learn_cities_baseline.json"
    base = json.loads(base_path.read_text()) if base_path.exists() else None
    summary: dict = {"bench": "learn_cities", "heldout_layout_seeds": parse_cities(args.heldout),
                     "final_layout_seeds": parse_cities(args.final_cities)}
    if base:
        summary["baseline"] = {"policy": base["policy"], "command": base["eval_command"], **_figures(base["final"])}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, r in enumerate(runs):
        steps = [h["env_step"] for h in r["curve"]]
        label = f"{r['config']} s{r['seed']}"
        ax.plot(steps, [h.get("eval/success_rate") for h in r["curve"]], "-o", ms=3, color=f"C{k}", label=label)
        ax.plot(steps, [h.get("eval_zero_messages/success_rate") for h in r["curve"]], "--", color=f"C{k}",
                alpha=0.6, label=f"{label}, messages zeroed")
    if base:
        ax.axhline(base["final"]["by_messages"]["live"]["success_rate"], color="grey", lw=1, ls="-.",
                   label="single-city team (baseline)")
    ax.axhline(0.9, color="k", lw=0.8, ls=":")
    ax.set_xlabel("env steps (training on random cities)")
    ax.set_ylabel("success on held-out cities")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    png = results / "learn_cities.png"
    fig.savefig(png, dpi=110)
    summary["png"] = str(png.resolve().relative_to(ROOT)) if png.resolve().is_relative_to(ROOT) else str(png)
    for name in sorted({r["config"] for r in runs}):
        rs = sorted((r for r in runs if r["config"] == name), key=lambda r: r["seed"])
        finals = [_figures(r["final"]) for r in rs]
        k = sum(f["successes"] for f in finals)
        n = sum(f["episodes"] for f in finals)
        summary[name] = {
            "seeds": [r["seed"] for r in rs],
            "train_flags": rs[0]["train_flags"],
            "commands": [r["train_command"] for r in rs] + [r["eval_command"] for r in rs],
            "env_steps_per_seed": [f["env_steps"] for f in finals],
            "heldout_success_rate_per_seed": [f["success_rate"] for f in finals],
            "heldout_success_rate_zero_messages_per_seed": [f["success_rate_zero_messages"] for f in finals],
            "heldout_success_rate_pooled": k / n if n else None,
            "heldout_success_rate_pooled_ci95": list(wilson_interval(k, n)) if n else None,
            "first_env_steps_to_90pct_heldout_per_seed": [first_step(r["curve"], "eval/success_rate", 0.9)
                                                          for r in rs],
            "success_rate_by_city_per_seed": [f["success_rate_by_city"] for f in finals],
            "success_rate_zero_messages_by_city_per_seed": [f["success_rate_zero_messages_by_city"] for f in finals],
            "curves": [[{"env_step": h["env_step"], "success_rate": h.get("eval/success_rate"),
                         "success_rate_zero_messages": h.get("eval_zero_messages/success_rate")}
                        for h in r["curve"]] for r in rs],
        }
    summary = nan_to_none(summary)
    (results / "learn_cities.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def export_best(summary: dict, runs_dir: str, results: Path) -> None:
    """The best finished seed's actors and encoders as policies/cities.pt (what `l2c eval` reads)."""
    from deploy.build.policies import export_policy

    best = None
    for name, figures in summary.items():
        if not isinstance(figures, dict) or "heldout_success_rate_per_seed" not in figures:
            continue
        for seed, rate in zip(figures["seeds"], figures["heldout_success_rate_per_seed"], strict=True):
            if best is None or rate > best[0]:
                best = (rate, name, seed)
    if best is not None:
        rate, name, seed = best
        checkpoint = Path(runs_dir) / f"{name}_s{seed}" / "checkpoint.pt"
        export_policy(checkpoint, results / "policies" / "cities.pt")
        print(f"{results / 'policies' / 'cities.pt'}: {name} seed {seed} ({rate:.0%} on held-out cities)")


def headline(summary: dict) -> dict:
    """The last line: each configuration's per-seed figures and the baseline's, without the curves."""
    line: dict = {"bench": "learn_cities", "heldout_layout_seeds": summary["heldout_layout_seeds"]}
    for name, figures in summary.items():
        if isinstance(figures, dict) and "seeds" in figures:
            line[name] = {k: figures[k] for k in ("seeds", "heldout_success_rate_per_seed",
                                                  "heldout_success_rate_zero_messages_per_seed",
                                                  "first_env_steps_to_90pct_heldout_per_seed")}
    if "baseline" in summary:
        line["baseline_heldout_success_rate"] = summary["baseline"]["success_rate"]
        line["baseline_heldout_success_rate_zero_messages"] = summary["baseline"]["success_rate_zero_messages"]
    return line


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", nargs="+", default=["rare_w200"], choices=list(CONFIGS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per run")
    p.add_argument("--eval-every", type=int, default=10_000, help="env steps between in-run evaluations")
    p.add_argument("--eval-episodes", type=int, default=100,
                   help="episodes of each in-run evaluation, spread over --heldout")
    p.add_argument("--heldout", default="1-10", help="held-out cities of the in-run evaluations (0-999)")
    p.add_argument("--final-cities", default="1-10", help="held-out cities of the final evaluation (0-999)")
    p.add_argument("--final-episodes", type=int, default=100, help="final evaluation episodes, over all cities")
    p.add_argument("--baseline", default=BASELINE_POLICY, help="the single-city team to compare with")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline's evaluation")
    p.add_argument("--runs-dir", default=str(ROOT / "runs" / "cities"), help="run folders and logs (resume from here)")
    p.add_argument("--out", default=str(RESULTS), help="results folder (archive/ for each run's JSON)")
    p.add_argument("--aggregate", action="store_true", help="only aggregate what the runs wrote")
    args = p.parse_args()
    for cities in (args.heldout, args.final_cities):
        if max(parse_cities(cities)) >= 1000:
            p.error(f"{cities}: held-out cities are layout seeds 0-999 (training draws 1000 and up)")
    (Path(args.out) / "archive").mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "policies").mkdir(parents=True, exist_ok=True)
    if not args.aggregate:
        for seed in args.seeds:
            for name in args.configs:
                run_one(name, seed, args)
        if not args.no_baseline:
            baseline(args)
    summary = aggregate(args)
    if not args.aggregate:
        export_best(summary, args.runs_dir, Path(args.out))
    print(json.dumps(headline(summary)))


if __name__ == "__main__":
    main()
