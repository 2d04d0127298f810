"""Checkpoint files, written atomically: a crash mid-save never leaves a torn checkpoint."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` with ``torch.save`` to a temporary file beside ``path``, then rename it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


class CheckpointError(Exception):
    """A checkpoint that cannot be used (truncated, corrupt, or of another run's sizes); names the file."""


def load_checkpoint(path: str | Path | None) -> dict[str, Any] | None:
    """The state saved at ``path``, or None when there is no path or no file; ``CheckpointError`` if unreadable."""
    if not path or not Path(path).exists():
        return None
    try:
        state = torch.load(path, weights_only=False)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(state).__name__}, not a saved state")
    return state


def restore(path: str | Path | None, apply: Callable[[dict[str, Any]], None]) -> dict[str, Any] | None:
    """Load the checkpoint at ``path`` and ``apply`` it; any failure (a foreign file: other sizes,
    missing entries) becomes one ``CheckpointError`` that names the file. None when there is none."""
    state = load_checkpoint(path)
    if state is None:
        return None
    try:
        apply(state)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} does not fit this run ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''})") from err
    return state
