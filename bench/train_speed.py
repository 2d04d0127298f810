"""Env steps/s while learning: the camera task against the ground-truth task, same run.

Both tasks run the serial trainer's loop (``SerialTrainer.train`` minus evaluation, logging
and checkpoints: ``SerialTrainer.advance``) with update-to-data 1 and the learning config of
``--preset`` (the commands' default unless told), the same torch threads and the same number of
timed steps. Each is timed after env step ``--learning-starts`` (learning on), and the time is
split into phases by timing the learners' own calls:

- env + render: ``env.step`` (physics, episode logic and, on the camera task, two renders)
- encode: the encoder's forward pass on each new image (``AgentLearner.encode``)
- critic round: replay sample, target actions mu'(o') (and, with the actors at the critic, the
  copies' relabelling of the batch's messages) and the TD step
- actor round: mu(o), dQ/da and the actor steps with their soft updates (the agents' or the
  critic's copies')
- encoder update: the autoencoder steps (``AgentLearner.encoder_step``)
- other: the rest (replay insertion, abstract observations, Python)

With ``--loop both`` (the default) each task that the trainer overlaps (``SerialRun.overlap_learning``:
the update rounds on a worker thread beside the next env steps, renders and encodings; with the
actors at the critic, on the camera task) runs twice: in the overlapped loop and in the plain one
(one after the other), the plain twin (``*_plain``) starting from its twin's checkpoint after the
warm-up. In the overlapped loop the critic and actor rounds run on the worker, beside the other
phases; ``wait_for_update`` is how long the loop waited for them, and ``other`` is the rest of
this thread's time. The ground-truth task runs the plain loop either way.

    .venv/bin/python bench/train_speed.py --timed-steps 1500 --learning-starts 2000

All tasks run in this one process and take turns every ``--chunk`` timed steps, so that a
noisy machine slows each alike. Beside the default camera config, the levers in ``VARIANTS``
are measured the same way: the paper's autoencoder (BatchNorm conv + transposed-conv decoder,
an update every 4 steps, no pre-training: the first wave's default) and other encoder cadences.

The default camera config pre-trains its encoders in one burst from env step
``encoder_pretrain_step`` (before learning starts, so outside the timed window), on a thread
for ``encoder_pretrain_lag`` steps; what it added to the wall time of those steps (against the
warm-up steps before it) is reported on its own and also spread over a 200k-step run
(``ratio_with_pretraining_over_200k``), so that the steady-state figure hides nothing.

Target (issue 27): camera steps/s >= 0.8 x ground-truth steps/s. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from deploy.build.presets import COMMANDS_DEFAULT  # noqa: E402
from deploy.serial.config import serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer  # noqa: E402

PHASES = ("env_render", "encode", "critic_round", "actor_round", "encoder_update", "wait_for_update", "other")


class PhaseClock:
    """Wall time per phase, accumulated by wrapping the objects' own methods, on whichever thread calls them;
    ``main_seconds`` holds what the loop's own thread spent (the rest of its time is "other")."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.main_seconds: dict[str, float] = defaultdict(float)
        self.on = False
        self._nested = threading.local()  # a phase timed inside another phase's call (on the same thread) is not
        self._lock = threading.Lock()

    def wrap(self, obj: Any, name: str, phase: str) -> None:
        inner: Callable = getattr(obj, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self.on or getattr(self._nested, "depth", 0):
                return inner(*args, **kwargs)
            self._nested.depth = 1
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self._nested.depth = 0
                with self._lock:
                    self.seconds[phase] += dt
                    if threading.current_thread() is threading.main_thread():
                        self.main_seconds[phase] += dt

        setattr(obj, name, timed)


def instrument(trainer: SerialTrainer, clock: PhaseClock) -> None:
    clock.wrap(trainer.env, "step", "env_render")
    clock.wrap(trainer.replay, "sample", "critic_round")
    clock.wrap(trainer.critic, "update", "critic_round")
    clock.wrap(trainer.critic, "action_gradients", "actor_round")
    clock.wrap(trainer.critic, "soft_update_target", "actor_round")
    # The agents' learners, and the critic's copies of their actors where those learn (actors_learn_at = critic).
    for ag in [*trainer.agents, *trainer.copies]:
        clock.wrap(ag, "encode", "encode")
        clock.wrap(ag, "target_actions", "critic_round")
        clock.wrap(ag, "differentiable_actions", "critic_round")  # the copies' relabelling of the batch's messages
        clock.wrap(ag, "policy_actions", "actor_round")
        clock.wrap(ag, "policy_gradient_step", "actor_round")
        clock.wrap(ag, "soft_update_target", "actor_round")
        clock.wrap(ag, "encoder_step", "encoder_update")
    clock.wrap(trainer, "_finished", "wait_for_update")  # waits only where steps were left to the worker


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
    """One trainer with its phase clock; steps are run (and timed) in chunks, in the overlapped loop or the plain one.
    ``warm_from``: a task of the same config whose warm-up this one starts from (its checkpoint), not its own."""

    def __init__(self, name: str, observation: str, args: argparse.Namespace, overrides: dict[str, Any],
                 overlapped: bool = True, warm_from: Task | None = None) -> None:
        overrides = dict(overrides)
        agent = overrides.pop("agent", {})
        env_kwargs = json.dumps({"observation": observation, "reward": "shaped"})
        self.name, self.observation, self.overlapped, self.warm_from = name, observation, overlapped, warm_from
        self.config = serial_preset(args.preset, env_kwargs=env_kwargs, total_steps=10**9, seed=args.seed,
                                    learning_starts=args.learning_starts, eval_every=0, progress=False,
                                    torch_threads=args.torch_threads, run_dir=str(ROOT / "runs" / "train_speed" / name),
                                    overlap_learning=overlapped, agent=agent, **overrides)
        self.trainer = SerialTrainer(self.config)
        self.clock = PhaseClock()
        instrument(self.trainer, self.clock)
        self.pretrain_s = 0.0
        """What the encoders' pre-training burst added to the wall time of the steps it ran beside."""
        self.pretrain_wait_s = 0.0
        """How long the loop waited for the burst's thread (``PretrainingBurst.waited_s``, all agents)."""
        self.timed_s = 0.0
        self.timed_steps = 0

    def warm_up(self, steps: int) -> None:
        """The untimed warm-up (random actions, the encoders' pre-training burst), or the twin's state after it."""
        if self.warm_from is not None:
            self.trainer.load_checkpoint(self.warm_from.trainer.save_checkpoint())
            self.pretrain_s, self.pretrain_wait_s = self.warm_from.pretrain_s, self.warm_from.pretrain_wait_s
            return
        a = self.config.train.agent
        width = a.encoder_pretrain_lag + 1  # the steps the burst runs beside (one: at once), and as many before it
        burst = range(a.encoder_pretrain_step, a.encoder_pretrain_step + width)
        before = range(max(1, burst.start - width), burst.start)
        seconds = {"before": 0.0, "burst": 0.0}
        for _ in range(steps):
            t0 = time.perf_counter()
            _, learned = self.trainer.advance()
            step = self.trainer.env_step
            part = "burst" if step in burst else "before" if step in before else None
            if part is not None:
                seconds[part] += time.perf_counter() - t0
            self.pretrain_wait_s += sum(v for m in learned for k, v in m.items() if k.endswith("/pretrain_wait_s"))
        if a.encoder_pretrain_updates and self.observation == "camera" and burst.stop <= steps + 1:
            self.pretrain_s = seconds["burst"] - seconds["before"] * len(burst) / max(1, len(before))

    def run(self, steps: int, timed: bool) -> None:
        trainer = self.trainer
        self.clock.on = timed
        began = time.perf_counter()
        for i in range(steps):
            # The chunk's last rounds end inside it, so that they never run beside another task's steps.
            trainer.advance(leave_running=self.overlapped and i < steps - 1)
        if timed:
            self.timed_s += time.perf_counter() - began
            self.timed_steps += steps
        self.clock.on = False

    def result(self) -> dict[str, Any]:
        n = self.timed_steps
        per_step_ms = {k: 1000 * self.clock.seconds[k] / n for k in PHASES[:-1]}
        per_step_ms["other"] = 1000 * (self.timed_s - sum(self.clock.main_seconds.values())) / n
        a = self.config.train.agent
        return {"steps_per_s": n / self.timed_s, "ms_per_step": {k: round(v, 2) for k, v in per_step_ms.items()},
                "overlapped": self.trainer.overlaps and self.overlapped,
                "pretrain_s": self.pretrain_s, "pretrain_wait_s": self.pretrain_wait_s,
                "encoder_every": self.config.train.encoder_every,
                "agent": {k: getattr(a, k) for k in ("encoder", "decoder", "encoder_norm", "conv_channels",
                                                     "reconstruction", "encoder_batch", "encoder_pretrain_updates")}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--timed-steps", type=int, default=1500, help="timed env steps per task, after the warm-up")
    p.add_argument("--chunk", type=int, default=100, help="tasks take turns every this many timed steps")
    p.add_argument("--learning-starts", type=int, default=2000, help="random warm-up steps, not timed")
    p.add_argument("--torch-threads", type=int, default=1, help="torch threads, the same for every task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default=COMMANDS_DEFAULT,
                   help="learning preset of every task (deploy/build/presets; the commands' default unless told)")
    p.add_argument("--loop", choices=("both", "overlapped", "plain"), default="both",
                   help="the trainer's loop: overlapped (update rounds beside the next env steps where the trainer "
                        "overlaps: actors at the critic, camera task), plain (one after the other), or both: each "
                        "task that overlaps twice (the plain twins named *_plain)")
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                   help="camera-task levers to measure beside the default (in the overlapped loop unless --loop plain)")
    args = p.parse_args()
    overlapped = args.loop != "plain"
    tasks = [Task("ground_truth", "ground_truth", args, {}, overlapped), Task("camera", "camera", args, {}, overlapped)]
    if args.loop == "both":
        tasks += [Task(f"{t.name}_plain", t.observation, args, {}, overlapped=False, warm_from=t)
                  for t in tasks if t.trainer.overlaps]
    tasks += [Task(v, "camera", args, VARIANTS[v], overlapped) for v in args.variants]
    for task in sorted(tasks, key=lambda t: t.warm_from is not None):  # warm-up (and the bursts), untimed
        task.warm_up(args.learning_starts)
    # The tasks take turns, so that a noisy machine slows each of them alike.
    for _ in range(0, args.timed_steps, args.chunk):
        for task in tasks:
            task.run(args.chunk, timed=True)
    results = {t.name: t.result() for t in tasks}
    gt = results["ground_truth"]["steps_per_s"]
    for name, r in results.items():
        phases = "  ".join(f"{k} {v:6.2f}" for k, v in r["ms_per_step"].items())
        loop = "overlapped" if r["overlapped"] else "plain"
        print(f"{name:20s} {loop:10s} {r['steps_per_s']:6.1f} steps/s  ratio {r['steps_per_s'] / gt:5.3f}   "
              f"ms/step: {phases}")
    camera = results["camera"]
    burst = camera["pretrain_s"]
    with_burst = 1 / (1 / camera["steps_per_s"] + burst / 200_000) / gt
    print(f"camera encoder pre-training burst: {burst:.1f} s once ({1000 * burst / 200_000:.2f} ms/step over a "
          f"200k-step run; ratio with it {with_burst:.3f}); the loop waited {camera['pretrain_wait_s']:.1f} s for "
          "its thread")
    line = {"bench": "train_speed", "preset": args.preset, "loop": args.loop,
            "ground_truth_steps_per_s": round(gt, 2),
            "camera_steps_per_s": round(camera["steps_per_s"], 2),
            "ratio_camera_to_ground_truth": round(camera["steps_per_s"] / gt, 3),
            "camera_pretrain_s": round(burst, 1), "camera_pretrain_wait_s": round(camera["pretrain_wait_s"], 1),
            "ratio_with_pretraining_over_200k": round(with_burst, 3)}
    if "camera_plain" in results:  # the same ratio in the plain loop, and what the overlap gained
        line["ratio_camera_to_ground_truth_plain"] = round(results["camera_plain"]["steps_per_s"] / gt, 3)
        line["overlap_speedup"] = {name[: -len("_plain")]: round(results[name[: -len("_plain")]]["steps_per_s"]
                                                                 / r["steps_per_s"], 3)
                                   for name, r in results.items() if name.endswith("_plain")}
    line.update({
        "steps_per_s": {name: round(r["steps_per_s"], 2) for name, r in results.items()},
        "overlapped": {name: r["overlapped"] for name, r in results.items()},
        "ms_per_step": {name: r["ms_per_step"] for name, r in results.items()},
        "ratio_to_ground_truth": {name: round(r["steps_per_s"] / gt, 3) for name, r in results.items()},
        "configs": {name: {"encoder_every": r["encoder_every"], **r["agent"]} for name, r in results.items()},
        "timed_steps": args.timed_steps, "chunk": args.chunk, "learning_starts": args.learning_starts,
        "torch_threads": args.torch_threads})
    print(json.dumps(line))


if __name__ == "__main__":
    main()
