"""Env steps/s while learning: every role its own process over Zenoh vs the one-process trainer.

Same configuration, same run: first the serial trainer, then ``l2c up`` (simulator,
one process per agent, critic; deterministic lockstep, so both do exactly the same
work), each timed from env step ``--learning-starts`` to ``--steps`` (updates on
throughout). The distributed rate is read off the critic's progress messages.

    .venv/bin/python bench/bus_overhead.py --steps 700 --learning-starts 200

Target: distributed / serial >= 0.8.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from deploy.run_config import TrainConfig  # noqa: E402
from deploy.serial_trainer import SerialTrainer  # noqa: E402
from deploy.smoke_command import free_port  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session  # noqa: E402
from protocol.schemas import CriticProgress  # noqa: E402


def serial_rate(config: TrainConfig, start: int) -> float:
    """Steps/s of the serial trainer between env steps ``start`` and ``config.total_steps``.

    The loop is ``SerialTrainer.train``'s, minus evaluation, logging and checkpoints."""
    trainer = SerialTrainer(config)
    began = None
    while trainer.env_step < config.total_steps:
        trainer.collect_step()
        step = trainer.env_step
        if step == start:
            began = time.perf_counter()
        trainer.learn_step(step)
    return (config.total_steps - start) / (time.perf_counter() - began)


def distributed_rate(args: argparse.Namespace, runs: Path, start: int) -> tuple[float, dict]:
    port = free_port()
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "overhead", "--runs-dir", str(runs), "--port",
               str(port), "--steps", str(args.steps), "--train-learning-starts", str(args.learning_starts),
               "--sim-preset", args.preset, "--sim-observation", args.observation, "--status-every-s", "10",
               "--checkpoint-every", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    times: dict[int, float] = {}
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        progress = Inbox(session, keys.data_key("overhead", keys.CRITIC_PROGRESS, "main"), CriticProgress,
                         BadInputLog("bench"), "overhead")
        while args.steps not in times:
            got = progress.get(timeout=300)
            if got is None:
                raise RuntimeError("the distributed run stalled")
            times.setdefault(got.message.transitions, time.perf_counter())
    stdout, _ = process.communicate(timeout=300)
    summary = json.loads([line for line in stdout.splitlines() if line.startswith('{"bench": "up"')][-1])
    return (args.steps - start) / (times[args.steps] - times[start]), summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=700, help="env steps per run")
    parser.add_argument("--learning-starts", type=int, default=200, help="random steps before updates begin")
    parser.add_argument("--preset", default="default", choices=["default", "paper"], help="camera sizes")
    parser.add_argument("--observation", default="camera", choices=["camera", "ground_truth"],
                        help="camera images, or the ground-truth stand-in (no rendering: the bus's share is largest)")
    parser.add_argument("--out", type=Path, default=None, help="write <out>/bus_overhead.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = args.learning_starts + 50  # past the first updates' warm-up
    env = {"preset": args.preset, "observation": args.observation}
    config = TrainConfig(env_kwargs=json.dumps(env), total_steps=args.steps,
                         learning_starts=args.learning_starts, eval_every=0, checkpoint_every=0, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        config.run_dir = str(Path(tmp) / "serial")
        serial = serial_rate(config, start)
        print(f"serial:      {serial:.2f} env steps/s (steps {start}..{args.steps}, learning)")
        distributed, summary = distributed_rate(args, Path(tmp), start)
        print(f"distributed: {distributed:.2f} env steps/s (4 processes over loopback Zenoh, lockstep)")
    ratio = distributed / serial
    print(f"ratio: {ratio:.3f} (target >= 0.8)")
    figures = {"bench": "bus_overhead", "preset": args.preset, "observation": args.observation, "steps": args.steps,
               "learning_starts": args.learning_starts, "timed_from_step": start,
               "serial_steps_per_s": round(serial, 3), "distributed_steps_per_s": round(distributed, 3),
               "ratio_distributed_to_serial": round(ratio, 3), "target_ratio": 0.8,
               "network_bytes_per_step": summary["network_bytes_per_step"], "cpu_count": os.cpu_count()}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        name = args.preset if args.observation == "camera" else args.observation
        (args.out / f"bus_overhead_{name}.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
