"""Oracle teams bench: what flying straight at the person makes, per team shape, on the fixed evaluation episodes.

Every seeker flies the hand-written policy of ``simulator.oracle.greedy_action`` (it knows where the person is,
turns toward it and flies once roughly facing it; it ignores obstacles and its teammates), every observer hovers,
on the task's own rules and the episodes ``l2c eval`` plays (its seeds, from ``--seed``). No learning and no
messages: the figure says how often the straight lines are clear for a team of that shape, so a learned team's
shortfall can be told from the task's own difficulty (issue 30: two seekers learn to 0.60-0.71 where one learns
to 0.98).

    MUJOCO_GL=egl .venv/bin/python bench/oracle_teams.py --shapes k1_m1 k1_m2 k2_m2 --episodes 100

Ends by printing one line of JSON (per shape: success rate, the episodes' endings, the collisions by kind);
``--out`` writes the same, indented.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from bench.teams import parse_shape  # noqa: E402
from deploy.cli.evaluate import EvalConfig  # noqa: E402
from deploy.report import evaluation  # noqa: E402
from simulator import parallel_env  # noqa: E402
from simulator.oracle import greedy_action  # noqa: E402


def play(env: Any, seed: int, options: dict | None = None) -> dict[str, Any]:
    """One episode of greedy seekers and hovering observers; how it ended. ``options`` as the env's reset takes
    them (a pinned start)."""
    env.reset(seed=seed, options=options)
    world, seekers = env.world, list(env.config.seeker_names)
    while env.agents:
        actions = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents}
        for i, name in enumerate(seekers):
            actions[name] = greedy_action(world.uav_state(i).vector(), world.person_xy)
        _, _, terminated, truncated, infos = env.step(actions)
        if any(terminated.values()) or any(truncated.values()):
            info = next(iter(infos.values()))
            return {"seed": seed, "reason": info["reason"], "collision": info.get("collision"), "length": info["step"]}
    raise RuntimeError(f"episode {seed} ended without a terminal step")


def shape_figures(shape: str, seeds: list[int]) -> dict[str, Any]:
    seekers, observers = parse_shape(shape)
    # The ground-truth observation: the same world and rules, no rendering (nothing here looks at an image).
    env = parallel_env(observation="ground_truth", seekers=seekers, observers=observers)
    try:
        episodes = [play(env, seed) for seed in seeds]
    finally:
        env.close()
    reasons = [e["reason"] for e in episodes]
    kinds = [str(e["collision"]) for e in episodes if e["collision"]]
    return {"seekers": seekers, "observers": observers, "episodes": len(episodes),
            "success_rate": reasons.count("success") / len(episodes),
            "reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
            "collisions": {k: kinds.count(k) for k in sorted(set(kinds))}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--shapes", nargs="+", default=["k1_m1", "k1_m2", "k2_m2"],
                        help="team shapes, k<seekers>_m<observers>")
    parser.add_argument("--episodes", type=int, default=100, help="fixed evaluation episodes (l2c eval's seeds)")
    parser.add_argument("--seed", type=int, default=EvalConfig.seed,
                        help="first index of the evaluation set, as l2c eval --seed (the same default)")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures here (JSON)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: need at least 1")
    for shape in args.shapes:
        try:
            parse_shape(shape)
        except ValueError as e:
            parser.error(str(e))
    seeds = evaluation.evaluation_seeds(args.seed, args.episodes)
    result = {"bench": "oracle_teams", "policy": "simulator.oracle.greedy_action", "seed": args.seed,
              "shapes": {shape: shape_figures(shape, seeds) for shape in args.shapes}}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
