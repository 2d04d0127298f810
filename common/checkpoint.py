"""Checkpoint files, written atomically: a crash mid-save never leaves a torn checkpoint."""

from __future__ import annotations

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


def load_checkpoint(path: str | Path | None) -> dict[str, Any] | None:
    """The state saved at ``path``, or None when there is no path or no file."""
    if not path or not Path(path).exists():
        return None
    return torch.load(path, weights_only=False)
