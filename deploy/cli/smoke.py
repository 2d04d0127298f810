"""``l2c smoke``: two real Zenoh sessions on loopback exchange every message type.

It checks that every message arrives intact and that the bandwidth meter's
counts equal the bytes sent, then prints the per-topic table.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np

from deploy.cli.command import Command
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, MeteredPublisher, open_session
from protocol.examples import example_messages
from protocol.meter import BandwidthMeter, format_table
from protocol.ports import free_port

log = logging.getLogger("l2c.smoke")


@dataclass
class SmokeConfig:
    """Bus smoke test settings."""

    run: str = "smoke"
    """Run id used in every key."""
    steps: int = 20
    """How many rounds of every message type to send."""
    port: int = 0
    """Loopback TCP port the receiving session listens on (0: pick a free one)."""
    timeout_s: float = 10.0
    """Give up waiting for a message after this many seconds."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not 0 <= self.port < 65536:
            raise ValueError(f"port must be in 0..65535, got {self.port}")


def run(config: SmokeConfig) -> int:
    port = config.port or free_port()
    receiver_bus = BusConfig(listen=[f"tcp/127.0.0.1:{port}"])
    sender_bus = BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    sent_meter, received_meter = BandwidthMeter(), BandwidthMeter()
    rng = np.random.default_rng(0)
    failures = 0
    with open_session(receiver_bus) as receiver, open_session(sender_bus) as sender:
        bad = BadInputLog("smoke")
        inboxes = {
            s: Inbox(receiver, keys.stream_wildcard(config.run, s), s.schema, bad, config.run,
                          meter=received_meter)
            for s in keys.STREAMS
        }
        publishers: dict[str, MeteredPublisher] = {}
        for step in range(config.steps):
            for stream, entity_id, message in example_messages(config.run, step, rng):
                key = keys.data_key(config.run, stream, entity_id)
                if key not in publishers:
                    publishers[key] = MeteredPublisher(sender, key, sent_meter)
                    if not publishers[key].wait_matched(config.timeout_s):
                        log.error("no subscriber matched %s", key)
                        return 1
                publishers[key].put(message)
                got = inboxes[stream].get(config.timeout_s)
                if got is None or got.message != message:
                    failures += 1
                    log.error("%s: %s", stream.name, "lost" if got is None else "corrupted")
            sent_meter.count_step()
            received_meter.count_step()
    print(format_table(received_meter.rates()))
    counts_match = sent_meter.total_bytes() == received_meter.total_bytes()
    print(json.dumps({
        "bench": "bus_smoke", "messages": config.steps * len(keys.STREAMS), "failures": failures,
        "sent_bytes": sent_meter.total_bytes(), "received_bytes": received_meter.total_bytes(),
        "counts_match": counts_match, "dropped_bad_input": bad.total,
    }))
    return 0 if failures == 0 and counts_match else 1


COMMAND = Command(config=SmokeConfig, run=run)
"""What `l2c smoke` is to the CLI."""
