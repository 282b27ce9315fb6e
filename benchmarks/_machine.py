"""A machine-speed reference to record beside every timing: this machine's speed drifts 1.3–1.5x
between days, so a figure is read as a ratio to this fixed torch workload measured in the same run."""

from __future__ import annotations

import os
import statistics
import time
from typing import Any


def speed_reference(repeats: int = 7) -> dict[str, Any]:
    """Median ms of a fixed single-threaded torch workload (a 3×3 conv over a 32×64×64 batch and a
    512² matmul), plus the machine, thread count and load average it ran under."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        x, w = torch.rand(8, 32, 64, 64, generator=g), torch.rand(32, 32, 3, 3, generator=g)
        a = torch.rand(512, 512, generator=g)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.nn.functional.conv2d(x, w, padding=1)
            a @ a
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(threads)
    return {
        "workload": "1-thread conv2d 8x32x64x64 (3x3, 32 ch) + 512^2 matmul, fp32",
        "ms_median": round(statistics.median(times[1:]), 2),
        "machine": f"{os.uname().machine}, {os.cpu_count()} cores",
        "loadavg": [round(v, 2) for v in os.getloadavg()],
    }
