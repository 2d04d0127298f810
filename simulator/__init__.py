"""Urban search simulator: MuJoCo city intersection, PID-controlled seekers (UAV 1), hovering observers (UAV 2).

`parallel_env(**kwargs)` returns the PettingZoo ParallelEnv; kwargs are
`SimConfig` fields.

The names below load on first use, so that a process that reads only ``simulator.config`` (the supervisor
of ``l2c up``) does not import MuJoCo.
"""

from __future__ import annotations

import os

from common.lazy import lazy_names

# MuJoCo picks its GL backend when first imported; EGL is the one that works
# offscreen on this CPU-only machine (osmesa and glfw fail).
os.environ.setdefault("MUJOCO_GL", "egl")

_HOMES = {"SimConfig": "simulator.config", "UrbanSearchEnv": "simulator.env", "parallel_env": "simulator.env"}

__all__ = sorted(_HOMES)

__getattr__ = lazy_names(__name__, _HOMES)
