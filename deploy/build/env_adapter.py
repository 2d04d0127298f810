"""The serial trainer's view of a PettingZoo ``ParallelEnv``: observation parts and action bounds.

``describe_agent`` splits any agent's Box / Dict observation space into a float vector part
and a uint8 (C,H,W) image part, and reads the Box action bounds; ``AgentIO`` then splits
observations and scales [-1,1] actions to the env's bounds. The sizes it finds go into the
layout contract (``deploy.build.roles.agent_layout``), as the simulator's ``SpacesMessage`` does
for the distributed roles.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces


@dataclass
class AgentIO:
    """Where one agent's vector and image are in its env observations, and its action bounds."""

    name: str
    vector_key: str | None      # None: no vector; "": the whole (Box) observation
    image_key: str | None
    vector_dim: int
    image_shape: tuple[int, int, int] | None
    action_low: np.ndarray
    action_high: np.ndarray

    @property
    def action_dim(self) -> int:
        return int(self.action_low.size)

    def split(self, obs: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
        vec = img = None
        if self.vector_key is not None:
            v = obs if self.vector_key == "" else obs[self.vector_key]
            vec = np.asarray(v, dtype=np.float32).reshape(-1)
        if self.image_key is not None:
            img = np.asarray(obs if self.image_key == "" else obs[self.image_key], np.uint8)
        return vec, img

    def scale(self, a: np.ndarray) -> np.ndarray:
        """[-1,1] -> the env's Box bounds (identity where a bound is infinite)."""
        lo, hi = self.action_low, self.action_high
        fin = np.isfinite(lo) & np.isfinite(hi)
        out = a.astype(np.float64).copy()
        out[fin] = lo[fin] + (a[fin] + 1.0) * 0.5 * (hi[fin] - lo[fin])
        return out.astype(np.float32)


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3


def describe_agent(name: str, obs_space: spaces.Space, act_space: spaces.Space) -> AgentIO:
    """Parse one agent's spaces into vector/image parts and action bounds."""
    vkey = ikey = None
    vdim, ishape = 0, None
    if isinstance(obs_space, spaces.Dict):
        for k, sp in obs_space.spaces.items():
            if _is_image(sp) and ikey is None:
                ikey, ishape = k, tuple(int(s) for s in sp.shape)
            elif isinstance(sp, spaces.Box) and vkey is None:
                vkey, vdim = k, int(np.prod(sp.shape))
            else:
                raise ValueError(f"agent {name}: unsupported observation entry {k!r}: {sp}")
    elif _is_image(obs_space):
        ikey, ishape = "", tuple(int(s) for s in obs_space.shape)
    elif isinstance(obs_space, spaces.Box):
        vkey, vdim = "", int(np.prod(obs_space.shape))
    else:
        raise ValueError(f"agent {name}: unsupported observation space {obs_space}")
    if not isinstance(act_space, spaces.Box):
        raise ValueError(f"agent {name}: action space must be a Box (MADDPG here needs continuous actions), "
                         f"got {act_space}")
    lo = np.asarray(act_space.low, np.float64).reshape(-1)
    hi = np.asarray(act_space.high, np.float64).reshape(-1)
    return AgentIO(name, vkey, ikey, vdim, ishape, lo, hi)  # type: ignore[arg-type]


def make_env_factory(spec: str, kwargs_json: str) -> Callable[[], Any]:
    """``SerialConfig.env`` ('module:function') and ``env_kwargs`` -> a function making the env."""
    mod_name, fn_name = spec.split(":", 1)
    fn = getattr(importlib.import_module(mod_name), fn_name)
    kwargs = json.loads(kwargs_json)
    return lambda: fn(**kwargs)
