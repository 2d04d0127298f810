"""Joins under a connection flood (issue 31, finding 5): idle TCP connections held on a hub's listener, by a
stranger without any certificate, must not keep a new session out of the run."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest

from deploy.orchestrate.secure import config_path, make_credentials
from protocol.bus import BusConfig, Liveliness, declare_alive, open_session, zenoh_config
from protocol.keys import Role
from protocol.ports import free_port
from protocol.transport import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS, SHM_POOL_BYTES, TLS_HANDSHAKE_TIMEOUT_MS

RUN = "floodtest"
TEAM = ["uav1", "uav2"]
FLOOD = 150
"""Idle connections held on each listener: more than Zenoh's 100 pending links, as in the issue's attack."""
HELD_S = 11.0
"""How long the flood is held before the new session joins: past Zenoh's 10 s TLS handshake timeout, whose
dropped handshakes each stalled the TLS listener 100 ms (15 s for 150 of them), held again at once."""
JOIN_S = 10.0
pytestmark = pytest.mark.timeout(90)


class IdleFlood:
    """Holds ``count`` idle TCP connections to ``port``, opening a new one for each the listener drops (an
    attacker that keeps its connections up); ``reopened`` counts those."""

    def __init__(self, port: int, count: int) -> None:
        self.port, self.reopened = port, 0
        self.sockets = [self._connect() for _ in range(count)]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._hold, daemon=True)

    def _connect(self) -> socket.socket | None:
        try:
            sock = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
        except OSError:
            return None  # the listener's backlog is full: try again on the next round
        sock.setblocking(False)
        return sock

    @staticmethod
    def _open(sock: socket.socket) -> bool:
        try:
            return sock.recv(1) != b""  # b"": the listener closed it
        except BlockingIOError:
            return True  # open, nothing said: held
        except OSError:
            return False

    def _hold(self) -> None:
        while not self._stop.wait(0.05):
            for n, sock in enumerate(self.sockets):
                if sock is not None and self._open(sock):
                    continue
                if sock is not None:
                    sock.close()
                self.sockets[n] = self._connect()
                self.reopened += 1

    @property
    def held(self) -> int:
        return sum(sock is not None for sock in self.sockets)

    def __enter__(self) -> IdleFlood:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        for sock in self.sockets:
            if sock is not None:
                sock.close()


def test_a_new_session_joins_hubs_held_by_idle_connections(tmp_path: Path) -> None:
    """A plain TCP hub and a ``--secure`` TLS hub, each held by 150 idle connections for 11 s. On Zenoh's
    defaults neither let a new session in (the TCP hub's 100 pending links stay full; the TLS hub stalls 100 ms
    per timed-out handshake); with ``protocol.transport``'s limits both do, in well under ``JOIN_S``."""
    folder = make_credentials(tmp_path / "secure", RUN, TEAM)
    tcp_hub, tls_hub = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    with open_session(BusConfig(listen=[tcp_hub])) as plain, \
            open_session(BusConfig(listen=[tls_hub], zenoh_config_file=config_path(folder, "sim"))) as secure:
        plain_watch, secure_watch = Liveliness(plain, RUN), Liveliness(secure, RUN)
        try:
            with IdleFlood(port_of(tcp_hub), FLOOD) as tcp_flood, IdleFlood(port_of(tls_hub), FLOOD) as tls_flood:
                time.sleep(HELD_S)  # the attack's duration: what the test is about, not a wait for a result
                assert (tcp_flood.held, tls_flood.held) == (FLOOD, FLOOD)  # the flood is really on
                with open_session(BusConfig(listen=[], connect=[tcp_hub])) as tcp_joiner, \
                        open_session(BusConfig(listen=[], connect=[tls_hub],
                                               zenoh_config_file=config_path(folder, "uav2"))) as tls_joiner:
                    tokens = [declare_alive(tcp_joiner, RUN, Role.AGENT, "uav1"),
                              declare_alive(tls_joiner, RUN, Role.AGENT, "uav2")]
                    deadline = time.monotonic() + JOIN_S
                    joined = {"tcp": plain_watch.wait_for({(Role.AGENT, "uav1")}, timeout=JOIN_S),
                              "tls": secure_watch.wait_for({(Role.AGENT, "uav2")},
                                                           timeout=max(0.1, deadline - time.monotonic()))}
                    for token in tokens:
                        token.undeclare()
                    assert joined == {"tcp": True, "tls": True}, f"hubs held by {FLOOD} idle connections"
                assert (tcp_flood.held, tls_flood.held) == (FLOOD, FLOOD)
        finally:
            plain_watch.undeclare()
            secure_watch.undeclare()


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def test_the_transport_limits_are_set_unless_a_config_file_sets_its_own(tmp_path: Path) -> None:
    config = zenoh_config(BusConfig(listen=["tls/127.0.0.1:0", "tcp/127.0.0.1:0"]))
    assert json.loads(config.get_json("transport/unicast/accept_timeout")) == ACCEPT_TIMEOUT_MS
    assert json.loads(config.get_json("transport/unicast/accept_pending")) == ACCEPT_PENDING
    assert json.loads(config.get_json("transport/shared_memory/transport_optimization/pool_size")) == SHM_POOL_BYTES
    assert json.loads(config.get_json("listen/endpoints")) == [
        f"tls/127.0.0.1:0#tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}", "tcp/127.0.0.1:0"]
    own = tmp_path / "own.json5"
    own.write_text('{transport: {unicast: {accept_timeout: 20000, accept_pending: 50}, '
                   'shared_memory: {transport_optimization: {pool_size: 4194304}}}}')
    mine = zenoh_config(BusConfig(listen=["tls/127.0.0.1:0#tls_handshake_timeout_ms=5"], zenoh_config_file=str(own)))
    assert json.loads(mine.get_json("transport/unicast/accept_timeout")) == 20_000
    assert json.loads(mine.get_json("transport/unicast/accept_pending")) == 50
    assert json.loads(mine.get_json("transport/shared_memory/transport_optimization/pool_size")) == 4 * 2**20
    assert json.loads(mine.get_json("listen/endpoints")) == ["tls/127.0.0.1:0#tls_handshake_timeout_ms=5"]
