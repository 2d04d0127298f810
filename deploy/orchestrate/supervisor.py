"""Start role processes, restart the ones that crash, stop them all cleanly.

Children are separate interpreters started with ``subprocess`` (fork + exec:
no Zenoh session crosses a fork). Each child's output goes to its own log
file in the run folder. A child that exits non-zero is restarted up to
``max_restarts`` times; a child that exits 0 has finished its job (the
simulator after its step budget, for instance) and is not restarted.

A child that cannot work however often it starts fails the run at once, with the last
lines of its log and a hint: one that exits with ``FATAL_EXIT`` (a corrupt or foreign
checkpoint, for instance), one whose log shows a port in use, and one that fails at
start-up the same way (same last log line) twice in a row.

Children die with the supervisor: each gets ``PR_SET_PDEATHSIG`` (SIGTERM when the
supervisor dies, even by SIGKILL), and ``stop_all`` stops them on SIGINT, SIGTERM and
SIGHUP (closing the terminal).

The run folder is its user's alone (``private_run_folder``): mode 700, and the supervisor's umask 077, which
every child inherits, makes everything the run writes there (checkpoints, replay journal, logs, metrics,
TensorBoard events, reports, videos) 600.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import stat
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.checkpoint import FATAL_EXIT
from protocol.bus import exec_follows

log = logging.getLogger("l2c.supervisor")

STARTUP_S = 60.0
"""A child that exits within this long of its start failed at start-up."""

_HINTS = (("Address already in use", "another process holds the port: choose another --port"),
          ("checkpoint", "move the named checkpoint away, or start a new --run"))


def die_with_parent() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def log_tail(path: Path, lines: int = 6) -> list[str]:
    """The last non-empty lines of a child's log."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 16_384))
            text = f.read().decode(errors="replace")
    except OSError:
        return []
    return [line for line in text.splitlines() if line.strip()][-lines:]


PRIVATE_UMASK = 0o077
"""The umask of ``l2c up`` and, inherited, of every role: files 600, folders 700."""


def private_run_folder(folder: Path) -> None:
    """Make ``folder`` (created if missing) readable by its owner alone, and what this process and its children
    write from now on: umask ``PRIVATE_UMASK``, the folder 700, and whatever an earlier part of the run left
    readable to others (a run resumed from before this rule) taken back to its owner. Checkpoints, the replay
    and the logs are the run's learning and the way into it (``--secure``'s keys are in ``secure/``, 700 itself)."""
    os.umask(PRIVATE_UMASK)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    for parent, folders, files in os.walk(folder):  # follows no links: a link's target is not the run's
        for name in [*folders, *files]:
            path = os.path.join(parent, name)
            mode = os.lstat(path).st_mode
            if not stat.S_ISLNK(mode) and mode & 0o077:
                os.chmod(path, stat.S_IMODE(mode) & ~0o077)


ROLE_ENV = {"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
"""Environment of every role process (and of the in-run evaluations)."""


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
    started: float = 0.0
    gave_up: bool = False
    """Not restarted: it would fail the same way again."""
    last_failure: str | None = None
    """The last log line of its previous failure at start-up."""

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
            with exec_follows():  # the fork that preexec_fn needs is followed by exec: no session is shared
                role.process = subprocess.Popen(role.argv, stdout=out, stderr=subprocess.STDOUT, env=self.env,
                                                start_new_session=True, preexec_fn=die_with_parent)
        role.started = time.monotonic()
        log.info("started %s (pid %d), log: %s", role.name, role.process.pid, role.log_path)

    def start_all(self) -> None:
        for role in self.roles:
            self.start(role)

    def check(self) -> list[str]:
        """Restart crashed children; returns the names of children that finished (exit 0) just now."""
        finished = []
        for role in self.roles:
            if role.process is None or role.finished or role.gave_up or role.running:
                continue
            code = role.process.returncode
            if code == 0:
                role.finished = True
                finished.append(role.name)
                log.info("%s finished", role.name)
            elif (fatal := self._fatal(role, code)) is not None:
                tail = log_tail(role.log_path)
                hint = next((h for pattern, h in _HINTS if any(pattern in line for line in tail)), None)
                self.failed = (f"{role.name} exited with code {code} ({fatal}); its last log lines "
                               f"({role.log_path}):\n    " + "\n    ".join(tail or ["(empty)"])
                               + (f"\n  hint: {hint}" if hint else ""))
                role.gave_up = True
                log.error("%s", self.failed)
            elif role.restarts < self.max_restarts:
                role.restarts += 1
                log.warning("%s exited with code %s; restart %d of %d (see %s)", role.name, code,
                            role.restarts, self.max_restarts, role.log_path)
                self.start(role)
            else:
                self.failed = f"{role.name} exited with code {code} after {role.restarts} restarts"
                log.error("%s", self.failed)
        return finished

    def _fatal(self, role: RoleProcess, code: int) -> str | None:
        """Why restarting ``role`` would not help, or None."""
        tail = log_tail(role.log_path, 3)
        last = tail[-1] if tail else None
        at_start = time.monotonic() - role.started < STARTUP_S
        previous, role.last_failure = role.last_failure, (last if at_start else None)
        if code == FATAL_EXIT:
            return "a fatal error"
        if at_start and any("Address already in use" in line for line in tail):
            return "its port is in use"
        if at_start and last is not None and last == previous:
            return "it failed at start-up the same way twice"
        return None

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
