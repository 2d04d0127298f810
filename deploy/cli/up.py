"""``l2c up``: start every role of a run on this machine, watch them, stop them cleanly.

The simulator listens on the run's hub port on loopback; the agents, the
critic and this supervisor connect to it (Zenoh peer mode, no router; gossip
lets the peers find each other directly). With ``--groups N`` there are N
simulators (rollout groups, each its own copy of the task with its own episodes,
``sim``, ``sim-g1``, ...): group 0's listens on the hub port and is started
first, the others connect to it like every other role. ``--secure`` makes per-run
certificates and gives every role TLS links with mutual authentication and the
run's access-control rules (``deploy.orchestrate.secure``); ``--bus-*`` reach every role. The run folder collects the
effective configs, one log per role, checkpoints, metrics and the
end-of-run report (bandwidth per topic, learning curve).

This module is the wiring: the pieces are ``deploy.orchestrate``'s (``up_config``: the Config; ``role_plan``: the
roles' configs and processes; ``watcher``: the run's figures and live status; ``supervised_run``: start, watch,
stop; ``in_run_eval``: the evaluations; ``run_report``: the end-of-run report).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
from pathlib import Path

from common.device import DeviceUnavailable, resolve_device
from deploy.cli.command import Command
from deploy.config import save
from deploy.orchestrate.in_run_eval import UpEvaluator
from deploy.orchestrate.role_plan import role_configs, role_processes
from deploy.orchestrate.run_report import final_evaluations, write_run_report
from deploy.orchestrate.supervised_run import ROLE_ENV, supervise
from deploy.orchestrate.supervisor import Supervisor
from deploy.orchestrate.up_config import UpConfig, saved_up_config
from deploy.orchestrate.watcher import RunWatcher, env_steps_so_far

log = logging.getLogger("l2c.up")

Config = UpConfig

RESUME_MAY_CHANGE = frozenset({"steps", "resume", "run", "runs_dir", "port", "max_restarts", "status_every_s",
                               "timeout_s", "eval_every", "eval_episodes", "record_every", "bus",
                               "critic_torch_threads"})
"""What a resumed run may change (its budget, how it is watched, how its roles reach each other: a run
moved to other hosts or behind a router, the critic's threads); everything else is the saved config's."""

RESUME_MAY_CHANGE_HARDWARE = frozenset({"train.device", "train.torch_threads"})
"""Per-process hardware a resumed run may change too: checkpoints are CPU tensors, whatever device wrote them."""


def resolve(config: UpConfig, given: set[str], from_file_or_preset: bool = False) -> UpConfig:
    """With --resume: the run's saved ``config.toml``, where the flags ``given`` may change only
    ``RESUME_MAY_CHANGE``; a flag that conflicts with the saved run is refused, by name."""
    if not config.resume:
        return config
    if "run" not in given:
        raise ValueError("--resume needs --run <the run to continue>")
    folder = Path(config.runs_dir) / config.run
    saved_path = folder / "config.toml"
    if not saved_path.exists():
        raise ValueError(f"--resume: there is no run to continue in {folder} (no {saved_path.name}); "
                         "leave out --resume to start it")
    if from_file_or_preset:
        raise ValueError(f"--resume continues the run with its saved {saved_path}: leave out --preset and --config")
    saved = saved_up_config(saved_path)
    conflicts = []
    for name in sorted(given):
        if name.split(".")[0] in RESUME_MAY_CHANGE or name in RESUME_MAY_CHANGE_HARDWARE:
            continue
        mine, theirs = _get(config, name), _get(saved, name)
        if mine != theirs:
            conflicts.append(f"--{name.replace('.', '-').replace('_', '-')} {mine!r} (the run has {theirs!r})")
    if conflicts:
        raise ValueError("--resume: these flags differ from the run's saved config, which the resumed run keeps: "
                         + "; ".join(conflicts) + " (leave them out, or start a new --run)")
    changed = ({name.split(".")[0] for name in given} & RESUME_MAY_CHANGE) | {"resume", "run", "runs_dir"}
    resumed = dataclasses.replace(saved, **{name: getattr(config, name) for name in changed})
    hardware = {name.split(".")[1]: _get(config, name) for name in given & RESUME_MAY_CHANGE_HARDWARE}
    return dataclasses.replace(resumed, train=dataclasses.replace(resumed.train, **hardware)) if hardware else resumed


def _get(config: object, dotted: str) -> object:
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def refusal_to_start(config: UpConfig, folder: Path) -> str | None:
    """Why the run cannot start, in one line (rather than roles that fail one by one), or None."""
    if folder.exists() and any(folder.iterdir()) and not config.resume:
        return f"run folder {folder} exists: add --resume to continue it from its checkpoints, or choose another --run"
    if config.resume and not (folder / "config.toml").exists():
        return f"--resume: there is no run to continue in {folder}; leave out --resume to start it"
    try:
        resolve_device(config.train.device, "--train-device")
    except DeviceUnavailable as err:
        return str(err)
    return None


def run(config: UpConfig) -> int:
    """Start every role under one supervisor, watch the run, evaluate and report at its end (run folder:
    config.toml, roles/, logs/, checkpoints/, episodes.csv, metrics.csv, report/)."""
    folder = Path(config.runs_dir) / config.run
    if (refusal := refusal_to_start(config, folder)) is not None:
        log.error("%s", refusal)
        return 2
    (folder / "roles").mkdir(parents=True, exist_ok=True)
    log.info("run %s: folder %s%s", config.run, folder, " (resuming)" if config.resume else "")
    save(config, folder / "config.toml")
    plan = role_configs(config, folder)
    roles = role_processes(plan, folder)
    supervisor = Supervisor(roles, max_restarts=config.max_restarts, env=ROLE_ENV)
    watcher = RunWatcher(folder, config.run)
    if config.resume:  # env steps count on from the run's earlier parts
        watcher.env_steps = watcher.started_steps = env_steps_so_far(folder)
    evaluator = (UpEvaluator(folder, config.team, config.eval_every, config.eval_episodes, config.eval_seed,
                             config.record_every) if config.eval_every else None)
    end = supervise(config.run, config.groups, plan.supervisor_bus, roles, supervisor, watcher, evaluator,
                    config.status_every_s)
    history = final_evaluations(evaluator, watcher, end, config.eval_every, config.eval_episodes)
    watcher.close()
    summary = write_run_report(folder, end, watcher, supervisor, roles, history)
    with contextlib.suppress(OSError):
        print(json.dumps(summary))
    return end.code


COMMAND = Command(config=Config, run=run, preset_section=("train",), resolve=resolve)
"""What `l2c up` is to the CLI."""
