"""Teams bench: the city task with K seekers and M observers, from the cameras, through ``l2c up`` (issue 30).

For each team shape (``k2_m2``: two seekers, two observers) it runs the headline bench's runner
(``bench/headline.py``: the installed ``l2c up`` with the commands' defaults, one run folder per seed, RSS sampled,
the final checkpoints evaluated on ``--final-episodes`` fixed episodes with the messages live and zeroed) with
``--up-flags "--sim-seekers K --sim-observers M"``, each shape in a folder of its own under ``--runs-dir``. The
headline runner resumes an interrupted seed and skips a finished one, so rerunning the same command goes on where
it stopped.

It writes ``<out>/teams.json`` (one object per shape: per-seed final success live and zeroed, first env steps to
>= 90% in the in-run evaluations, network bytes per env step, the largest RSS of a run's processes together, env
steps/s, the commands) and ``<out>/teams.md``, and ends by printing one line of JSON.

    MUJOCO_GL=egl .venv/bin/python bench/teams.py --shapes k2_m2 k1_m2 --seeds 0 1 2 --steps 100000

Targets (issue 30, each shape, every seed): >= 90% within 100k env steps on 100 fixed evaluation episodes, and the
messages zeroed at least 40 points lower.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.headline import curve_points, max_per_role, pooled  # noqa: E402

TARGET_SUCCESS = 0.90
TARGET_STEPS = 100_000
TARGET_ZERO_MESSAGE_GAP = 0.40


def parse_shape(shape: str) -> tuple[int, int]:
    """``k2_m2`` -> (2, 2); ValueError for anything else."""
    match = re.fullmatch(r"k(\d+)_m(\d+)", shape)
    if not match or int(match[1]) < 1 or int(match[2]) < 1:
        raise ValueError(f"team shape {shape!r}: write it k<seekers>_m<observers>, each >= 1 (e.g. k2_m2)")
    return int(match[1]), int(match[2])


def headline_command(shape: str, args: argparse.Namespace) -> list[str]:
    seekers, observers = parse_shape(shape)
    runs = Path(args.runs_dir) / shape
    command = [sys.executable, str(ROOT / "bench" / "headline.py"), "--seeds", *map(str, args.seeds),
               "--steps", str(args.steps), "--eval-every", str(args.eval_every),
               "--final-episodes", str(args.final_episodes), "--runs-dir", str(runs),
               "--out", str(runs.with_name(f"{shape}-out")),
               "--up-flags", f"--sim-seekers {seekers} --sim-observers {observers}"]
    if args.eval_episodes:
        command += ["--eval-episodes", str(args.eval_episodes)]
    if args.checkpoint_every:
        command += ["--checkpoint-every", str(args.checkpoint_every)]
    return command


def seed_entries(headline: dict[str, Any], command: list[str]) -> list[dict[str, Any]]:
    """One entry per seed of a headline.json: what teams.json keeps of it, with the commit and the runner's command
    that made it, so that seeds gathered by different calls can stand in one shape."""
    return [{"seed": s["seed"], "commit": headline["commit"], "command": shlex.join(command),
             "final_live": s["final_live"], "final_zero": s["final_zero"],
             "first_env_steps_to_90pct": s["first_env_steps_to_90pct"],
             "network_bytes_per_step": s["network_bytes_per_step"], "env_steps_per_s": s["env_steps_per_s"],
             "eval_curve": s["eval_curve"], "rss_mb_total_max": s["rss_mb_total_max"],
             "rss_mb_max_per_role": s["rss_mb_max_per_role"], "up_commands": s["up_commands"],
             "final_eval_command": s["final_eval_command"]} for s in headline["per_seed"]]


def entries_of(shape: str, figures: dict[str, Any]) -> list[dict[str, Any]]:
    """The per-seed entries of a shape object of teams.json. An object written before it kept them (``per_seed``)
    is split from its per-seed lists; its figures of the whole run (RSS, commit, commands) belong to one seed only
    when it holds one, so an older object of several seeds is refused."""
    if "per_seed" in figures:
        return figures["per_seed"]
    if len(figures["seeds"]) != 1:
        raise ValueError(f"{shape}: the earlier teams.json holds seeds {figures['seeds']} without per-seed "
                         "entries; gather all of them again rather than merge")
    pooled = figures["final_success_rate_pooled"]
    zero_rate = figures["final_success_rate_zero_messages_per_seed"][0]
    return [{"seed": figures["seeds"][0], "commit": figures["commit"], "command": figures["command"],
             "final_live": {k: pooled[k] for k in ("successes", "episodes", "success_rate", "ci95")},
             "final_zero": {"successes": round(zero_rate * pooled["episodes"]), "episodes": pooled["episodes"],
                            "success_rate": zero_rate},
             "first_env_steps_to_90pct": figures["first_env_steps_to_90pct_per_seed"][0],
             "network_bytes_per_step": figures["network_bytes_per_step_per_seed"][0],
             "env_steps_per_s": figures["env_steps_per_s_per_seed"][0], "eval_curve": figures["eval_curves"][0],
             "rss_mb_total_max": figures["rss_mb_total_max"], "rss_mb_max_per_role": figures["rss_mb_max_per_role"],
             "up_commands": figures["up_commands"], "final_eval_command": figures["final_eval_commands"][0]}]


def merge_seeds(earlier: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The earlier entries of seeds the new ones do not hold, with the new ones, in seed order."""
    gathered = {e["seed"]: e for e in earlier} | {e["seed"]: e for e in new}
    return [gathered[seed] for seed in sorted(gathered)]


def keep_earlier_seeds(shape: str, earlier: dict[str, Any] | None, new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``new`` with the seeds of ``earlier`` (the shape's object in the earlier teams.json, ``--merge``; None:
    none) that it does not hold. Where the new entries hold every earlier seed nothing of the earlier object is
    kept, so an older object is not split (``entries_of``) for nothing."""
    if earlier is None or set(earlier["seeds"]) <= {e["seed"] for e in new}:
        return new
    return merge_seeds(entries_of(shape, earlier), new)


def shape_figures(shape: str, entries: list[dict[str, Any]], steps: int) -> dict[str, Any]:
    """The issue's figures of one shape from its seeds' entries, with the targets judged."""
    live = [e["final_live"]["success_rate"] for e in entries]
    zero = [e["final_zero"]["success_rate"] for e in entries]
    first = [e["first_env_steps_to_90pct"] for e in entries]
    bytes_per_step = [e["network_bytes_per_step"] for e in entries]
    known_bytes = [b for b in bytes_per_step if b is not None]
    seekers, observers = parse_shape(shape)
    gaps = [round(a - b, 4) for a, b in zip(live, zero, strict=True)]
    commits = list(dict.fromkeys(e["commit"] for e in entries))
    commands = list(dict.fromkeys(e["command"] for e in entries))
    return {
        "seekers": seekers, "observers": observers, "seeds": [e["seed"] for e in entries], "steps": steps,
        "final_success_rate_per_seed": live,
        "final_success_rate_ci95_per_seed": [e["final_live"]["ci95"] for e in entries],
        "final_success_rate_pooled": pooled([e["final_live"] for e in entries]),
        "final_success_rate_zero_messages_per_seed": zero,
        "first_env_steps_to_90pct_per_seed": first,
        "network_bytes_per_step": statistics.median(known_bytes) if known_bytes else None,
        "network_bytes_per_step_per_seed": bytes_per_step,
        "rss_mb_total_max": max(e["rss_mb_total_max"] for e in entries),
        "rss_mb_max_per_role": dict(sorted(max_per_role(entries).items())),
        "env_steps_per_s_per_seed": [e["env_steps_per_s"] for e in entries],
        "eval_curves": [e["eval_curve"] for e in entries],
        "commit": commits[0] if len(commits) == 1 else None, "commit_per_seed": [e["commit"] for e in entries],
        "command": commands[0] if len(commands) == 1 else None, "commands": commands,
        "up_commands": [c for e in entries for c in e["up_commands"]],
        "final_eval_commands": [e["final_eval_command"] for e in entries],
        "targets": [
            {"target": f"every seed >= {TARGET_SUCCESS:.0%} within {TARGET_STEPS:,} env steps (in-run)",
             "figure": first, "pass": all(s is not None and s <= TARGET_STEPS for s in first)},
            {"target": f"every seed >= {TARGET_SUCCESS:.0%} in the final evaluation", "figure": live,
             "pass": all(x >= TARGET_SUCCESS for x in live)},
            {"target": f"messages zeroed >= {TARGET_ZERO_MESSAGE_GAP * 100:.0f} points lower (every seed)",
             "figure": gaps, "pass": all(g >= TARGET_ZERO_MESSAGE_GAP for g in gaps)},
        ],
        "per_seed": entries,
    }


HAND_WRITTEN = "## Conditions"
"""Where teams.md's hand-written part begins: --merge carries it over from the earlier file, as it stood."""


def network_sentence(f: dict[str, Any]) -> str:
    """The shape's network bytes per env step, over the seeds that know theirs (a seed one of whose sittings left
    no report does not: ``bench.headline.lost_report``)."""
    known = [seed for seed, b in zip(f["seeds"], f["network_bytes_per_step_per_seed"], strict=True) if b is not None]
    if not known:
        return "Network B per env step unknown (every seed has a sitting that left no report)"
    others = "" if len(known) == len(f["seeds"]) else "; the others have a sitting that left no report"
    return (f"Network {f['network_bytes_per_step']} B per env step (median of seeds "
            f"{', '.join(map(str, known))}{others})")


def markdown(result: dict[str, Any], hand_written: str = "") -> str:
    lines = ["# Teams: K seekers and M observers from the cameras through `l2c up` (issue 30)", "",
             "```", *result.get("earlier_commands", []), result["command"], "```", ""]
    if result.get("earlier_commands"):
        lines += ["The last command wrote its shapes over the earlier file's (`--merge`); each shape below names "
                  "its own runner command.", ""]
    for shape, f in result["shapes"].items():
        lines += [f"## `{shape}`: {f['seekers']} seeker(s), {f['observers']} observer(s)", ""]
        commit = f"Commit `{f['commit']}`, " if f.get("commit") else ""  # else each seed's is in the table
        if f.get("command"):  # one call gathered every seed (and every file before per_seed)
            lines += [f"{commit}{f['steps']:,} env steps per seed; the runner's command:", "",
                      "```", f["command"], "```", ""]
        else:  # seeds gathered by several calls (--merge)
            lines += [f"{commit}{f['steps']:,} env steps per seed; the runner's commands (each seed's is the one "
                      "that names it in `--seeds`):", "", "```", *f["commands"], "```", ""]
        commits = f.get("commit_per_seed") if not f.get("commit") else None
        lines += [f"| seed | final success [Wilson 95%] | messages zeroed | first >= 90% at (in-run) | env steps/s "
                  f"|{' commit |' if commits else ''}", "|---|---|---|---|---|" + ("---|" if commits else "")]
        for i, seed in enumerate(f["seeds"]):
            low, high = f["final_success_rate_ci95_per_seed"][i]
            first = f["first_env_steps_to_90pct_per_seed"][i]
            lines.append(f"| {seed} | {f['final_success_rate_per_seed'][i]:.2f} [{low:.3f}-{high:.3f}] "
                         f"| {f['final_success_rate_zero_messages_per_seed'][i]:.2f} "
                         f"| {'never' if first is None else f'{first:,}'} | {f['env_steps_per_s_per_seed'][i]} |"
                         + (f" `{commits[i]}` |" if commits else ""))
        lines += ["", "In-run evaluations (success live / zeroed at env steps):", ""]
        lines += [f"- seed {seed}: {curve_points(curve, wall=False)}"
                  for seed, curve in zip(f["seeds"], f["eval_curves"], strict=True)]
        lines += ["", f"{network_sentence(f)}; largest RSS of a run's processes together "
                  f"{f['rss_mb_total_max']:,.0f} MB.", "", "| target | figure | pass |", "|---|---|---|"]
        lines += [f"| {t['target']} | {t['figure']} | {'yes' if t['pass'] else 'no'} |" for t in f["targets"]]
        lines.append("")
    return "\n".join(lines) + (hand_written and "\n" + hand_written)


def merge_earlier(result: dict[str, Any], out: Path) -> str:
    """Carry into ``result`` every shape of ``out``'s earlier teams.json, and its commands; ``main`` then merges
    each shape it gathers with the earlier seeds of that shape (``merge_seeds``). Returns the hand-written part of
    the earlier teams.md ("" if none)."""
    earlier = out / "teams.json"
    if earlier.exists():
        before = json.loads(earlier.read_text())
        result["earlier_commands"] = [*before.get("earlier_commands", []), before["command"]]
        result["shapes"] = dict(before["shapes"])
    text = earlier.with_suffix(".md").read_text() if earlier.with_suffix(".md").exists() else ""
    return text[text.index(HAND_WRITTEN):] if HAND_WRITTEN in text else ""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--shapes", nargs="+", default=["k2_m2", "k1_m2"], help="team shapes, k<seekers>_m<observers>")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=TARGET_STEPS, help="env steps of each run (l2c up --steps)")
    p.add_argument("--eval-every", type=int, default=10_000, help="in-run evaluations (l2c up --eval-every)")
    p.add_argument("--eval-episodes", type=int, default=0, help="episodes of each in-run evaluation (0: l2c up's)")
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="l2c up --checkpoint-every (0: its default); must divide --eval-every")
    p.add_argument("--final-episodes", type=int, default=100, help="fixed episodes of each final evaluation")
    p.add_argument("--runs-dir", default=str(ROOT / "runs" / "teams"), help="<runs-dir>/<shape>/seed<S> per run")
    p.add_argument("--out", default=str(ROOT / "bench" / "results"), help="folder of teams.json|md")
    p.add_argument("--merge", action="store_true",
                   help="keep what an existing <out>/teams.json holds: the shapes --shapes does not name, the "
                   "seeds of a named shape that --seeds does not (a seed run again replaces its earlier figures), "
                   f"and the hand-written part of its teams.md (from '{HAND_WRITTEN}' on)")
    args = p.parse_args()
    for shape in args.shapes:
        try:
            parse_shape(shape)
        except ValueError as e:
            p.error(str(e))
    result: dict[str, Any] = {"bench": "teams", "command": shlex.join([Path(sys.executable).name, *sys.argv]),
                              "shapes": {}}
    hand_written = merge_earlier(result, Path(args.out)) if args.merge else ""
    for shape in args.shapes:
        command = headline_command(shape, args)
        print(f"[teams] {shape}: {shlex.join(command)}", file=sys.stderr, flush=True)
        code = subprocess.run(command).returncode
        if code != 0:
            print(f"[teams] {shape}: the headline runner exited with {code}; rerun to resume", file=sys.stderr)
            return code
        out = Path(args.runs_dir) / f"{shape}-out" / "headline.json"
        entries = seed_entries(json.loads(out.read_text()), command)
        try:
            entries = keep_earlier_seeds(shape, result["shapes"].get(shape), entries)
        except ValueError as e:
            print(f"[teams] {e}", file=sys.stderr)
            return 2
        result["shapes"][shape] = shape_figures(shape, entries, args.steps)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "teams.json").write_text(json.dumps(result, indent=1) + "\n")
    (out_dir / "teams.md").write_text(markdown(result, hand_written))
    line = {"bench": "teams"}
    for shape, f in result["shapes"].items():
        line[shape] = {k: f[k] for k in ("final_success_rate_per_seed", "final_success_rate_zero_messages_per_seed",
                                         "first_env_steps_to_90pct_per_seed", "network_bytes_per_step",
                                         "rss_mb_total_max", "env_steps_per_s_per_seed")}
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
