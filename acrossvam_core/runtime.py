"""Process-level settings: glibc's allocator for latency-critical serving (the panel), and how loud
other libraries may be.

glibc hands every allocation above its mmap threshold straight to the kernel and unmaps it again on
free, so each decode's large activations arrive as fresh pages: on this machine a 5-frame predict
took ~7,950 minor page faults and ~13 ms of system time per call. Raising the mmap threshold and the
trim threshold keeps freed blocks in the heap for the next call (no faults after the first).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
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


def verbose() -> bool:
    """Whether the ``acrossvam`` logger shows debug messages (the CLI's ``-v``)."""
    return logging.getLogger("acrossvam").isEnabledFor(logging.DEBUG)


def quiet_third_party() -> None:
    """Silence other libraries' progress bars and info logs (transformers prints a "Loading weights
    103/103" bar each time the text tower loads) unless the ``acrossvam`` logger is verbose. Call it
    before importing them: the Hugging Face libraries read these variables once, at import."""
    if verbose():
        return
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
    if "transformers" in sys.modules:  # imported before this call: switch its bars off directly
        sys.modules["transformers"].utils.logging.disable_progress_bar()
