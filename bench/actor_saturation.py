"""How saturated are the trained actors? Reads serial-trainer checkpoints (``runs/learn_vector/*/checkpoint.pt``).

A tanh actor whose pre-activations grow large outputs its bounds and passes almost no gradient back
(tanh'(13) ~ 1e-11, below Adam's epsilon), so it cannot leave them whatever the critic asks. For each
checkpoint and agent this prints, over the last ``--frames`` observations of the checkpoint's replay
(what the agent acted on lately), the mean |pre-tanh| per action entry and the fraction of entries
beyond 0.99 in magnitude. Ends with one JSON line.

    .venv/bin/python bench/actor_saturation.py runs/learn_vector/*/checkpoint.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.learner import SATURATED  # noqa: E402
from common.checkpoint import safe_load  # noqa: E402
from deploy.build.policies import load_team  # noqa: E402


def saturation(path: Path, frames: int) -> dict:
    team = load_team(path)  # the actors as l2c eval builds them from the checkpoint's config
    replay = safe_load(path)["replay"]
    last = np.arange(max(0, replay["filled"] - frames), replay["filled"])
    out: dict = {"checkpoint": str(path), "env_step": team.env_steps, "agents": []}
    for i, learner in enumerate(team.policy.learners):
        if learner.actor is None:
            continue
        segments = sorted((k for k in replay if k.startswith(f"obs_{i}_")), key=lambda k: int(k.split("_")[2]))
        obs = torch.from_numpy(np.concatenate([replay[k][last] for k in segments], 1)).float()
        with torch.no_grad():
            action, pre = learner.actor(obs)
        out["agents"].append({
            "index": i,
            "pre_tanh_abs_mean_per_entry": [round(float(v), 2) for v in pre.abs().mean(0)],
            "saturated_fraction_per_entry": [round(float(v), 2) for v in (action.abs() > SATURATED).float().mean(0)],
            "saturated_fraction": round(float((action.abs() > SATURATED).float().mean()), 3)})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path, help="serial-trainer checkpoint files")
    p.add_argument("--frames", type=int, default=5000, help="last replay frames to run the actors on")
    args = p.parse_args()
    rows = []
    for path in args.checkpoints:
        row = saturation(path, args.frames)
        rows.append(row)
        print(f"{path.parent.name} @ {row['env_step']}")
        for a in row["agents"]:
            print(f"  agent {a['index']}: |pre-tanh| {a['pre_tanh_abs_mean_per_entry']}  "
                  f"saturated {a['saturated_fraction_per_entry']}  (all: {a['saturated_fraction']})")
    print(json.dumps({"bench": "actor_saturation", "runs": [
        {"run": Path(r["checkpoint"]).parent.name, "env_step": r["env_step"],
         "saturated_fraction_per_agent": [a["saturated_fraction"] for a in r["agents"]]} for r in rows]}))


if __name__ == "__main__":
    main()
