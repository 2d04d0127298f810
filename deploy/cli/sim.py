"""``l2c sim``: the simulator node (the urban search env on the bus, in lockstep).

The node itself lives in ``simulator.node``; this module is the CLI's handle on it and gives
it the run's episode seeds (``deploy.build.seeds.episode_seed``, the serial trainer's rule, for its rollout group).
"""

from __future__ import annotations

import threading
from typing import Any

from deploy.build.seeds import episode_seed
from deploy.cli.command import Command
from simulator.config import saved_task
from simulator.node import SimNode, SimNodeConfig


def run(config: SimNodeConfig, stop: threading.Event | None = None) -> int:
    return SimNode(config, stop, episode_seed=lambda seed, episode: episode_seed(seed, episode, config.group)).run()


def read_sim_file(values: dict[str, Any]) -> dict[str, Any]:
    """A ``--config`` file (a run's roles/sim.toml): a task written before a field existed keeps the task it ran
    (``saved_task``)."""
    sim = values.get("sim")
    return {**values, "sim": saved_task(sim)} if isinstance(sim, dict) else values


COMMAND = Command(config=SimNodeConfig, run=run, read_config=read_sim_file)
"""What `l2c sim` is to the CLI."""
