"""Bandwidth per key, the way ``ros2 topic bw`` reports it, plus bytes per env step.

Pure bookkeeping (no bus import): publishers or a listening subscriber call
``record(key, nbytes)``; the simulator's step counter calls ``count_step()``.
Reports split totals into onboard-link and network topics (see ``protocol.keys``).
``TrafficTotals`` merges the senders' own counts (``TrafficMessage``) into run totals.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.keys import PREFIX, Link, link_of
from protocol.trust import Refusal, traffic_problem


@dataclass(frozen=True)
class KeyRates:
    """One key's figures: sliding-window rates and sizes, and run totals."""

    key: str
    link: Link
    bytes_per_s: float
    messages_per_s: float
    size_mean: float
    size_min: int
    size_max: int
    total_bytes: int
    total_messages: int
    bytes_per_step: float


@dataclass
class _KeyLog:
    window: deque[tuple[float, int]] = field(default_factory=deque)
    total_bytes: int = 0
    total_messages: int = 0


class BandwidthMeter:
    """Counts payload bytes per key over a sliding window and over the whole run."""

    def __init__(self, window_s: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        if window_s <= 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self._clock = clock
        self._logs: dict[str, _KeyLog] = {}
        self.env_steps = 0

    @classmethod
    def from_totals(cls, totals: dict[str, tuple[int, int]], env_steps: int) -> BandwidthMeter:
        """A meter that knows only run totals per key ``(bytes, messages)`` (no window rates)."""
        meter = cls()
        for key, (nbytes, messages) in totals.items():
            meter._logs[key] = _KeyLog(total_bytes=int(nbytes), total_messages=int(messages))
        meter.env_steps = env_steps
        return meter

    def record(self, key: str, nbytes: int) -> None:
        log = self._logs.setdefault(key, _KeyLog())
        now = self._clock()
        log.window.append((now, nbytes))
        log.total_bytes += nbytes
        log.total_messages += 1
        self._expire(log, now)

    def count_step(self, steps: int = 1) -> None:
        self.env_steps += steps

    def _expire(self, log: _KeyLog, now: float) -> None:
        while log.window and log.window[0][0] < now - self.window_s:
            log.window.popleft()

    def rates(self) -> list[KeyRates]:
        """Figures for every key seen, sorted by key."""
        now = self._clock()
        out = []
        for key in sorted(self._logs):
            log = self._logs[key]
            self._expire(log, now)
            sizes = [n for _, n in log.window]
            out.append(
                KeyRates(
                    key=key,
                    link=link_of(key),
                    bytes_per_s=sum(sizes) / self.window_s,
                    messages_per_s=len(sizes) / self.window_s,
                    size_mean=sum(sizes) / len(sizes) if sizes else (
                        log.total_bytes / log.total_messages if log.total_messages else 0.0),
                    size_min=min(sizes, default=0),
                    size_max=max(sizes, default=0),
                    total_bytes=log.total_bytes,
                    total_messages=log.total_messages,
                    bytes_per_step=log.total_bytes / self.env_steps if self.env_steps else 0.0,
                )
            )
        return out

    def total_bytes(self, link: Link | None = None) -> int:
        """All bytes counted so far, optionally only those of one link."""
        return sum(
            log.total_bytes
            for key, log in self._logs.items()
            if link is None or link_of(key) is link
        )

    def bytes_per_step(self, link: Link | None = None) -> float:
        return self.total_bytes(link) / self.env_steps if self.env_steps else 0.0

    def summary(self) -> dict[str, float]:
        """Run totals split by link, for the end-of-run report and bench JSON."""
        return {
            "env_steps": self.env_steps,
            "onboard_bytes": self.total_bytes(Link.ONBOARD),
            "network_bytes": self.total_bytes(Link.NETWORK),
            "onboard_bytes_per_step": self.bytes_per_step(Link.ONBOARD),
            "network_bytes_per_step": self.bytes_per_step(Link.NETWORK),
        }


class TrafficTotals:
    """Run totals per key from the senders' traffic reports (``TrafficMessage.sent``).

    A report holds totals since its sender started. A total that goes down means the sender
    restarted (its meter starts from zero again): what it reported before is kept as a base, so a
    restarted role's earlier bytes still count."""

    def __init__(self, run: str) -> None:
        self.run = run
        self._base: dict[str, tuple[int, int]] = {}
        self._last: dict[str, tuple[int, int]] = {}

    def add(self, sender: str, sent: dict[str, tuple[int, int]]) -> Refusal | None:
        """Take one report; a report about topics ``sender`` does not own is refused whole (``protocol.trust``)."""
        if (refusal := traffic_problem(self.run, sender, sent)) is not None:
            return refusal
        for topic, (nbytes, messages) in sent.items():
            key = f"{PREFIX}/{self.run}/{topic}"
            last = self._last.get(key, (0, 0))
            if nbytes < last[0] or messages < last[1]:  # the sender restarted
                base = self._base.get(key, (0, 0))
                self._base[key] = (base[0] + last[0], base[1] + last[1])
            self._last[key] = (nbytes, messages)
        return None

    def carry(self, earlier: dict[str, tuple[int, int]]) -> None:
        """Count ``earlier`` (key -> (bytes, messages): a resumed run's earlier parts) in every total: the roles'
        meters start from zero in each part."""
        for key, (nbytes, messages) in earlier.items():
            base = self._base.get(key, (0, 0))
            self._base[key] = (base[0] + nbytes, base[1] + messages)
            self._last.setdefault(key, (0, 0))

    def totals(self) -> dict[str, tuple[int, int]]:
        """Key -> (bytes, messages) over every lifetime of its sender."""
        out = {}
        for key, (nbytes, messages) in self._last.items():
            base = self._base.get(key, (0, 0))
            out[key] = (base[0] + nbytes, base[1] + messages)
        return out

    def meter(self, env_steps: int) -> BandwidthMeter:
        """A meter of these totals (no window rates), for ``deploy.report.bandwidth``."""
        return BandwidthMeter.from_totals(self.totals(), env_steps)


def format_table(rows: list[KeyRates]) -> str:
    """A plain-text table (what ``l2c bw`` prints when no terminal UI is wanted)."""
    header = f"{'key':<48} {'link':<8} {'B/s':>10} {'msg/s':>7} {'mean B':>9} {'min':>7} {'max':>7} {'B/step':>9}"
    lines = [header]
    for r in rows:
        lines.append(
            f"{r.key:<48} {r.link.value:<8} {r.bytes_per_s:>10.0f} {r.messages_per_s:>7.1f} "
            f"{r.size_mean:>9.0f} {r.size_min:>7d} {r.size_max:>7d} {r.bytes_per_step:>9.0f}"
        )
    return "\n".join(lines)
