"""The supervised part of an ``l2c up`` run: start the roles (the hub's simulator first), watch them with a live
status until they finish, fail or are stopped, then stop them all and collect their last reports."""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

from rich.console import Console
from rich.live import Live

from deploy.orchestrate.in_run_eval import UpEvaluator
from deploy.orchestrate.supervisor import RoleProcess, Supervisor
from deploy.orchestrate.watcher import RunWatcher
from protocol import keys
from protocol.bus import BusConfig, Inbox
from protocol.node import NodeRuntime

log = logging.getLogger("l2c.up")

WATCH_PERIOD_S = 0.25
"""How often the supervisor wakes to read outcomes and metrics and check its children. Waking once per outcome
put a fifth process into every lockstep step, competing for the cores at the moment the agents take their states;
a batch every 0.25 s costs next to nothing."""



@dataclass
class RunEnd:
    """How the supervised run ended: status (finished | failed | interrupted) and the exit code of ``l2c up``."""

    status: str = "interrupted"
    code: int = 0


def supervise(run: str, groups: int, bus: BusConfig, roles: list[RoleProcess], supervisor: Supervisor,
              watcher: RunWatcher, evaluator: UpEvaluator | None, status_every_s: float) -> RunEnd:
    """Start ``roles`` under ``supervisor`` and watch the run on ``bus`` until it ends. Whatever ends the watch
    (Ctrl-C, SIGTERM/SIGHUP, a failed role, an error here, the stdout of a closed terminal or pipe), the roles are
    stopped: none is left behind."""
    end = RunEnd()
    with NodeRuntime(run, keys.Role.SUPERVISOR, "main", bus) as node:
        outcomes = node.inbox(keys.OUTCOME, keys.ENV_ID, groups=range(groups))
        reports = node.inbox(keys.SIM_METRICS, keys.ENV_ID, (keys.AGENT_METRICS, "*"), (keys.CRITIC_METRICS, "main"),
                             (keys.SIM_TRAFFIC, keys.ENV_ID), (keys.AGENT_TRAFFIC, "*"), (keys.CRITIC_TRAFFIC, "main"),
                             groups=range(groups))
        try:
            _start(node, roles, supervisor)
            _watch(node, roles, supervisor, watcher, evaluator, outcomes, reports, status_every_s, end)
        except OSError as err:  # the display's terminal or pipe is gone: stop, and still write the report
            log.warning("the status display failed (%s); stopping the run", err)
        finally:
            # Ignore a second Ctrl-C while the roles save their checkpoints.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            supervisor.stop_all()
        for received in outcomes.drain():
            watcher.on_outcome(received.message, received.group)
        for received in reports.wait_quiet(timeout=2.0):  # the roles' final byte counts
            watcher.on_report(received, node.bad)
    return end


def _start(node: NodeRuntime, roles: list[RoleProcess], supervisor: Supervisor) -> None:
    """The supervisor connects to the simulator's hub, which exists only once the simulator runs: start it first
    and the others once the supervisor hears it, so that no outcome is published before the supervisor is
    connected (Zenoh retries a failed connect with a growing back-off, seconds, in which a short run could pass
    unseen). With rollout groups, group 0's simulator is the hub and the other groups' simulators start with the
    other roles."""
    sim = next(role for role in roles if role.name == "sim")
    supervisor.start(sim)
    while not (node.stopping or supervisor.failed or supervisor.check()) \
            and not node.liveliness.wait_for({(keys.Role.SIM, keys.ENV_ID)}, timeout=0.2):
        pass
    for role in roles:
        if role is not sim:
            supervisor.start(role)


def _watch(node: NodeRuntime, roles: list[RoleProcess], supervisor: Supervisor, watcher: RunWatcher,
           evaluator: UpEvaluator | None, outcomes: Inbox, reports: Inbox, status_every_s: float,
           end: RunEnd) -> None:
    """The live status, refreshed every ``status_every_s``, until a role fails, one finishes or the run is
    stopped; ``end`` says which as soon as it is known (an error of the display after that keeps it)."""
    console = Console()
    last_status = 0.0
    with Live(watcher.status(roles), console=console, refresh_per_second=2) as live, _logs_above(live):
        while not node.stop_event.wait(WATCH_PERIOD_S):
            for received in outcomes.drain():
                watcher.on_outcome(received.message, received.group)
            for received in reports.drain():
                watcher.on_report(received, node.bad)
            if evaluator is not None and (entry := evaluator.poll(watcher.env_steps)) is not None:
                watcher.on_eval(entry)
            finished = supervisor.check()
            if supervisor.failed:
                end.status, end.code = "failed", 1
                break
            if finished:
                log.info("%s finished; stopping the run", ", ".join(finished))
                end.status = "finished"
                break
            if time.monotonic() - last_status >= status_every_s:
                live.update(watcher.status(roles))
                last_status = time.monotonic()
        live.update(watcher.status(roles))
    with contextlib.suppress(OSError):  # the terminal may be gone (SIGHUP): the report is still written
        console.print()  # the live table ends without a newline


@contextlib.contextmanager
def _logs_above(_live: Live) -> Iterator[None]:
    """Log lines go through the live display's console (printed above it), never across it."""
    handlers = [h for h in logging.getLogger().handlers
                if isinstance(h, logging.StreamHandler) and h.stream in (sys.__stderr__, sys.__stdout__)]
    previous = [h.stream for h in handlers]
    for handler in handlers:
        handler.setStream(sys.stderr)  # while the display is live, sys.stderr prints above it
    try:
        yield
    finally:
        for handler, stream in zip(handlers, previous, strict=True):
            handler.setStream(stream)
