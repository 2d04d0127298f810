"""Urban search simulator: MuJoCo city intersection, PID-controlled UAV 1, hovering UAV 2.

`parallel_env(**kwargs)` returns the PettingZoo ParallelEnv; kwargs are
`SimConfig` fields.
"""

import os

# MuJoCo picks its GL backend when first imported; EGL is the one that works
# offscreen on this CPU-only machine (osmesa and glfw fail).
os.environ.setdefault("MUJOCO_GL", "egl")

from simulator.config import SimConfig  # noqa: E402
from simulator.env import UrbanSearchEnv, parallel_env  # noqa: E402

__all__ = ["SimConfig", "UrbanSearchEnv", "parallel_env"]
