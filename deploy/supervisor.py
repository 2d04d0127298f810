"""Start role processes, restart the ones that crash, stop them all cleanly.

Children are separate interpreters started with ``subprocess`` (fork + exec:
no Zenoh session crosses a fork). Each child's output goes to its own log
file in the run folder. A child that exits non-zero is restarted up to
``max_restarts`` times; a child that exits 0 has finished its job (the
simulator after its step budget, for instance) and is not restarted.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("l2c.supervisor")


@dataclass
class RoleProcess:
    """One role to keep running."""

    name: str
    """Short name used in logs and the status table (e.g. ``agent-uav1``)."""
    argv: list[str]
    """Command line of the child."""
    log_path: Path
    """The child's stdout and stderr go here (appended across restarts)."""
    restarts: int = 0
    finished: bool = False
    process: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None


class Supervisor:
    """Owns the children of one run."""

    def __init__(self, roles: list[RoleProcess], max_restarts: int = 3,
                 env: dict[str, str] | None = None, stop_timeout_s: float = 30.0) -> None:
        self.roles = roles
        self.max_restarts = max_restarts
        self.env = {**os.environ, **(env or {})}
        self.stop_timeout_s = stop_timeout_s
        self.failed: str | None = None

    def start(self, role: RoleProcess) -> None:
        role.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(role.log_path, "ab") as out:
            role.process = subprocess.Popen(role.argv, stdout=out, stderr=subprocess.STDOUT, env=self.env,
                                            start_new_session=True)
        log.info("started %s (pid %d), log: %s", role.name, role.process.pid, role.log_path)

    def start_all(self) -> None:
        for role in self.roles:
            self.start(role)

    def check(self) -> list[str]:
        """Restart crashed children; returns the names of children that finished (exit 0) just now."""
        finished = []
        for role in self.roles:
            if role.process is None or role.finished or role.running:
                continue
            code = role.process.returncode
            if code == 0:
                role.finished = True
                finished.append(role.name)
                log.info("%s finished", role.name)
            elif role.restarts < self.max_restarts:
                role.restarts += 1
                log.warning("%s exited with code %s; restart %d of %d (see %s)", role.name, code,
                            role.restarts, self.max_restarts, role.log_path)
                self.start(role)
            else:
                self.failed = f"{role.name} exited with code {code} after {role.restarts} restarts"
                log.error("%s", self.failed)
        return finished

    def stop_all(self) -> None:
        """SIGTERM every child (they save checkpoints and exit), SIGKILL the ones that hang."""
        for role in self.roles:
            if role.running:
                role.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for role in self.roles:
            if role.process is None:
                continue
            try:
                role.process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.0f s; killing it", role.name, self.stop_timeout_s)
                role.process.kill()
                role.process.wait()
        log.info("all roles stopped")
