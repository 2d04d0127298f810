"""``l2c sim``: the simulator node (the urban search env on the bus, in lockstep).

The node itself lives in ``simulator.node``; this module is the CLI's handle on it and gives
it the run's episode seeds (``deploy.build.seeds.episode_seed``, the serial trainer's rule, for its rollout group).
"""

from __future__ import annotations

import threading

from deploy.build.seeds import episode_seed
from deploy.cli.command import Command
from simulator.node import SimNode, SimNodeConfig


def run(config: SimNodeConfig, stop: threading.Event | None = None) -> int:
    return SimNode(config, stop, episode_seed=lambda seed, episode: episode_seed(seed, episode, config.group)).run()


COMMAND = Command(config=SimNodeConfig, run=run)
"""What `l2c sim` is to the CLI."""
