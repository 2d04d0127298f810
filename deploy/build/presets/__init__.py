"""Named learning configurations as TOML files beside this module (LearnConfig values: top-level keys, [agent]
and [critic] tables). ``--preset NAME`` applies one under the command's own config file and flags, in its
``train`` section. A file with ``base = "OTHER"`` holds only what differs from preset OTHER.

- ``default``: every command's default: ``paper_td3`` with the actors trained at the critic (float16 weights
  every 200 transitions) and coded messages, relabelled in the replay.
- ``paper_td3``: the paper's update round with TD3-style stabilisers; equal to the config dataclasses' defaults.
- ``paper``: the plain MADDPG/DDPG of the paper's Algorithm 1.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).parent

COMMANDS_DEFAULT = "default"
"""What ``l2c train``, ``up``, ``critic`` and ``agent`` start from without --preset (default.toml). The config
dataclasses' own defaults are the ``paper_td3`` preset."""

RENAMED = {"lean": "default"}
"""Preset names of earlier versions -> what they are called now (refused with the new name)."""


def names() -> list[str]:
    return sorted(p.stem for p in FOLDER.glob("*.toml"))


def values(name: str, _bases_of: tuple[str, ...] = ()) -> dict[str, Any]:
    """The preset's LearnConfig values as a nested dict."""
    path = FOLDER / f"{name}.toml"
    if not path.exists():
        renamed = f"preset {name!r} is now called {RENAMED[name]!r}; " if name in RENAMED else \
            f"preset {name!r} does not exist: "
        raise ValueError(f"{renamed}choose one of {', '.join(names())} (deploy/build/presets/)")
    with open(path, "rb") as f:
        own = tomllib.load(f)
    base = own.pop("base", None)
    if base is None:
        return own
    if base == name or base in _bases_of:
        raise ValueError(f"preset {name!r} is its own base (deploy/build/presets/{name}.toml: "
                         f"{' -> '.join((*_bases_of, name, base))})")
    merged = values(base, (*_bases_of, name))
    for key, value in own.items():  # the [agent] and [critic] tables update the base's, key by key
        merged[key] = {**merged.get(key, {}), **value} if isinstance(value, dict) else value
    return merged
