"""Process-level settings: the torch device a command runs on, glibc's allocator for latency-critical
serving (the panel), and how loud other libraries may be.

Devices: every command that runs the model takes ``--device {auto,cpu,cuda}`` (:data:`DEVICES`);
:func:`resolve_device` turns the name into a ``torch.device`` (``auto``: the GPU when CUDA is
available, else the CPU; under ``torchrun`` the rank's own GPU, ``cuda:$LOCAL_RANK``), and
:func:`autocast` is the bf16 autocast context of that device's type.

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
from typing import TYPE_CHECKING

from acrossvam_core.errors import UsageError

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")
DECODE_PRECISIONS = ("auto", "bf16", "fp32")  # auto: bf16 where the CPU has it natively, else fp32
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


BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16", "bf16"})  # x86 (AMX, AVX-512) and ARM cpuinfo names


def cpu_flags() -> frozenset[str]:
    """The CPU feature flags Linux reports (``flags``, or ``Features`` on ARM); empty where unknown."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        pass
    return frozenset()


def cpu_model() -> str:
    """The CPU's model name as Linux reports it (``model name``), ``unknown`` where it does not."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return "unknown"


def native_bf16() -> bool | None:
    """Whether the CPU computes bf16 natively (AMX-BF16, AVX512-BF16 or ARM BF16), None where the flags
    are unknown. Without it oneDNN emulates bf16: on an AVX2-only AMD EPYC a 16-channel 3×3 conv over
    5 × 128² ran 11x slower in bf16 than in fp32 (67.6 vs 5.9 ms)."""
    flags = cpu_flags()
    return bool(flags & BF16_FLAGS) if flags else None


def use_bf16(wanted: bool, device: torch.device) -> bool:
    """Whether training on ``device`` runs bf16 autocast when a schedule ``wanted`` it: on CUDA, or on
    a CPU that computes bf16 natively. oneDNN emulates it elsewhere, and a stage-iv decoder step ran
    ~20x slower than fp32 on an AVX2-only EPYC (52 s against 2.7 s at batch 16)."""
    return wanted and (device.type != "cpu" or bool(native_bf16()))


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


def resolve_device(name: str = "auto") -> torch.device:
    """``auto`` (CUDA when available, else the CPU), ``cpu`` or ``cuda`` → a ``torch.device``; ``cuda``
    without a usable GPU is a UsageError (one line). Under ``torchrun`` (``LOCAL_RANK`` set) a GPU is
    the rank's own, ``cuda:$LOCAL_RANK``."""
    import torch

    if name not in DEVICES:
        raise UsageError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here (torch sees none); use cpu or auto")
    index = int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count()
    return torch.device("cuda", index)


def autocast(device: torch.device | str, enabled: bool = True) -> torch.autocast:
    """bf16 autocast for ``device``'s type (``cpu`` or ``cuda``); a no-op context when not ``enabled``."""
    import torch

    kind = torch.device(device).type
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=enabled)


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (the CPU for a module without any)."""
    import torch

    return next(module.parameters(), torch.empty(0)).device
