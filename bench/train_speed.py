"""Env steps/s while learning: the camera task against the ground-truth task, same run.

Both tasks run the serial trainer's loop (``SerialTrainer.train`` minus evaluation, logging
and checkpoints) with update-to-data 1 and the default learning config, the same torch
threads and the same number of steps, one after the other in this process. Each is timed
from env step ``--learning-starts`` (learning on) to ``--steps``, and the time is split
into phases by timing the learners' own calls:

- env + render: ``env.step`` (physics, episode logic and, on the camera task, two renders)
- encode: the encoder's forward pass on each new image (``AgentLearner.encode``)
- critic round: replay sample, target actions mu'(o') and the TD step
- actor round: mu(o), dQ/da and the actor steps with their soft updates
- encoder update: the autoencoder steps (``AgentLearner.encoder_step``)
- other: the rest (replay insertion, abstract observations, Python)

    .venv/bin/python bench/train_speed.py --steps 3500 --learning-starts 2000

The default camera config pre-trains its encoders in one burst at env step
``encoder_pretrain_step`` (before learning starts, so outside the timed window); the burst's
wall time is reported on its own and also spread over a 200k-step run
(``ratio_with_pretraining_over_200k``), so that the steady-state figure hides nothing.

Target: camera steps/s >= 0.6 x ground-truth steps/s. Ends with one JSON line.
Extra ``--camera-agent KEY=VALUE`` settings (AgentConfig fields) measure a lever on the camera
task alone, e.g. ``--camera-agent encoder=conv --camera-agent decoder=deconv``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from deploy.run_config import preset  # noqa: E402
from deploy.serial_trainer import SerialTrainer  # noqa: E402

PHASES = ("env_render", "encode", "critic_round", "actor_round", "encoder_update", "other")


class PhaseClock:
    """Wall time per phase, accumulated by wrapping the objects' own methods."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.on = False
        self._depth = 0

    def wrap(self, obj: Any, name: str, phase: str) -> None:
        inner: Callable = getattr(obj, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self.on or self._depth:
                return inner(*args, **kwargs)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[phase] += time.perf_counter() - t0
                self._depth -= 1

        setattr(obj, name, timed)


def instrument(trainer: SerialTrainer, clock: PhaseClock) -> None:
    clock.wrap(trainer.env, "step", "env_render")
    clock.wrap(trainer.replay, "sample", "critic_round")
    clock.wrap(trainer.critic, "update", "critic_round")
    clock.wrap(trainer.critic, "action_gradients", "actor_round")
    clock.wrap(trainer.critic, "soft_update_target", "actor_round")
    for ag in trainer.agents:
        clock.wrap(ag, "encode", "encode")
        clock.wrap(ag, "target_actions", "critic_round")
        clock.wrap(ag, "policy_actions", "actor_round")
        clock.wrap(ag, "policy_gradient_step", "actor_round")
        clock.wrap(ag, "soft_update_target", "actor_round")
        clock.wrap(ag, "encoder_step", "encoder_update")


def measure(observation: str, args: argparse.Namespace, agent_overrides: dict[str, Any]) -> dict:
    env_kwargs = json.dumps({"observation": observation, "reward": "shaped"})
    extra = {"encoder_every": args.encoder_every} if args.encoder_every and observation == "camera" else {}
    config = preset("default", env_kwargs=env_kwargs, **extra, total_steps=args.steps, seed=args.seed,
                    learning_starts=args.learning_starts, eval_every=0, progress=False,
                    torch_threads=args.torch_threads, run_dir=str(ROOT / "runs" / "train_speed"),
                    agent=agent_overrides)
    trainer = SerialTrainer(config)
    clock = PhaseClock()
    instrument(trainer, clock)
    began, pretrain_s = None, 0.0
    while trainer.env_step < config.total_steps:
        trainer.collect_step()
        step = trainer.env_step
        if step == args.learning_starts:
            clock.on, began = True, time.perf_counter()
        t0 = time.perf_counter()
        trainer.learn_step(step)
        if step == config.agent.encoder_pretrain_step and config.agent.encoder_pretrain_updates:
            pretrain_s += time.perf_counter() - t0
    wall = time.perf_counter() - began
    steps = config.total_steps - args.learning_starts
    per_step_ms = {k: 1000 * clock.seconds[k] / steps for k in PHASES[:-1]}
    per_step_ms["other"] = 1000 * wall / steps - sum(per_step_ms.values())
    return {"steps_per_s": steps / wall, "ms_per_step": {k: round(v, 2) for k, v in per_step_ms.items()},
            "pretrain_s": pretrain_s,
            "agent": {k: getattr(config.agent, k) for k in ("encoder", "decoder", "encoder_norm", "conv_channels",
                                                             "reconstruction", "encoder_batch",
                                                             "encoder_pretrain_updates")},
            "encoder_every": config.encoder_every}


def parse_overrides(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3500, help="env steps per task (total, warm-up included)")
    p.add_argument("--learning-starts", type=int, default=2000, help="random warm-up steps, not timed")
    p.add_argument("--torch-threads", type=int, default=1, help="torch threads, the same for both tasks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera-agent", action="append", default=[], metavar="KEY=VALUE",
                   help="AgentConfig override for the camera task only (a lever to measure)")
    p.add_argument("--encoder-every", type=int, default=None,
                   help="TrainConfig.encoder_every for the camera task (default: the config's)")
    p.add_argument("--skip-ground-truth", action="store_true", help="measure the camera task only")
    args = p.parse_args()
    overrides = parse_overrides(args.camera_agent)
    results = {}
    if not args.skip_ground_truth:
        results["ground_truth"] = measure("ground_truth", args, {})
    results["camera"] = measure("camera", args, overrides)
    for task, r in results.items():
        phases = "  ".join(f"{k} {v:6.2f}" for k, v in r["ms_per_step"].items())
        print(f"{task:13s} {r['steps_per_s']:6.1f} steps/s   ms/step: {phases}")
    camera = results["camera"]
    if camera["pretrain_s"]:
        print(f"camera encoder pre-training burst: {camera['pretrain_s']:.1f} s once "
              f"({1000 * camera['pretrain_s'] / 200_000:.2f} ms/step over a 200k-step run)")
    line = {"bench": "train_speed", "camera_steps_per_s": round(results["camera"]["steps_per_s"], 2),
            "camera_ms_per_step": results["camera"]["ms_per_step"], "camera_agent": results["camera"]["agent"],
            "camera_pretrain_s": round(camera["pretrain_s"], 1), "encoder_every": camera["encoder_every"],
            "camera_overrides": overrides, "steps": args.steps, "learning_starts": args.learning_starts,
            "torch_threads": args.torch_threads}
    if "ground_truth" in results:
        gt = results["ground_truth"]["steps_per_s"]
        line.update(ground_truth_steps_per_s=round(gt, 2),
                    ground_truth_ms_per_step=results["ground_truth"]["ms_per_step"],
                    ratio_camera_to_ground_truth=round(results["camera"]["steps_per_s"] / gt, 3))
        per_step_with_burst = 1 / camera["steps_per_s"] + camera["pretrain_s"] / 200_000
        line["ratio_with_pretraining_over_200k"] = round(1 / per_step_with_burst / gt, 3)
    print(json.dumps(line))


if __name__ == "__main__":
    main()
