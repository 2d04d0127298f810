"""Fake peers for node tests: a real Zenoh session that plays the roles a test replaces."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import Any

from protocol import keys
from protocol.bus import (
    BadInputLog,
    BusConfig,
    Inbox,
    Liveliness,
    MeteredPublisher,
    ask,
    declare_alive,
    open_session,
    serve,
)
from protocol.keys import Role, Stream
from protocol.node import NodeRuntime
from protocol.ports import free_port
from protocol.schemas import WireMessage

RUN = "node-test"


class FakePeers:
    """One session that publishes and listens on behalf of the faked roles."""

    def __init__(self, node_port: int) -> None:
        # Everything this session declares is undeclared by close(), newest first, then the session closes.
        with contextlib.ExitStack() as stack:
            self.session = stack.enter_context(open_session(BusConfig(listen=[],
                                                                      connect=[f"tcp/127.0.0.1:{node_port}"])))
            self.liveliness = Liveliness(self.session, RUN)
            stack.callback(self.liveliness.undeclare)
            self._lifetimes = stack.pop_all()
        self.bad = BadInputLog("fakes")
        self._publishers: dict[str, MeteredPublisher] = {}

    def _declared(self, thing: Any) -> Any:
        self._lifetimes.callback(thing.undeclare)
        return thing

    def __enter__(self) -> FakePeers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def alive(self, role: Role, entity_id: str) -> None:
        self._declared(declare_alive(self.session, RUN, role, entity_id))

    def serve(self, stream: Stream, entity_id: str, answer: Callable[[], WireMessage]) -> None:
        self._declared(serve(self.session, keys.data_key(RUN, stream, entity_id), answer))

    def ask(self, stream: Stream, entity_id: str, timeout: float = 10.0) -> Any:
        key = keys.data_key(RUN, stream, entity_id)
        for _ in range(int(timeout / 0.5)):
            found = ask(self.session, key, stream.schema, self.bad, RUN, timeout=0.5)
            if found is not None:
                return found
        return None

    def listen(self, stream: Stream, entity_id: str = "*") -> Inbox[Any]:
        key = keys.stream_wildcard(RUN, stream) if entity_id == "*" else keys.data_key(RUN, stream, entity_id)
        return self._declared(Inbox(self.session, key, stream.schema, self.bad, RUN))

    def record_keys(self) -> list[str]:
        """Every data key anyone publishes on in this run, as it arrives."""
        seen: list[str] = []
        self._declared(self.session.declare_subscriber(keys.run_wildcard(RUN),
                                                       lambda sample: seen.append(str(sample.key_expr))))
        return seen

    def publish(self, stream: Stream, entity_id: str, message: WireMessage) -> None:
        key = keys.data_key(RUN, stream, entity_id)
        if key not in self._publishers:
            self._publishers[key] = self._declared(MeteredPublisher(self.session, key))
            assert self._publishers[key].wait_matched(10), f"nobody subscribes to {key}"
        self._publishers[key].put(message)

    def publish_raw(self, stream: Stream, entity_id: str, payload: bytes) -> None:
        self.session.put(keys.data_key(RUN, stream, entity_id), payload)

    def close(self) -> None:
        self._lifetimes.close()


def expect(inbox: Inbox[Any], step: int | None = None, timeout: float = 20.0) -> Any:
    """The next message in ``inbox`` (of ``step`` if given, skipping older ones)."""
    while True:
        got = inbox.get(timeout=timeout)
        assert got is not None, f"nothing arrived (waiting for step {step})"
        if step is None or got.message.step == step:
            return got.message
        assert got.message.step < step, f"got step {got.message.step} while waiting for {step}"


class NodeThread:
    """Runs a node's ``run()`` in a thread with its own NodeRuntime on a fresh loopback port."""

    def __init__(self, role: Role, entity_id: str, make_node: Callable[[NodeRuntime], Any],
                 connect: list[str] | None = None, bus: BusConfig | None = None) -> None:
        self.port = free_port()
        bus = bus or BusConfig(listen=[f"tcp/127.0.0.1:{self.port}"], connect=connect or [])
        self.runtime = NodeRuntime(RUN, role, entity_id, bus, handle_signals=False, announce_on_enter=False)
        self._lifetime = contextlib.ExitStack()
        self._lifetime.enter_context(self.runtime)  # left by stop()
        self.node = make_node(self.runtime)
        self.result: list[int] = []
        self.error: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.result.append(self.node.run())
        except BaseException as err:  # surfaced by stop()
            self.error.append(err)

    def start(self) -> NodeThread:
        self.thread.start()
        return self

    def stop(self) -> None:
        self.runtime.stop_event.set()
        self.thread.join(timeout=30)
        self._lifetime.close()
        assert not self.thread.is_alive(), "node did not stop"
        if self.error:
            raise self.error[0]
