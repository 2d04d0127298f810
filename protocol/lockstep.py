"""Putting a step back together from the messages that make it up (pure, no bus).

A node hears a step's parts separately (state, image and outcome for an agent;
every agent's observation and the outcome for the critic), possibly from a
restarted peer or with hostile step ids. ``StepAssembler`` keeps the parts per
step id, hands out complete steps in increasing order, forgets steps that a
newer complete step has overtaken, and bounds what it holds (``protocol.trust``): step ids
further than ``window`` ahead of the current step are refused, a part already held is not
replaced, and beyond ``max_pending`` steps the furthest future one goes, never the live one.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

from protocol.trust import MAX_PENDING_STEPS, STEP_WINDOW


class StepAssembler:
    """Parts per step id; ``pop()`` returns the oldest complete step after the last one popped."""

    def __init__(self, required: Collection[str], max_pending: int = MAX_PENDING_STEPS,
                 window: int = STEP_WINDOW, anchor: int | None = None) -> None:
        self.required = frozenset(required)
        self.max_pending = max_pending
        self.window = window
        self.anchor = anchor
        """The current step before any was popped (e.g. the simulator's when this node joined);
        None: unknown, any step id is taken until the first pop."""
        self._pending: dict[int, dict[str, Any]] = {}
        self.last_popped = -1
        self.overtaken = 0
        """Incomplete steps given up because a newer step completed (a peer missed them)."""
        self.evicted = 0
        """Future steps dropped to make room for nearer ones (a flood of future step ids)."""

    @property
    def current(self) -> int | None:
        """The step ids are judged against: the last popped one, else the anchor."""
        return self.last_popped if self.last_popped >= 0 else self.anchor

    def add(self, step: int, part: str, message: Any) -> str | None:
        """Keep ``part`` of ``step``; returns why it was refused (None: kept)."""
        if part not in self.required:
            raise KeyError(f"unknown part {part!r}; expected one of {sorted(self.required)}")
        if step <= self.last_popped:
            return "step_stale"  # late duplicate of a step already handled (or a replay)
        current = self.current
        if current is not None and step > current + self.window:
            return "step_outside_window"
        parts = self._pending.get(step)
        if parts is not None and part in parts:
            return "duplicate_part"  # the first one stays: a replay or forgery cannot replace it
        if parts is None and len(self._pending) >= self.max_pending:
            furthest = max(self._pending)
            if step > furthest:
                return "pending_full"
            del self._pending[furthest]  # the furthest future goes first; the live step stays
            self.evicted += 1
        self._pending.setdefault(step, {})[part] = message
        return None

    @property
    def pending_steps(self) -> tuple[int, ...]:
        """The step ids held while they wait for their other parts, in increasing order."""
        return tuple(sorted(self._pending))

    def parts(self, step: int) -> dict[str, Any]:
        """The parts of ``step`` held so far (a copy: empty if none)."""
        return dict(self._pending.get(step, {}))

    def held(self, step: int, part: str) -> Any | None:
        """The ``part`` of ``step`` held while that step waits for its other parts (None: not held)."""
        return self._pending.get(step, {}).get(part)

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
        """Accept step ids from ``step`` on again (a restarted peer counts from 0); what was
        pending belongs to the old lifetime and is forgotten."""
        self.last_popped = step - 1
        self.anchor = step
        self._pending = {}
