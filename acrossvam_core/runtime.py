"""Process-level CPU settings for latency-critical serving (the panel).

glibc hands every allocation above its mmap threshold straight to the kernel and unmaps it again on
free, so each decode's large activations arrive as fresh pages: on this machine a 5-frame predict
took ~7,950 minor page faults and ~13 ms of system time per call. Raising the mmap threshold and the
trim threshold keeps freed blocks in the heap for the next call (no faults after the first).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's ceiling on 64-bit; a typed edit's largest activation is ~13 MB
TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Make glibc keep freed allocations below 32 MB for reuse (freed memory above 1 GB is still
    returned). Affects the whole process; True when applied, False where there is no glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other libcs have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
