"""Env steps/s while learning: every role its own process over Zenoh vs the one-process trainer, on both tasks.

Same configuration, same run, same cores. For each task (the ground-truth stand-in, where the bus's hops
dominate, and the camera task): first the serial trainer, with torch using every core this process may run
on and with one thread (the faster is the baseline), then ``l2c up`` (simulator, one process per agent,
critic; deterministic lockstep, so both do exactly the same work), its roles likewise with as many torch
threads as cores and with one, and with ``--critic-threads N`` every role at one but the critic at N (the
fastest is its figure). Each is timed from 50 env steps after
learning starts to the end, updates on throughout. The distributed rate is read off the critic's progress
messages; the CPU each process of the distributed run used per env step is read from /proc over the same
span (the supervisor's share is the figure to watch).

    .venv/bin/python bench/bus_overhead.py --out bench/results

With ``--repeats R`` each task runs R serial-then-distributed pairs back to back and reports the median of the
pairs' ratios: this machine's speed drifts by up to 2x between runs minutes apart, so a ratio is only fair
between neighbours.

``--learn-preset NAME`` (default: the commands' default, ``default``) runs both sides with preset NAME's learning
settings and its own update traffic settings; ``--actors-learn-at``, ``--actor-sync-every`` and
``--update-wire-dtype`` override those for both.

Target (issue 27): distributed / serial >= 1.0 on the ground-truth task, since the roles run in parallel. Ends with
one line of JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from deploy.build import presets  # noqa: E402
from deploy.serial.config import SerialConfig, serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import CriticProgress  # noqa: E402

TASKS = ("ground_truth", "camera")
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cores_available() -> int:
    """The cores this process may run on (its affinity set), which the distributed run's processes share too."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a live process (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S


def role_processes(up_pid: int) -> dict[str, int]:
    """``l2c up``'s process ("supervisor") and its children, by role (the name after ``deploy.cli``)."""
    found = {"supervisor": up_pid}
    children = Path(f"/proc/{up_pid}/task/{up_pid}/children")
    for pid in (int(p) for p in children.read_text().split()) if children.exists() else ():
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        config = next((a.decode() for a in argv if a.endswith(b".toml")), str(pid))
        found[Path(config).stem] = pid  # roles/<name>.toml: sim, critic, agent-uav1, ...
    return found


def serial_rate(config: SerialConfig, start: int, max_s: float) -> float:
    """Steps/s of the serial trainer from env step ``start`` to ``config.total_steps``, or to where it is after
    ``max_s`` seconds of that span (a thread count that stalls on a busy machine must not stall the bench).

    The loop is ``SerialTrainer.train``'s, minus evaluation, logging and checkpoints."""
    with SerialTrainer(config) as trainer:
        began = None
        while trainer.env_step < config.total_steps:
            trainer.collect_step()
            step = trainer.env_step
            if step == start:
                began = time.perf_counter()
            trainer.learn_step(step)
            if began is not None and step > start and time.perf_counter() - began > max_s:
                break
        return (trainer.env_step - start) / (time.perf_counter() - began)


def distributed_rate(observation: str, preset: str, steps: int, learning_starts: int, runs: Path, start: int,
                     threads: int = 1, extra: list[str] | None = None, critic_threads: int = 0,
                     learn_preset: str = "default") -> tuple[float, dict[str, float], dict]:
    """Env steps/s of ``l2c up`` (every role with ``threads`` torch threads) between env steps ``start`` and
    ``steps``, the CPU ms per env step of each of its processes over that span, and its end-of-run summary."""
    port = free_port()
    command = [sys.executable, "-m", "deploy.cli", "up", "--preset", learn_preset,
               "--run", "overhead", "--runs-dir", str(runs), "--port",
               str(port), "--steps", str(steps), "--train-learning-starts", str(learning_starts),
               "--sim-preset", preset, "--sim-observation", observation, "--status-every-s", "10",
               "--checkpoint-every", "0", "--eval-every", "0",  # as the serial loop: no evaluation, no checkpoints
               "--train-torch-threads", str(threads), "--critic-torch-threads", str(critic_threads), *(extra or [])]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    # The span runs from the first progress at or past ``start`` to the one at ``steps``: a critic that batches its
    # reports (free-running, or with the actors at the critic) does not report every transition count.
    marks: list[tuple[int, float, dict[str, float | None]]] = []  # (transitions, time, CPU s per process)
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        progress = Inbox(session, keys.data_key("overhead", keys.CRITIC_PROGRESS, "main"), CriticProgress,
                         BadInputLog("bench"), "overhead")
        while not marks or marks[-1][0] < steps:
            got = progress.get(timeout=300)
            if got is None:
                raise RuntimeError("the distributed run stalled")
            transitions = got.message.transitions
            if transitions >= steps or (not marks and transitions >= start):
                marks.append((transitions, time.perf_counter(),
                              {name: cpu_seconds(pid) for name, pid in role_processes(process.pid).items()}))
    stdout, _ = process.communicate(timeout=300)
    summary = json.loads([line for line in stdout.splitlines() if line.startswith('{"bench": "up"')][-1])
    (first_n, first_t, first), (last_n, last_t, last) = marks[0], marks[-1]
    cpu_ms = {name: round(1000 * (last[name] - first[name]) / (last_n - first_n), 3)
              for name in sorted(last) if last[name] is not None and first.get(name) is not None}
    return (last_n - first_n) / (last_t - first_t), cpu_ms, summary


WIRE_SETTINGS = ("actors_learn_at", "actor_sync_every", "update_wire_dtype")
"""The update traffic settings a flag of this bench may set for both sides; unset, the preset's own."""


def wire_settings(args: argparse.Namespace) -> dict[str, str | int]:
    """The update traffic settings given by flag (the serial trainer and ``l2c up`` get the same values)."""
    return {name: getattr(args, name) for name in WIRE_SETTINGS if getattr(args, name) is not None}


def wire_flags(args: argparse.Namespace) -> list[str]:
    """``wire_settings`` as ``l2c up`` flags."""
    return [flag for name, value in wire_settings(args).items()
            for flag in (f"--train-{name.replace('_', '-')}", str(value))]


def measure_once(observation: str, args: argparse.Namespace, threads_to_time: list[int], tmp: Path,
                 repeat: int) -> dict:
    """One serial-then-distributed pair: each timed at every thread count, the best of each compared."""
    steps, learning_starts = getattr(args, f"{observation}_steps"), getattr(args, f"{observation}_learning_starts")
    start = learning_starts + 50  # past the first updates' warm-up
    env = {"preset": args.preset, "observation": observation}
    # The one process may use every core the distributed run shares: torch's threads = cores. Small networks
    # may not gain from a second thread (or lose, on a busy machine), so one thread is timed too, and the
    # baseline is the faster of the two: the best this process does on these cores.
    by_threads: dict[int, float] = {}
    for threads in threads_to_time:
        config = serial_preset(args.learn_preset, env_kwargs=json.dumps(env), total_steps=steps,
                               learning_starts=learning_starts, eval_every=0, checkpoint_every=0, progress=False,
                               torch_threads=threads, run_dir=str(tmp / f"serial-{observation}-{threads}-{repeat}"),
                               **wire_settings(args))
        by_threads[threads] = serial_rate(config, start, args.serial_max_s)
        print(f"{observation} #{repeat}: serial      {by_threads[threads]:.2f} env steps/s (from step {start}, "
              f"learning, {threads} torch threads)", flush=True)
    best_threads = max(by_threads, key=by_threads.__getitem__)
    serial = by_threads[best_threads]
    # The same choice for the roles: in lockstep they mostly run one at a time (each waits on the others within a
    # step), so a role may use a second core while the rest wait.
    # Keyed "<roles' threads>" or, with --critic-threads, "1+<critic's threads>": every role at 1, the critic at more.
    runs: dict[str, tuple[float, dict[str, float], dict]] = {}
    variants = [(t, 0) for t in threads_to_time]
    variants += [(1, args.critic_threads)] if args.critic_threads > 1 else []
    for threads, critic_threads in variants:
        label = f"1+{critic_threads}" if critic_threads else str(threads)
        runs[label] = distributed_rate(observation, args.preset, steps, learning_starts,
                                       tmp / f"up-{observation}-{label}-{repeat}", start, threads, wire_flags(args),
                                       critic_threads, args.learn_preset)
        print(f"{observation} #{repeat}: distributed {runs[label][0]:.2f} env steps/s (4 roles over loopback Zenoh, "
              f"lockstep, torch threads {label} each); CPU ms per env step {runs[label][1]}", flush=True)
    role_threads = max(runs, key=lambda t: runs[t][0])
    distributed, cpu_ms, summary = runs[role_threads]
    ratio = distributed / serial
    print(f"{observation} #{repeat}: ratio {ratio:.3f} (best distributed / best serial)", flush=True)
    return {"steps": steps, "learning_starts": learning_starts, "timed_from_step": start,
            "serial_env_steps_per_s_by_torch_threads": {str(t): round(r, 3) for t, r in by_threads.items()},
            "serial_torch_threads": best_threads, "serial_env_steps_per_s": round(serial, 3),
            "distributed_env_steps_per_s_by_torch_threads": {str(t): round(r[0], 3) for t, r in runs.items()},
            "distributed_torch_threads": role_threads, "distributed_env_steps_per_s": round(distributed, 3),
            "ratio_distributed_to_serial": round(ratio, 3), "cpu_ms_per_env_step": cpu_ms,
            "network_bytes_per_env_step": summary["network_bytes_per_step"]}


def measure_task(observation: str, args: argparse.Namespace, cores: int, tmp: Path) -> dict:
    """``--repeats`` interleaved pairs, since this machine's speed drifts between runs minutes apart: each pair's
    ratio compares two runs made back to back, and the task's figure is the median of the pairs' ratios. The other
    figures are those of the pair whose ratio is nearest that median (with an odd ``--repeats``, the median's own)."""
    threads_to_time = args.torch_threads or sorted({1, cores}, reverse=True)
    pairs = [measure_once(observation, args, threads_to_time, tmp, repeat) for repeat in range(args.repeats)]
    ratios = [pair["ratio_distributed_to_serial"] for pair in pairs]
    median = float(statistics.median(ratios))
    print(f"{observation}: ratios {ratios}, median {median:.3f}", flush=True)
    median_pair = min(pairs, key=lambda pair: abs(pair["ratio_distributed_to_serial"] - median))
    return {**median_pair, "ratio_distributed_to_serial": round(median, 3),
            "ratio_distributed_to_serial_per_pair": ratios,
            "serial_env_steps_per_s_per_pair": [pair["serial_env_steps_per_s"] for pair in pairs],
            "distributed_env_steps_per_s_per_pair": [pair["distributed_env_steps_per_s"] for pair in pairs],
            "pairs": pairs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS,
                        help="ground_truth (no rendering, no encoder: the bus's share is largest) and/or camera")
    parser.add_argument("--ground-truth-steps", type=int, default=2000, help="env steps per run, ground-truth task")
    parser.add_argument("--ground-truth-learning-starts", type=int, default=500,
                        help="random steps before updates begin, ground-truth task")
    parser.add_argument("--camera-steps", type=int, default=500, help="env steps per run, camera task")
    parser.add_argument("--camera-learning-starts", type=int, default=200,
                        help="random steps before updates begin, camera task")
    parser.add_argument("--serial-max-s", type=float, default=150.0,
                        help="time each serial run for at most this many seconds after its timing starts")
    parser.add_argument("--preset", default="default", choices=["default", "paper"], help="camera sizes")
    parser.add_argument("--learn-preset", default="default", choices=presets.names(),
                        help="learning preset of both sides (l2c up --preset; the serial trainer the same), with its "
                             "own update traffic settings unless the three flags below are given")
    parser.add_argument("--actors-learn-at", default=None, choices=["agents", "critic"],
                        help="LearnConfig.actors_learn_at, for both: agents (update rounds over the bus) or critic "
                             "(default: the preset's)")
    parser.add_argument("--actor-sync-every", type=int, default=None,
                        help="LearnConfig.actor_sync_every (with the actors at the critic; default: the preset's)")
    parser.add_argument("--update-wire-dtype", default=None, choices=["float32", "float16"],
                        help="LearnConfig.update_wire_dtype, for both (default: the preset's)")
    parser.add_argument("--critic-threads", type=int, default=0,
                        help="also time the distributed run with every role at 1 torch thread but the critic at this "
                             "many (l2c up --critic-torch-threads; 0: not)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="serial-then-distributed pairs per task, run back to back; the figure is the median of "
                             "the pairs' ratios")
    parser.add_argument("--torch-threads", type=int, nargs="+", default=None,
                        help="torch thread counts to time each side at (default: the cores available, and 1)")
    parser.add_argument("--out", type=Path, default=None, help="write <out>/<--name>.json")
    parser.add_argument("--name", default="bus_overhead", help="file name of the JSON under --out")
    args = parser.parse_args()
    cores = cores_available()
    with tempfile.TemporaryDirectory() as tmp:
        tasks = {task: measure_task(task, args, cores, Path(tmp)) for task in args.tasks}
    learning = serial_preset(args.learn_preset, **wire_settings(args)).train
    figures = {"bench": "bus_overhead", "preset": args.preset, "learn_preset": args.learn_preset, "cores": cores,
               "load_average_1min": round(os.getloadavg()[0], 2),
               "target_ratio_ground_truth": 1.0, "actors_learn_at": learning.actors_learn_at,
               "actor_sync_every": learning.actor_sync_every, "update_wire_dtype": learning.update_wire_dtype,
               "wire_from_preset": not wire_settings(args),
               "repeats": args.repeats,
               "command": " ".join(["python", "bench/bus_overhead.py", *sys.argv[1:]]), "tasks": tasks}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{args.name}.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
