"""``l2c router``: a Zenoh router in a Python process (zenohd is not needed).

Roles on several hosts can all connect to one router (``--bus-mode client
--bus-connect tcp/ROUTER_HOST:7447``) instead of finding each other as peers:
the way many simulators on many hosts will feed one critic. A Zenoh JSON5 file
(``--bus-zenoh-config-file``) adds TLS, user/password authentication or access
control; note that an ACL denies silently and binds only traffic through the
node that holds it.
"""

from __future__ import annotations

import logging
import signal
import threading
from dataclasses import dataclass, field

from deploy.cli.command import Command
from protocol.bus import BusConfig, open_session

log = logging.getLogger("l2c.router")


def _router_bus() -> BusConfig:
    return BusConfig(mode="router", listen=["tcp/127.0.0.1:7447"])


@dataclass
class RouterConfig:
    """A Zenoh router."""

    bus: BusConfig = field(default_factory=_router_bus)
    """Where the router listens (use tcp/0.0.0.0:7447 to serve other hosts) and whom it connects to."""

    def __post_init__(self) -> None:
        if self.bus.mode != "router":
            raise ValueError(f"bus.mode must be router for l2c router, got {self.bus.mode!r}")


def run(config: RouterConfig, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with open_session(config.bus) as session:
        log.info("router %s listening on %s", session.zid(), config.bus.listen)
        stop.wait()
    log.info("router stopped")
    return 0


COMMAND = Command(config=RouterConfig, run=run)
"""What `l2c router` is to the CLI."""
