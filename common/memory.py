"""Memory: what a config asks for, checked before it is allocated; what a process holds, read from ``/proc``.

numpy allocates zeros lazily, so an absurd capacity (the replay of 10^9 frames: ~80 GB)
would not fail at start but kill the machine later. Builders call ``check_fits`` with
the bytes a field implies and get an error that names the field instead.

``rss_mb``, ``descendants`` and ``MemorySampler`` are the one place that reads resident memory (VmRSS) for the
benches and tests; ``release_freed_memory`` hands freed heap back to the system.
"""

from __future__ import annotations

import ctypes
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

MAX_SHARE = 0.8
"""One allocation may take at most this share of the machine's physical memory."""


def physical_memory_bytes() -> int:
    """Physical memory of this machine, bytes (0 when the platform does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def check_fits(field: str, value: int, nbytes: int, share: float = MAX_SHARE, total: int | None = None) -> None:
    """Raise ``ValueError`` naming ``field`` if ``nbytes`` is more than ``share`` of the machine's memory."""
    total = physical_memory_bytes() if total is None else total
    if total and nbytes > share * total:
        raise ValueError(f"{field}={value:,} needs {nbytes / 2**30:,.1f} GiB, more than {share:.0%} of this "
                         f"machine's {total / 2**30:,.1f} GiB of memory; lower {field}")


def release_freed_memory() -> bool:
    """Hand the memory glibc holds freed back to the system (``malloc_trim``), after a burst of work whose
    buffers are gone: an agent held ~120 MB more after its encoder's pre-training burst (380 MB against 255 MB
    trimmed). Mapping large allocations on their own instead (``mallopt``) returned it too, but made each of the
    burst's updates twice as slow. False where there is no glibc.

    glibc is looked up among what the process has loaded already: ``ctypes.util.find_library`` runs
    ``ldconfig -p`` in a child process, a fork of the whole process (an agent's 300 MB counted twice while it
    lasts)."""
    try:
        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False


RSS_PARTS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")
"""What ``rss_parts`` reads: the resident set and its three parts, the process's own memory (anonymous), pages of
files it maps (libraries' code: shared with every process that maps them, counted in each one's VmRSS) and shared
memory (Zenoh's pools)."""


def rss_parts(pid: int | str = "self") -> dict[str, float] | None:
    """``RSS_PARTS`` of process ``pid`` ("self": this one) in MB (kB / 1024), from ``/proc/<pid>/status``; None if
    it is gone or a zombie (which has no VmRSS)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            parts = {line.split(":")[0]: int(line.split()[1]) / 1024 for line in f if line.startswith(RSS_PARTS)}
    except (OSError, ValueError, IndexError):
        return None
    return parts if "VmRSS" in parts else None


def rss_mb(pid: int | str = "self") -> float | None:
    """Resident set (``VmRSS``) of process ``pid`` ("self": this one) in MB (kB / 1024); None if it is gone or a
    zombie."""
    parts = rss_parts(pid)
    return None if parts is None else parts["VmRSS"]


def children_by_parent() -> dict[int, list[int]]:
    """Parent pid -> its children's pids, for every process now alive (one pass over /proc)."""
    tree: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            continue
        # The command name (field 2) may hold spaces and parentheses: the ppid comes after its last ')'.
        parent = int(stat[stat.rindex(b")") + 2:].split()[1])
        tree.setdefault(parent, []).append(int(entry.name))
    return tree


def descendants(root: int) -> list[int]:
    """``root`` and every process below it, now."""
    tree = children_by_parent()
    found, stack = [], [root]
    while stack:
        pid = stack.pop()
        found.append(pid)
        stack.extend(tree.get(pid, []))
    return found


@dataclass
class MemorySampler:
    """Samples the RSS of a process tree every ``period_s`` on a thread, naming each process by ``role_of(pid)``:
    each role's maximum, the maximum of the sum over every process at one moment, and of the sum without the roles
    in ``apart`` (a process beside the run, such as an in-run evaluation). ``timeline`` (when ``keep_timeline``):
    (seconds since ``start``, {role: MB}) per sample; ``parts_at_max``: each role's ``RSS_PARTS`` when it reached
    its maximum."""

    root_pid: int
    role_of: Callable[[int], str]
    period_s: float = 1.0
    apart: tuple[str, ...] = ()
    keep_timeline: bool = False
    max_per_role: dict[str, float] = field(default_factory=dict)
    parts_at_max: dict[str, dict[str, float]] = field(default_factory=dict)
    total_max: float = 0.0
    total_without_apart_max: float = 0.0
    samples: int = 0
    timeline: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _start: float = 0.0

    def sample(self) -> None:
        total = without_apart = 0.0
        now: dict[str, float] = {}
        for pid in descendants(self.root_pid):
            parts = rss_parts(pid)
            if parts is None:
                continue
            mb, role = parts["VmRSS"], self.role_of(pid)
            # A role's maximum is one process's (a restart overlapping its predecessor does not add to it); the
            # timeline sums a role's processes.
            now[role] = now.get(role, 0.0) + mb
            if mb > self.max_per_role.get(role, 0.0):
                self.max_per_role[role] = mb
                self.parts_at_max[role] = parts
            total += mb
            if role not in self.apart:
                without_apart += mb
        self.total_max = max(self.total_max, total)
        self.total_without_apart_max = max(self.total_without_apart_max, without_apart)
        self.samples += 1
        if self.keep_timeline:
            self.timeline.append((round(time.monotonic() - self._start, 2), now))

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def start(self) -> None:
        self._start = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="rss-sampler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
