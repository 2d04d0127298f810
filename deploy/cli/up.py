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

This module is the wiring: the pieces are ``deploy.orchestrate``'s (``up_config``: the UpConfig, what --resume
may change, why a run cannot start; ``role_plan``: the roles' configs and processes; ``watcher``: the run's figures
and live status; ``supervised_run``: start, watch, stop; ``in_run_eval``: the evaluations; ``run_report``: the
end-of-run report).
"""

from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path

from deploy.cli.command import Command
from deploy.config import save
from deploy.orchestrate.in_run_eval import UpEvaluator
from deploy.orchestrate.role_plan import role_configs, role_processes
from deploy.orchestrate.run_report import final_evaluations, write_run_report
from deploy.orchestrate.supervised_run import supervise
from deploy.orchestrate.supervisor import ROLE_ENV, Supervisor, private_run_folder
from deploy.orchestrate.up_config import UpConfig, refusal_to_start, resolve
from deploy.orchestrate.watcher import RunWatcher

log = logging.getLogger("l2c.up")


def run(config: UpConfig) -> int:
    """Start every role under one supervisor, watch the run, evaluate and report at its end (run folder:
    config.toml, roles/, logs/, checkpoints/, episodes.csv, metrics.csv, report/)."""
    folder = Path(config.runs_dir) / config.run
    if (refusal := refusal_to_start(config, folder)) is not None:
        log.error("%s", refusal)
        return 2
    private_run_folder(folder)  # before anything is written there: 700, files 600 (the roles inherit the umask)
    (folder / "roles").mkdir(parents=True, exist_ok=True)
    log.info("run %s: folder %s%s", config.run, folder, " (resuming)" if config.resume else "")
    save(config, folder / "config.toml")
    plan = role_configs(config, folder)
    roles = role_processes(plan, folder)
    supervisor = Supervisor(roles, max_restarts=config.max_restarts, env=ROLE_ENV)
    watcher = RunWatcher(folder, config.run)
    if config.resume:
        watcher.go_on_from_earlier_parts(folder)
    evaluator = (UpEvaluator(folder, config.team, config.eval_every, config.eval_episodes, config.eval_seed,
                             config.record_every) if config.eval_every else None)
    end = supervise(config.run, config.groups, plan.supervisor_bus, roles, supervisor, watcher, evaluator,
                    config.status_every_s)
    # The report first, then again if the final evaluation added to it: after a stop signal the supervisor exits 60 s on
    # (protocol.node.STOP_GRACE_S), and an evaluation on a crowded machine once outlasted that, losing the part's
    # report, so the resumed run counted its env steps on but not the bytes it had sent.
    before = list(evaluator.history) if evaluator else []
    summary = write_run_report(folder, end, watcher, supervisor, roles, before)
    history = final_evaluations(evaluator, watcher, end)
    if history != before:
        summary = write_run_report(folder, end, watcher, supervisor, roles, history)
    watcher.close()
    with contextlib.suppress(OSError):
        print(json.dumps(summary))
    return end.code


COMMAND = Command(config=UpConfig, run=run, preset_section=("train",), resolve=resolve)
"""What `l2c up` is to the CLI."""
