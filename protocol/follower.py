"""Following one rollout group's simulator: its lifetime (epoch) and the steps put together from its parts.

Both the agents and the critic follow each group's simulator the same way (``protocol.trust``): a part of a step
from an older lifetime is a replayed capture and refused (``old_epoch``), one from a newer lifetime means the
simulator restarted, so its step ids start again from that message's (``StepAssembler.restart_from``) and what
was pending is forgotten; a part of this lifetime goes into the assembler, which refuses stale, far-future and
second, different parts. What each role keeps beside it (the agent's phase and peers' messages, the critic's
progress and continuity) extends ``SimulatorLine``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from protocol.lockstep import StepAssembler
from protocol.trust import EpochGate, Refusal


class Lifetime(Enum):
    SAME = "same"
    """Of the simulator lifetime followed."""
    RESTARTED = "restarted"
    """Of a newer one: the line now follows it (``SimulatorLine.follow``)."""


@dataclass
class SimulatorLine:
    """One rollout group's simulator as a role follows it."""

    index: int
    assembler: StepAssembler
    epochs: EpochGate = field(default_factory=EpochGate)
    """The lifetime of the group's simulator on the wire (``protocol.trust``)."""
    restarts: int = 0
    """Restarts of the group's simulator seen."""

    def follow(self, message: Any, log: logging.Logger, who: str, problem: Refusal | None = None
               ) -> Refusal | Lifetime:
        """Judge ``message`` (a part of a step) by its epoch: a ``Refusal`` for an older lifetime, else
        ``problem`` (what the role found wrong with it) if any, else follow it (a newer epoch: the simulator
        restarted, logged as ``<who>: simulator restarted``)."""
        verdict = self.epochs.check(message.epoch)
        if verdict == "old":  # a replayed capture of an older simulator: no false restart
            return Refusal("old_epoch", f"epoch {message.epoch} < {self.epochs.epoch}")
        if problem is not None:
            return problem
        if verdict == "same":
            return Lifetime.SAME
        log.warning("%s: simulator%s restarted (epoch %d, step ids from %d)", who,
                    f" of group {self.index}" if self.index else "", message.epoch, message.step)
        self.epochs.adopt(message.epoch)
        self.assembler.restart_from(message.step)
        self.restarts += 1
        return Lifetime.RESTARTED

    def take(self, part: str, message: Any) -> Refusal | None:
        """Keep ``part`` of ``message.step`` for the step being put together (None: kept)."""
        reason = self.assembler.add(message.step, part, message)
        return None if reason is None else Refusal(reason, f"step {message.step}")

    def other_epoch(self, message: Any) -> Refusal | None:
        """``message`` (a peer's, not a part of a step) is not of the lifetime followed (None: it is)."""
        if self.epochs.check(message.epoch) == "same":
            return None
        return Refusal("other_epoch", f"epoch {message.epoch}, following {self.epochs.epoch}")
