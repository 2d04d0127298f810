"""Access-control denials, counted and logged once per kind (``l2c up --secure``).

Under ``--secure`` each node's Zenoh access control drops, on the way in, what a certificate may not do: a put on
another role's exact key, a reply or a liveliness token in its name. No subscriber ever sees such a message, and
zenoh-python (1.10) offers no hook for it: no callback, and no counter (the admin space's ``metrics`` are those of
a build without Zenoh's ``stats`` feature, whose ``access-control`` drop counts would say it). The one trace is
Zenoh's own log: its access-control interceptor writes a trace line for every decision it takes,
``<zid> on <subject> is unauthorized to Put (ingress) on <key>``, and zenoh-python sends Zenoh's log to the
process's standard output through Rust's ``tracing`` (not to Python's ``logging``).

``watch_denials(bad)`` reads that log: it turns on Zenoh's trace log of the access-control interceptor alone and
takes the process's file descriptor 1 through a pipe, read by a thread of its own. Each ingress denial on a key of
``run`` is counted in ``bad`` as ``access_denied`` (``BadInputLog`` logs the first, naming the certificate); the
interceptor's other lines (every permitted message has one) are dropped, and everything else written to the
standard output goes on to where it went before.

The decisions Zenoh logs when it fills its permission cache for a key expression (``caching permissions for
`<key>```, then one line per kind of message) stand for no message and are skipped. What this cannot see, and so
does not count: what Zenoh drops on another node (each node counts what reached it), and anything if Zenoh's log
is configured otherwise (``RUST_LOG`` set by hand, which Zenoh's logging takes instead) or its wording changes
(``tests/test_insider.py`` pins it for this version, on a live ``--secure`` pair of sessions).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import logging
import os
import re
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from protocol.errors import RefusalKind
from protocol.keys import ALIVE_PREFIX, PREFIX
from protocol.trust import BadInputLog

log = logging.getLogger(__name__)

ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"
"""The ``tracing`` target of Zenoh's access-control decisions (trace level)."""

READ_PERIOD_S = 0.05
"""How long the reader sleeps between reads: the lines of a burst are taken in one go (the pipe holds them)."""

PIPE_BYTES = 1 << 20
"""The pipe's capacity (Linux's unprivileged maximum): ~4,000 decision lines, a burst's worth between reads, so that
Zenoh's threads never wait on a full pipe while the reader sleeps."""

_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_TARGET = ACL_LOG_TARGET.encode()
_ACL_LINE = re.compile(rb"[^\n]*" + re.escape(_TARGET) + rb"[^\n]*\n")
_MARKERS = (b"unauthorized", b"caching permissions")
"""What a line of a denial, or the start of a permission-cache fill, holds (any other decision is a permit)."""
_DECISION = re.compile(
    r"ThreadId\((?P<thread>\d+)\).*?access_control: (?:Using cached result: )?[0-9a-f]+"
    r"(?: on (?P<subject>\S+))? is (?P<verdict>authorized|unauthorized) to (?P<action>[A-Za-z/ ]+?) "
    r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_SUBJECT_NAME = re.compile(r"CertCommonName\(([^)]*)\)")

_CACHE_FILL = re.compile(r"ThreadId\((?P<thread>\d+)\).*?access_control: ACL \(ingress\): caching permissions for "
                         r"`(?P<key>[^`]*)`")
CACHE_FILL_LINES = 9
"""The decisions Zenoh logs after ``caching permissions for `<key>```, one per kind of message, whatever the message
that made it fill its permission cache for that key expression: no message is behind them."""


@dataclass
class _Decision:
    thread: str
    subject: str
    denied: bool
    action: str
    key: str


@dataclass
class _CacheFill:
    """A thread's permission-cache fill in progress: its key and the lines of it still to come."""

    key: str
    left: int = CACHE_FILL_LINES


class DenialLog:
    """Reads Zenoh's access-control decisions from the log lines handed to ``feed`` and counts the ingress denials on
    keys of ``run`` in every ``BadInputLog`` watching that run (pure: ``watch_denials`` hands it the lines)."""

    def __init__(self) -> None:
        self.watchers: list[tuple[str, BadInputLog]] = []
        self._fills: dict[str, _CacheFill] = {}
        self._lock = threading.Lock()

    def watch(self, run: str, bad: BadInputLog) -> None:
        with self._lock:
            if not any(b is bad for _, b in self.watchers):
                self.watchers.append((run, bad))

    def unwatch(self, bad: BadInputLog) -> None:
        with self._lock:
            self.watchers = [(run, b) for run, b in self.watchers if b is not bad]

    @property
    def holding(self) -> bool:
        """Some thread is filling a permission cache: its permitted decisions must be read too, to count it out."""
        return bool(self._fills)

    def feed(self, line: str) -> None:
        """One line of Zenoh's access-control log (others are ignored)."""
        if (fill := _CACHE_FILL.search(line)) is not None:
            self._fills[fill["thread"]] = _CacheFill(fill["key"])
            return
        match = _DECISION.search(line)
        if match is None or match["flow"] != "ingress":
            return
        filling = self._fills.get(match["thread"])
        if filling is not None and match["key"] == filling.key:
            filling.left -= 1
            if filling.left <= 0:
                del self._fills[match["thread"]]
            return  # a line of the cache fill, not a message
        if match["verdict"] == "unauthorized":
            subject = _SUBJECT_NAME.search(match["subject"] or "")
            self._count(_Decision(match["thread"], subject[1] if subject else "?", True, match["action"],
                                  match["key"]))

    def _count(self, decision: _Decision) -> None:
        if not decision.denied:
            return
        with self._lock:
            watchers = list(self.watchers)
        for run, bad in watchers:
            if decision.key.startswith((f"{PREFIX}/{run}/", f"{ALIVE_PREFIX}/{run}/")):
                bad.refuse(decision.key, RefusalKind.ACCESS_DENIED.value,
                           f"Zenoh's access control denied {decision.subject!r}'s certificate a "
                           f"{decision.action} on it")


class _StdoutTap:
    """File descriptor 1 through a pipe: Zenoh's access-control lines to the ``DenialLog``, the rest to where fd 1
    went before."""

    def __init__(self, denials: DenialLog) -> None:
        self.denials = denials
        self.read_end, write_end = os.pipe()
        with contextlib.suppress(OSError):  # a smaller pipe only makes the reader's bursts smaller
            fcntl.fcntl(write_end, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        with contextlib.suppress(ValueError, OSError):
            sys.stdout.flush()
        self.forward = os.dup(1)
        os.dup2(write_end, 1)
        self.pipe_inode = os.fstat(write_end).st_ino
        os.close(write_end)
        if os.isatty(self.forward):
            # Python's own output goes straight to the terminal: a live display (rich) must still see one.
            sys.stdout = open(os.dup(self.forward), "w", buffering=1, encoding=sys.stdout.encoding,  # noqa: SIM115
                              errors=sys.stdout.errors)
        self.thread = threading.Thread(target=self._read, name="zenoh acl log", daemon=True)
        self.thread.start()
        atexit.register(self.close)

    def close(self) -> None:
        """Give fd 1 back to where it went, and let the reader pass on what the pipe still holds (at exit: the last
        lines a process prints must not be lost)."""
        with contextlib.suppress(ValueError, OSError):
            sys.stdout.flush()
        if self.installed:
            os.dup2(self.forward, 1)  # the pipe's last write end is gone: the reader drains it and stops
            self.thread.join(timeout=2.0)

    @property
    def installed(self) -> bool:
        """fd 1 is still this pipe (a test harness may have put its own back since)."""
        try:
            return os.fstat(1).st_ino == self.pipe_inode
        except OSError:
            return False

    def _read(self) -> None:
        rest = b""
        while True:
            try:
                chunk = os.read(self.read_end, PIPE_BYTES)
            except OSError:
                return
            if not chunk:  # fd 1 given back (or closed): what is left of a last line, then stop
                if rest and _TARGET not in rest:
                    with contextlib.suppress(OSError):
                        os.write(self.forward, rest)
                return
            data = rest + chunk
            end = data.rfind(b"\n") + 1
            data, rest = data[:end], data[end:]
            if self.denials.holding or any(marker in data for marker in _MARKERS):
                passed = self._lines(data)
            else:  # the usual case: permitted messages only, whose lines go (in C, not line by line)
                passed = _ACL_LINE.sub(b"", data)
            if passed:
                with contextlib.suppress(OSError):
                    os.write(self.forward, passed)
            if len(chunk) < PIPE_BYTES // 2:  # a burst leaves more waiting: take it at once
                time.sleep(READ_PERIOD_S)

    def _lines(self, data: bytes) -> bytes:
        """Feed the decisions that may matter to the ``DenialLog``; what is not Zenoh's access-control log, back."""
        passed = []
        for raw in data.split(b"\n")[:-1]:
            if _TARGET not in raw:
                passed.append(raw + b"\n")
            elif any(marker in raw for marker in _MARKERS) or (self.denials.holding and b"(ingress)" in raw):
                # Lines of permitted messages (one per message) matter only inside a possible cache fill.
                self.denials.feed(_ANSI.sub(b"", raw).decode("utf-8", "replace"))
        return b"".join(passed)


_denials = DenialLog()
_tap: _StdoutTap | None = None
_tap_lock = threading.Lock()


def access_control_on(config: zenoh.Config) -> bool:
    """``config`` enables Zenoh's access control (``l2c up --secure`` gives every role such a config)."""
    try:
        return config.get_json("access_control/enabled") == "true"
    except zenoh.ZError:
        return False


def watch_denials(run: str, bad: BadInputLog) -> DenialLog:
    """Count the access-control denials of this process's Zenoh sessions on keys of ``run`` in ``bad`` (see the
    module's docstring) until ``unwatch_denials``. Safe to call again (one reader per process)."""
    global _tap
    with _tap_lock:
        zenoh.init_log_from_env_or(f"{ACL_LOG_TARGET}=trace")  # Zenoh's log is set up once per process
        if _tap is None or not _tap.installed:
            _tap = _StdoutTap(_denials)
    _denials.watch(run, bad)
    return _denials


def unwatch_denials(bad: BadInputLog) -> None:
    _denials.unwatch(bad)
