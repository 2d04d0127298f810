"""Zenoh helpers: config builder, session lifetime, metered publishers, safe subscribers.

The rules docs/architecture.md records, learned the hard way, are built in: multicast scouting off
and endpoints on loopback by default; BLOCK congestion control for data that
must arrive (DROP silently lost half a burst); callbacks only decode and
enqueue; every session is closed; no fork after a session is open.

Two inboxes: ``Inbox`` decodes on Zenoh's callback threads (bounded, refuses
what overflows); ``PullInbox``, for a node that takes in thousands of messages
a second (the critic), decodes in the node's own thread, which pulls Zenoh's
FIFO channels while it is busy: no GIL hand-over per message.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from protocol.codec import decode, encode
from protocol.errors import DecodeError, RefusalKind
from protocol.faults import RECONNECT_RETRY_MS
from protocol.keys import Role, alive_key, alive_wildcard, parse_alive_key, parse_data_key
from protocol.meter import BandwidthMeter
from protocol.schemas import WireMessage
from protocol.transport import listen_endpoint, set_transport_limits
from protocol.trust import BadInputLog, sender_problem

log = logging.getLogger(__name__)

M = TypeVar("M", bound=WireMessage)

MODES = ("peer", "client", "router")

INBOX_MAX = 4096
"""Messages an inbox holds at most; beyond it new ones are refused (counted ``inbox_full``)."""

INBOX_MAX_PER_KEY = 512
"""Messages of one key an inbox holds at most, so that a flood on one key cannot crowd out the others."""


@dataclass
class BusConfig:
    """How a process joins the Zenoh bus."""

    mode: str = "peer"
    """Zenoh mode: peer (default, no router needed), client (through a router) or router."""
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (port 0: any free port)."""
    connect: list[str] = field(default_factory=list)
    """Endpoints to connect to, e.g. tcp/127.0.0.1:7447 or a router's tcp/HOST:7447."""
    multicast_scouting: bool = False
    """Discover peers by UDP multicast (off: it finds strangers on shared networks)."""
    zenoh_config_file: str = ""
    """A Zenoh JSON5 config file (TLS, ACL, ...) applied first; the fields above override it."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("listen", "connect"):
            for endpoint in getattr(self, name):
                if "/" not in endpoint:
                    raise ValueError(f"{name} endpoint {endpoint!r} must look like tcp/HOST:PORT")
        if self.zenoh_config_file and not Path(self.zenoh_config_file).is_file():
            raise ValueError(f"zenoh_config_file {self.zenoh_config_file!r} does not exist")


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """A ``zenoh.Config`` for ``bus``, with ``protocol.transport``'s limits (a config file's own values stay)."""
    config = zenoh.Config.from_file(bus.zenoh_config_file) if bus.zenoh_config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(bus.mode))
    config.insert_json5("listen/endpoints", json.dumps([listen_endpoint(e) for e in bus.listen]))
    set_transport_limits(config)
    config.insert_json5("connect/endpoints", json.dumps(bus.connect))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    if json.loads(config.get_json("connect/retry")) is None:  # a config file's own retry rules stay
        config.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY_MS))
    if bus.mode == "client":
        # A client cannot open without its router: wait for it instead of failing at once.
        config.insert_json5("connect/timeout_ms", "-1")
        config.insert_json5("connect/exit_on_failure", "false")
    return config


_open_sessions = 0
_open_lock = threading.Lock()
_exec_follows = threading.local()


def _warn_fork() -> None:
    if _open_sessions and not getattr(_exec_follows, "active", False):
        log.error("fork() with an open Zenoh session: the child's session will not work; use spawn")


@contextmanager
def exec_follows() -> Iterator[None]:
    """Around a ``subprocess.Popen`` whose ``preexec_fn`` forces a fork: the child execs at once and never
    touches the parent's session, so the fork warning would be a false alarm."""
    _exec_follows.active = True
    try:
        yield
    finally:
        _exec_follows.active = False


os.register_at_fork(before=_warn_fork)


@contextmanager
def open_session(bus: BusConfig) -> Iterator[zenoh.Session]:
    """Open a session and always close it (a live subscriber keeps Python alive otherwise)."""
    global _open_sessions
    session = zenoh.open(zenoh_config(bus))
    with _open_lock:
        _open_sessions += 1
    try:
        yield session
    finally:
        session.close()
        with _open_lock:
            _open_sessions -= 1


class MeteredPublisher:
    """A publisher for one key that encodes, sends with BLOCK, and counts bytes."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        meter: BandwidthMeter | None = None,
        must_arrive: bool = True,
    ) -> None:
        self.key = key
        self.meter = meter
        congestion = zenoh.CongestionControl.BLOCK if must_arrive else zenoh.CongestionControl.DROP
        self._publisher = session.declare_publisher(key, congestion_control=congestion)
        self._matched = threading.Event()
        self._listener = self._publisher.declare_matching_listener(self._on_matching)
        if self._publisher.matching_status.matching:
            self._matched.set()

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._matched.set()
        else:
            self._matched.clear()

    def wait_matched(self, timeout: float | None = None) -> bool:
        """Block until some subscriber matches this key (no sleeping to 'let it connect')."""
        return self._matched.wait(timeout)

    def put(self, message: WireMessage) -> int:
        """Send ``message``; returns the payload size in bytes."""
        return self.put_encoded(encode(message))

    def put_encoded(self, payload: bytes) -> int:
        """Send a payload ``encode`` made earlier (a bench's prepared feed); returns its size in bytes."""
        self._publisher.put(payload)
        if self.meter is not None:
            self.meter.record(self.key, len(payload))
        return len(payload)

    def undeclare(self) -> None:
        self._listener.undeclare()
        self._publisher.undeclare()


@dataclass(frozen=True)
class Received(Generic[M]):
    """A decoded message and the key it came on."""

    key: str
    message: M
    size: int
    group: int = 0
    """The rollout group named by the key (``protocol.keys``): 0 for a key without a group chunk."""
    sender: str = ""
    """Who sent it, as its key says (``protocol.trust.key_sender``): the identity to believe (under ``--secure``
    the access control lets only the key's owner publish on it); the message's own ``sender`` field equals it."""


def accept_sample(sample: zenoh.Sample, schema: type[WireMessage], run: str, bad: BadInputLog,
                  meter: BandwidthMeter | None = None) -> Received[WireMessage] | None:
    """``sample`` decoded and checked as an inbox takes it in, or None (refused and counted in ``bad``): a key the
    protocol cannot parse (a wildcard such as ``*``, ``**`` or ``$*`` in a published key names no owner, and one
    inside a role's own grant would otherwise reach every subscriber it intersects), a payload that breaks
    ``schema``, a message of another run, or one whose ``sender`` does not own its key."""
    key = str(sample.key_expr)
    payload = sample.payload.to_bytes()
    if meter is not None:
        meter.record(key, len(payload))
    parsed = parse_data_key(key)
    if parsed is None:
        bad.refuse(key, RefusalKind.KEY_NOT_PARSED.value,
                   "no data key of the protocol: a wildcard in a published key, or a chunk that is no role, id, stream")
        return None
    try:
        message = decode(payload, schema)
    except DecodeError as err:
        bad.refuse(key, err.kind.value, err.detail)
        return None
    if message.run != run or parsed.run != run:
        bad.refuse(key, RefusalKind.WRONG_RUN.value, f"run {message.run!r}, expected {run!r}")
        return None
    if (problem := sender_problem(key, message.sender)) is not None:
        bad.refuse(key, problem, f"sender {message.sender!r} on {key}")
        return None
    return Received(key, message, len(payload), parsed.group, message.sender)


class _Reading(Generic[M]):
    """What both inboxes offer on top of their ``get``."""

    def get(self, timeout: float | None = None) -> Received[M] | None:
        raise NotImplementedError

    def wait_quiet(self, timeout: float) -> list[Received[M]]:
        """Everything that arrives until nothing has come for ``timeout`` seconds."""
        out = []
        while (got := self.get(timeout=timeout)) is not None:
            out.append(got)
        return out


class Inbox(_Reading[M]):
    """Subscribers whose callbacks only decode, check and enqueue, into one queue.

    Hostile or malformed payloads are counted in ``bad`` and dropped, never raised, and so
    are messages whose ``sender`` field is not the owner of their key (``protocol.trust``:
    identity comes from the key). The queue is bounded, in all and per key.
    ``get`` blocks in the node's own thread, never in Zenoh's. Several key
    expressions can feed one inbox (``also``), so that a node handles, say, batch
    requests and Q-gradients in the order they were sent.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        schema: type[M],
        bad: BadInputLog,
        run: str,
        meter: BandwidthMeter | None = None,
        maxsize: int = INBOX_MAX,
        per_key: int = INBOX_MAX_PER_KEY,
    ) -> None:
        self.session = session
        self.bad = bad
        self.run = run
        self.meter = meter
        self.per_key = per_key
        self.maxsize = maxsize
        # Not SimpleQueue (faster): its timed get waits forever once a signal handler outlasts the deadline (CPython
        # 3.11; docs/architecture.md, tests/test_protocol_bus.py). The bounds are kept by the counts beside it.
        self._queue: queue.Queue[Received[M]] = queue.Queue()
        self._queued: Counter[str] = Counter()
        self._queued_total = 0
        self._queued_lock = threading.Lock()
        self._subscribers: list[zenoh.Subscriber] = []
        self.also(key_expr, schema)

    def also(self, key_expr: str, schema: type[WireMessage]) -> Inbox[M]:
        """Feed messages of ``schema`` on ``key_expr`` into this inbox too."""
        self._subscribers.append(
            self.session.declare_subscriber(key_expr, lambda sample: self.offer(sample, schema))
        )
        return self

    def offer(self, sample: zenoh.Sample, schema: type[WireMessage]) -> None:
        """Take ``sample`` in as a subscriber of ``schema`` hands it over: decoded, checked, queued or refused."""
        accepted = accept_sample(sample, schema, self.run, self.bad, self.meter)
        if accepted is None:
            return
        key = accepted.key
        with self._queued_lock:
            full = self._queued[key] >= self.per_key or self._queued_total >= self.maxsize
            if not full:
                self._queued[key] += 1
                self._queued_total += 1
        if full:
            waiting = f"{self.per_key} messages of {key}" if self._queued[key] >= self.per_key else f"{self.maxsize}"
            self.bad.refuse(key, "inbox_full", f"{waiting} messages waiting")
            return
        self._queue.put(accepted)  # type: ignore[arg-type]

    @property
    def queued_per_key(self) -> dict[str, int]:
        """Messages waiting per key (a copy; a key with none waiting is not named)."""
        with self._queued_lock:
            return dict(self._queued)

    def _taken(self, key: str) -> None:
        with self._queued_lock:
            self._queued[key] -= 1
            self._queued_total -= 1
            if self._queued[key] <= 0:
                del self._queued[key]

    def get(self, timeout: float | None = None) -> Received[M] | None:
        """The next message, or None after ``timeout`` seconds."""
        try:
            got = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        self._taken(got.key)
        return got

    def drain(self, limit: int | None = None) -> list[Received[M]]:
        """What waits now (at most ``limit`` messages), without blocking."""
        out = []
        while limit is None or len(out) < limit:
            try:
                got = self._queue.get_nowait()
            except queue.Empty:
                return out
            self._taken(got.key)
            out.append(got)
        return out

    def undeclare(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


class _PulledStream:
    """One subscription of a ``PullInbox``: Zenoh's FIFO channel, and a waiter thread that blocks on it only while
    the node's thread is idle (``armed``), so that the node wakes when a sample comes."""

    def __init__(self, box: PullInbox[Any], session: zenoh.Session, key_expr: str, schema: type[WireMessage],
                 capacity: int) -> None:
        self.box = box
        self.schema = schema
        self.session = session
        self.key_expr = key_expr
        self.subscriber = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        self.armed = threading.Event()
        self.armed.set()  # idle until the node first pulls: the waiter waits for it
        self.closing = False
        self.thread = threading.Thread(target=self._wait, name=f"pull {key_expr}", daemon=True)
        self.thread.start()

    def _wait(self) -> None:
        while True:
            self.armed.wait()
            if self.closing:
                return
            self.armed.clear()
            try:
                sample = self.subscriber.recv()
            except zenoh.ZError:  # the session closed under it
                return
            if self.closing:
                return
            self.box._woken.put((self, sample))

    def close(self) -> None:
        """Stop the waiter, then undeclare (a subscriber cannot be undeclared while a thread waits in its ``recv``).

        A waiter blocked there is woken by an empty sample put to this session's own subscribers only, from a thread
        of its own: into a full channel that put would block until there is room, so this thread meanwhile empties
        the channel of what nobody will read, and it does so once more before undeclaring (Zenoh may wait to push)."""
        self.closing = True
        self.armed.set()
        self.thread.join(timeout=0.05)  # a waiter idle in ``armed.wait`` leaves at once
        if self.thread.is_alive():
            threading.Thread(target=self._wake, name=f"wake {self.key_expr}", daemon=True).start()
            deadline = time.monotonic() + 5.0
            while self.thread.is_alive() and time.monotonic() < deadline:
                self._discard_waiting()
                self.thread.join(timeout=0.01)
        self._discard_waiting()
        self.subscriber.undeclare()

    def _wake(self) -> None:
        wake = "/".join("_wake" if chunk in ("*", "**") else chunk for chunk in self.key_expr.split("/"))
        try:
            self.session.put(wake, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except zenoh.ZError:  # the session closed first: its end ends the waiter's recv too
            pass

    def _discard_waiting(self) -> None:
        try:
            while self.subscriber.try_recv() is not None:
                pass
        except zenoh.ZError:
            pass


class PullInbox(_Reading[M]):
    """An inbox the node's own thread pulls from Zenoh's FIFO channels: no Python callback, and no hand-over
    between threads, per message while the node is busy.

    With ``Inbox`` every sample is decoded on a Zenoh callback thread and handed to the node's thread: two
    threads take the GIL in turn per message, which costs more than the message's own Python (``bench/
    scale_out.py``). Here a stream is either *pulled* (the node takes its samples with ``try_recv``) or
    *armed* (the node is idle and the stream's waiter thread blocks in ``recv`` for it: the first sample
    wakes the node, and the stream is pulled again). Each stream's samples are taken in the order they came;
    across streams, in turn. The same checks as ``Inbox`` refuse what is bad, in the node's thread. A full
    channel (``capacity`` samples waiting) holds Zenoh back instead of refusing (``Inbox`` counts ``inbox_full``):
    a flood is not dropped unread but slows its link down, and Zenoh's receive thread of that link waits while
    the node works through it (the critic takes in tens of thousands of messages a second, so a flood costs it
    time, as with ``Inbox``, whose callbacks decode every message too)."""

    def __init__(self, session: zenoh.Session, key_expr: str, schema: type[M], bad: BadInputLog, run: str,
                 capacity: int = INBOX_MAX_PER_KEY) -> None:
        self.session = session
        self.bad = bad
        self.run = run
        self.capacity = capacity
        self._woken: queue.Queue[tuple[_PulledStream, zenoh.Sample]] = queue.Queue()  # not SimpleQueue: see Inbox
        self._streams: list[_PulledStream] = []
        self._pulled: list[_PulledStream] = []
        self._turn = 0
        self.also(key_expr, schema)

    def also(self, key_expr: str, schema: type[WireMessage]) -> PullInbox[M]:
        """Take messages of ``schema`` on ``key_expr`` into this inbox too."""
        self._streams.append(_PulledStream(self, self.session, key_expr, schema, self.capacity))
        return self

    def _next_sample(self, block: bool = False,
                     timeout: float | None = None) -> tuple[_PulledStream, zenoh.Sample] | None:
        """A sample that waits: first those the waiters took (each its stream's oldest), then the pulled streams' in
        turn. If none waits and ``block``: hand every stream to its waiter and wait up to ``timeout`` for one."""
        try:
            stream, sample = self._woken.get_nowait()
        except queue.Empty:
            pass
        else:
            self._pulled.append(stream)
            return stream, sample
        pulled = self._pulled
        for k in range(len(pulled)):
            stream = pulled[(self._turn + k) % len(pulled)]
            sample = stream.subscriber.try_recv()
            if sample is not None:
                self._turn = (self._turn + k + 1) % len(pulled)
                return stream, sample
        if not block:
            return None
        for stream in pulled:
            stream.armed.set()
        pulled.clear()
        try:
            stream, sample = self._woken.get(timeout=timeout)
        except queue.Empty:
            return None
        pulled.append(stream)
        return stream, sample

    def _next_valid(self, block: bool, deadline: float | None = None) -> Received[M] | None:
        """The next sample that passes the checks (the others are counted in ``bad``), or None: none waits (and,
        with ``block``, none came by ``deadline``)."""
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            got = self._next_sample(block, left)
            if got is None:
                return None
            if (accepted := accept_sample(got[1], got[0].schema, self.run, self.bad)) is not None:
                return accepted  # type: ignore[return-value]

    def get(self, timeout: float | None = None) -> Received[M] | None:
        """The next valid message, or None after ``timeout`` seconds."""
        return self._next_valid(True, None if timeout is None else time.monotonic() + timeout)

    def drain(self, limit: int | None = None) -> list[Received[M]]:
        """What waits now (at most ``limit`` valid messages), without blocking."""
        out: list[Received[M]] = []
        while (limit is None or len(out) < limit) and (got := self._next_valid(False)) is not None:
            out.append(got)
        return out

    def undeclare(self) -> None:
        for stream in self._streams:
            try:
                stream.close()
            except zenoh.ZError:  # the session is gone already: nothing left to undeclare
                log.debug("closing %s failed", stream.key_expr, exc_info=True)


def serve(session: zenoh.Session, key: str, answer: Callable[[], WireMessage]) -> zenoh.Queryable:
    """Answer every query on ``key`` with ``answer()`` (e.g. an agent's spec)."""

    def on_query(query: zenoh.Query) -> None:
        query.reply(key, encode(answer()))

    return session.declare_queryable(key, on_query)


MAX_REPLIES = 64
"""Replies one query reads at most: more than any honest run gives (one queryable per key, a copy per path)."""


def ask(session: zenoh.Session, key: str, schema: type[M], bad: BadInputLog, run: str,
        timeout: float = 2.0) -> M | None:
    """Query ``key`` once a queryable answers it; the valid reply of ``schema`` for ``run``, or None.

    Every queryable is asked and every reply read (``QueryTarget.ALL``, ``ConsolidationMode.NONE``): Zenoh's default
    hands over one reply per key, so an impostor answering beside the real role (a late one won) went unseen. Copies
    of one reply (the same bytes, e.g. through two paths) are one answer; replies that differ in anything are a
    conflict, refused by name (``conflicting_replies``: counted, logged once) with None, so that the caller asks
    again rather than believe either. So are more than ``MAX_REPLIES`` replies (``too_many_replies``).

    A query sent before the queryable's declaration has reached this session finds nobody and
    ends at once, so wait (up to ``timeout``) until the querier matches one."""
    querier = session.declare_querier(key, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
    matched = threading.Event()
    listener = querier.declare_matching_listener(lambda status: matched.set() if status.matching else None)
    try:
        if not (querier.matching_status.matching or matched.wait(timeout)):
            return None
        answers: dict[bytes, M] = {}  # by the bytes on the wire: a copy is the same answer
        replies = 0
        for reply in querier.get():
            if reply.ok is None:
                continue
            replies += 1
            if replies > MAX_REPLIES:
                bad.refuse(key, "too_many_replies", f"more than {MAX_REPLIES} replies to one query")
                return None
            if (reply_key := str(reply.ok.key_expr)) != key:
                bad.refuse(key, "reply_other_key", f"a reply on {reply_key}")
                continue
            payload = reply.ok.payload.to_bytes()
            try:
                message = decode(payload, schema)
            except DecodeError as err:
                bad.refuse(key, err.kind.value, err.detail)
                continue
            if message.run != run:
                bad.refuse(key, "wrong_run", f"run {message.run!r}, expected {run!r}")
            elif (problem := sender_problem(key, message.sender)) is not None:
                bad.refuse(key, problem, f"sender {message.sender!r} on {key}")
            else:
                answers.setdefault(payload, message)
        if len(answers) > 1:  # one of them is an impostor's: believe neither, and ask again
            detail = "; ".join(f"epoch {m.epoch} step {m.step}" for m in answers.values())
            bad.refuse(key, "conflicting_replies", f"{len(answers)} different answers ({detail})")
            return None
        return next(iter(answers.values()), None)
    finally:
        listener.undeclare()
        querier.undeclare()


def declare_alive(session: zenoh.Session, run: str, role: Role, entity_id: str,
                  group: int = 0) -> zenoh.LivelinessToken:
    """Announce that this role instance (of rollout ``group``) is up; the token vanishes when the session dies."""
    return session.liveliness().declare_token(alive_key(run, role, entity_id, group))


class Liveliness:
    """Tracks which role instances of a run are alive, from their tokens."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self._alive: set[tuple[Role, str]] = set()
        self._changed = threading.Condition()
        self._subscriber = session.liveliness().declare_subscriber(
            alive_wildcard(run), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parsed = parse_alive_key(str(sample.key_expr))
        if parsed is None:
            return
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(parsed)
            else:
                self._alive.discard(parsed)
            self._changed.notify_all()

    def alive(self) -> set[tuple[Role, str]]:
        with self._changed:
            return set(self._alive)

    def wait_for(self, wanted: set[tuple[Role, str]], timeout: float | None = None) -> bool:
        """Block until every wanted role instance is alive; False on timeout."""
        with self._changed:
            return self._changed.wait_for(lambda: wanted <= self._alive, timeout)

    def wait_gone(self, role: Role, entity_id: str, timeout: float | None = None) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: (role, entity_id) not in self._alive, timeout)

    def undeclare(self) -> None:
        self._subscriber.undeclare()
