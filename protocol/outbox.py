"""What a role's protocol state machine hands its node to send (pure: no bus).

A role's protocol state (lockstep, groups, resync, trust) is a plain class that takes one decoded message
(``handle``) or a tick of its clock and returns the ``Outgoing`` it produced: ``Send`` records (a message for the
publisher of one stream, entity and group) and ``PublishMetrics`` (named figures, sent with the node's traffic
report). The node declares its publishers up front (``protocol.node.Publishers``) and puts what it is handed, in
order; tests read the same records with no Zenoh at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol.keys import Stream
from protocol.schemas import WireMessage
from protocol.trust import BadInputLog, Refusal


@dataclass(frozen=True)
class Send:
    """``message`` for the publisher of ``stream`` / ``entity`` in rollout ``group``."""

    stream: Stream
    entity: str
    message: WireMessage
    group: int = 0

    @property
    def topic(self) -> str:
        """``<stream>/<entity>`` (and ``/g<group>`` beyond group 0): how tests and logs name where it goes."""
        return f"{self.stream.name}/{self.entity}" + (f"/g{self.group}" if self.group else "")


@dataclass(frozen=True)
class PublishMetrics:
    """Named figures for the role's metrics topic (then its traffic report, ``NodeRuntime.publish_metrics``)."""

    step: int
    episode: int
    values: dict[str, float]


Outgoing = list[Send | PublishMetrics]


class ProtocolState:
    """The base of a role's protocol state machine: a table of handlers by message type, an outbox, and the
    refusals it counts (``BadInputLog``, shared with the node, which logs them)."""

    def __init__(self, run: str, bad: BadInputLog) -> None:
        self.run = run
        self.bad = bad
        self._outbox: Outgoing = []
        self._handlers: dict[type, Callable[[Any, int], None]] = {}

    def on(self, message_type: type, handler: Callable[[Any, int], None]) -> None:
        """Hand every message of ``message_type`` to ``handler(message, group)`` (``handle``)."""
        self._handlers[message_type] = handler

    def handle(self, message: WireMessage, group: int = 0) -> Outgoing:
        """Take one decoded message of rollout ``group`` (the group its key names; ungrouped streams: 0) and
        return what it makes this role send. A type the role does not handle changes nothing."""
        handler = self._handlers.get(type(message))
        if handler is not None:
            handler(message, group)
        return self.take()

    def take(self) -> Outgoing:
        """What was produced since the last call, in the order it was produced."""
        out, self._outbox = self._outbox, []
        return out

    def send(self, stream: Stream, entity: str, message: WireMessage, group: int = 0) -> None:
        self._outbox.append(Send(stream, entity, message, group))

    def publish_metrics(self, step: int, episode: int, values: dict[str, float]) -> None:
        self._outbox.append(PublishMetrics(step, episode, values))

    def refuse(self, message: object, refusal: Refusal | str | None, detail: str = "") -> bool:
        """Count a refused message (True) or do nothing (None: accepted, False). ``message`` may be its type's
        name (a reply judged once a round is complete)."""
        if refusal is None:
            return False
        if isinstance(refusal, str):
            refusal = Refusal(refusal, detail)
        name = message if isinstance(message, str) else getattr(message, "TYPE", "?")
        self.bad.refuse(name, refusal.reason, refusal.detail)
        return True
