"""Named learning configurations as TOML files beside this module (TrainConfig values: top-level keys,
[agent] and [critic] tables). ``l2c train|up|sweep --preset NAME`` applies one under the command's
own config file and flags."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).parent


def names() -> list[str]:
    return sorted(p.stem for p in FOLDER.glob("*.toml"))


def values(name: str) -> dict[str, Any]:
    """The preset's TrainConfig values as a nested dict."""
    path = FOLDER / f"{name}.toml"
    if not path.exists():
        raise ValueError(f"preset {name!r} does not exist: choose one of {', '.join(names())} (deploy/presets/)")
    with open(path, "rb") as f:
        return tomllib.load(f)
