"""Learning bench: the urban task from the cameras (the paper's experiment).

UAV 2 sees the intersection from above (RGB 96x96 at the default sizes) and can only talk;
UAV 1 sees three grey frames of its front camera and its own state, and must reach the
person. Each configuration x seed trains with the serial trainer for ``--steps`` env steps;
every ``--eval-every`` steps the deterministic policy is evaluated on ``--eval-episodes``
fixed episodes whose seeds no training episode uses, with messages live and zeroed.

The bench is resumable: each run checkpoints under ``--runs-dir`` at every evaluation and
rewrites ``bench/results/archive/learn_pixels_<config>_s<seed>.json`` (its curve so far, with
``"finished": false`` until the last step); a finished run is skipped, an interrupted one
resumes from its checkpoint. ``--aggregate`` plots every run's curve and writes the summary beside them
(archive/learn_pixels.json|png); ``bench/collect_results.py`` then writes the headline learn_pixels.json.

    .venv/bin/python bench/learn_pixels.py --configs keypoints --seeds 0 1 2
    .venv/bin/python bench/learn_pixels.py --configs paper --seeds 0
    .venv/bin/python bench/learn_pixels.py --aggregate

Targets: >= 90% success within 200k env steps on every seed; success with messages zeroed at
least 40 points lower; the paper-faithful run above the paper's ~25%.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from deploy.build.policies import export_policy  # noqa: E402
from deploy.report.stats import nan_to_none  # noqa: E402
from deploy.serial.config import serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer, first_step_reaching  # noqa: E402

RESULTS = ROOT / "bench" / "results"
RUNS = RESULTS / "archive"
"""Per-run curves and this script's own aggregates (the headline learn_pixels.json: bench/collect_results.py)."""

# Every configuration uses the same task (camera observations, default image sizes, shaped
# reward) and the same networks and batch as bench/learn_vector.py; they differ in the
# learner's preset and the encoder.
CONFIGS: dict[str, dict] = {
    # The encoder this project recommends: keypoints that track the person, pre-trained on the
    # warm-up images, then updated rarely (the slowest time scale), no BatchNorm drift.
    "keypoints": dict(preset="paper_td3", encoder_every=32, agent=dict(
        encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="foreground",
        encoder_pretrain_updates=300, encoder_pretrain_step=1_000)),
    # The same encoder frozen after its pre-training burst: the replay's features never drift.
    "keypoints_frozen": dict(preset="paper_td3", encoder_every=0, agent=dict(
        encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="foreground",
        encoder_pretrain_updates=300, encoder_pretrain_step=1_000)),
    # The frozen encoder shaped by the task after its burst (LearnConfig.feature_gradient_weight): on every actor
    # round the critic's dl_TD/df of the batch goes back through each camera agent's encoder, on its own images.
    "keypoints_shaped": dict(preset="paper_td3", encoder_every=0, feature_gradient_weight=1.0, agent=dict(
        encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="foreground",
        encoder_pretrain_updates=300, encoder_pretrain_step=1_000)),
    # The paper's learner (Algorithm 1: one critic, no smoothing, actor every update, gamma
    # 0.99, encoder step every env step) with the paper's plain MSE conv autoencoder.
    "paper": dict(preset="paper", agent=dict(encoder="conv", decoder="deconv", encoder_norm="batch",
                                             reconstruction="mse")),
}

# The frozen encoder with the default preset (every command's; called lean when these runs were named): the actors
# trained at the critic (weights every 200 transitions as float16), messages that code what their speakers see,
# relabelled.
CONFIGS["keypoints_frozen_default"] = {**CONFIGS["keypoints_frozen"], "preset": "default"}


def result_path(name: str, seed: int) -> Path:
    return RUNS / f"learn_pixels_{name}_s{seed}.json"


def run_one(name: str, seed: int, args: argparse.Namespace) -> dict:
    out = result_path(name, seed)
    if out.exists() and json.loads(out.read_text()).get("finished"):
        return json.loads(out.read_text())
    spec = CONFIGS[name]
    agent = dict(hidden=args.hidden, **spec.get("agent", {}))
    extra = {k: v for k, v in spec.items() if k not in ("preset", "agent")}
    cfg = serial_preset(spec["preset"], env_kwargs=json.dumps({"observation": "camera", "reward": "shaped"}),
                        total_steps=args.steps, seed=seed, eval_every=args.eval_every,
                        eval_episodes=args.eval_episodes, learning_starts=args.learning_starts,
                        run_dir=str(Path(args.runs_dir) / f"{name}_s{seed}"),
                        checkpoint_every=args.checkpoint_every or args.eval_every,
                        resume=True, progress=False, agent=agent,
                        critic=dict(hidden=args.hidden, batch_size=args.batch), **extra)
    t0 = time.time()
    command = " ".join(["bench/learn_pixels.py", "--configs", name, "--seeds", str(seed),
                        "--steps", str(args.steps), "--eval-every", str(args.eval_every),
                        "--eval-episodes", str(args.eval_episodes)]
                       + (["--checkpoint-every", str(args.checkpoint_every)] if args.checkpoint_every else []))

    def write(history: list[dict], finished: bool) -> dict:
        res = {"config": name, "seed": seed, "steps": args.steps, "finished": finished,
               "curve": history, "wall_s_this_sitting": time.time() - t0, "command": command,
               "first_step_90pct": first_step_reaching(history, "eval/success_rate", 0.90),
               "train_config": {"preset": spec["preset"], **{k: v for k, v in spec.items() if k != "preset"}}}
        out.write_text(json.dumps(nan_to_none(res), indent=1))
        return res

    def log(tr: SerialTrainer, ev: dict) -> None:
        print(f"[{name} s{seed}] step {int(ev['env_step']):7d}  success {ev['eval/success_rate']:.2f}  "
              f"zero-msg {ev.get('eval_zero_messages/success_rate', math.nan):.2f}  "
              f"return {ev['eval/mean_return']:8.2f}  ({time.time() - t0:6.0f} s)", flush=True)
        write(tr.history, finished=False)

    with SerialTrainer(cfg) as trainer:  # its envs are closed however the run ends
        history = trainer.train(log)
    # The acting part (actors and encoders, a few MB): `l2c eval` reads it like the checkpoint.
    export_policy(Path(cfg.run_dir) / "checkpoint.pt", RESULTS / "policies" / f"pixels_{name}_s{seed}.pt")
    return write(history, finished=True)


def aggregate() -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(p.read_text()) for p in sorted(RUNS.glob("learn_pixels_*_s*.json"))]
    summary: dict = {"bench": "learn_pixels"}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, r in enumerate(runs):
        steps = [h["env_step"] for h in r["curve"]]
        label = f"{r['config']} s{r['seed']}" + ("" if r["finished"] else " (unfinished)")
        ax.plot(steps, [h["eval/success_rate"] for h in r["curve"]], "-o", ms=3, color=f"C{k}", label=label)
        ax.plot(steps, [h.get("eval_zero_messages/success_rate", math.nan) for h in r["curve"]], "--",
                color=f"C{k}", alpha=0.6, label=f"{label}, messages zeroed")
    ax.axhline(0.9, color="k", lw=0.8, ls=":")
    ax.axhline(0.25, color="r", lw=0.8, ls=":", label="paper (~25%)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate (fixed evaluation episodes)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RUNS / "learn_pixels.png", dpi=110)
    for name in sorted({r["config"] for r in runs}):
        rs = sorted((r for r in runs if r["config"] == name), key=lambda r: r["seed"])
        summary[name] = {
            "seeds": [r["seed"] for r in rs],
            "finished_per_seed": [r["finished"] for r in rs],
            "last_env_step_per_seed": [r["curve"][-1]["env_step"] if r["curve"] else 0 for r in rs],
            "final_success_rate_per_seed": [r["curve"][-1]["eval/success_rate"] if r["curve"] else None
                                            for r in rs],
            "final_success_rate_zero_messages_per_seed": [
                r["curve"][-1].get("eval_zero_messages/success_rate") if r["curve"] else None for r in rs],
            "first_env_steps_to_90pct_per_seed": [r["first_step_90pct"] for r in rs],
        }
        print(f"{name}: " + "; ".join(
            f"s{r['seed']} " + " ".join(f"{int(h['env_step']) // 1000}k:{h['eval/success_rate']:.2f}/"
                                        f"{h.get('eval_zero_messages/success_rate', math.nan):.2f}"
                                        for h in r["curve"]) for r in rs))
    summary["png"] = "bench/results/archive/learn_pixels.png"
    summary = nan_to_none(summary)
    (RUNS / "learn_pixels.json").write_text(json.dumps(summary, indent=1))
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", nargs="+", default=["keypoints"], choices=list(CONFIGS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--eval-every", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--learning-starts", type=int, default=2_000)
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="env steps between checkpoints (0: at every evaluation); a slow run then loses less")
    p.add_argument("--hidden", type=int, default=128, help="actor and critic MLP width")
    p.add_argument("--batch", type=int, default=128, help="critic mini-batch M")
    p.add_argument("--runs-dir", default=str(ROOT / "runs" / "learn_pixels"),
                   help="checkpoints (resume from here)")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--aggregate", action="store_true", help="only aggregate what the runs wrote")
    args = p.parse_args()
    torch.set_num_threads(args.torch_threads)
    if not args.aggregate:
        for seed in args.seeds:
            for name in args.configs:
                run_one(name, seed, args)
    print(json.dumps(aggregate()))


if __name__ == "__main__":
    main()
