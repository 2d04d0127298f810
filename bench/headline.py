"""Headline bench: the shipped default, run the way users run it (``l2c up``), from the cameras, on N seeds.

For each seed it runs the installed ``.venv/bin/l2c up`` as a child process with the commands' defaults (the
cameras, preset ``default``), ``--train-seed S``, ``--steps`` and in-run evaluations every ``--eval-every`` env
steps, one run folder per seed under ``--runs-dir`` (``seed<S>/``). While a run goes it samples, every second, the
resident set (VmRSS) of the ``l2c up`` supervisor and of every process below it, by role (sim, critic,
agent-<id>, eval), keeping each role's maximum and the maximum of their sum. After the run it evaluates the final
checkpoints on ``--final-episodes`` fixed episodes with the messages live and zeroed
(``l2c eval <run folder> --episodes N --messages live,zero``).

From each run folder it reads the in-run evaluation curve (``metrics.csv``, source ``eval``: env step, success,
success with messages zeroed, and the wall clock, turned into seconds of the run since its start), env steps/s and
network bytes per step (``report/summary.json``) and the image sizes (``config.toml`` [sim]). It writes
``<out>/headline.json`` and ``<out>/headline.md`` (per seed and pooled Wilson 95% intervals, first env steps and
seconds to >= 90%, RSS, bytes, issue 27's targets with pass/fail) and ends by printing one line of JSON.

Resumable: running the same command again skips a finished seed (its bench record ``seed<S>.headline.json``
beside the run folder holds the final evaluation), resumes an interrupted one with ``l2c up --resume``, and only
evaluates a run that finished training but not its final evaluation. Ctrl-C stops the run's processes cleanly (the
roles save their checkpoints) so that the next call resumes it.

The 5-seed headline (about 15 minutes per seed on 2 cores):

    MUJOCO_GL=egl .venv/bin/python bench/headline.py --seeds 0 1 2 3 4 --steps 30000 --eval-every 5000

A smoke run (checkpoints must fall on the evaluation steps, hence --checkpoint-every):

    MUJOCO_GL=egl .venv/bin/python bench/headline.py --seeds 0 --steps 1200 --eval-every 600 \\
        --checkpoint-every 600 --eval-episodes 3 --final-episodes 3 --runs-dir /tmp/hs/runs --out /tmp/hs

For a resumed seed, env steps/s is that of ``l2c up``'s last part, and network bytes per step the whole run's (its
report/summary.json carries the earlier parts' bytes, episodes and evaluations); every part's figures are under
``per_seed[i].parts``.

Times ("wall_s") are seconds of the runs' own wall clock, counted from the moment this bench started ``l2c up``
(start-up included), summed over a resumed run's parts. ``wall_s_to_90pct`` is when the run had made the env
steps of its first evaluation at >= 90%; ``wall_s_to_90pct_known`` when that evaluation's result came in.
RSS in MB is VmRSS kB / 1024.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import signal
import statistics
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.memory import MemorySampler  # noqa: E402
from critic.config import CriticConfig  # noqa: E402
from deploy.report.stats import nan_to_none, wilson_interval  # noqa: E402
from protocol.ports import free_port  # noqa: E402

L2C = ROOT / ".venv" / "bin" / "l2c"
TARGET_SUCCESS = 0.90
TARGET_STEPS_TO_90PCT = 30_000
TARGET_ZERO_MESSAGE_GAP = 0.40
TARGET_MEDIAN_WALL_S_TO_90PCT = 300.0
TARGET_RSS_MB_TOTAL = 1500.0
TARGET_RSS_MB_AGENT = 300.0
TARGET_SEEDS = 5
STOP_GRACE_S = 120.0
"""How long a stopped ``l2c up`` may take to save checkpoints and write its report before it is killed."""


def progress(text: str) -> None:
    print(f"[headline] {text}", file=sys.stderr, flush=True)


# --- processes and their memory -------------------------------------------------------------------------------


def role_of(pid: int, supervisor_pid: int) -> str:
    """The role a process of the run plays, from its command line: deploy.orchestrate.role_plan starts each role
    as ``python -m deploy.cli <command> --config <run>/roles/<role>.toml`` (so the file's stem names the role,
    e.g. agent-uav1 or sim-g1) and in_run_eval its evaluations as ``python -m deploy.cli eval ...``."""
    if pid == supervisor_pid:
        return "supervisor"
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "gone"
    if "deploy.cli" in argv:
        rest = argv[argv.index("deploy.cli") + 1:]
        if "--config" in rest and rest.index("--config") + 1 < len(rest):
            return Path(rest[rest.index("--config") + 1]).stem
        if rest:
            return rest[0]
    return "other:" + Path(argv[0]).name if argv and argv[0] else "other"


def stop_process_group(process: subprocess.Popen[bytes]) -> None:
    """Ctrl-C for ``l2c up``'s process group (it stops its roles, which save checkpoints, and writes its report),
    then SIGTERM and SIGKILL if it hangs. Its roles run in sessions of their own and die with it (PDEATHSIG)."""
    for sig, grace_s in ((signal.SIGINT, STOP_GRACE_S), (signal.SIGTERM, 30.0), (signal.SIGKILL, 30.0)):
        if process.poll() is not None:
            return
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            continue


def child_env() -> dict[str, str]:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1"}


# --- one seed ------------------------------------------------------------------------------------------------


@dataclass
class SeedPaths:
    runs_dir: Path
    seed: int

    @property
    def run(self) -> str:
        return f"seed{self.seed}"

    @property
    def folder(self) -> Path:
        return self.runs_dir / self.run

    @property
    def record(self) -> Path:
        """The bench's own record of the seed, beside (not in) the run folder: l2c up refuses a folder it did not
        make."""
        return self.runs_dir / f"{self.run}.headline.json"

    @property
    def up_log(self) -> Path:
        return self.runs_dir / f"{self.run}.up.log"

    @property
    def eval_log(self) -> Path:
        return self.runs_dir / f"{self.run}.eval.log"


def load_record(paths: SeedPaths) -> dict[str, Any]:
    if paths.record.exists():
        return json.loads(paths.record.read_text())
    return {"seed": paths.seed, "parts": [], "rss_mb_max_per_role": {}, "rss_mb_total_max": 0.0,
            "rss_mb_learning_roles_total_max": 0.0, "up_commands": [], "final_eval": None}


def save_record(paths: SeedPaths, record: dict[str, Any]) -> None:
    paths.record.write_text(json.dumps(nan_to_none(record), indent=2) + "\n")


def read_summary(folder: Path) -> dict[str, Any] | None:
    path = folder / "report" / "summary.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def training_done(folder: Path, steps: int) -> bool:
    """The roles finished a run whose budget (its config's ``steps``) is at least ``steps``. "finished" is the
    roles' word that the budget is spent; the summary's env steps are the supervisor's count of the outcomes it
    heard, which fell 251 short of 100,000 in a run resumed on a crowded machine (and so was resumed again, in vain)."""
    summary = read_summary(folder)
    if summary is None or summary.get("status") != "finished":
        return False
    try:
        budget = int(tomllib.loads((folder / "config.toml").read_text())["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        budget = int(summary.get("env_steps", 0))
    return budget >= steps


def up_command(args: argparse.Namespace, paths: SeedPaths, port: int, resume: bool) -> list[str]:
    common = ["--run", paths.run, "--runs-dir", str(paths.runs_dir), "--steps", str(args.steps), "--port", str(port),
              "--eval-every", str(args.eval_every)]
    if args.eval_episodes:
        common += ["--eval-episodes", str(args.eval_episodes)]
    if resume:  # the resumed run keeps its saved config; only what --resume may change is given
        return [str(L2C), "up", "--resume", *common]
    command = [str(L2C), "up", *common, "--train-seed", str(paths.seed)]
    if args.checkpoint_every:
        command += ["--checkpoint-every", str(args.checkpoint_every)]
    return command + shlex.split(args.up_flags)


def run_up(args: argparse.Namespace, paths: SeedPaths, record: dict[str, Any], port: int) -> int:
    """One part of the seed's run (the first, or a resumed one), its memory sampled; returns l2c up's exit code."""
    resume = (paths.folder / "config.toml").exists()
    command = up_command(args, paths, port, resume)
    record["up_commands"].append(" ".join(command))
    part: dict[str, Any] = {"start_unix": time.time(), "end_unix": None, "resume": resume, "port": port}
    record["parts"].append(part)
    save_record(paths, record)
    progress(f"seed {paths.seed}: {'resuming' if resume else 'starting'} l2c up (port {port}), log {paths.up_log}")
    with open(paths.up_log, "ab") as log:
        # A process group of its own: Ctrl-C reaches this bench, which stops l2c up in order (stop_process_group).
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=child_env(),
                                   start_new_session=True)
    sampler = MemorySampler(process.pid, lambda pid: role_of(pid, process.pid), apart=("eval",))
    sampler.start()
    try:
        code = process.wait()
    except BaseException:
        progress(f"seed {paths.seed}: stopping l2c up (its roles save their checkpoints; rerun to resume)")
        stop_process_group(process)
        raise
    finally:
        sampler.stop()
        part["end_unix"] = time.time()
        part["exit_code"] = process.poll()
        part["rss_samples"] = sampler.samples
        # Each part's summary as l2c up wrote it at the part's end (a resumed part's covers the run so far).
        summary = read_summary(paths.folder) or {}
        part["summary"] = {k: summary.get(k) for k in ("status", "env_steps", "env_steps_per_s",
                                                       "network_bytes_per_step", "raw_images_to_network_ratio")}
        for role, mb in sampler.max_per_role.items():
            record["rss_mb_max_per_role"][role] = round(max(record["rss_mb_max_per_role"].get(role, 0.0), mb), 1)
        record["rss_mb_total_max"] = round(max(record["rss_mb_total_max"], sampler.total_max), 1)
        record["rss_mb_learning_roles_total_max"] = round(
            max(record["rss_mb_learning_roles_total_max"], sampler.total_without_apart_max), 1)
        save_record(paths, record)
    return code


def final_evaluation(args: argparse.Namespace, paths: SeedPaths) -> dict[str, Any]:
    result_path = paths.runs_dir / f"{paths.run}.eval.json"
    command = [str(L2C), "eval", str(paths.folder), "--episodes", str(args.final_episodes), "--messages", "live,zero",
               "--json-out", str(result_path)]
    progress(f"seed {paths.seed}: evaluating the final checkpoints on {args.final_episodes} episodes")
    started = time.monotonic()
    result_path.unlink(missing_ok=True)
    with open(paths.eval_log, "ab") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=child_env(),
                                   start_new_session=True)
        try:
            process.wait()
        except BaseException:
            stop_process_group(process)
            raise
    if process.returncode != 0 or not result_path.exists():
        raise RuntimeError(f"seed {paths.seed}: {' '.join(command)} exited with {process.returncode} "
                           f"and wrote no {result_path} (see {paths.eval_log})")
    return {"command": " ".join(command), "wall_s": round(time.monotonic() - started, 1),
            "result": json.loads(result_path.read_text())}


def run_seed(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """Train (or resume) and evaluate one seed unless its record says it is done; returns the record."""
    paths = SeedPaths(Path(args.runs_dir), seed)
    paths.runs_dir.mkdir(parents=True, exist_ok=True)
    record = load_record(paths)
    final = record.get("final_eval")
    if final is not None and final.get("steps_budget", 0) >= args.steps:
        progress(f"seed {seed}: finished already ({paths.record}); skipped")
        return record
    for attempt in range(1, args.max_attempts + 1):
        if training_done(paths.folder, args.steps):
            break
        code = run_up(args, paths, record, free_port())  # each part's hub on a port no one holds
        if training_done(paths.folder, args.steps):
            break
        summary = read_summary(paths.folder) or {}
        progress(f"seed {seed}: l2c up exited with {code}, status {summary.get('status')!r} at "
                 f"{summary.get('env_steps')} env steps (attempt {attempt} of {args.max_attempts})")
    else:
        raise RuntimeError(f"seed {seed}: the run did not finish in {args.max_attempts} attempts (see {paths.up_log})")
    record["final_eval"] = {**final_evaluation(args, paths), "steps_budget": args.steps}
    save_record(paths, record)
    return record


# --- what a run folder says ----------------------------------------------------------------------------------


def active_seconds(parts: list[dict[str, Any]], at_unix: float) -> float:
    """Seconds of the run's own wall clock up to ``at_unix``: the time within each part (l2c up start to its exit),
    so that the gap between an interrupted part and its resumption does not count."""
    total = 0.0
    for i, part in enumerate(parts):
        start = part["start_unix"]
        # A part whose end was never written (this bench was killed) ends at the next part's start at the latest.
        end = part.get("end_unix") or (parts[i + 1]["start_unix"] if i + 1 < len(parts) else at_unix)
        total += max(0.0, min(at_unix, end) - start)
    return total


def metric_rows(folder: Path) -> Iterator[dict[str, str]]:
    path = folder / "metrics.csv"
    if not path.exists():
        return
    with open(path, newline="") as f:
        yield from csv.DictReader(f)


def eval_curve(folder: Path, parts: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The in-run evaluations from metrics.csv (source ``eval``), which every part of a resumed run appends to.
    Each point: env step, success live and zeroed, the run's seconds when it had made those env steps and when the
    evaluation's result came in."""
    evaluations: dict[int, dict[str, Any]] = {}
    reached: list[tuple[int, float]] = []  # (env steps, unix time) of every other role's rows: the run's progress
    for row in metric_rows(folder):
        step, wall = int(row["step"]), float(row["wall_time"])
        if row["source"] != "eval":
            reached.append((step, wall))
            continue
        point = evaluations.setdefault(step, {"env_step": step, "known_unix": wall})
        if row["name"] == "eval/success_rate":
            point["success_rate"] = float(row["value"])
        elif row["name"] == "eval_zero_messages/success_rate":
            point["success_rate_zero_messages"] = float(row["value"])
    reached.sort()
    curve = []
    for step in sorted(evaluations):
        point = evaluations[step]
        reached_unix = next((wall for s, wall in reached if s >= step), point["known_unix"])
        curve.append({"env_step": step, "success_rate": point.get("success_rate"),
                      "success_rate_zero_messages": point.get("success_rate_zero_messages"),
                      "wall_s": round(active_seconds(parts, reached_unix), 1),
                      "wall_s_known": round(active_seconds(parts, point.pop("known_unix")), 1)})
    return curve


def unheard_messages(folder: Path) -> dict[str, int]:
    """The run's messages that did not arrive in time (an agent stepped on zeros: ``agent/<id>/message_timeouts``)
    and the transitions the critic left out for it (``critic/unheard_skipped``), from metrics.csv. Each is a
    process's running count, which a restart begins again at 0: the total adds up its increments."""
    totals: dict[str, int] = {}
    last: dict[tuple[str, str], float] = {}
    for row in metric_rows(folder):
        name = row["name"]
        if not (name.endswith("/message_timeouts") or name == "critic/unheard_skipped"):
            continue
        value, key = float(row["value"]), (row["source"], name)
        before = last.get(key, 0.0)
        totals[name] = totals.get(name, 0) + int(value - before if value >= before else value)
        last[key] = value
    return dict(sorted(totals.items()))


def image_sizes(folder: Path) -> dict[str, Any]:
    with open(folder / "config.toml", "rb") as f:
        sim = tomllib.load(f).get("sim", {})
    return {"sim_preset": sim.get("preset"), "observation": sim.get("observation"),
            "front_hw": [sim.get("front_height"), sim.get("front_width")],
            "top_hw": [sim.get("top_height"), sim.get("top_width")]}


def mode_figures(result: dict[str, Any], mode: str) -> dict[str, Any]:
    summary = result["by_messages"][mode]
    return {"successes": int(summary["successes"]), "episodes": int(summary["episodes"]),
            "success_rate": float(summary["success_rate"]),
            "ci95": [round(summary["success_rate_ci95_low"], 4), round(summary["success_rate_ci95_high"], 4)]}


def reported_its_own(parts: list[dict[str, Any]]) -> list[bool]:
    """Per part, whether it left a report of its own: a part whose l2c up exited before writing one (it outlasted
    its stop grace) reads the part before's summary, unchanged, or none."""
    summaries = [part.get("summary") or {} for part in parts]
    return [s.get("env_steps_per_s") is not None and bool(part.get("end_unix")) and (i == 0 or s != summaries[i - 1])
            for i, (part, s) in enumerate(zip(parts, summaries, strict=True))]


def lost_report(parts: list[dict[str, Any]]) -> bool:
    """Whether a part before the last left no report of its own: the parts after it counted its env steps on (from
    episodes.csv) but not the bytes it sent, so the run's bytes per step are unknown."""
    return not all(reported_its_own(parts)[:-1])


def longest_sitting(parts: list[dict[str, Any]], summary: dict[str, Any]) -> float | None:
    """Env steps/s of the longest of a seed's sittings that reported their own (l2c up rates one sitting: a resumed
    run's last may be a few steps, whose rate says nothing of the run); the summary's if none did."""
    rated = [part for part, own in zip(parts, reported_its_own(parts), strict=True) if own]
    if not rated:
        return summary.get("env_steps_per_s")
    return max(rated, key=lambda p: p["end_unix"] - p["start_unix"])["summary"]["env_steps_per_s"]


def seed_figures(args: argparse.Namespace, record: dict[str, Any]) -> dict[str, Any]:
    paths = SeedPaths(Path(args.runs_dir), record["seed"])
    summary = read_summary(paths.folder) or {}
    curve = eval_curve(paths.folder, record["parts"])
    first_90 = next((p for p in curve if (p["success_rate"] or 0.0) >= TARGET_SUCCESS), None)
    result = record["final_eval"]["result"]
    return {
        "seed": record["seed"], "run_dir": str(paths.folder), "resumed": len(record["parts"]) > 1,
        "env_steps": summary.get("env_steps"), "env_steps_per_s": longest_sitting(record["parts"], summary),
        "network_bytes_per_step": None if lost_report(record["parts"]) else summary.get("network_bytes_per_step"),
        "raw_images_to_network_ratio": summary.get("raw_images_to_network_ratio"),
        "raw_images_to_network_ratio_at_paper_sizes": summary.get("raw_images_to_network_ratio_at_paper_sizes"),
        "restarts": summary.get("restarts"), "run_wall_s": round(active_seconds(record["parts"], time.time()), 1),
        "final_eval_env_steps": result.get("env_steps"),
        "final_live": mode_figures(result, "live"), "final_zero": mode_figures(result, "zero"),
        "first_env_steps_to_90pct": first_90["env_step"] if first_90 else None,
        "wall_s_to_90pct": first_90["wall_s"] if first_90 else None,
        "wall_s_to_90pct_known": first_90["wall_s_known"] if first_90 else None,
        "parts": [{"resume": part["resume"], "exit_code": part.get("exit_code"), **part.get("summary", {})}
                  for part in record["parts"]],
        "eval_curve": curve, "rss_mb_max_per_role": record["rss_mb_max_per_role"],
        "rss_mb_total_max": record["rss_mb_total_max"],
        "rss_mb_learning_roles_total_max": record["rss_mb_learning_roles_total_max"],
        "unheard_messages": unheard_messages(paths.folder),
        "image_sizes": image_sizes(paths.folder), "up_commands": record["up_commands"],
        "final_eval_command": record["final_eval"]["command"],
    }


def pooled(per_seed_mode: list[dict[str, Any]]) -> dict[str, Any]:
    """Every seed's final episodes of one messages mode as one binomial sample."""
    successes = sum(m["successes"] for m in per_seed_mode)
    episodes = sum(m["episodes"] for m in per_seed_mode)
    low, high = wilson_interval(successes, episodes)
    return {"successes": successes, "episodes": episodes, "success_rate": successes / episodes if episodes else None,
            "ci95": [round(low, 4), round(high, 4)]}


def target_checks(per_seed: list[dict[str, Any]], rss_total: float, rss_roles: dict[str, float]) -> list[dict]:
    """Issue 27's targets, each with the figure it is judged on."""
    # A seed that never reached 90% counts as infinitely slow in the median.
    wall_to_90 = [s["wall_s_to_90pct"] if s["wall_s_to_90pct"] is not None else math.inf for s in per_seed]
    median_wall = statistics.median(wall_to_90) if wall_to_90 else math.inf
    gaps = [s["final_live"]["success_rate"] - s["final_zero"]["success_rate"] for s in per_seed]
    agent_rss = max((mb for role, mb in rss_roles.items() if role.startswith("agent")), default=None)
    steps_to_90 = [s["first_env_steps_to_90pct"] for s in per_seed]
    return [
        {"target": f"{TARGET_SEEDS} seeds", "figure": len(per_seed), "pass": len(per_seed) >= TARGET_SEEDS},
        {"target": f"every seed >= {TARGET_SUCCESS:.0%} at the end",
         "figure": [s["final_live"]["success_rate"] for s in per_seed],
         "pass": all(s["final_live"]["success_rate"] >= TARGET_SUCCESS for s in per_seed)},
        {"target": f"every seed first >= {TARGET_SUCCESS:.0%} within {TARGET_STEPS_TO_90PCT:,} env steps",
         "figure": steps_to_90, "pass": all(s is not None and s <= TARGET_STEPS_TO_90PCT for s in steps_to_90)},
        {"target": f"messages zeroed >= {TARGET_ZERO_MESSAGE_GAP * 100:.0f} points lower (every seed)",
         "figure": [round(g, 4) for g in gaps], "pass": all(g >= TARGET_ZERO_MESSAGE_GAP for g in gaps)},
        {"target": f"median wall-clock to {TARGET_SUCCESS:.0%} <= {TARGET_MEDIAN_WALL_S_TO_90PCT:.0f} s",
         "figure": median_wall if math.isfinite(median_wall) else None,
         "pass": median_wall <= TARGET_MEDIAN_WALL_S_TO_90PCT},
        {"target": f"whole run <= {TARGET_RSS_MB_TOTAL:,.0f} MB RSS", "figure": rss_total,
         "pass": rss_total <= TARGET_RSS_MB_TOTAL},
        {"target": f"each agent process <= {TARGET_RSS_MB_AGENT:.0f} MB RSS", "figure": agent_rss,
         "pass": agent_rss is not None and agent_rss <= TARGET_RSS_MB_AGENT},
    ]


def git_commit() -> str:
    """This checkout's commit; for a tree exported without .git (``git archive``), the one its COMMIT file names."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        stamp = ROOT / "COMMIT"
        return stamp.read_text().strip() if stamp.exists() else "unknown"


CRITIC_FRAME_IDS_BYTES = 8 + 4 + 8
"""What the critic keeps per replay frame beside the buffer's arrays: its step (int64), epoch (int32) and rollout
group (int64), as bench/replay_memory.py's journal timing lays them out."""


def rss_at_full_replay(rss_roles: dict[str, float], env_steps: int) -> dict[str, Any]:
    """Each role's RSS once the critic's replay holds 10^6 transitions, estimated: only the critic's replay grows
    with transitions (an agent's image buffer is freed with its burst, and with the actors at the critic it keeps
    nothing per step), so every other role keeps its maximum of this run, and the critic adds the resident bytes
    per frame that bench/results/replay_memory.json measured on a full 10^6-transition buffer, plus its per-frame
    ids, for the frames this run did not reach."""
    measured = json.loads((ROOT / "bench" / "results" / "replay_memory.json").read_text())
    per_frame = measured["resident_bytes"] / measured["frames"] + CRITIC_FRAME_IDS_BYTES
    capacity = CriticConfig().replay_capacity  # the default's frames, ~ transitions
    estimate = {role: mb for role, mb in rss_roles.items() if role != "eval"}
    if "critic" in estimate:
        estimate["critic"] = round(estimate["critic"] + max(0, capacity - env_steps) * per_frame / 2**20, 1)
    return {"transitions": capacity, "resident_bytes_per_frame": round(per_frame, 1), "rss_mb_per_role": estimate,
            "rss_mb_total": round(sum(estimate.values()) + rss_roles.get("eval", 0.0), 1)}


def max_per_role(per_seed: list[dict[str, Any]]) -> dict[str, float]:
    """Each role's largest RSS over the seeds (each seed's ``rss_mb_max_per_role``)."""
    rss_roles: dict[str, float] = {}
    for s in per_seed:
        for role, mb in s["rss_mb_max_per_role"].items():
            rss_roles[role] = max(rss_roles.get(role, 0.0), mb)
    return rss_roles


def aggregate(args: argparse.Namespace, per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """The bench's figures from every seed's ``seed_figures``."""
    rss_roles = max_per_role(per_seed)
    rss_total = max((s["rss_mb_total_max"] for s in per_seed), default=0.0)
    bytes_per_step = [s["network_bytes_per_step"] for s in per_seed if s["network_bytes_per_step"] is not None]
    return {
        "bench": "headline", "runner": "l2c up", "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "commit": git_commit(), "up_flags": args.up_flags, "seeds": [s["seed"] for s in per_seed],
        "steps": args.steps,
        "eval_every": args.eval_every, "eval_episodes": args.final_episodes,
        "in_run_eval_episodes": args.eval_episodes or "l2c up's default",
        "final_success_rate_per_seed": [s["final_live"]["success_rate"] for s in per_seed],
        "final_success_rate_ci95_per_seed": [s["final_live"]["ci95"] for s in per_seed],
        "final_success_rate_pooled": pooled([s["final_live"] for s in per_seed]),
        "final_success_rate_zero_messages_per_seed": [s["final_zero"]["success_rate"] for s in per_seed],
        "final_success_rate_zero_messages_ci95_per_seed": [s["final_zero"]["ci95"] for s in per_seed],
        "final_success_rate_zero_messages_pooled": pooled([s["final_zero"] for s in per_seed]),
        "first_env_steps_to_90pct_per_seed": [s["first_env_steps_to_90pct"] for s in per_seed],
        "wall_s_to_90pct_per_seed": [s["wall_s_to_90pct"] for s in per_seed],
        "wall_s_to_90pct_known_per_seed": [s["wall_s_to_90pct_known"] for s in per_seed],
        "env_steps_per_s_per_seed": [s["env_steps_per_s"] for s in per_seed],
        "unheard_messages_per_seed": [sum(s["unheard_messages"].values()) for s in per_seed],
        "rss_mb_total_max": rss_total,
        "rss_mb_learning_roles_total_max": max((s["rss_mb_learning_roles_total_max"] for s in per_seed), default=0.0),
        "rss_mb_max_per_role": dict(sorted(rss_roles.items())),
        "rss_at_full_replay_estimate": rss_at_full_replay(rss_roles, args.steps),
        "network_bytes_per_step": statistics.median(bytes_per_step) if bytes_per_step else None,
        "network_bytes_per_step_per_seed": [s["network_bytes_per_step"] for s in per_seed],
        "raw_images_to_network_ratio_per_seed": [s["raw_images_to_network_ratio"] for s in per_seed],
        "raw_images_to_network_ratio_at_paper_sizes_per_seed": [s["raw_images_to_network_ratio_at_paper_sizes"]
                                                                for s in per_seed],
        "image_sizes": per_seed[0]["image_sizes"] if per_seed else None,
        "targets": target_checks(per_seed, rss_total, rss_roles),
        "per_seed": per_seed,
    }


# --- output --------------------------------------------------------------------------------------------------


def fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "never"
    if isinstance(value, list):
        return "[" + ", ".join(fmt(v, spec) for v in value) + "]"
    return format(value, spec)


def curve_points(curve: list[dict[str, Any]], wall: bool = True) -> str:
    """In-run evaluations as ``5,000: 0.20 / 0.05 (209 s), ...`` (success live / zeroed at env steps)."""
    return ", ".join(f"{p['env_step']:,}: {fmt(p['success_rate'], '.2f')} / "
                     f"{fmt(p['success_rate_zero_messages'], '.2f')}" + (f" ({p['wall_s']:.0f} s)" if wall else "")
                     for p in curve) or "none"


def markdown(result: dict[str, Any]) -> str:
    sizes = result["image_sizes"] or {}
    variant = f" with `{result['up_flags']}`" if result.get("up_flags") else ""
    lines = [
        f"# Headline: `l2c up` from the cameras, preset `default`{variant}, on "
        f"{len(result['seeds'])} seed(s)", "",
        f"Commit `{result['commit']}`, runner `{result['runner']}`, {result['steps']:,} env steps per seed, "
        f"in-run evaluations every {result['eval_every']:,} env steps ({result['in_run_eval_episodes']} episodes), "
        f"final evaluation on {result['eval_episodes']} fixed episodes with the messages live and zeroed. "
        f"Images: front {sizes.get('front_hw')}, top {sizes.get('top_hw')} (sim preset `{sizes.get('sim_preset')}`).",
        "", "```", result["command"], "```", "",
        "| seed | final success [Wilson 95%] | messages zeroed | first >= 90% at | wall s to 90% (known) "
        "| env steps/s | network B/step | RSS total max MB | unheard messages |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in result["per_seed"]:
        live, zero = s["final_live"], s["final_zero"]
        lines.append(
            f"| {s['seed']} | {live['success_rate']:.2f} [{live['ci95'][0]:.3f}-{live['ci95'][1]:.3f}] "
            f"| {zero['success_rate']:.2f} [{zero['ci95'][0]:.3f}-{zero['ci95'][1]:.3f}] "
            f"| {fmt(s['first_env_steps_to_90pct'], ',')} | {fmt(s['wall_s_to_90pct'])} "
            f"({fmt(s['wall_s_to_90pct_known'])}) | {fmt(s['env_steps_per_s'])} | {fmt(s['network_bytes_per_step'])} "
            f"| {s['rss_mb_total_max']:,.0f} | {sum(s['unheard_messages'].values())} |")
    if any(s["resumed"] for s in result["per_seed"]):
        lines += ["", "A resumed seed's env steps/s are its longest sitting's (l2c up rates one sitting; a sitting of "
                  "a few steps gives a rate that says nothing of the run), its network B/step its last sitting's (none "
                  "where a sitting left no report: the bytes it sent were not carried on)."]
    live, zero = result["final_success_rate_pooled"], result["final_success_rate_zero_messages_pooled"]
    lines += ["", f"Pooled: {live['successes']}/{live['episodes']} live, Wilson {live['ci95'][0]:.3f}-"
              f"{live['ci95'][1]:.3f}; {zero['successes']}/{zero['episodes']} messages zeroed, Wilson "
              f"{zero['ci95'][0]:.3f}-{zero['ci95'][1]:.3f}.", "",
              "In-run evaluations (success live / zeroed at env steps, wall s):", ""]
    for s in result["per_seed"]:
        lines.append(f"- seed {s['seed']}{' (resumed)' if s['resumed'] else ''}: {curve_points(s['eval_curve'])}")
    lines += ["", "RSS max per role (MB, VmRSS sampled every second): "
              + ", ".join(f"{role} {mb:,.0f}" for role, mb in result["rss_mb_max_per_role"].items())
              + f"; all processes together {result['rss_mb_total_max']:,.0f} (without the in-run evaluation "
              f"{result['rss_mb_learning_roles_total_max']:,.0f}).", "",
              "At 10^6 transitions in the critic's replay (an estimate: only the critic grows with transitions; it "
              f"adds {result['rss_at_full_replay_estimate']['resident_bytes_per_frame']:.0f} B per frame, "
              "`replay_memory.json`): " + ", ".join(
                  f"{role} {mb:,.0f}" for role, mb in result["rss_at_full_replay_estimate"]["rss_mb_per_role"].items())
              + f"; with an in-run evaluation {result['rss_at_full_replay_estimate']['rss_mb_total']:,.0f} MB in all.",
              "",
              "| target (issue 27) | figure | pass |", "|---|---|---|"]
    for t in result["targets"]:
        lines.append(f"| {t['target']} | {fmt(t['figure'])} | {'yes' if t['pass'] else 'no'} |")
    return "\n".join(lines) + "\n"


def one_line(result: dict[str, Any]) -> dict[str, Any]:
    keys = ("bench", "runner", "commit", "seeds", "eval_episodes", "final_success_rate_per_seed",
            "final_success_rate_zero_messages_per_seed", "first_env_steps_to_90pct_per_seed",
            "wall_s_to_90pct_per_seed", "env_steps_per_s_per_seed", "rss_mb_total_max", "rss_mb_max_per_role",
            "network_bytes_per_step", "unheard_messages_per_seed")
    line = {k: result[k] for k in keys}
    line["targets_passed"] = sum(t["pass"] for t in result["targets"])
    line["targets_total"] = len(result["targets"])
    return line


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=30_000, help="env steps of each run (l2c up --steps)")
    parser.add_argument("--eval-every", type=int, default=5_000, help="in-run evaluations (l2c up --eval-every)")
    parser.add_argument("--eval-episodes", type=int, default=0,
                        help="episodes of each in-run evaluation (l2c up --eval-episodes; 0: its default)")
    parser.add_argument("--checkpoint-every", type=int, default=0,
                        help="l2c up --checkpoint-every (0: its default); in-run evaluations happen at checkpoints, "
                             "so it must divide --eval-every")
    parser.add_argument("--final-episodes", type=int, default=100,
                        help="episodes of the evaluation after each run (l2c eval --episodes)")
    parser.add_argument("--runs-dir", default="runs/headline", help="one run folder per seed: <runs-dir>/seed<S>")
    parser.add_argument("--max-attempts", type=int, default=3,
                        help="l2c up parts per seed before giving up (a failed part is resumed)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results"), help="folder of headline.json|md")
    parser.add_argument("--up-flags", default="",
                        help="more l2c up flags for a variant of the default, one string (e.g. "
                             "'--train-message-dropout 0.3'); given to each seed's first part, which its run "
                             "folder's config keeps for a resumed one. The headline itself is the default's: none")
    args = parser.parse_args()
    if args.up_flags and Path(args.out).resolve() == (ROOT / "bench" / "results").resolve():
        parser.error("--up-flags makes a variant, not the headline: give it its own --out (and --runs-dir)")
    if args.eval_every <= 0 or args.steps < args.eval_every:
        parser.error("need 0 < --eval-every <= --steps: the curve and the targets come from in-run evaluations")
    return args


def main() -> int:
    args = parse_args()
    if not L2C.exists():
        progress(f"{L2C} is missing: run ./test.sh or ./run.sh once to make .venv")
        return 2
    # SIGTERM as Ctrl-C: the run's processes are stopped in order either way.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    per_seed = []
    try:
        for seed in args.seeds:
            started = time.monotonic()
            per_seed.append(s := seed_figures(args, run_seed(args, seed)))
            progress(f"seed {seed}: {s['env_steps']} env steps ({s['env_steps_per_s']}/s), final "
                     f"{s['final_live']['success_rate']:.2f} live / {s['final_zero']['success_rate']:.2f} zeroed on "
                     f"{s['final_live']['episodes']} episodes, first >= 90%: {fmt(s['first_env_steps_to_90pct'])} "
                     f"env steps, {fmt(s['wall_s_to_90pct'])} s; RSS max {s['rss_mb_total_max']:,.0f} MB; "
                     f"{time.monotonic() - started:.0f} s in this call")
    except KeyboardInterrupt:
        progress("interrupted; run the same command again to resume")
        return 130
    result = aggregate(args, per_seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "headline.json").write_text(json.dumps(nan_to_none(result), indent=2) + "\n")
    (out / "headline.md").write_text(markdown(result))
    progress(f"wrote {out / 'headline.json'} and {out / 'headline.md'}")
    print(json.dumps(nan_to_none(one_line(result))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
