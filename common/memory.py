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


def release_freed_memory() -> bool:
    """Hand the memory glibc holds freed back to the system (``malloc_trim``), after a burst of work whose
    buffers are gone: an agent held ~120 MB more after its encoder's pre-training burst (380 MB against 255 MB
    trimmed). Mapping large allocations on their own instead (``mallopt``) returned it too, but made each of the
    burst's updates twice as slow. False where there is no glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        return bool(libc is not None and libc.malloc_trim(0))
    except (OSError, AttributeError):
        return False
