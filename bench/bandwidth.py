"""Network bytes per env step, every network topic including the update traffic, vs the raw images.

Runs ``l2c up`` (all roles as processes on loopback Zenoh, lockstep, learning on) at one camera
size preset for each wire configuration (update traffic dtype, batch size M, update-to-data
ratio), and splits what crossed the network (from the roles' own traffic reports):

- observation path: abstract observations (features, not pixels), messages, outcomes,
  progress, metrics, traffic reports;
- update traffic: batch requests (step ids), batch replies (mu, mu'), Q-gradients; or, with the
  actors trained at the critic (a setting ``WIRE:M:UTD:critic<K>``), the actors' weights every K
  transitions (deltas on the sending before, the first on the initial weights both ends built:
  ``protocol.weights_delta``), and no round on the network;

and compares with the raw images the cameras produced per step (the onboard ``image`` topics),
i.e. what sending the images over the network instead would cost. The image sizes are checked:
one frame of both cameras must be the preset's C*H*W per camera (plus headers). Raw bytes per
env step are a little above one frame: episode starts and the simulator's republished steps
send images without an env step (``image_messages_per_env_step_per_camera``).

Without ``--settings`` it measures the learning preset as it is, with its own wire settings (no
wire flag on ``l2c up``); each ``--settings`` entry is one more run on top of the preset (one
that equals the preset's own is not run twice). Every run's bytes per env step are given per
stream too (``network_bytes_per_step_by_stream``): where the bytes go.

    nice .venv/bin/python bench/bandwidth.py --learn-preset default --steps 400 --learning-starts 100 --keep

Target (issue 27): at least 200x fewer network bytes than raw image bytes, update traffic included,
at the paper's sizes, once learning runs (observation path + update bytes per round x rounds per
step, or + bytes per weight sending / K). The bytes per weight sending are the run's mean: the first
sending, a delta on the initial weights, costs next to nothing, so a run with few sendings (two in 400
steps from step 100) is below the steady state, where each sending is a delta on the one 200
transitions before (``docs/options.md``, ``actor_sync_key_every``).
Ends by printing one line of JSON, whose top-level ``raw_image_bytes_per_step``,
``learning_network_bytes_per_step`` and ``raw_images_to_learning_network_ratio`` are the preset's own.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.build.learn_config import PRESETS, preset  # noqa: E402
from deploy.build.presets import COMMANDS_DEFAULT  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from simulator.config import SimConfig  # noqa: E402

UPDATE_STREAMS = ("batch_request", "batch_reply", "q_gradient", "actor_weights", "weights_wanted")
"""The update traffic (``weights_wanted``: an agent's request for a sending whole, none in a clean run)."""
TARGET_RATIO = 200.0
"""Issue 27: raw images / network bytes per env step while learning, at the paper's sizes (100.0 before it)."""


@dataclass(frozen=True)
class WireSetting:
    """One configuration of the update traffic."""

    wire: str
    """``LearnConfig.update_wire_dtype``: float32 | float16."""
    batch: int
    """Critic mini-batch M."""
    updates_per_step: float
    """Update rounds per env step (update-to-data ratio)."""
    sync_every: int = 0
    """0: the actors learn at the agents (the paper's update round over the bus); K > 0: at the critic
    (``LearnConfig.actors_learn_at = "critic"``), whose copies' weights go to the agents every K transitions."""
    from_preset: bool = False
    """The learning preset's own wire settings: ``l2c up`` gets no wire flag."""

    @classmethod
    def of_preset(cls, name: str) -> WireSetting:
        """Preset ``name``'s own wire settings."""
        config = preset(name)
        return cls(config.update_wire_dtype, config.critic.batch_size, config.updates_per_step,
                   config.actor_sync_every if config.actors_learn_at == "critic" else 0, from_preset=True)

    def same_wire(self, other: WireSetting) -> bool:
        return (self.wire, self.batch, self.updates_per_step, self.sync_every) == (
            other.wire, other.batch, other.updates_per_step, other.sync_every)

    @property
    def name(self) -> str:
        at_critic = f"-critic-sync{self.sync_every}" if self.sync_every else ""
        return f"{self.wire}-M{self.batch}-utd{self.updates_per_step:g}{at_critic}"

    @classmethod
    def parse(cls, text: str) -> WireSetting:
        """``float16:64:0.125`` -> WireSetting("float16", 64, 0.125); ``float16:256:1:critic1000``: the actors
        learn at the critic, weights every 1000 transitions."""
        wire, batch, utd, *where = text.split(":")
        if where and not (len(where) == 1 and where[0].startswith("critic") and where[0][6:].isdigit()
                          and int(where[0][6:]) > 0):
            raise SystemExit(f"--settings {text}: the fourth part must be critic<K>, K >= 1 (e.g. critic1000)")
        return cls(wire, int(batch), float(utd), int(where[0][6:]) if where else 0)


EXAMPLE_SETTINGS = ("float16:128:1:critic1000", "float32:128:1", "float16:128:1", "float16:64:0.125")
"""Settings measured beside the preset's in earlier runs (``--settings``)."""


def settings_to_measure(learn_preset: str, extra: list[str]) -> list[WireSetting]:
    """The preset's own wire settings first, then every ``--settings`` entry that differs from them."""
    own = WireSetting.of_preset(learn_preset)
    out = [own]
    for text in extra:
        setting = WireSetting.parse(text)
        if not any(setting.same_wire(s) for s in out):
            out.append(setting)
    return out


def expected_image_bytes(preset: str) -> int:
    """Pixel bytes per env step of both cameras at ``preset`` (3 channels, uint8), headers left out."""
    sim = SimConfig(preset=preset)
    return 3 * (sim.front_height * sim.front_width + sim.top_height * sim.top_width)


def measure(index: int, setting: WireSetting, args: argparse.Namespace, runs: Path) -> dict:
    # Every message carries the run id: the same short one for every setting, so they compare fairly.
    run = f"bw{index}"
    command = ["-m", "deploy.cli", "up", "--preset", args.learn_preset, "--run", run, "--runs-dir", "<tmp>",
               "--port", "<free>",
               "--steps", str(args.steps), "--train-learning-starts", str(args.learning_starts),
               "--sim-preset", args.preset, "--eval-every", "0", "--status-every-s", "10", "--checkpoint-every", "0"]
    if not setting.from_preset:
        command += ["--train-update-wire-dtype", setting.wire, "--train-critic-batch-size", str(setting.batch),
                    "--train-updates-per-step", str(setting.updates_per_step)]
        if setting.sync_every:
            command += ["--train-actors-learn-at", "critic", "--train-actor-sync-every", str(setting.sync_every)]
    real = [sys.executable] + [str(runs) if c == "<tmp>" else str(free_port()) if c == "<free>" else c
                               for c in command]
    started = time.monotonic()
    subprocess.run(real, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=1800)
    wall = time.monotonic() - started
    report = json.loads((runs / run / "report" / "bandwidth.json").read_text())
    steps = report["env_steps"]
    topics = report["topics"]
    per_stream = {s: sum(t["total_bytes"] for k, t in topics.items() if k.endswith(f"/{s}")) for s in UPDATE_STREAMS}
    update = sum(per_stream.values())
    # What the update traffic is counted in: rounds (each a batch request to every agent), or, with the actors at
    # the critic, weight sendings (one to every agent).
    counted = "actor_weights" if setting.sync_every else "batch_request"
    agents = sum(1 for k in topics if k.endswith(f"/{counted}"))
    rounds = sum(t["messages"] for k, t in topics.items() if k.endswith(f"/{counted}")) / max(agents, 1)
    network = report["network_bytes"]
    raw = report["raw_image_bytes"]
    image_topics = {k: t for k, t in topics.items() if k.endswith("/image") and t["messages"]}
    frame = sum(t["total_bytes"] / t["messages"] for t in image_topics.values())
    summary = json.loads((runs / run / "report" / "summary.json").read_text())
    if args.keep:
        for suffix in ("png", "txt"):
            shutil.copy(runs / run / "report" / f"bandwidth.{suffix}",
                        args.out / f"bandwidth_{args.preset}_{setting.name}.{suffix}")
    by_stream: dict[str, float] = {}
    for key, t in topics.items():
        if t["link"] == "network":
            stream = key.split("/")[4]  # l2c/<run>/<role>/<id>/<stream>[/g<k>]
            by_stream[stream] = by_stream.get(stream, 0.0) + t["total_bytes"] / steps
    observation_path = (network - update) / steps
    per_round = update / rounds if rounds else 0.0
    # Once learning runs on every step: a round per 1 / updates_per_step steps, or a sending per sync_every steps.
    learning = observation_path + per_round * (1 / setting.sync_every if setting.sync_every
                                               else setting.updates_per_step)
    return {
        "setting": setting.name,
        "wire_from_preset": setting.from_preset,
        "run_id": run,
        "update_wire_dtype": setting.wire,
        "batch_size": setting.batch,
        "updates_per_step": setting.updates_per_step,
        "actors_learn_at": "critic" if setting.sync_every else "agents",
        "actor_sync_every": setting.sync_every or None,
        "update_bytes_counted_per": "weight sending" if setting.sync_every else "update round",
        "env_steps": steps,
        "update_rounds": rounds,
        "wall_s": round(wall, 1),
        "raw_image_bytes_per_step": raw / steps,
        "image_bytes_per_camera_frame": frame,
        "image_messages_per_env_step_per_camera": sum(t["messages"] for k, t in image_topics.items())
        / (len(image_topics) * steps),
        "env_steps_per_s": summary["env_steps_per_s"],
        "network_bytes_per_step": network / steps,
        "network_bytes_per_step_by_stream": dict(sorted(by_stream.items(), key=lambda kv: -kv[1])),
        "observation_path_bytes_per_step": observation_path,
        "update_bytes_per_round": per_round,
        "update_bytes_per_round_by_stream": {s: b / rounds if rounds else 0.0 for s, b in per_stream.items()},
        "raw_images_to_network_ratio": raw / network,
        "raw_images_to_observation_path_ratio": raw / (network - update),
        "learning_network_bytes_per_step": learning,
        "raw_images_to_learning_network_ratio": (raw / steps) / learning,
        "command": " ".join(["python", *command]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400, help="env steps per run")
    parser.add_argument("--learning-starts", type=int, default=100, help="env steps before update traffic begins")
    parser.add_argument("--preset", default="paper", choices=["default", "paper"], help="camera size preset")
    parser.add_argument("--learn-preset", default=COMMANDS_DEFAULT, choices=PRESETS,
                        help="learning preset of every run (l2c up --preset); measured with its own wire settings "
                             "first, then with each of --settings on top of it")
    parser.add_argument("--settings", nargs="+", default=[],
                        help="more wire settings as WIRE_DTYPE:BATCH:UPDATES_PER_STEP[:critic<K>], e.g. "
                             f"float16:64:0.125 (earlier runs: {' '.join(EXAMPLE_SETTINGS)})")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "archive",
                        help="results folder (the headline bench/results/bandwidth.json: bench/collect_results.py)")
    parser.add_argument("--keep", action="store_true", help="copy each run's table and PNG into --out")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    settings = settings_to_measure(args.learn_preset, args.settings)
    expected = expected_image_bytes(args.preset)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for index, setting in enumerate(settings):
            row = measure(index, setting, args, Path(tmp))
            # The preset must have applied: one image of each camera is the preset's pixels (+ a ~75 B header).
            if not expected <= row["image_bytes_per_camera_frame"] < expected + 400:
                raise SystemExit(f"{setting.name}: {row['image_bytes_per_camera_frame']:.0f} image B per frame of "
                                 f"both cameras, expected {expected} (+ headers) at --preset {args.preset}")
            rows.append(row)
            print(f"{row['setting']:>22}: raw images {row['raw_image_bytes_per_step']:,.0f} B/step | observation "
                  f"path {row['observation_path_bytes_per_step']:,.0f} B/step | {row['update_bytes_per_round']:,.0f}"
                  f" B per {row['update_bytes_counted_per']} | while learning "
                  f"{row['learning_network_bytes_per_step']:,.0f} B/step "
                  f"({row['raw_images_to_learning_network_ratio']:.1f}x below raw images)", flush=True)
    best = max(rows, key=lambda r: r["raw_images_to_learning_network_ratio"])
    own = rows[0]  # the preset's own wire settings
    figures = {"bench": "bandwidth", "preset": args.preset, "learn_preset": args.learn_preset, "steps": args.steps,
               "learning_starts": args.learning_starts, "expected_image_pixel_bytes_per_step": expected,
               "target_ratio": TARGET_RATIO,
               "command": " ".join(["python", "bench/bandwidth.py", *sys.argv[1:]]),
               "learn_preset_setting": own["setting"],
               "raw_image_bytes_per_step": own["raw_image_bytes_per_step"],
               "learning_network_bytes_per_step": own["learning_network_bytes_per_step"],
               "raw_images_to_learning_network_ratio": own["raw_images_to_learning_network_ratio"],
               "learn_preset_meets_target": own["raw_images_to_learning_network_ratio"] >= TARGET_RATIO,
               "runs": rows,
               "best_setting": best["setting"],
               "best_raw_images_to_learning_network_ratio": round(best["raw_images_to_learning_network_ratio"], 1),
               "target_met_by": [r["setting"] for r in rows
                                 if r["raw_images_to_learning_network_ratio"] >= TARGET_RATIO]}
    (args.out / "bandwidth.json").write_text(json.dumps(figures, indent=2) + "\n")
    summary = {"bench": "bandwidth", "preset": args.preset, "learn_preset": args.learn_preset,
               "setting": own["setting"],
               "raw_image_bytes_per_step": round(own["raw_image_bytes_per_step"]),
               "learning_network_bytes_per_step": round(own["learning_network_bytes_per_step"]),
               "raw_images_to_learning_network_ratio": round(own["raw_images_to_learning_network_ratio"], 1),
               **{f"learning_network_bytes_per_step[{r['setting']}]": round(r["learning_network_bytes_per_step"])
                  for r in rows},
               **{f"raw_images_to_learning_network_ratio[{r['setting']}]":
                  round(r["raw_images_to_learning_network_ratio"], 1) for r in rows},
               "target_ratio": TARGET_RATIO, "learn_preset_meets_target": figures["learn_preset_meets_target"],
               "target_met_by": figures["target_met_by"]}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
