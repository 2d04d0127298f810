"""Each role's resident memory through a small ``l2c up`` run: where the headline's RSS goes, in minutes.

Runs ``python -m deploy.cli up`` with the commands' defaults (the cameras, preset ``default``, whose encoder
pre-training burst starts at env step 750) and whatever flags follow ``--``, samples every role's VmRSS once a
second (``common.memory.MemorySampler``, roles named as ``bench/headline.py`` names them) and prints, per role, its
maximum, when it was reached and its last sample, then one line of JSON (with the whole timeline). It writes no
results file; ``--json-out`` saves the JSON where asked.

    MUJOCO_GL=egl .venv/bin/python bench/role_memory.py --steps 1500 --runs-dir /tmp/mem-runs -- --eval-every 0
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.headline import role_of, stop_process_group  # noqa: E402
from common.memory import MemorySampler  # noqa: E402
from protocol.ports import free_port  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1500, help="env steps of the run (l2c up --steps)")
    parser.add_argument("--runs-dir", default="/tmp/l2c-role-memory", help="where the run's folder goes")
    parser.add_argument("--run", default=None, help="the run's name (default: mem-<unix time>)")
    parser.add_argument("--period-s", type=float, default=1.0, help="seconds between two samples")
    parser.add_argument("--json-out", default=None, help="also write the JSON here")
    parser.add_argument("--repo", default=str(ROOT),
                        help="the checkout whose code the run uses (default: this one), to measure another commit")
    parser.add_argument("up_flags", nargs="*", help="after --: more l2c up flags (e.g. --eval-every 0)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    run = args.run or f"mem-{int(time.time())}"
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", run, "--runs-dir", args.runs_dir, "--steps",
               str(args.steps), "--port", str(free_port()), *args.up_flags]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": args.repo}
    print(f"$ (in {args.repo}) " + " ".join(command), file=sys.stderr, flush=True)
    process = subprocess.Popen(command, env=env, cwd=args.repo, start_new_session=True, stdout=subprocess.DEVNULL)
    sampler = MemorySampler(process.pid, lambda pid: role_of(pid, process.pid), period_s=args.period_s,
                            apart=("eval",), keep_timeline=True)
    sampler.start()
    try:
        code = process.wait()
    except BaseException:
        stop_process_group(process)
        raise
    finally:
        sampler.stop()
    peaks: dict[str, dict[str, float]] = {}  # each role's processes together: when they peaked, their last sample
    for t, roles in sampler.timeline:
        for role, mb in roles.items():
            peak = peaks.setdefault(role, {"max_mb": 0.0, "at_s": t, "last_mb": mb})
            if mb > peak["max_mb"]:
                peak.update(max_mb=mb, at_s=t)
            peak["last_mb"] = mb
    print(f"{'role':<14} {'max MB':>8} {'at s':>7} {'last MB':>8}   at the max: anon / file / shmem MB")
    for role, peak in sorted(peaks.items()):
        parts = sampler.parts_at_max.get(role, {})
        split = " / ".join(f"{parts.get(k, 0.0):.1f}" for k in ("RssAnon", "RssFile", "RssShmem"))
        print(f"{role:<14} {sampler.max_per_role[role]:>8.1f} {peak['at_s']:>7.1f} {peak['last_mb']:>8.1f}   {split}")
    print(f"all processes together: max {sampler.total_max:.1f} MB (without the in-run evaluation "
          f"{sampler.total_without_apart_max:.1f}); {sampler.samples} samples; l2c up exited {code}")
    result = {"bench": "role_memory", "repo": args.repo, "command": command, "exit_code": code,
              "run_folder": str(Path(args.runs_dir) / run),
              "rss_mb_max_per_role": {r: round(mb, 1) for r, mb in sorted(sampler.max_per_role.items())},
              "rss_mb_total_max": round(sampler.total_max, 1),
              "rss_mb_total_without_eval_max": round(sampler.total_without_apart_max, 1),
              "rss_parts_mb_at_max": sampler.parts_at_max, "peaks": peaks, "timeline": sampler.timeline}
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "timeline"}))
    return result


if __name__ == "__main__":
    main()
