"""Env steps/s while learning: the camera task against the ground-truth task, same run.

Both tasks run the serial trainer's loop (``SerialTrainer.train`` minus evaluation, logging
and checkpoints) with update-to-data 1 and the default learning config, the same torch
threads and the same number of timed steps. Each is timed after env step
``--learning-starts`` (learning on), and the time is split into phases by timing the
learners' own calls:

- env + render: ``env.step`` (physics, episode logic and, on the camera task, two renders)
- encode: the encoder's forward pass on each new image (``AgentLearner.encode``)
- critic round: replay sample, target actions mu'(o') and the TD step
- actor round: mu(o), dQ/da and the actor steps with their soft updates
- encoder update: the autoencoder steps (``AgentLearner.encoder_step``)
- other: the rest (replay insertion, abstract observations, Python)

    .venv/bin/python bench/train_speed.py --timed-steps 1500 --learning-starts 2000

All tasks run in this one process and take turns every ``--chunk`` timed steps, so that a
noisy machine slows each alike. Beside the default camera config, the levers in ``VARIANTS``
are measured the same way: the paper's autoencoder (BatchNorm conv + transposed-conv decoder,
an update every 4 steps, no pre-training: the first wave's default) and other encoder cadences.

The default camera config pre-trains its encoders in one burst at env step
``encoder_pretrain_step`` (before learning starts, so outside the timed window); the burst's
wall time is reported on its own and also spread over a 200k-step run
(``ratio_with_pretraining_over_200k``), so that the steady-state figure hides nothing.

Target: camera steps/s >= 0.6 x ground-truth steps/s. Ends with one JSON line.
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

from deploy.serial.config import serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer  # noqa: E402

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


# Camera-task variants measured beside the default (each a lever, see the module docstring):
# SerialConfig / LearnConfig overrides, with "agent" holding AgentConfig overrides.
VARIANTS: dict[str, dict[str, Any]] = {
    "paper_autoencoder": dict(encoder_every=4, agent=dict(
        encoder="conv", decoder="deconv", encoder_norm="batch", conv_channels=32, reconstruction="mse",
        encoder_pretrain_updates=0)),
    # Cadences of the default encoder (a one-update "burst": only the steady state is timed).
    "keypoints_every_4": dict(encoder_every=4, agent=dict(encoder_pretrain_updates=1)),
    "keypoints_every_64": dict(encoder_every=64, agent=dict(encoder_pretrain_updates=1)),
    "keypoints_every_32": dict(encoder_every=32, agent=dict(encoder_pretrain_updates=1)),  # the default until now
}


class Task:
    """One trainer with its phase clock; steps are run (and timed) in chunks."""

    def __init__(self, name: str, observation: str, args: argparse.Namespace, overrides: dict[str, Any]) -> None:
        overrides = dict(overrides)
        agent = overrides.pop("agent", {})
        env_kwargs = json.dumps({"observation": observation, "reward": "shaped"})
        self.name = name
        self.config = serial_preset("paper_td3", env_kwargs=env_kwargs, total_steps=10**9, seed=args.seed,
                                    learning_starts=args.learning_starts, eval_every=0, progress=False,
                                    torch_threads=args.torch_threads, run_dir=str(ROOT / "runs" / "train_speed" / name),
                                    agent=agent, **overrides)
        self.trainer = SerialTrainer(self.config)
        self.clock = PhaseClock()
        instrument(self.trainer, self.clock)
        self.pretrain_s = 0.0
        self.timed_s = 0.0
        self.timed_steps = 0

    def run(self, steps: int, timed: bool) -> None:
        c, trainer = self.config.train.agent, self.trainer
        self.clock.on = timed
        began = time.perf_counter()
        for _ in range(steps):
            trainer.collect_step()
            step = trainer.env_step
            t0 = time.perf_counter()
            trainer.learn_step(step)
            if step == c.encoder_pretrain_step and c.encoder_pretrain_updates:
                self.pretrain_s += time.perf_counter() - t0
        if timed:
            self.timed_s += time.perf_counter() - began
            self.timed_steps += steps
        self.clock.on = False

    def result(self) -> dict[str, Any]:
        n = self.timed_steps
        per_step_ms = {k: 1000 * self.clock.seconds[k] / n for k in PHASES[:-1]}
        per_step_ms["other"] = 1000 * self.timed_s / n - sum(per_step_ms.values())
        a = self.config.train.agent
        return {"steps_per_s": n / self.timed_s, "ms_per_step": {k: round(v, 2) for k, v in per_step_ms.items()},
                "pretrain_s": self.pretrain_s, "encoder_every": self.config.train.encoder_every,
                "agent": {k: getattr(a, k) for k in ("encoder", "decoder", "encoder_norm", "conv_channels",
                                                     "reconstruction", "encoder_batch", "encoder_pretrain_updates")}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--timed-steps", type=int, default=1500, help="timed env steps per task, after the warm-up")
    p.add_argument("--chunk", type=int, default=100, help="tasks take turns every this many timed steps")
    p.add_argument("--learning-starts", type=int, default=2000, help="random warm-up steps, not timed")
    p.add_argument("--torch-threads", type=int, default=1, help="torch threads, the same for every task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                   help="camera-task levers to measure beside the default")
    args = p.parse_args()
    tasks = [Task("ground_truth", "ground_truth", args, {}), Task("camera", "camera", args, {})]
    tasks += [Task(v, "camera", args, VARIANTS[v]) for v in args.variants]
    for task in tasks:   # warm-up (and the default's pre-training burst), untimed
        task.run(args.learning_starts, timed=False)
    # The tasks take turns, so that a noisy machine slows each of them alike.
    for _ in range(0, args.timed_steps, args.chunk):
        for task in tasks:
            task.run(args.chunk, timed=True)
    results = {t.name: t.result() for t in tasks}
    gt = results["ground_truth"]["steps_per_s"]
    for name, r in results.items():
        phases = "  ".join(f"{k} {v:6.2f}" for k, v in r["ms_per_step"].items())
        print(f"{name:20s} {r['steps_per_s']:6.1f} steps/s  ratio {r['steps_per_s'] / gt:5.3f}   ms/step: {phases}")
    camera = results["camera"]
    burst = camera["pretrain_s"]
    with_burst = 1 / (1 / camera["steps_per_s"] + burst / 200_000) / gt
    print(f"camera encoder pre-training burst: {burst:.1f} s once ({1000 * burst / 200_000:.2f} ms/step over a "
          f"200k-step run; ratio with it {with_burst:.3f})")
    line = {"bench": "train_speed", "ground_truth_steps_per_s": round(gt, 2),
            "camera_steps_per_s": round(camera["steps_per_s"], 2),
            "ratio_camera_to_ground_truth": round(camera["steps_per_s"] / gt, 3),
            "camera_pretrain_s": round(burst, 1), "ratio_with_pretraining_over_200k": round(with_burst, 3),
            "ms_per_step": {name: r["ms_per_step"] for name, r in results.items()},
            "ratio_to_ground_truth": {name: round(r["steps_per_s"] / gt, 3) for name, r in results.items()},
            "configs": {name: {"encoder_every": r["encoder_every"], **r["agent"]} for name, r in results.items()},
            "timed_steps": args.timed_steps, "chunk": args.chunk, "learning_starts": args.learning_starts,
            "torch_threads": args.torch_threads}
    print(json.dumps(line))


if __name__ == "__main__":
    main()
