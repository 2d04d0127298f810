"""Learning bench: the urban task with images replaced by ground truth.

UAV 2 observes the person's and UAV 1's positions, UAV 1 only its own state, so UAV 1 can
find the person only through UAV 2's messages. For each reward ('shaped', 'paper') and seed,
trains with the serial trainer, evaluates the deterministic policy on 100 fixed-seed
episodes (and again with all messages zeroed) every --eval-every env steps, and writes one
JSON per run (bench/results/archive/learn_vector_<reward>_s<seed>.json) as soon as it finishes, so
the bench is incremental: finished runs are skipped, an interrupted run resumes from its
checkpoint. ``--aggregate`` prints the curves, writes the PNG and the summary JSON beside them (archive/);
``bench/collect_results.py`` writes the headline learn_vector.json.

Target: >= 95% success within 100k env steps.

``--presets paper_td3 paper`` compares whole presets (deploy/build/presets/*.toml, each as it is: only the
task, the budget and the evaluation are set here) through ``l2c sweep``: resumable runs under
runs/presets_vector/, results in bench/results/archive/presets_vector.{md,json,png} with 95% intervals.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from critic.config import MESSAGE_GRADIENTS  # noqa: E402
from deploy.report.stats import nan_to_none  # noqa: E402
from deploy.serial.config import serial_preset  # noqa: E402
from deploy.serial.trainer import SerialTrainer, first_step_reaching  # noqa: E402

RESULTS = ROOT / "bench" / "results"
RUNS = RESULTS / "archive"
"""Per-run curves and this script's own aggregates (the headline learn_vector.json: bench/collect_results.py)."""


def given(**values: object) -> dict:
    """The config fields whose flags were given (not None); the others stay the preset's."""
    return {name: value for name, value in values.items() if value is not None}


def agent_overrides(args: argparse.Namespace) -> dict:
    """The AgentConfig fields whose flags were given."""
    start, final = args.message_noise or (None, None)
    return given(action_l2=args.action_l2, message_l2=args.message_l2, pre_tanh_bound=args.pre_tanh_bound,
                 message_reconstruction=args.message_reconstruction, message_q_weight=args.message_q_weight,
                 message_noise_std=start, message_noise_std_final=final)


def run_one(reward: str, seed: int, args: argparse.Namespace) -> dict:
    out = RUNS / f"learn_vector_{args.tag}{reward}_s{seed}.json"
    if out.exists():
        return json.loads(out.read_text())
    env_kwargs = json.dumps({"observation": "ground_truth", "reward": reward})
    env = "bench.informed_env:parallel_env" if args.informed else "simulator:parallel_env"
    cfg = serial_preset(args.preset, env=env, env_kwargs=env_kwargs,
                        total_steps=args.steps, seed=seed, eval_every=args.eval_every,
                        eval_episodes=args.eval_episodes, learning_starts=args.learning_starts,
                        updates_per_step=args.utd, update_wire_dtype=args.update_wire_dtype,
                        actors_learn_at=args.actors_learn_at, actor_sync_every=args.actor_sync_every,
                        run_dir=str(ROOT / "runs" / "learn_vector" / f"{args.tag}{reward}_s{seed}"),
                        checkpoint_every=args.eval_every, resume=True, progress=False,
                        agent=dict(hidden=args.hidden, message_size=args.message_size,
                                   noise_decay_steps=args.noise_decay, acting_statistics=args.acting_statistics,
                                   **agent_overrides(args)),
                 critic=dict(hidden=args.hidden, batch_size=args.batch,
                             gamma=args.gamma, n_step=args.n_step, message_gradient=args.message_gradient,
                             layer_norm=args.critic_layer_norm, relabel_messages=args.relabel_messages,
                             **given(replay_capacity=args.replay_capacity)))
    t0 = time.time()

    def log(tr: SerialTrainer, ev: dict) -> None:
        print(f"[{reward} s{seed}] step {int(ev['env_step']):6d}  "
              f"success {ev['eval/success_rate']:.2f}  zero-msg "
              f"{ev.get('eval_zero_messages/success_rate', float('nan')):.2f}  "
              f"return {ev['eval/mean_return']:8.2f}  ({time.time() - t0:5.0f} s)", flush=True)

    with SerialTrainer(cfg) as tr:  # its envs are closed however the run ends
        hist = tr.train(log)
    res = {"reward": reward, "seed": seed, "steps": args.steps, "preset": args.preset,
           "curve": hist, "wall_s": time.time() - t0,
           "first_step_95pct": first_step_reaching(hist, "eval/success_rate", 0.95),
           "config": {k: v for k, v in vars(args).items() if k not in ("aggregate",)}}
    out.write_text(json.dumps(nan_to_none(res), indent=1))
    return res


LOG_LINE = re.compile(r"^\[(\w+) s(\d+)\] step\s+(\d+)\s+success ([\d.]+)\s+zero-msg "
                      r"([\d.na]+)\s+return\s+(-?[\d.]+)")


def own_files(tag: str, suffix: str) -> list[Path]:
    """The per-run results of ``tag``, learn_vector_<tag><reward>_s<seed>.json (or .log; a log may hold several seeds,
    learn_vector_<tag><reward>.log), and not those of a longer tag that starts with this one."""
    seed = r"_s\d+" if suffix == "json" else r"(_s\d+)?"
    own = re.compile(rf"learn_vector_{re.escape(tag)}(shaped|paper|potential){seed}\.{suffix}")
    return [p for p in sorted(RUNS.glob(f"learn_vector_{tag}*.{suffix}")) if own.fullmatch(p.name)]


def partial_runs(tag: str, done: set) -> list[dict]:
    """Curves of unfinished runs, parsed from the bench logs (learn_vector_<tag><reward>.log)."""
    curves: dict = {}
    for log in own_files(tag, "log"):
        for line in log.read_text().splitlines():
            m = LOG_LINE.match(line)
            if not m or (m[1], int(m[2])) in done:
                continue
            curves.setdefault((m[1], int(m[2])), []).append({
                "env_step": float(m[3]), "eval/success_rate": float(m[4]),
                "eval_zero_messages/success_rate": float(m[5]), "eval/mean_return": float(m[6])})
    return [{"reward": r, "seed": s, "curve": c, "partial": True, "wall_s": math.nan,
             "first_step_95pct": first_step_reaching(c, "eval/success_rate", 0.95)}
            for (r, s), c in sorted(curves.items())]


def aggregate(args: argparse.Namespace) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(p.read_text()) for p in own_files(args.tag, "json")]
    runs += partial_runs(args.tag, {(r["reward"], r["seed"]) for r in runs})
    summary: dict = {"bench": "learn_vector", "tag": args.tag or "main"}
    rewards = [reward for reward in ("shaped", "paper") if any(r["reward"] == reward for r in runs)] or ["paper"]
    fig, axes = plt.subplots(1, len(rewards), figsize=(5.5 * len(rewards) + 0.5, 4), sharey=True, squeeze=False)
    axes = axes[0]
    for ax, reward in zip(axes, rewards, strict=True):
        rs = [r for r in runs if r["reward"] == reward]
        for r in rs:
            steps = [h["env_step"] for h in r["curve"]]
            col = f"C{r['seed']}"
            ax.plot(steps, [h["eval/success_rate"] for h in r["curve"]], "-o", ms=3, color=col,
                    label=f"seed {r['seed']}" + (" (unfinished)" if r.get("partial") else ""))
            ax.plot(steps, [h.get("eval_zero_messages/success_rate", math.nan)
                            for h in r["curve"]], "--", alpha=0.6, color=col,
                    label=f"seed {r['seed']}, messages zeroed")
        ax.axhline(0.95, color="k", lw=0.8, ls=":")
        ax.set_title(f"reward = {reward}")
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if rs:
            ax.legend(fontsize=7)
        print(f"\nreward={reward}")
        for r in rs:
            print(f"  seed {r['seed']}: " + "  ".join(
                f"{int(h['env_step']) // 1000}k:{h['eval/success_rate']:.2f}"
                f"/{h.get('eval_zero_messages/success_rate', math.nan):.2f}"
                for h in r["curve"]) + f"   first>=95%: {r['first_step_95pct']}"
                + ("  (unfinished)" if r.get("partial") else ""))
        if rs:
            finals = [r["curve"][-1]["eval/success_rate"] for r in rs]
            zeros = [r["curve"][-1].get("eval_zero_messages/success_rate", math.nan) for r in rs]
            bests = [max(h["eval/success_rate"] for h in r["curve"]) for r in rs]
            summary[f"{reward}_seeds"] = len(rs)
            summary[f"{reward}_final_success_rate_mean"] = sum(finals) / len(finals)
            summary[f"{reward}_final_success_rate_per_seed"] = finals
            summary[f"{reward}_best_success_rate_per_seed"] = bests
            summary[f"{reward}_final_success_rate_zero_messages_per_seed"] = zeros
            summary[f"{reward}_first_env_steps_to_95pct_per_seed"] = [
                r["first_step_95pct"] for r in rs]
            summary[f"{reward}_wall_s_per_seed"] = [r["wall_s"] for r in rs]
            summary[f"{reward}_last_env_step_per_seed"] = [r["curve"][-1]["env_step"] for r in rs]
            summary[f"{reward}_unfinished_seeds"] = [r["seed"] for r in rs if r.get("partial")]
    axes[0].set_ylabel("success rate (100 fixed-seed episodes)")
    fig.tight_layout()
    png = RUNS / f"learn_vector{('_' + args.tag.rstrip('_')) if args.tag else ''}.png"
    fig.savefig(png, dpi=110)
    summary["png"] = str(png.relative_to(ROOT))
    summary = nan_to_none(summary)
    (RUNS / f"learn_vector{('_' + args.tag.rstrip('_')) if args.tag else ''}.json"
     ).write_text(json.dumps(summary, indent=1))
    return summary


def presets_vector(args: argparse.Namespace) -> int:
    """Presets against each other on the vector task, through l2c sweep (deploy/cli/sweep.py)."""
    from deploy.cli.sweep import SweepConfig
    from deploy.cli.sweep import run as sweep

    env_kwargs = json.dumps({"observation": "ground_truth", "reward": args.rewards[0]})
    return sweep(SweepConfig(env="simulator:parallel_env", env_kwargs=env_kwargs, total_steps=args.steps,
                             eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                             checkpoint_every=args.eval_every, preset=args.presets, seeds=args.seeds,
                             out=str(ROOT / "runs" / "presets_vector"), results_dir=str(RUNS),
                             name="presets_vector", aggregate_only=args.aggregate))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--presets", nargs="+", default=None,
                   help="compare these presets as they are (l2c sweep) on the first of --rewards")
    p.add_argument("--rewards", nargs="+", default=["shaped", "paper"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--learning-starts", type=int, default=2_000)
    p.add_argument("--utd", type=float, default=1.0, help="updates per env step")
    p.add_argument("--update-wire-dtype", default="float32", choices=["float32", "float16"],
                   help="how update traffic would travel (the serial trainer rounds as the wire would)")
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--message-size", type=int, default=4)
    p.add_argument("--noise-decay", type=int, default=50_000)
    p.add_argument("--gamma", type=float, default=0.95)
    p.add_argument("--n-step", type=int, default=1)
    p.add_argument("--preset", default="paper_td3")
    p.add_argument("--actors-learn-at", default="agents", choices=["agents", "critic"],
                   help="agents: the paper's update round; critic: the critic trains copies of the actors and sends "
                        "their weights every --actor-sync-every transitions (LearnConfig.actors_learn_at)")
    p.add_argument("--actor-sync-every", type=int, default=1000,
                   help="with --actors-learn-at critic: transitions between two weight sendings")
    p.add_argument("--acting-statistics", choices=("own", "at_sending"), default="own",
                   help="with --actors-learn-at critic: the input statistics the agents act with "
                        "(AgentConfig.acting_statistics)")
    p.add_argument("--message-gradient", choices=MESSAGE_GRADIENTS, default="critic",
                   help="how the messages learn (CriticConfig.message_gradient): critic, dQ/dm where sent (the paper); "
                        "listeners, through the listeners' actors at the next step (needs --actors-learn-at critic)")
    p.add_argument("--action-l2", type=float, default=None,
                   help="weight of the L2 penalty on the actors' pre-tanh outputs (AgentConfig.action_l2); "
                        "default: the preset's")
    p.add_argument("--message-l2", type=float, default=None,
                   help="weight of the L2 penalty on the messages' pre-tanh outputs alone (AgentConfig.message_l2); "
                        "default: the preset's")
    p.add_argument("--message-reconstruction", type=float, default=None,
                   help="weight of the loss that makes each message a linear code of its speaker's own observation "
                        "(AgentConfig.message_reconstruction); default: the preset's")
    p.add_argument("--message-q-weight", type=float, default=None,
                   help="scale of the critic's dQ/dm on the messages in the actors' step "
                        "(AgentConfig.message_q_weight; 0 with --message-reconstruction: the messages learn only to "
                        "code what their speaker sees); "
                        "default: the preset's")
    p.add_argument("--replay-capacity", type=int, default=None,
                   help="transitions the critic's replay keeps (CriticConfig.replay_capacity); default: the preset's")
    p.add_argument("--relabel-messages", action="store_true",
                   help="every sampled message as the speakers' current actors would send it "
                        "(CriticConfig.relabel_messages; needs --actors-learn-at critic)")
    p.add_argument("--critic-layer-norm", action="store_true",
                   help="a LayerNorm after each hidden layer of the critic's Q networks (CriticConfig.layer_norm)")
    p.add_argument("--informed", action="store_true",
                   help="UAV 1 also observes where the person is (bench/informed_env.py): the control task alone, "
                        "with what perfect messages could tell it")
    p.add_argument("--pre-tanh-bound", type=float, default=None,
                   help="where the actors' pre-tanh outputs stop (AgentConfig.pre_tanh_bound); default: the preset's")
    p.add_argument("--message-noise", type=float, nargs=2, metavar=("START", "FINAL"), default=None,
                   help="std of the exploration noise on the messages, at the start and after --noise-decay steps "
                        "(AgentConfig.message_noise_std, message_noise_std_final); default: the preset's")
    p.add_argument("--tag", default="", help="prefix of result files (variants)")
    p.add_argument("--aggregate", action="store_true", help="only aggregate finished runs")
    args = p.parse_args()
    if args.tag and not args.tag.endswith("_"):
        args.tag += "_"
    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.presets:
        sys.exit(presets_vector(args))
    if not args.aggregate:
        for seed in args.seeds:
            for reward in args.rewards:
                run_one(reward, seed, args)
    summary = aggregate(args)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
