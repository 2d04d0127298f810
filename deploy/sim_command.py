"""``l2c sim``: the simulator node (the urban search env on the bus, in lockstep).

The node itself lives in ``simulator.node``; this module is the CLI's handle on it.
"""

from __future__ import annotations

from simulator.node import SimNodeConfig, run

Config = SimNodeConfig

__all__ = ["Config", "run"]
