"""The simulator process's config (``l2c sim``), apart from the node, so that a process that only writes it (the
supervisor of ``l2c up``) does not import MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol import keys
from protocol.bus import BusConfig
from simulator.config import SimConfig


@dataclass
class SimNodeConfig:
    """Simulator node: the urban search env published on the bus."""

    run: str = "l2c"
    """Run id: the first chunk of every key; all roles of one run share it."""
    group: int = 0
    """Rollout group of this simulator (0 .. groups - 1): each group is an independent copy of the task with its own
    episodes, step ids and keys (``protocol.keys``); the agents and the critic serve every group."""
    timeout_s: float = 30.0
    """Seconds to wait for each actuated agent's command of a step before the fallback (hover, marked in the
    outcome so that it is never stored as the agents' action); the step is republished every
    ``protocol.faults.Timeouts(timeout_s).resend_s`` meanwhile, for peers that missed it."""
    state_path: str = ""
    """File where the step and episode counters are kept, so that a restarted simulator continues them with a
    fresh episode (empty: they restart at 0)."""
    real_time: bool = False
    """Advance at the decision rate in wall-clock time (10 Hz) instead of as fast as commands come."""
    start_timeout_s: float = 0.0
    """Seconds to wait for every agent's liveliness token before the first step (0: forever)."""
    max_steps: int = 0
    """Stop after publishing this many step ids (0: run until stopped)."""
    max_episodes: int = 0
    """Stop after this many finished episodes (0: run until stopped)."""
    metrics_every: int = 50
    """Publish sim metrics every this many steps (and at every episode end)."""
    record_every: int = 0
    """Record every N-th episode (0, N, 2N, ...) as MP4 under record_dir (0: never; slows the sim)."""
    record_dir: str = "runs/videos"
    """Folder for episode videos: third-person view beside every seeker's and observer's camera."""
    bus: BusConfig = field(default_factory=BusConfig)
    """How this process joins the Zenoh bus."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The simulated task."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        keys.check_group(self.group)
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s={self.timeout_s!r} must be > 0")
        for name in ("start_timeout_s", "max_steps", "max_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        if self.record_every < 0:
            raise ValueError(f"record_every={self.record_every!r} must be >= 0")
        if self.metrics_every < 1:
            raise ValueError(f"metrics_every={self.metrics_every!r} must be >= 1")
