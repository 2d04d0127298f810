"""Named learning configurations as TOML files beside this module (TrainConfig values: top-level keys,
[agent] and [critic] tables). ``l2c train|up|sweep --preset NAME`` applies one under the command's
own config file and flags. A file with ``base = "OTHER"`` holds only what differs from preset OTHER."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).parent

COMMANDS_DEFAULT = "lean"
"""What ``l2c train``, ``up``, ``critic`` and ``agent`` start from without --preset: the fewest network bytes that met
the learning bars (lean.toml). The config dataclasses' own defaults are the ``default`` preset."""


def names() -> list[str]:
    return sorted(p.stem for p in FOLDER.glob("*.toml"))


def values(name: str, _bases_of: tuple[str, ...] = ()) -> dict[str, Any]:
    """The preset's TrainConfig values as a nested dict."""
    path = FOLDER / f"{name}.toml"
    if not path.exists():
        raise ValueError(f"preset {name!r} does not exist: choose one of {', '.join(names())} (deploy/build/presets/)")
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
