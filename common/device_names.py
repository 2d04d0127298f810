"""The names a ``--device`` flag takes, apart from ``common.device`` so that a config can name them without
importing torch."""

from __future__ import annotations

from typing import Literal

DeviceName = Literal["cpu", "cuda", "auto"]
"""What a ``--device`` flag accepts: ``auto`` is cuda when available, else cpu."""

DEVICE_NAMES: tuple[str, ...] = ("cpu", "cuda", "auto")
