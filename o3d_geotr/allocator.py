"""Process-wide glibc malloc settings for fast CPU inference and training.

PyTorch's CPU tensors come from glibc malloc, which by default gives large freed blocks back
to the kernel. Every registration then touches hundreds of MB of fresh pages again: on the
demo pair ~150 000 minor page faults, ~0.1 s of its ~1.2 s (`bench/pair_speed.py`). Raising
the mmap and trim thresholds keeps freed memory in the heap for the next tensors. Peak memory
is unchanged; the process keeps it after the call instead of faulting it in again.

Set O3D_GEOTR_MALLOC_TUNING=0 to leave malloc alone. Off glibc this is a no-op.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX): blocks up to this
# size come from the heap, so they are reused instead of re-mapped.
_MMAP_THRESHOLD_BYTES = 32 * 2 ** 20
_TRIM_THRESHOLD_BYTES = 2 ** 31 - 1

_tuned: bool | None = None


def tune_malloc() -> bool:
    """Apply the settings once per process; True when they are in effect."""
    global _tuned
    if _tuned is None:
        _tuned = False
        if os.environ.get("O3D_GEOTR_MALLOC_TUNING", "1") != "0":
            name = ctypes.util.find_library("c")
            libc = ctypes.CDLL(name) if name else None
            mallopt = getattr(libc, "mallopt", None)
            if mallopt is not None:
                _tuned = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)
                              and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES))
    return _tuned
