"""What every role process needs: a session, a liveliness token, publishers and
inboxes declared in one place, bad-input counters, a bandwidth meter (reported
as ``TrafficMessage`` beside the node's metrics), and a stop flag set by
SIGINT/SIGTERM/SIGHUP.

A node uses it as a context manager::

    with NodeRuntime(run, Role.CRITIC, "main", bus) as node:
        observations = node.inbox(keys.OBSERVATION, "*")
        progress = node.publisher(keys.CRITIC_PROGRESS, "main")
        node.wait_for({(Role.SIM, keys.ENV_ID)})
        while not node.stopping: ...
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
from types import TracebackType
from typing import Any

from protocol import keys
from protocol.bus import (
    INBOX_MAX,
    BusConfig,
    Inbox,
    Liveliness,
    MeteredPublisher,
    PullInbox,
    declare_alive,
    open_session,
    zenoh_config,
)
from protocol.denials import access_control_on, unwatch_denials, watch_denials
from protocol.errors import RefusalKind
from protocol.keys import Role, Stream
from protocol.meter import BandwidthMeter
from protocol.outbox import Outgoing, PublishMetrics
from protocol.schemas import MetricsMessage, TrafficField, TrafficMessage
from protocol.trust import SENDER_OF_ROLE, BadInputLog, metric_names_of

log = logging.getLogger(__name__)


STOP_GRACE_S = 60.0
"""A role still running this long after SIGTERM/SIGINT/SIGHUP exits at once (longer than the supervisor's own
30 s before its SIGKILL, so under ``l2c up`` the supervisor decides)."""


def _exit_after(seconds: float, name: str) -> None:
    time.sleep(seconds)
    log.error("%s still running %.0f s after the stop signal; exiting now", name, seconds)
    logging.shutdown()
    os._exit(75)


class NodeRuntime:
    """The bus side of one role instance."""

    def __init__(self, run: str, role: Role, entity_id: str, bus: BusConfig,
                 handle_signals: bool = True, announce_on_enter: bool = True, group: int = 0) -> None:
        self.run = keys.check_name("run", run)
        self.role = role
        self.entity_id = keys.check_name("id", entity_id)
        self.group = keys.check_group(group)
        """The rollout group of a grouped role instance (a simulator); its liveliness token carries it."""
        self.bus = bus
        self.name = f"{role.value}/{keys.instance_id(entity_id, group)}"
        self.bad = BadInputLog(self.name)
        self.meter = BandwidthMeter()
        self.stop_event = threading.Event()
        self._handle_signals = handle_signals
        self._announce_on_enter = announce_on_enter
        self._token: Any = None
        self._declared = contextlib.ExitStack()
        """The publishers, inboxes and queryables of this node, undeclared on exit in the reverse order."""
        self._lifetimes = contextlib.ExitStack()
        self._traffic_pub: MeteredPublisher | None = None
        self._last_metrics_head = (0, 0)

    # ------------------------------------------------------------------ lifetime
    def __enter__(self) -> NodeRuntime:
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: the terminal closed
                signal.signal(sig, self._on_signal)
        # Lifetimes end in the reverse order of these lines: the final traffic report, every declared topic,
        # the liveliness token, the liveliness watch, the session, then the departure is logged.
        with contextlib.ExitStack() as stack:
            stack.callback(self._log_departure)
            if access_control_on(zenoh_config(self.bus)):  # --secure: what Zenoh denies is counted too
                watch_denials(self.run, self.bad)
                stack.callback(unwatch_denials, self.bad)
            self.session = stack.enter_context(open_session(self.bus))
            self.liveliness = Liveliness(self.session, self.run)
            stack.callback(self.liveliness.undeclare)
            stack.callback(self._undeclare_token)
            stack.enter_context(self._declared)
            stack.callback(self._final_traffic_report)
            if self._announce_on_enter:
                self.announce()
            self._lifetimes = stack.pop_all()
        log.info("%s joined run %s (%s mode, listen %s, connect %s)", self.name, self.run, self.bus.mode,
                 self.bus.listen, self.bus.connect)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._lifetimes.__exit__(exc_type, exc, tb)

    def _final_traffic_report(self) -> None:
        if self._traffic_pub is not None:
            try:  # the final byte counts, so that the run's bandwidth report is complete
                self.publish_traffic(*self._last_metrics_head)
            except Exception:
                log.debug("final traffic report failed", exc_info=True)

    def _undeclare_token(self) -> None:
        if self._token is not None:
            self._token.undeclare()

    def _log_departure(self) -> None:
        if self.bad.total:
            log.warning("%s dropped %d bad messages: %s", self.name, self.bad.total, dict(self.bad.counts))
        log.info("%s left run %s", self.name, self.run)

    def declared(self, thing: Any) -> Any:
        """Undeclare ``thing`` (a publisher, inbox, queryable: anything with ``undeclare()``) when the node exits,
        before the topics declared earlier; a closed transport must not hide the real exit reason."""
        def undeclare() -> None:
            try:
                thing.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)

        self._declared.callback(undeclare)
        return thing

    def announce(self) -> None:
        """Declare this role's liveliness token: peers that wait for it may start sending.

        Declare subscriptions first, so that nothing sent after the token is missed.
        """
        if self._token is None:
            self._token = declare_alive(self.session, self.run, self.role, self.entity_id, self.group)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        log.info("%s got %s: stopping", self.name, signal.Signals(signum).name)
        if not self.stop_event.is_set():
            # A role busy in a long computation (an encoder's pre-training burst takes minutes on a loaded
            # CPU) sees the flag only when it returns; if its supervisor died (PDEATHSIG), nobody would kill
            # it. Its checkpoints are atomic, so ending it after a grace period loses only what is unsaved.
            threading.Thread(target=_exit_after, args=(STOP_GRACE_S, self.name), daemon=True).start()
        self.stop_event.set()

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    @property
    def sender(self) -> str:
        """The sender field of this role's messages: the owner of its keys (``protocol.trust.key_sender``)."""
        return self.entity_id if self.role is Role.AGENT else SENDER_OF_ROLE[self.role]

    # ------------------------------------------------------------------ topics
    def publisher(self, stream: Stream, entity_id: str, must_arrive: bool = True, group: int = 0) -> MeteredPublisher:
        pub = self.declared(MeteredPublisher(self.session, keys.data_key(self.run, stream, entity_id, group),
                                             self.meter, must_arrive))
        if stream.name == "metrics" and self.role in keys.TRAFFIC_OF_ROLE:
            # Must arrive (BLOCK): a report is small and rare, and the last one completes the run's totals. In the
            # metrics topic's group: group k's simulator reports on its own key, not on group 0's.
            self._traffic_pub = self.declared(MeteredPublisher(
                self.session, keys.data_key(self.run, keys.TRAFFIC_OF_ROLE[self.role], entity_id, group), self.meter))
        return pub

    def inbox(self, stream: Stream, entity_id: str = "*", *more: tuple[Stream, str],
              maxsize: int = INBOX_MAX, groups: tuple[int, ...] | range = (0,),
              pull: bool = False) -> Inbox[Any] | PullInbox[Any]:
        """Subscribe to ``stream`` of one entity (or of all: ``*``), plus ``more`` streams,
        into one queue that keeps their arrival order. A grouped stream (``Stream.grouped``) is
        subscribed for each of ``groups`` (``Received.group`` tells them apart); any other once.

        ``pull``: a ``PullInbox`` instead, for a node that takes in thousands of messages a second and joins
        them by step id, not by arrival (the critic): each key's messages keep their order, the keys are
        taken in turn, and ``maxsize`` does not apply (a full channel holds Zenoh back instead)."""
        # The meter counts what this node sends; what it receives is counted by its senders.
        box: Inbox[Any] | PullInbox[Any] | None = None
        for one, one_id in ((stream, entity_id), *more):
            for group in (groups if one.grouped else (0,)):
                if box is None and pull:
                    box = PullInbox(self.session, self._key_expr(one, one_id, group), one.schema, self.bad, self.run)
                elif box is None:
                    box = Inbox(self.session, self._key_expr(one, one_id, group), one.schema, self.bad,
                                self.run, None, maxsize)
                else:
                    box.also(self._key_expr(one, one_id, group), one.schema)
        assert box is not None, "groups must name at least one group"
        return self.declared(box)

    def _key_expr(self, stream: Stream, entity_id: str, group: int = 0) -> str:
        if entity_id == "*":
            return keys.stream_wildcard(self.run, stream, group)
        return keys.data_key(self.run, stream, entity_id, group)

    def publish_metrics(self, publisher: MeteredPublisher, step: int, episode: int,
                        values: dict[str, float]) -> None:
        """Named figures on ``publisher``, then this node's traffic report (``publish_traffic``)."""
        finite = {k: float(v) for k, v in values.items() if math.isfinite(v)}
        if (denied := self.bad.counts.get(RefusalKind.ACCESS_DENIED.value)) and (own := metric_names_of(publisher.key)):
            finite[f"{own[0]}access_denied"] = float(denied)  # dropped by Zenoh before any inbox: in bad_input too
        publisher.put(MetricsMessage(run=self.run, sender=self.sender, episode=episode, step=step,
                                     values=dict(list(finite.items())[:48])))
        self._last_metrics_head = (step, episode)
        self.publish_traffic(step, episode)

    def publish_traffic(self, step: int, episode: int) -> None:
        """Bytes and messages this node has sent per topic so far, as a ``TrafficMessage`` on its traffic key.

        The supervisor builds the run's bandwidth report from these instead of listening to
        every topic itself, which would slow every publisher down. Nothing before the node's
        first metrics publisher (which declares the traffic key beside it). A report's own bytes
        are counted in the next one, so the last report (~200 B) is the one thing no total holds."""
        if self._traffic_pub is None:
            return
        prefix_len = len(f"{keys.PREFIX}/{self.run}/")
        totals = [(r.key[prefix_len:], (r.total_bytes, r.total_messages)) for r in self.meter.rates()]
        per_message = TrafficField().max_entries
        for start in range(0, len(totals), per_message):  # a report per 64 topics (the receiver merges them)
            self._traffic_pub.put(TrafficMessage(run=self.run, sender=self.sender, episode=episode, step=step,
                                                 sent=dict(totals[start:start + per_message])))

    # ------------------------------------------------------------------ peers
    def wait_for(self, wanted: set[tuple[Role, str]], timeout: float | None = None) -> bool:
        """Block until the wanted roles are alive (logging who is missing), or stop/timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.stopping:
            if self.liveliness.wait_for(wanted, timeout=5.0):
                return True
            missing = sorted(f"{r.value}/{i}" for r, i in wanted - self.liveliness.alive())
            log.info("%s waiting for %s", self.name, ", ".join(missing))
            if deadline is not None and time.monotonic() > deadline:
                return False
        return False


class Publishers:
    """A node's publishers by stream, entity and group, declared up front (before the node announces itself), that
    put what its protocol state machine hands over (``protocol.outbox``), in order."""

    def __init__(self, node: NodeRuntime) -> None:
        self.node = node
        self._by_topic: dict[tuple[str, str, int], MeteredPublisher] = {}
        self._metrics: MeteredPublisher | None = None

    def declare(self, stream: Stream, entity_id: str, group: int = 0) -> None:
        self._by_topic[(stream.name, entity_id, group)] = self.node.publisher(stream, entity_id, group=group)

    def declare_metrics(self, stream: Stream, entity_id: str, group: int = 0) -> None:
        """The node's metrics topic (dropped under congestion: metrics must never stall the lockstep), and its
        traffic report beside it."""
        self._metrics = self.node.publisher(stream, entity_id, must_arrive=False, group=group)

    def wait_matched(self, timeout: float | None = None) -> None:
        """Block until some subscriber matches each declared topic (the metrics topic aside), ``timeout`` each."""
        for publisher in self._by_topic.values():
            publisher.wait_matched(timeout=timeout)

    def put(self, outgoing: Outgoing) -> None:
        for item in outgoing:
            if isinstance(item, PublishMetrics):
                assert self._metrics is not None, "this node declared no metrics topic"
                self.node.publish_metrics(self._metrics, item.step, item.episode, item.values)
            else:
                self._by_topic[(item.stream.name, item.entity, item.group)].put(item.message)
