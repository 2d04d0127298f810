"""The Zenoh transport limits every session of the project sets (``protocol.bus.zenoh_config``): they keep joins
working while strangers hold connections open on a listener, and a session's shared memory small
(docs/protocol.md#transport-settings)."""

from __future__ import annotations

import json

import zenoh

ACCEPT_TIMEOUT_MS = 3_000
"""How long a listener waits for an accepted link to finish Zenoh's own handshake (Zenoh: 10 s). A link that
says nothing (an idle TCP connection, or a certified insider's idle TLS link) holds one pending slot this long;
on loopback or a LAN a real handshake takes milliseconds."""

ACCEPT_PENDING = 4_096
"""Accepted links a listener keeps in that handshake at once (Zenoh: 100); beyond it a new link, a real
session's too, is closed at once. Zenoh's 100 let ~150 idle TCP connections, reopened as they were
dropped, keep every new session out of the hub (issue 31); 4096 idle links cost ~40 MB of a listener's
memory (10 KB each, measured), so a stranger has to hold thousands of connections open to do the same."""

TLS_HANDSHAKE_TIMEOUT_MS = 3_600_000
"""How long a TLS listener waits for a connection's TLS handshake (Zenoh: 10 s), set on each ``tls/`` listen
endpoint. Zenoh's TLS listener pauses accepting for 100 ms after every failed handshake, a timed-out one
included (eclipse-zenoh/zenoh#2685, not configurable): 150 idle connections timing out together at 10 s
shut out every join for 15 s, and for good when reopened at once. Dropped only after an hour, an idle
connection costs its holder a socket and the run nothing. Connections that fail their handshake quickly
(opened and closed at once, tens a second) still stall the listener: only Zenoh can fix that."""

SHM_POOL_BYTES = 2 * 2**20
"""Shared memory a session takes for the payloads of 3 KB or more it sends to sessions on its host (Zenoh: 16 MiB).
Every page of it ends up resident in the sender and in each receiver that reads from it, so Zenoh's 16 MiB put
~17.7 MB into the resident set of both (2 MiB: 3.3 MB), in every role: a run's per-step payloads (images of at
most 28 KB, actor weights of 52 KB) need far less. A payload that finds the pool full goes the ordinary way."""

_ZENOH_DEFAULTS = zenoh.Config()

_TRANSPORT_LIMITS = {"transport/unicast/accept_timeout": ACCEPT_TIMEOUT_MS,
                     "transport/unicast/accept_pending": ACCEPT_PENDING,
                     "transport/shared_memory/transport_optimization/pool_size": SHM_POOL_BYTES}


def listen_endpoint(endpoint: str) -> str:
    """A ``tls/`` listen endpoint with ``TLS_HANDSHAKE_TIMEOUT_MS`` in its endpoint config, unless it sets its own."""
    if not endpoint.startswith("tls/") or "tls_handshake_timeout_ms" in endpoint:
        return endpoint
    return f"{endpoint}{';' if '#' in endpoint else '#'}tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"


def set_transport_limits(config: zenoh.Config) -> None:
    """``config`` with the accept timeout and pending links above, where it does not set its own (a value equal
    to Zenoh's default is taken for not set)."""
    for key, value in _TRANSPORT_LIMITS.items():
        if config.get_json(key) == _ZENOH_DEFAULTS.get_json(key):
            config.insert_json5(key, json.dumps(value))
