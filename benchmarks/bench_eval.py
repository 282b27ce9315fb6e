"""Wall time of the full ``acrossvam eval`` on this machine: every row (video rows, oracles, three
mask seeds, the mask-free path, trajectory baselines, every dynamics variant, five shuffle draws,
bootstrap intervals) of the SimVRS ``default`` test split, against issue #14's target of 5 minutes.

It calls the evaluation exactly as ``acrossvam eval --data … --checkpoint …`` does with its defaults
(split test, seeds 0,1,2, particles auto, protocol standard, ``--decode auto``), on the CPU, and
writes ``benchmarks/results/eval.json`` with the machine-speed reference of the same run.

``--decode`` is the decode precision (``acrossvam eval --decode``): ``auto`` (the default) is bf16
where the CPU computes bf16 natively, else fp32; without native bf16 (AVX2-only CPUs) oneDNN emulates
bf16 convolutions ~7x slower than fp32. The JSON records the precision asked for and the one used
(``decode_precision``), whether the CPU has native bf16, its model and the video rows' PSNR beside
the committed test metrics' (decoded in bf16), so a run in fp32 shows what the precision moves.

A test-split run is a test evaluation of the committed checkpoint, whose test metrics are already
published (the model card): it selects nothing, and the data folder's ledger records it like any
other (``test_evaluation`` in metrics.json). ``--split val`` times the validation split instead.

    .venv/bin/python benchmarks/bench_eval.py [--data data/simvrs-default] [--split test] [--decode auto]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from _machine import speed_reference

from acrossvam_core.runtime import DECODE_PRECISIONS

ROOT = Path(__file__).resolve().parent.parent
OUT = Path(__file__).parent / "results" / "eval.json"
TEST_METRICS = ROOT / "docs" / "simvrs-default-test-metrics.json"
TARGET_S = 300.0
PSNR_ROWS = ("raw_generation", "fixed_alpha", "learned_mask", "particle_oracle")


def _committed(m: dict[str, Any], split: str) -> dict[str, Any]:
    """The committed test evaluation's own figures, and on the test split the PSNR moved against it."""
    test = json.loads(TEST_METRICS.read_text()) if TEST_METRICS.is_file() else {}
    out: dict[str, Any] = {
        "windows": test.get("n_clips"),
        "seconds": test.get("seconds"),
        # recorded since the evaluation took --decode; before, it always decoded in bf16
        "decode_precision": test.get("decode_precision") or "bfloat16",
        "source": str(TEST_METRICS.relative_to(ROOT)),
    }
    if split == "test" and test:
        out["psnr_minus_committed"] = {
            row: round(m["rows"][row]["psnr"] - test["rows"][row]["psnr"], 4) for row in PSNR_ROWS
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "simvrs-default")
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "simvrs-default")
    ap.add_argument("--split", default="test", choices=("train", "val", "test"), help="split (default test)")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--decode", default="auto", choices=DECODE_PRECISIONS, help="default auto")
    args = ap.parse_args()
    import torch

    from acrossvam_core.eval.protocol import run_evaluation
    from acrossvam_core.runtime import cpu_model, native_bf16

    before = speed_reference()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        m = run_evaluation(
            args.data,
            args.checkpoint,
            Path(tmp) / "eval",
            split=args.split,
            progress=False,
            decode=args.decode,
        )
        seconds = time.perf_counter() - t0
    result = {
        "what": "acrossvam eval, every row (mask and mask-free paths, all variants, bootstrap CIs)",
        "split": args.split,
        "windows": m["n_clips"],
        "seconds": round(seconds, 1),
        "seconds_per_window": round(seconds / max(m["n_clips"], 1), 3),
        "rows": sorted(m["rows"]),
        "mask_free_path": "proposal_path" in m,
        "mask_seeds": m["rows"]["learned_mask"].get("n_seeds"),
        "decode": args.decode,
        "decode_precision": m["decode_precision"],
        "psnr": {row: m["rows"][row]["psnr"] for row in PSNR_ROWS},
        "committed_test_evaluation": _committed(m, args.split),
        "target_s": TARGET_S,
        "meets_target": bool(seconds < TARGET_S) if args.split == "test" else None,  # a test-split target
        "machine": {
            "cpu": platform.machine(),
            "cpu_model": cpu_model(),
            "native_bf16": native_bf16(),
            "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "device": m["device"],
        },
        "machine_reference": {"before": before, "after": speed_reference()},
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
