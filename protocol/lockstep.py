"""Putting a step back together from the messages that make it up (pure, no bus).

A node hears a step's parts separately (state, image and outcome for an agent;
every agent's observation and the outcome for the critic), possibly from a
restarted peer or with hostile step ids. ``StepAssembler`` keeps the parts per
step id, hands out complete steps in increasing order, forgets steps that a
newer complete step has overtaken, and bounds what it holds.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any


class StepAssembler:
    """Parts per step id; ``pop()`` returns the oldest complete step after the last one popped."""

    def __init__(self, required: Collection[str], max_pending: int = 64) -> None:
        self.required = frozenset(required)
        self.max_pending = max_pending
        self._pending: dict[int, dict[str, Any]] = {}
        self.last_popped = -1
        self.overtaken = 0
        """Incomplete steps given up because a newer step completed (a peer missed them)."""

    def add(self, step: int, part: str, message: Any) -> None:
        if part not in self.required:
            raise KeyError(f"unknown part {part!r}; expected one of {sorted(self.required)}")
        if step <= self.last_popped:
            return  # late duplicate of a step already handled
        self._pending.setdefault(step, {})[part] = message
        while len(self._pending) > self.max_pending:
            del self._pending[min(self._pending)]

    def ready(self) -> bool:
        """Some step is complete (``pop`` would return it)."""
        return any(self.required <= parts.keys() for parts in self._pending.values())

    def pop(self) -> tuple[int, dict[str, Any]] | None:
        complete = [s for s, parts in self._pending.items() if self.required <= parts.keys()]
        if not complete:
            return None
        step = min(complete)
        for older in [s for s in self._pending if s < step]:
            del self._pending[older]
            self.overtaken += 1
        self.last_popped = step
        return step, self._pending.pop(step)

    def restart_from(self, step: int) -> None:
        """Accept step ids from ``step`` on again (a restarted peer counts from 0)."""
        self.last_popped = step - 1
        self._pending = {s: p for s, p in self._pending.items() if s >= step}
