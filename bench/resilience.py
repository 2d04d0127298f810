"""Resilience bench: a trained team's success when the link between the agents loses messages (issue 29).

For each policy, ``l2c eval`` runs the same ``--episodes`` fixed evaluation episodes (reset seeds no training
episode uses) with the messages live through a lossy link: each received message lost with probability P
(``--message-loss``, independently per listener, sender and step), and all of them lost for S consecutive steps
from a random step of each episode (``--message-outage``); plus once with every message zeroed, the floor. A lost
message is what a live node gets for one: zeros. The losses follow from each episode's seed, so every policy meets
the same ones.

Every figure comes from the CLI a user runs (``l2c eval``, in a subprocess); each evaluation's JSON is kept under
``bench/results/archive/resilience/`` and read back on a rerun (delete one to measure it again).

    .venv/bin/python bench/resilience.py --policies bench/results/policies/pixels_keypoints_frozen_s1.pt

Targets (issue 29, for a team trained for it, 3 seeds): >= 85% at 30% loss, >= 70% with a 20-step outage, live
still >= 90%.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from bench.l2c_cli import run_l2c  # noqa: E402
from deploy.report.stats import wilson_interval  # noqa: E402

RESULTS = ROOT / "bench" / "results"
LOSSES = (0.0, 0.1, 0.3, 0.5)
OUTAGES = (10, 20)


def evaluate(policy: str, flags: list[str], out: Path, episodes: int, log: Path) -> dict:
    """``l2c eval POLICY --episodes N FLAGS`` with its JSON in ``out`` (read back if it is there)."""
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        run_l2c("eval", policy, "--episodes", str(episodes), "--json-out", str(out), *flags, log=log)
    return json.loads(out.read_text())


def figures(result: dict, mode: str = "live") -> dict:
    s = result["by_messages"][mode]
    return {"success_rate": s["success_rate"], "successes": s["successes"], "episodes": s["episodes"],
            "ci95": [s["success_rate_ci95_low"], s["success_rate_ci95_high"]],
            "messages_lost_share": s.get("messages_lost_share", 0.0)}


def archive_name(policy: str) -> str:
    """What a policy's evaluations are filed under: a policy file's stem; for a run folder its parent's name and
    its own (``runs/headline/seed0`` -> ``headline_seed0``), since every bench names its seeds' folders alike."""
    path = Path(policy)
    return "_".join(path.parts[-2:]) if path.is_dir() else path.stem


def measure(policy: str, args: argparse.Namespace) -> dict:
    name = archive_name(policy)
    where = Path(args.out) / "archive" / "resilience"
    log = where / f"{name}.log"
    by_loss, by_outage = {}, {}
    commands = []
    for p in args.losses:
        flags = ["--messages", "live"] + (["--message-loss", str(p)] if p else [])
        by_loss[str(p)] = figures(evaluate(policy, flags, where / f"{name}_loss{p}.json", args.episodes, log))
        commands.append(f"l2c eval {policy} --episodes {args.episodes} {' '.join(flags)}")
    for s in args.outages:
        flags = ["--messages", "live", "--message-outage", str(s)]
        by_outage[str(s)] = figures(evaluate(policy, flags, where / f"{name}_outage{s}.json", args.episodes, log))
        commands.append(f"l2c eval {policy} --episodes {args.episodes} {' '.join(flags)}")
    zero = figures(evaluate(policy, ["--messages", "zero"], where / f"{name}_zero.json", args.episodes, log), "zero")
    commands.append(f"l2c eval {policy} --episodes {args.episodes} --messages zero")
    return {"policy": policy, "episodes": args.episodes, "commands": commands,
            "success_rate_by_message_loss": {k: v["success_rate"] for k, v in by_loss.items()},
            "success_rate_by_outage_steps": {k: v["success_rate"] for k, v in by_outage.items()},
            "success_rate_zero_messages": zero["success_rate"],
            "detail_by_message_loss": by_loss, "detail_by_outage_steps": by_outage, "detail_zero_messages": zero}


def pooled(runs: list[dict], key: str) -> dict:
    """Each condition's successes over every policy's episodes, with one Wilson interval."""
    out = {}
    for cond in runs[0][key]:
        k = sum(r[key][cond]["successes"] for r in runs)
        n = sum(r[key][cond]["episodes"] for r in runs)
        out[cond] = {"success_rate": k / n, "ci95": list(wilson_interval(k, n)), "episodes": n}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policies", nargs="+", required=True, help="policies or run folders to measure")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per condition")
    p.add_argument("--label", default="baseline", help="what these policies are (the JSON's key)")
    p.add_argument("--losses", type=float, nargs="+", default=list(LOSSES),
                   help="message-loss probabilities to evaluate at (0: no loss, the live figure)")
    p.add_argument("--outages", type=int, nargs="*", default=list(OUTAGES), help="outage lengths in steps")
    p.add_argument("--out", default=str(RESULTS), help="results folder (resilience.json; archive/resilience/)")
    args = p.parse_args()
    runs = [measure(policy, args) for policy in args.policies]
    path = Path(args.out) / "resilience.json"
    summary = json.loads(path.read_text()) if path.exists() else {"bench": "resilience"}
    summary[args.label] = {
        "policies": args.policies, "per_policy": runs,
        "success_rate_by_message_loss": {c: [r["success_rate_by_message_loss"][c] for r in runs]
                                         for c in runs[0]["success_rate_by_message_loss"]},
        "success_rate_by_outage_steps": {c: [r["success_rate_by_outage_steps"][c] for r in runs]
                                         for c in runs[0]["success_rate_by_outage_steps"]},
        "success_rate_zero_messages": [r["success_rate_zero_messages"] for r in runs],
        "pooled_by_message_loss": pooled(runs, "detail_by_message_loss"),
        "pooled_by_outage_steps": pooled(runs, "detail_by_outage_steps"),
    }
    path.write_text(json.dumps(summary, indent=1) + "\n")
    line = {"bench": "resilience", "label": args.label, "episodes": args.episodes,
            "success_rate_by_message_loss": summary[args.label]["success_rate_by_message_loss"],
            "success_rate_by_outage_steps": summary[args.label]["success_rate_by_outage_steps"],
            "success_rate_zero_messages": summary[args.label]["success_rate_zero_messages"]}
    print(json.dumps(line))


if __name__ == "__main__":
    main()
