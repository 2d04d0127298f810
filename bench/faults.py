"""Faults without loss: a learning ``l2c up`` run while its roles are SIGKILLed and SIGSTOPped.

Starts ``l2c up`` with a step budget, then, at random moments, SIGKILLs each role in turn
(several rounds) and SIGSTOPs one role for ``--stop-s`` seconds. It follows the critic's
progress on the bus and reports:

- budget_reached: the run stored its ``--steps`` transitions and finished;
- transitions_lost: transitions the critic had counted before a kill that its restart did
  not keep (its count before the kill minus the lowest it reports after; the critic journals
  every step it stores, so a kill should cost at most the step in flight);
- max_recovery_s: after each fault (after a pause: after SIGCONT), the time until the run again
  stored transitions at the speed it had before the fault (``--recovered-fraction`` of it over
  ``--window-s``, from progress heard after the fault only);
- the replay audit, from the replay the critic left on disk: replay_gaps (a stored transition whose
  next frame is not the next step id), replay_duplicates (two frames of one step id) and
  unexecuted_actions (stored transitions into a step whose outcome, heard by this bench on the
  bus, says the simulator ran its fallback instead of the agents' commands).

``--repeat N`` makes N such runs one after the other (other fault moments each), written together. Each run
prints its figures as a JSON line; the last line is one JSON object over all runs (its ``--out`` .json also
holds each run's faults). Results: ``bench/results/faults.{md,json}``.

    python bench/faults.py --steps 3000 --kill-rounds 2 --stop-s 40      # ground truth, lockstep
    python bench/faults.py --observation camera --no-lockstep
    python bench/faults.py --repeat 3 --steps 6000 --kill-rounds 1 --stop-s 40 --up-flags --preset default
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import CriticProgress, OutcomeMessage  # noqa: E402

ROLES = ("sim", "critic", "agent-uav1", "agent-uav2")


def pid_of(folder: Path, role: str) -> int | None:
    needle = str(folder / "roles" / f"{role}.toml").encode()
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if needle in (proc / "cmdline").read_bytes().split(b"\0"):
                    return int(proc.name)
            except OSError:
                continue
    return None


class Progress:
    """The critic's stored transitions over time, from its progress messages."""

    def __init__(self, session, run: str) -> None:
        self.inbox = Inbox(session, keys.data_key(run, keys.CRITIC_PROGRESS, "main"), CriticProgress,
                           BadInputLog("bench"), run)
        # The simulator's own word on which steps ran its fallback (hover) instead of the agents' commands.
        self.outcomes = Inbox(session, keys.data_key(run, keys.OUTCOME, keys.ENV_ID), OutcomeMessage,
                              BadInputLog("bench"), run, maxsize=1_000_000, per_key=1_000_000)
        self.samples: list[tuple[float, int]] = []
        # Step ids only: the critic numbers epochs its own way, and a step id the simulator repeats after a
        # restart can only make this audit stricter.
        self.fallback_steps: set[int] = set()
        """Steps whose outcome said the transition into them was not the agents' commands."""
        self.outcomes_seen: set[tuple[int, int]] = set()

    def poll(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            got = self.inbox.get(timeout=max(0.0, min(0.5, end - time.monotonic())))
            if got is not None:
                self.samples.append((time.monotonic(), got.message.transitions))
            for received in self.outcomes.drain():
                outcome = received.message
                self.outcomes_seen.add((outcome.epoch, outcome.step))
                if outcome.commands_missing and not outcome.episode_start:
                    self.fallback_steps.add(outcome.step)

    @property
    def transitions(self) -> int:
        return self.samples[-1][1] if self.samples else 0

    def rate(self, start: float, end: float) -> float:
        inside = [(t, n) for t, n in self.samples if start <= t <= end]
        if len(inside) < 2:
            return 0.0
        return (inside[-1][1] - inside[0][1]) / max(inside[-1][0] - inside[0][0], 1e-9)


IN_FLIGHT_S = 0.3
"""Progress heard this soon after a fault was sent before it (queued on the way): not a sign of recovery."""


def lost_at(samples: list[tuple[float, int]], at: float, count: int) -> int:
    """Transitions a critic killed at ``at`` with ``count`` stored did not keep: ``count`` minus the lowest count
    it reports after, up to when it is past ``count`` again (a restarted critic reports its checkpoint's count,
    possibly after other faults)."""
    lowest = count
    for t, n in samples:
        if t > at + IN_FLIGHT_S:
            if n > count:
                break
            lowest = min(lowest, n)
    return count - lowest


def wall_clock(monotonic: float) -> str:
    """A ``time.monotonic()`` moment as the roles' logs write their times."""
    moment = datetime.datetime.now() - datetime.timedelta(seconds=time.monotonic() - monotonic)
    return moment.isoformat(sep=" ", timespec="milliseconds")


def audit(folder: Path, fallback_steps: set[int]) -> dict[str, int]:
    from critic.replay_journal import read_replay_folder

    replay, _ = read_replay_folder(folder / "checkpoints" / "critic.replay")
    steps, epochs, valid = replay["frame_step"], replay["frame_epoch"], replay["valid"]
    written = steps >= 0
    k = np.flatnonzero(valid)  # stored transitions: frame k to its o', frame next[k]
    nxt = replay["next"][k]
    gaps = int(((steps[nxt] != steps[k] + 1) | (epochs[nxt] != epochs[k])).sum())
    pairs = list(zip(epochs[written].tolist(), steps[written].tolist(), strict=True))
    # A stored transition into a step whose outcome said the fallback ran: an action that did not happen.
    unexecuted = sum(int(t) in fallback_steps for t in steps[nxt])
    return {"replay_gaps": gaps, "replay_duplicates": len(pairs) - len(set(pairs)),
            "replay_transitions": int(valid.sum()), "unexecuted_actions": unexecuted}


def critic_counter(folder: Path, name: str) -> int:
    """The last value of a critic metric in metrics.csv."""
    value = 0
    path = folder / "metrics.csv"
    if path.exists():
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) >= 4 and parts[2] == f"critic/{name}":
                value = int(float(parts[3]))
    return value


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--observation", default="ground_truth", choices=["ground_truth", "camera"])
    parser.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--kill-rounds", type=int, default=2)
    parser.add_argument("--stop-s", type=float, default=40.0)
    parser.add_argument("--timeout-s", type=float, default=10.0)
    parser.add_argument("--checkpoint-every", type=int, default=200)
    parser.add_argument("--window-s", type=float, default=5.0)
    parser.add_argument("--recovered-fraction", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs, one after the other (seeds --seed, --seed + 1, ...), in one JSON and md")
    parser.add_argument("--max-wall-s", type=float, default=1800.0)
    parser.add_argument("--up-flags", nargs=argparse.REMAINDER, default=[],
                        help="more l2c up flags, last on the command line (e.g. --train-actors-learn-at critic "
                             "--train-actor-sync-every 500)")
    parser.add_argument("--runs-dir", default=str(ROOT / "runs" / "bench-faults"))
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "faults"))
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    return args


def run_once(args: argparse.Namespace, seed: int) -> dict:
    """One ``l2c up`` run with its faults; its figures."""
    rng = random.Random(seed)
    run = f"faults-{int(time.time())}"
    folder = Path(args.runs_dir) / run
    port = free_port()
    command = [sys.executable, "-m", "deploy.cli", "up", "--preset", "paper_td3",
               "--run", run, "--runs-dir", args.runs_dir, "--port",
               str(port), "--steps", str(args.steps), "--sim-observation", args.observation,
               "--checkpoint-every", str(args.checkpoint_every), "--timeout-s", str(args.timeout_s),
               "--max-restarts", str(4 * args.kill_rounds + 2), "--eval-every", "0",
               "--train-learning-starts", "200", "--lockstep" if args.lockstep else "--no-lockstep", *args.up_flags]
    started = time.monotonic()
    up = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                          env={**os.environ, "MUJOCO_GL": "egl"})
    faults: list[dict] = []
    critic_kills: list[tuple[float, int]] = []  # (when, stored transitions then): for transitions_lost
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        progress = Progress(session, run)
        while progress.transitions < 250 and up.poll() is None:  # past learning_starts: updates running
            progress.poll(1.0)
        plan = [("kill", role) for _ in range(args.kill_rounds) for role in ROLES] + [("stop", "agent-uav2")]
        for kind, role in plan:
            if up.poll() is not None or progress.transitions >= args.steps * 0.9:
                break
            progress.poll(rng.uniform(3.0, 10.0))
            before_rate = progress.rate(time.monotonic() - args.window_s * 2, time.monotonic())
            pid = pid_of(folder, role)
            if pid is None:
                continue
            at, count = time.monotonic(), progress.transitions
            if kind == "kill":
                os.kill(pid, signal.SIGKILL)
            else:
                os.kill(pid, signal.SIGSTOP)
                progress.poll(args.stop_s)
                os.kill(pid, signal.SIGCONT)
            recovered = None
            resumed = at + (args.stop_s if kind == "stop" else 0.0) + IN_FLIGHT_S  # what came before is stale
            while up.poll() is None and time.monotonic() - at < 300:
                progress.poll(1.0)
                now = time.monotonic()
                if now - resumed >= 1.0 and progress.rate(max(resumed, now - args.window_s), now) \
                        >= args.recovered_fraction * max(before_rate, 1e-9):
                    recovered = now - at - (args.stop_s if kind == "stop" else 0.0)
                    break
            faults.append({"fault": kind, "role": role, "at_transitions": count, "rate_before": round(before_rate, 1),
                           "recovery_s": None if recovered is None else round(recovered, 1),
                           "at": wall_clock(at)})  # to find the fault in the roles' logs
            if role == "critic":
                critic_kills.append((at, count))
            print(json.dumps(faults[-1]), flush=True)
        while up.poll() is None and time.monotonic() - started < args.max_wall_s:
            progress.poll(2.0)
    lost = sum(lost_at(progress.samples, at, count) for at, count in critic_kills)
    if up.poll() is None:
        up.send_signal(signal.SIGTERM)
    stdout, _ = up.communicate(timeout=300)
    summary = next((json.loads(line) for line in reversed(stdout.splitlines()) if line.startswith('{"bench": "up"')),
                   {})
    return {"seed": seed, "observation": args.observation, "lockstep": args.lockstep, "steps": args.steps,
            "budget_reached": summary.get("status") == "finished", "transitions_lost": lost,
            "max_recovery_s": max((f["recovery_s"] or float("inf") for f in faults), default=0.0),
            **audit(folder, progress.fallback_steps),
            "fallback_steps_seen": len(progress.fallback_steps), "outcomes_seen": len(progress.outcomes_seen),
            "unexecuted_skipped": critic_counter(folder, "unexecuted_skipped"),
            "unheard_skipped": critic_counter(folder, "unheard_skipped"),
            "wall_s": round(time.monotonic() - started, 1), "run_dir": str(folder), "faults": faults}


def summary_line(run: dict) -> str:
    return (f"budget reached {run['budget_reached']}, transitions lost {run['transitions_lost']}, replay gaps "
            f"{run['replay_gaps']}, duplicates {run['replay_duplicates']}, unexecuted actions stored "
            f"{run['unexecuted_actions']} (the simulator's fallback ran at {run['fallback_steps_seen']} of the "
            f"{run['outcomes_seen']} steps it reported; the critic skipped {run['unexecuted_skipped']}), "
            f"max recovery {run['max_recovery_s']} s, {run['wall_s']} s")


def main() -> int:
    args = parse_args()
    runs = []
    for k in range(args.repeat):
        runs.append(run_once(args, args.seed + k))
        print(json.dumps({k: v for k, v in runs[-1].items() if k != "faults"}), flush=True)
    result = {"bench": "faults", "command": " ".join(sys.argv), "runs_count": len(runs),
              "max_recovery_s": max(r["max_recovery_s"] for r in runs),
              "max_recovery_s_per_run": [r["max_recovery_s"] for r in runs],
              "transitions_lost": sum(r["transitions_lost"] for r in runs),
              **{k: sum(r[k] for r in runs) for k in ("replay_gaps", "replay_duplicates", "unexecuted_actions")},
              "budget_reached": all(r["budget_reached"] for r in runs), "runs": runs}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    sections = []
    for k, run in enumerate(runs, 1):
        rows = "\n".join(f"| {f['fault']} | {f['role']} | {f['at_transitions']} | {f['recovery_s']} |"
                         for f in run["faults"])
        sections.append(f"## Run {k} (seed {run['seed']})\n\n| fault | role | at transitions | recovery s |\n"
                        f"|---|---|---|---|\n{rows}\n\n{summary_line(run)}\n")
    out.with_suffix(".md").write_text(
        f"# Faults without loss\n\n`{result['command']}`\n\nmax recovery per run "
        f"{result['max_recovery_s_per_run']} s, transitions lost {result['transitions_lost']}, budget reached "
        f"{result['budget_reached']}\n\n" + "\n".join(sections))
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
