"""``l2c bw``: live bandwidth per topic of a running system, and an end-of-run report.

It joins the bus, listens to every data key of the run (``l2c/<run>/**``),
counts payload bytes per key (the Zenoh wheel has no per-key statistics) and
env steps (one ``outcome`` message per step), and shows a table like
``ros2 topic bw``. Beside what it heard since it joined, the table shows each
topic's total since its sender started, from the roles' own traffic reports
(``TrafficMessage``, checked like every input: see ``protocol.trust``). On exit
(Ctrl-C or ``--duration-s``) it writes the report. The raw-images ratios are stated for the run's team and
image sizes, read from the config.toml ``l2c up`` saved in the run's folder (``--run-dir``; by default
``runs/<run>`` where it exists on this host).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from deploy.cli.command import Command
from deploy.report.bandwidth import CameraCounts, ImageSizes, report_figures, saved_run_cameras, write_report
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, open_session
from protocol.codec import decode
from protocol.errors import DecodeError
from protocol.meter import BandwidthMeter, TrafficTotals
from protocol.schemas import TrafficMessage
from protocol.trust import sender_problem

log = logging.getLogger("l2c.bw")


@dataclass
class BwConfig:
    """Bandwidth monitor settings."""

    run: str = "local"
    """Run id of the system to watch."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(listen=[], connect=["tcp/127.0.0.1:7447"]))
    """How to join the running system's bus (by default: connect to the local supervisor's port)."""
    window_s: float = 5.0
    """Sliding window for the rates, seconds."""
    refresh_s: float = 1.0
    """How often the live table is redrawn, seconds."""
    duration_s: float = 0.0
    """Stop after this many seconds (0: run until Ctrl-C)."""
    report_dir: str = ""
    """Write bandwidth.txt/.json/.png here at the end (empty: print the table only)."""
    run_dir: str = ""
    """The run's folder on this host, whose config.toml (saved by l2c up) gives the team and the image sizes the
    raw-images ratios are stated for (empty: runs/<run> where it exists, else one camera of each at unknown
    sizes)."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        for name in ("window_s", "refresh_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.duration_s < 0:
            raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")


class TopicCounter:
    """Subscriber callback: counts bytes per key; one outcome message = one env step; takes the roles'
    traffic reports into ``reported`` (totals since each sender started)."""

    def __init__(self, meter: BandwidthMeter, run: str, image_sizes: ImageSizes | None = None,
                 camera_counts: CameraCounts | None = None) -> None:
        self.meter = meter
        self.run = run
        self.image_sizes = image_sizes
        self.camera_counts = camera_counts
        self.reported = TrafficTotals(run)
        self.bad = BadInputLog("l2c bw")
        self._lock = threading.Lock()

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        size = len(sample.payload)
        with self._lock:
            self.meter.record(key, size)
            parsed = keys.parse_data_key(key)
            if parsed is not None and parsed.stream is keys.OUTCOME:
                self.meter.count_step()
        if parsed is not None and parsed.stream.schema is TrafficMessage:
            self.on_traffic(key, sample.payload.to_bytes())

    def on_traffic(self, key: str, payload: bytes) -> None:
        """A role's report of its own traffic: decoded and checked as every node checks its input."""
        try:
            message = decode(payload, TrafficMessage)
        except DecodeError as err:
            self.bad.refuse(key, err.kind.value, err.detail)
            return
        problem = ("wrong_run" if message.run != self.run else sender_problem(key, message.sender))
        if problem is not None:
            self.bad.refuse(key, problem, f"sender {message.sender!r}, run {message.run!r} on {key}")
            return
        with self._lock:
            refusal = self.reported.add(message.sender, message.sent)
        if refusal is not None:
            self.bad.refuse(key, refusal.reason, refusal.detail)

    def sender_totals(self) -> dict[str, tuple[int, int]]:
        with self._lock:
            return self.reported.totals()

    def table(self) -> Table:
        with self._lock:
            rows = self.meter.rates()
            figures = report_figures(self.meter, self.image_sizes, self.camera_counts)
            reported = self.reported.totals()
        table = Table(title=f"bandwidth per topic ({self.meter.env_steps} env steps)")
        table.add_column("topic", no_wrap=True, min_width=26)  # the key names are the point: never cut them
        for column in ("link", "B/s", "msg/s", "mean B", "min B", "max B", "B/step", "sent total B"):
            table.add_column(column, justify="left" if column == "link" else "right")
        for r in rows:
            sent = reported.get(r.key)
            table.add_row("/".join(r.key.split("/")[2:]), r.link.value, f"{r.bytes_per_s:,.0f}",
                          f"{r.messages_per_s:.1f}", f"{r.size_mean:,.0f}", f"{r.size_min:,}",
                          f"{r.size_max:,}", f"{r.bytes_per_step:,.0f}", "-" if sent is None else f"{sent[0]:,}")
        table.caption = (f"network {figures['network_bytes_per_step']:,.0f} B/step, "
                         f"onboard {figures['onboard_bytes_per_step']:,.0f} B/step, raw images "
                         f"{figures['raw_images_to_network_ratio']:.1f}x network")
        at_paper = figures["raw_images_to_network_ratio_at_paper_sizes"]
        if at_paper is not None:
            table.caption += f", {at_paper:.1f}x at the paper's sizes ({figures['paper_image_sizes']})"
        return table


def run_cameras(config: BwConfig) -> tuple[ImageSizes | None, CameraCounts | None]:
    """The watched run's image sizes and cameras per kind, from its folder's config.toml (None, None: unknown)."""
    folder = Path(config.run_dir) if config.run_dir else Path("runs") / config.run
    if not config.run_dir and not (folder / "config.toml").exists():
        log.info("no %s here: the raw-images ratios assume one camera of each kind", folder / "config.toml")
        return None, None
    return saved_run_cameras(folder)


def run(config: BwConfig) -> int:
    meter = BandwidthMeter(window_s=config.window_s)
    image_sizes, camera_counts = run_cameras(config)
    counter = TopicCounter(meter, config.run, image_sizes, camera_counts)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    console = Console()
    deadline = time.monotonic() + config.duration_s if config.duration_s else None
    with open_session(config.bus) as session:
        subscriber = session.declare_subscriber(keys.run_wildcard(config.run), counter.on_sample)
        log.info("listening to %s", keys.run_wildcard(config.run))
        with Live(counter.table(), console=console, refresh_per_second=4, transient=False) as live:
            while not stop.wait(config.refresh_s):
                live.update(counter.table())
                if deadline is not None and time.monotonic() >= deadline:
                    break
        subscriber.undeclare()
    if counter.bad.total:
        log.warning("l2c bw refused %d traffic reports: %s", counter.bad.total, dict(counter.bad.counts))
    if config.report_dir:
        figures = write_report(meter, config.report_dir, sender_totals=counter.sender_totals(),
                               image_sizes=image_sizes, camera_counts=camera_counts)
        log.info("report written to %s (raw images / network = %.1fx)", config.report_dir,
                 figures["raw_images_to_network_ratio"])
    return 0


COMMAND = Command(config=BwConfig, run=run)
"""What `l2c bw` is to the CLI."""
