"""Following one rollout group's simulator: its lifetime (epoch) and the steps put together from its parts.

Both the agents and the critic follow each group's simulator the same way (``protocol.trust``): a part of a step
from an older lifetime is a replayed capture and refused (``old_epoch``), one from a newer lifetime means the
simulator restarted, so its step ids start again from that message's (``StepAssembler.restart_from``) and what
was pending is forgotten; a part of this lifetime goes into the assembler, which refuses stale, far-future and
second, different parts. What each role keeps beside it (the agent's phase and peers' messages, the critic's
progress and continuity) extends ``SimulatorLine``.

Only the simulator's own messages move the epoch: a message of a simulator stream's schema (``SIMULATOR_SCHEMAS``;
the codec refuses a type that is not the one of the key it came on, so the type names the key's role). Everything
else a role hears (an agent's observation, a peer's message, the critic's progress) only copies the epoch it got from
the simulator and must carry exactly the one followed: a newer one is refused (``epoch_ahead_of_simulator``), never
taken for a restart, so one message of a compromised agent cannot move a role onto a lifetime the simulator never had.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from protocol.keys import STREAMS, Role
from protocol.lockstep import StepAssembler
from protocol.trust import EpochGate, Refusal

SIMULATOR_SCHEMAS: frozenset[type] = frozenset(s.schema for s in STREAMS if s.role is Role.SIM) - frozenset(
    s.schema for s in STREAMS if s.role is not Role.SIM)
"""The message types only the simulator's keys carry (state, image, outcome, spaces): the only ones that may move
an epoch (metrics and traffic, which every role sends, are not among them)."""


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
        ``problem`` (what the role found wrong with it) if any, else follow it (a newer epoch of the simulator's
        own: it restarted, logged as ``<who>: simulator restarted``). A part another role sent (the critic's
        agents' observations) is of the lifetime followed or refused (``other_epoch``, older: ``old_epoch``)."""
        if type(message) not in SIMULATOR_SCHEMAS:
            return self.other_epoch(message, older="old_epoch") or problem or Lifetime.SAME
        if self.epochs.epoch is None:  # the first lifetime this role hears of: no restart
            self.epochs.adopt(message.epoch)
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

    def other_epoch(self, message: Any, older: str = "other_epoch") -> Refusal | None:
        """``message`` (not the simulator's) is not of the lifetime followed (None: it is). Such a message never
        moves the epoch: an older one is of another lifetime (``older``), a newer one claims a restart only the
        simulator's own messages can announce (``epoch_ahead_of_simulator``), and before the simulator's lifetime is
        known nothing is of it (``epoch_unknown``)."""
        followed = self.epochs.epoch
        if message.epoch == followed:
            return None
        if followed is None:
            return Refusal("epoch_unknown", f"epoch {message.epoch} before the simulator's is known")
        if message.epoch < followed:
            return Refusal(older, f"epoch {message.epoch}, following {followed}")
        return Refusal("epoch_ahead_of_simulator", f"epoch {message.epoch}, following the simulator's {followed}: "
                                                   "only its own messages move it")
