"""Loopback TCP ports for a session to listen on."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A TCP port on 127.0.0.1 that no one listens on now (the OS picks it; another process may take it before the
    caller binds it, which tests and benches accept)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
