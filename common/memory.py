"""Memory a config asks for, checked against this machine before it is allocated.

numpy allocates zeros lazily, so an absurd capacity (the replay of 10^9 frames: ~80 GB)
would not fail at start but kill the machine later. Builders call ``check_fits`` with
the bytes a field implies and get an error that names the field instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

MAX_SHARE = 0.8
"""One allocation may take at most this share of the machine's physical memory."""


def physical_memory_bytes() -> int:
    """Physical memory of this machine, bytes (0 when the platform does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def check_fits(field: str, value: int, nbytes: int, share: float = MAX_SHARE, total: int | None = None) -> None:
    """Raise ``ValueError`` naming ``field`` if ``nbytes`` is more than ``share`` of the machine's memory."""
    total = physical_memory_bytes() if total is None else total
    if total and nbytes > share * total:
        raise ValueError(f"{field}={value:,} needs {nbytes / 2**30:,.1f} GiB, more than {share:.0%} of this "
                         f"machine's {total / 2**30:,.1f} GiB of memory; lower {field}")


M_MMAP_THRESHOLD = -3
"""glibc's mallopt parameter: allocations of at least this many bytes get their own mapping."""

MMAP_THRESHOLD_BYTES = 256 * 1024


def give_back_large_frees() -> bool:
    """Make glibc map every allocation of 256 KB or more on its own, so that freeing it returns the memory.

    Otherwise glibc raises its threshold as large blocks are freed (up to 32 MB), keeps them in its heap, and a
    process keeps the peak of its past work resident: an agent held ~120 MB more after its encoder's
    pre-training burst (380 MB against 257 MB). Small allocations (a step's tensors) stay in the heap, so
    steps pay no extra mapping. False where there is no glibc (the setting is then left alone)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        return bool(libc is not None and libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False
