"""What the bus roles are configured with: ``RoleConfig`` (run id, team, bus, run folder, learning settings), shared by
``AgentRunConfig`` (``l2c agent``) and ``CriticRunConfig`` (``l2c critic``), which ``l2c up`` writes for its roles."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from deploy.build.learn_config import LearnConfig, split_saved, written_before_the_split
from protocol import keys
from protocol.bus import BusConfig

HUB_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where roles started by hand meet by default: the simulator listens, the others connect."""


def joining_bus() -> BusConfig:
    return BusConfig(listen=["tcp/127.0.0.1:0"], connect=[HUB_ENDPOINT])


@dataclass
class RoleConfig:
    """Fields common to ``l2c agent`` and ``l2c critic`` (and written by ``l2c up``)."""

    run: str = "local"
    """Run id: every key of this run starts with l2c/<run>/ (roles of other runs are ignored)."""
    team: list[str] = field(default_factory=lambda: ["uav1", "uav2"])
    """Every agent of the team, in the order the critic concatenates them (the simulator's: --sim-seekers K and
    --sim-observers M make uav1 .. uav(K+M), seekers first)."""
    lockstep: bool = True
    """Deterministic lockstep: agents wait for the critic's update round before acting (same as the serial trainer)."""
    run_dir: str = "runs/local"
    """Run folder: checkpoints/ go here."""
    checkpoint_every: int = 5_000
    """Save a checkpoint every this many transitions, and on exit (0: only on exit)."""
    groups: int = 1
    """Rollout groups of the run: simulators 0 .. groups - 1 (``l2c sim --group``), each an independent copy of the
    task; every agent and the critic serve them all."""
    timeout_s: float = 30.0
    """The run's one timeout, from which every wait on a peer derives (``protocol.faults.Timeouts``): a peer's
    message or the critic's batch replies are given up after a quarter of it, the critic's progress after half."""
    bus: BusConfig = field(default_factory=joining_bus)
    """How this process joins the Zenoh bus."""
    train: LearnConfig = field(default_factory=LearnConfig)
    """Learning settings; every role of a run must use the same values."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        if not self.team or len(set(self.team)) != len(self.team):
            raise ValueError(f"team must list distinct agent ids, got {self.team}")
        for agent in self.team:
            keys.check_name("team agent id", agent)
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        refuse_serial_only(self.train)


def read_role_file(values: dict[str, Any]) -> dict[str, Any]:
    """A role's ``--config`` file as it would be written now: the roles/*.toml of runs written before 2026-12-20
    kept the flat ``TrainConfig`` in [train], whose serial run fields (``PRE_SPLIT_RUN_FIELDS``) no role reads:
    they are dropped."""
    train = values.get("train")
    if not isinstance(train, dict) or not written_before_the_split(train):
        return values
    logging.getLogger("l2c").info("--config: [train] written before 2026-12-20; its serial run fields are dropped")
    learning, _ = split_saved(train)
    return {**values, "train": learning}


def refuse_serial_only(train: LearnConfig) -> None:
    """What the bus roles cannot do yet is refused by name, never ignored."""
    if train.feature_gradient_weight > 0:
        raise ValueError(f"train.feature_gradient_weight={train.feature_gradient_weight}: task-shaped features run in "
                         "the serial trainer only so far (l2c train); the bus roles do not carry them yet")


@dataclass
class AgentRunConfig(RoleConfig):
    """An agent process."""

    id: str = "uav1"
    """This agent's id (one of --team)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        keys.check_name("id", self.id)
        if self.id not in self.team:
            raise ValueError(f"id {self.id!r} is not in team {self.team}")


@dataclass
class CriticRunConfig(RoleConfig):
    """The critic process."""

    max_transitions: int = 0
    """Finish after this many transitions, with their updates done (0: run until stopped)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_transitions < 0:
            raise ValueError(f"max_transitions must be >= 0, got {self.max_transitions}")
