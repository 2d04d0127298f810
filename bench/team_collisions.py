"""Team collisions bench: in a team of several seekers, which seeker ends an episode, and what the others do.

A team of K seekers fails as soon as any one of them touches an obstacle or another seeker. This bench plays a
trained team's fixed evaluation episodes (the seeds ``l2c eval`` uses, messages live, in process) and records for
each episode its outcome, the seeker(s) in the ending contact, whether that seeker was then the closest to the
person, and how far each seeker flew and ended from the person. It tells a seeker left idle or wandering (far from
the person at the end after flying a long way) from one that crashes on its way. Who touched is the world's own record
(``World.touching_seekers``, over every physics step of the last decision); where two seekers touch something in
the same decision and one of them is the closest, the episode counts for the closest.

``--hold closest|farthest`` holds one seeker still (it hovers, whatever its actor says; it still observes and
speaks), the one closest to or farthest from the person at the episode's start, and lets the others fly: how well
each seeker of a trained team does without its teammate's flying, on the same episodes.

    MUJOCO_GL=egl .venv/bin/python bench/team_collisions.py runs/teams/k2_m2/seed0 --episodes 100
    MUJOCO_GL=egl .venv/bin/python bench/team_collisions.py runs/teams/k2_m2/seed0 --episodes 100 --hold farthest

It writes ``--out`` (one JSON line per episode, then the summary) where given, and ends by printing one line of JSON.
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

import torch  # noqa: E402

from bench.informed_env import hover_actions  # noqa: E402
from deploy.build.policies import load_team  # noqa: E402
from deploy.cli.evaluate import EvalConfig  # noqa: E402
from deploy.report import evaluation  # noqa: E402

HOLD_RULES = ("closest", "farthest")


class HeldSeeker:
    """The task with one seeker held still: at each reset, the one ``rule`` names (closest to or farthest from the
    person at the start) hovers whatever its action says, for the whole episode."""

    def __init__(self, env: Any, rule: str) -> None:
        if rule not in HOLD_RULES:
            raise ValueError(f"hold={rule!r}: must be one of {HOLD_RULES}")
        self.env, self.rule = env, rule
        self.held: str | None = None

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        out = self.env.reset(seed=seed, options=options)
        distances = self.env.world.distances()
        index = int(np.argmin(distances) if self.rule == "closest" else np.argmax(distances))
        self.held = self.env.config.seeker_names[index]
        return out

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        return self.env.step({**actions, **hover_actions(self.env, [self.held] if self.held else [])})

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


def play(env: Any, team: Any, seed: int) -> dict[str, Any]:
    """One live episode; where each seeker went and, if it ended in a collision, who touched."""
    positions: list[np.ndarray] = []
    distances: list[list[float]] = []

    def watch(env_: Any, _record: Any) -> None:
        world = env_.world
        positions.append(np.array([world.uav_xy(i) for i in range(len(world.seekers))]))
        distances.append(world.distances())

    result, _ = evaluation.run_episode(env, team.policy, seed, "live", observer=watch)
    track = np.array(positions)
    flown = np.linalg.norm(np.diff(track, axis=0), axis=2).sum(axis=0) if len(track) > 1 else np.zeros(track.shape[1])
    end = distances[-1]
    touching = list(env.world.touching_seekers) if result.collision else []  # over the last decision's physics
    closest = int(np.argmin(end))
    return {"seed": seed, "reason": result.reason, "collision": result.collision, "length": result.length,
            "touching": touching, "closest_at_end": closest, "closest_touched": closest in touching,
            "start_distance_m": [round(float(d), 2) for d in distances[0]],
            "end_distance_m": [round(float(d), 2) for d in end],
            "flown_m": [round(float(f), 2) for f in flown]}


def summarize(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    city = [e for e in episodes if e["collision"] not in (None, "uav", "person")]
    far = [e["end_distance_m"][j] for e in episodes for j in range(len(e["end_distance_m"]))
           if j != e["closest_at_end"]]
    return {
        "episodes": len(episodes),
        "successes": sum(e["reason"] == "success" for e in episodes),
        "reasons": {r: sum(e["reason"] == r for e in episodes) for r in sorted({str(e["reason"]) for e in episodes})},
        "city_collisions": len(city),
        "city_collisions_by_the_closest_seeker": sum(e["closest_touched"] for e in city),
        "city_collisions_by_another_seeker": sum(bool(e["touching"]) and not e["closest_touched"] for e in city),
        "city_collisions_unattributed": sum(not e["touching"] for e in city),
        "seeker_collisions": sum(e["collision"] == "uav" for e in episodes),
        "other_seekers_end_distance_m_median": round(float(np.median(far)), 2) if far else None,
        "other_seekers_ending_beyond_15m": sum(d > 15.0 for d in far),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="an l2c up or l2c train run folder (or a policy file) of a team of seekers")
    parser.add_argument("--episodes", type=int, default=100, help="fixed evaluation episodes (l2c eval's seeds)")
    parser.add_argument("--seed", type=int, default=EvalConfig.seed,
                        help="first index of the evaluation set, as l2c eval --seed (the same default: the episodes "
                             "of the runners' final evaluations)")
    parser.add_argument("--hold", choices=HOLD_RULES, default=None,
                        help="hold one seeker still all episode (it hovers): the one closest to or farthest from the "
                             "person at the start; the others fly as trained")
    parser.add_argument("--out", type=Path, default=None, help="write each episode and the summary here (JSON lines)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    team = load_team(args.run)
    env = evaluation.task_env(team, {})
    try:
        if not hasattr(env, "world"):
            parser.error(f"{args.run}: not a team of the urban task's seekers")
        if args.hold:
            if len(env.config.seeker_names) < 2:
                parser.error(f"--hold: {args.run} has one seeker; holding it still leaves nobody flying")
            env = HeldSeeker(env, args.hold)
        episodes = [play(env, team, seed) for seed in evaluation.evaluation_seeds(args.seed, args.episodes)]
    finally:
        env.close()
    summary = {"bench": "team_collisions", "run": args.run, "env_steps": team.env_steps, "hold": args.hold,
               **summarize(episodes)}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("".join(json.dumps(e) + "\n" for e in episodes) + json.dumps(summary) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
