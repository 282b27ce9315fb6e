"""Time SSIM, PSNR, motion PSNR and LPIPS on 500 frames of 128x128; write benchmarks/results/metrics.json.

Usage: ``python benchmarks/bench_metrics.py [--frames 500] [--size 128] [--repeats 3] [--out PATH]``.
Reports the best of ``repeats`` runs (after one warm-up) to damp noise from other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acrossvam_core.common.lpips import load_lpips, lpips_unavailable_reason
from acrossvam_core.common.metrics import motion_psnr, motion_region, psnr, ssim

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "metrics.json"


def _best_of(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (allocator, oneDNN primitives)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _frames(n: int, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    pred = np.clip(gt.astype(np.int16) + rng.integers(-12, 13, gt.shape), 0, 255).astype(np.uint8)
    masks = np.zeros((9, size, size), dtype=bool)
    masks[:, size // 4 : size // 2, size // 4 : size // 2] = True
    return pred, gt, motion_region(masks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()

    pred, gt, region = _frames(args.frames, args.size)
    res: dict[str, Any] = {
        "frames": args.frames,
        "size": [args.size, args.size],
        "dtype": "uint8",
        "repeats": args.repeats,
        "statistic": "min seconds over repeats, after one warm-up",
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "seconds": {},
    }
    secs: dict[str, float | None] = res["seconds"]
    secs["psnr"] = _best_of(lambda: psnr(pred, gt), args.repeats)
    secs["motion_psnr"] = _best_of(lambda: motion_psnr(pred, gt, region), args.repeats)
    secs["ssim"] = _best_of(lambda: ssim(pred, gt), args.repeats)
    metric = load_lpips("alex")
    if metric is None:
        secs["lpips"] = None
        res["lpips_unavailable"] = lpips_unavailable_reason("alex")
    else:
        secs["lpips"] = _best_of(lambda: metric(pred, gt), max(1, args.repeats - 1))
        res["lpips_backbone"] = metric.backbone
        res["lpips_batch_size"] = metric.batch_size
    res["frames_per_second"] = {k: (None if v is None else args.frames / v) for k, v in secs.items()}

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
