"""Message content bench: how much of where the person and the seekers are each observer's message says.

An observer's message is a code of what it sees (``AgentConfig.message_reconstruction``). This bench plays a trained
team's fixed evaluation episodes (``l2c eval``'s seeds, messages live, in process) and fits, per observer, a linear
map (least squares with a bias) from what it sent at each step to the world x, y of the person (only the steps where
the person stands in that observer's view) and of each seeker; and the same from the observer's whole observation
(its image features among it), the most a code of it could say. Fitted on the even episodes, scored on the odd ones:
the held-out R^2 per target, 1 saying all of it, 0 nothing more than its mean. A code that leaves out the person
while its observation holds it is too narrow for what the observer sees.

    MUJOCO_GL=egl .venv/bin/python bench/message_content.py runs/cam/own_sum_s0 --episodes 40

It ends by printing one line of JSON.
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

from deploy.build.policies import load_team  # noqa: E402
from deploy.cli.evaluate import EvalConfig  # noqa: E402
from deploy.report import evaluation  # noqa: E402

RIDGE = 0.01
"""Ridge weight per training row on the standardised inputs: an episode's person stands still, so a few dozen
episodes give few distinct positions, and an unpenalised fit on a whole observation learns each episode by heart."""


def held_out_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray) -> float | None:
    """R^2 on the rows not in ``train`` of the ridge fit y ~ [x, 1] on the rows in ``train`` (mean over y's
    columns); None with too few rows on either side."""
    test = ~train
    if train.sum() < 2 or test.sum() < 2:
        return None
    mean, std = x[train].mean(0), x[train].std(0) + 1e-6
    z = (x - mean) / std
    y_mean = y[train].mean(0)
    gram = z[train].T @ z[train] + RIDGE * train.sum() * np.eye(x.shape[1])
    w = np.linalg.solve(gram, z[train].T @ (y[train] - y_mean))
    err = ((z[test] @ w + y_mean - y[test]) ** 2).sum(0)
    var = ((y[test] - y[test].mean(0)) ** 2).sum(0)
    return round(float(np.mean(1.0 - err / np.maximum(var, 1e-12))), 3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="an l2c up or l2c train run folder (or a policy file) of the urban task")
    parser.add_argument("--episodes", type=int, default=40, help="fixed evaluation episodes (l2c eval's seeds)")
    parser.add_argument("--seed", type=int, default=EvalConfig.seed, help="first index of the evaluation set")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    team = load_team(args.run)
    env = evaluation.task_env(team, {})
    policy = team.policy
    rows: list[dict[str, Any]] = []
    observed: list[list[np.ndarray]] = []
    act = policy.act

    def act_and_keep(obs: Any) -> Any:
        observed.append([np.asarray(o, np.float32).copy() for o in obs])
        return act(obs)

    policy.act = act_and_keep  # type: ignore[method-assign]
    try:
        if not hasattr(env, "world"):
            parser.error(f"{args.run}: not a team of the urban task")
        observers = [policy.names.index(name) for name in env.observers]
        for episode, seed in enumerate(evaluation.evaluation_seeds(args.seed, args.episodes)):
            def watch(env_: Any, record: Any, episode: int = episode) -> None:
                if record.step == 0 or not observed:
                    return
                world = env_.world
                rows.append({"episode": episode, "obs": observed[-1], "sent": [np.asarray(m) for m in record.messages],
                             "person": np.asarray(world.person_xy, np.float64).copy(),
                             "seekers": np.array([world.uav_xy(i) for i in range(len(world.seekers))]),
                             "in_view": [env_.person_in_view(k) for k in range(len(env_.observers))]})
            observed.clear()
            evaluation.run_episode(env, policy, seed, "live", observer=watch)
    finally:
        env.close()
    train = np.array([r["episode"] % 2 == 0 for r in rows])
    report: dict[str, Any] = {}
    for k, j in enumerate(observers):
        name = policy.names[j]
        sent = np.array([r["sent"][j] for r in rows], np.float64)
        obs = np.array([r["obs"][j] for r in rows], np.float64)
        seen = np.array([r["in_view"][k] for r in rows])
        person = np.array([r["person"] for r in rows])
        entry: dict[str, Any] = {"steps": len(rows), "steps_person_in_view": int(seen.sum())}
        for source, x in (("message", sent), ("observation", obs)):
            entry[f"{source}_r2_person_xy_in_view"] = held_out_r2(x[seen], person[seen], train[seen])
            for s in range(rows[0]["seekers"].shape[0]):
                seeker = np.array([r["seekers"][s] for r in rows])
                entry[f"{source}_r2_seeker{s + 1}_xy"] = held_out_r2(x, seeker, train)
        report[name] = entry
    print(json.dumps({"bench": "message_content", "run": args.run, "env_steps": team.env_steps,
                      "episodes": args.episodes, "observers": report}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
