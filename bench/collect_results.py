"""Writes the headline JSONs of bench/results/ from the runs kept in bench/results/archive/.

Each bench's ``bench/results/<bench>.json`` is its current headline for the commands' default where the bench
measures it. Most benches write that file themselves; for these five it is collected from archived runs:

- ``learn_vector.json``: the default preset's five seeds (the per-seed JSONs of the tag
  ``critic_f16_k200_atsending_rec10_nonoise_relabel_q0``), under the reward names ``bench/learn_vector.py
  --aggregate`` reports, plus each seed's Wilson interval at 100k and the pooled one; ``learn_vector.png`` is the
  aggregate's plot of that tag.
- ``learn_pixels.json``: the default preset from the cameras (``keypoints_frozen_lean``) as the headline, beside the
  other configs of ``bench/learn_pixels.py``, each with its curve's intervals.
- ``bandwidth.json``: ``bandwidth_default.json`` (``bench/bandwidth.py --learn-preset default ...``, schema 6).
- ``bus_overhead.json``: ``bus_overhead_interleaved.json`` (the latest interleaved run).
- ``actor_saturation.json``: the last JSON line of each ``actor_saturation_*.log``.

Reads only JSON and text (no torch); changes no figure. ``python bench/collect_results.py`` rewrites the five files.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from deploy.report.stats import wilson_interval  # noqa: E402  (numpy only: no torch)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
ARCHIVE = RESULTS / "archive"

LEARN_VECTOR_TAG = "critic_f16_k200_atsending_rec10_nonoise_relabel_q0_"
LEARN_VECTOR_COMMAND = (
    ".venv/bin/python bench/learn_vector.py --rewards paper --seeds S --steps 100000 --eval-every 10000 "
    "--eval-episodes 100 --hidden 128 --batch 128 --actors-learn-at critic --actor-sync-every 200 "
    "--update-wire-dtype float16 --acting-statistics at_sending --message-reconstruction 10 --message-noise 0 0 "
    "--relabel-messages --message-q-weight 0 --tag critic_f16_k200_atsending_rec10_nonoise_relabel_q0   # S = 0 ... 4")


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def learn_vector() -> dict:
    aggregate = json.loads((ARCHIVE / f"learn_vector_{LEARN_VECTOR_TAG.rstrip('_')}.json").read_text())
    files = sorted(ARCHIVE.glob(f"learn_vector_{LEARN_VECTOR_TAG}paper_s*.json"))
    runs = [json.loads(p.read_text()) for p in files]
    episodes = runs[0]["config"]["eval_episodes"]
    finals = [r["curve"][-1] for r in runs]
    successes = sum(round(f["eval/success_rate"] * episodes) for f in finals)
    low, high = wilson_interval(successes, episodes * len(runs))
    out = {k: v for k, v in aggregate.items() if k != "png"}
    out.update({
        "preset": "default (the commands' default; called lean before 2026-12-20)",
        "command": LEARN_VECTOR_COMMAND,
        "aggregate_command": ".venv/bin/python bench/learn_vector.py --aggregate --rewards paper "
                             "--tag critic_f16_k200_atsending_rec10_nonoise_relabel_q0",
        "sources": [rel(p) for p in files],
        "eval_episodes": episodes,
        "paper_final_success_rate_ci95_per_seed": [
            [round(f["eval/success_rate_ci95_low"], 3), round(f["eval/success_rate_ci95_high"], 3)] for f in finals],
        "paper_final_successes_pooled": [successes, episodes * len(runs)],
        "paper_final_success_rate_pooled_ci95": [round(low, 3), round(high, 3)],
        "paper_curve_per_seed": [[{"env_step": h["env_step"], "success_rate": h["eval/success_rate"],
                                   "zero_messages_success_rate": h.get("eval_zero_messages/success_rate")}
                                  for h in r["curve"]] for r in runs],
        "png": "bench/results/learn_vector.png",
    })
    shutil.copyfile(ARCHIVE / f"learn_vector_{LEARN_VECTOR_TAG.rstrip('_')}.png", RESULTS / "learn_vector.png")
    return out


def learn_pixels() -> dict:
    aggregate = json.loads((ARCHIVE / "learn_pixels.json").read_text())
    out: dict = {"bench": "learn_pixels", "headline": "keypoints_frozen_lean",
                 "headline_preset": "default (the commands' default; called lean before 2026-12-20)"}
    for config in ("keypoints_frozen_lean", "keypoints_frozen", "keypoints", "paper"):
        entry = dict(aggregate[config])
        curves, commands, sources = [], [], []
        for seed in entry["seeds"]:
            path = ARCHIVE / f"learn_pixels_{config}_s{seed}.json"
            run = json.loads(path.read_text())
            sources.append(rel(path))
            commands.append(run.get("command"))
            curves.append([{"env_step": h["env_step"], "success_rate": h["eval/success_rate"],
                            "ci95": [round(h["eval/success_rate_ci95_low"], 3),
                                     round(h["eval/success_rate_ci95_high"], 3)],
                            "zero_messages_success_rate": h.get("eval_zero_messages/success_rate")}
                           for h in run["curve"]])
        entry.update({"curve_per_seed": curves, "command_per_seed": commands, "sources": sources})
        out[config] = entry
    out["png"] = "bench/results/learn_pixels.png"
    return out


SCRATCH = re.compile(r"--out /\S+")
"""A run's scratch folder in its recorded command: a path on the machine that ran it, not in this repository."""


def copied(name: str) -> dict:
    figures = json.loads((ARCHIVE / name).read_text())
    if isinstance(figures.get("command"), str):
        figures["command"] = SCRATCH.sub("--out <scratch folder>", figures["command"])
    return {**figures, "source": rel(ARCHIVE / name)}


def actor_saturation() -> dict:
    """Each group's log's last line, with the exact command that wrote the log (its runs, in the log's order)."""
    out: dict = {"bench": "actor_saturation", "command": [],
                 "measured": "not the commands' default: the learn_vector runs of 2026-12-15 (archive/learn_vector.md)"}
    for log in sorted(ARCHIVE.glob("actor_saturation_*.log")):
        last = json.loads(log.read_text().strip().splitlines()[-1])
        checkpoints = " ".join(f"runs/learn_vector/{run['run']}/checkpoint.pt" for run in last["runs"])
        command = f".venv/bin/python bench/actor_saturation.py {checkpoints} > archive/{log.name}"
        out["command"].append(command)
        out[log.stem.removeprefix("actor_saturation_")] = {"source": rel(log), "command": command, "runs": last["runs"]}
    return out


def main() -> None:
    built = {"learn_vector": learn_vector(), "learn_pixels": learn_pixels(),
             "bandwidth": copied("bandwidth_default.json"), "bus_overhead": copied("bus_overhead_interleaved.json"),
             "actor_saturation": actor_saturation()}
    for name, figures in built.items():
        (RESULTS / f"{name}.json").write_text(json.dumps(figures, indent=1) + "\n")
        print(f"bench/results/{name}.json")


if __name__ == "__main__":
    main()
