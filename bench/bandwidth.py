"""Network bytes per env step, every network topic including the update traffic, vs the raw images.

Runs ``l2c up`` (all roles as processes on loopback Zenoh, learning on) at the default
and the paper camera sizes, then splits what crossed the network:

- observation path: abstract observations (features, not pixels), messages, outcomes,
  progress, metrics;
- update traffic: batch requests (step ids), batch replies (mu, mu'), Q-gradients;

and compares with the raw images the cameras produced per step (the onboard ``image``
topics), i.e. what sending the images over the network instead would cost.

    .venv/bin/python bench/bandwidth.py --steps 600 --learning-starts 200

Target: at least 100x fewer network bytes than raw image bytes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.smoke_command import free_port  # noqa: E402

UPDATE_STREAMS = ("batch_request", "batch_reply", "q_gradient")


def measure(preset: str, args: argparse.Namespace, runs: Path) -> dict:
    run = f"bw-{preset}"
    command = [sys.executable, "-m", "deploy.cli", "up", "--run", run, "--runs-dir", str(runs), "--port",
               str(free_port()), "--steps", str(args.steps), "--train-learning-starts", str(args.learning_starts),
               "--sim-preset", preset, "--status-every-s", "10", "--checkpoint-every", "0"]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=1800)
    report = json.loads((runs / run / "report" / "bandwidth.json").read_text())
    steps = report["env_steps"]
    update = sum(t["total_bytes"] for k, t in report["topics"].items()
                 if t["link"] == "network" and k.rsplit("/", 1)[-1] in UPDATE_STREAMS)
    requests = sum(t["messages"] for k, t in report["topics"].items() if k.endswith("/batch_request"))
    agents = sum(1 for k in report["topics"] if k.endswith("/batch_request"))
    updates = requests / agents if agents else 0
    network = report["network_bytes"]
    raw = report["raw_image_bytes"]
    if args.keep:
        shutil.copy(runs / run / "report" / "bandwidth.png", args.out / f"bandwidth_{preset}.png")
        shutil.copy(runs / run / "report" / "bandwidth.txt", args.out / f"bandwidth_{preset}.txt")
    observation_path = (network - update) / steps
    per_update = update / updates if updates else 0.0
    steady = observation_path + per_update * args.updates_per_step  # once learning runs on every step
    return {
        "preset": preset,
        "env_steps": steps,
        "updates": updates,
        "raw_image_bytes_per_step": raw / steps,
        "network_bytes_per_step": network / steps,
        "observation_path_bytes_per_step": (network - update) / steps,
        "update_bytes_per_update": update / updates if updates else 0.0,
        "raw_images_to_network_ratio": raw / network,
        "raw_images_to_observation_path_ratio": raw / (network - update),
        "learning_network_bytes_per_step": steady,
        "raw_images_to_learning_network_ratio": (raw / steps) / steady,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=600, help="env steps per run")
    parser.add_argument("--learning-starts", type=int, default=200, help="steps before update traffic begins")
    parser.add_argument("--updates-per-step", type=float, default=1.0, help="the run's update-to-data ratio")
    parser.add_argument("--presets", nargs="+", default=["default", "paper"], help="camera size presets")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results", help="results folder")
    parser.add_argument("--keep", action="store_true", help="copy each run's table and PNG into --out")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            row = measure(preset, args, Path(tmp))
            rows.append(row)
            print(f"{preset:>8}: raw images {row['raw_image_bytes_per_step']:,.0f} B/step | network "
                  f"{row['network_bytes_per_step']:,.0f} B/step ({row['raw_images_to_network_ratio']:.1f}x fewer) | "
                  f"without update traffic {row['observation_path_bytes_per_step']:,.0f} B/step "
                  f"({row['raw_images_to_observation_path_ratio']:.1f}x fewer) | "
                  f"{row['update_bytes_per_update']:,.0f} B per update round | while learning "
                  f"{row['learning_network_bytes_per_step']:,.0f} B/step "
                  f"({row['raw_images_to_learning_network_ratio']:.1f}x fewer)")
    figures = {"bench": "bandwidth", "steps": args.steps, "learning_starts": args.learning_starts,
               "target_ratio": 100.0, "runs": rows}
    (args.out / "bandwidth.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
