"""Wall time of ``acrossvam eval`` with every row (video rows, oracles, three mask seeds, the
mask-free path, trajectory baselines, every dynamics variant, five shuffle draws, bootstrap
intervals): the target is under 5 minutes for the SimVRS ``default`` test split.

The test split is evaluated once per committed checkpoint (the model card's ledger), so this
benchmark times the validation split by default and reads the test evaluation's own recorded
``seconds`` from the committed metrics; both are written to ``benchmarks/results/eval.json`` with the
machine-speed reference of the same run.

``--decode`` is the video rows' decode precision (``acrossvam eval --decode``; default bf16, the
committed metrics'): on a CPU without native bf16 (AVX2 only) oneDNN emulates bf16 convolutions ~8x
slower than fp32, so the result records the precision, whether the CPU has native bf16 and its model,
and the video rows' PSNR (a bf16 and an fp32 run side by side show what the precision moves).

    .venv/bin/python benchmarks/bench_eval.py [--data data/simvrs-default] [--split val] [--decode fp32]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import speed_reference

from acrossvam_core.runtime import DECODE_PRECISIONS

ROOT = Path(__file__).resolve().parent.parent
OUT = Path(__file__).parent / "results" / "eval.json"
TEST_METRICS = ROOT / "docs" / "simvrs-default-test-metrics.json"
TARGET_S = 300.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "simvrs-default")
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "simvrs-default")
    ap.add_argument("--split", default="val", choices=("train", "val"), help="never test: see the docstring")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--decode", default="bf16", choices=DECODE_PRECISIONS, help="decode precision")
    args = ap.parse_args()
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
    test = json.loads(TEST_METRICS.read_text()) if TEST_METRICS.is_file() else {}
    result = {
        "what": "acrossvam eval, every row (mask and mask-free paths, all variants, bootstrap CIs)",
        "split": args.split,
        "windows": m["n_clips"],
        "seconds": round(seconds, 1),
        "seconds_per_window": round(seconds / max(m["n_clips"], 1), 3),
        "decode": f"{args.decode} → {m['decode_precision']}",
        "psnr": {row: m["rows"][row]["psnr"] for row in ("raw_generation", "fixed_alpha", "learned_mask")},
        "test_split": {
            "windows": test.get("n_clips"),
            "seconds": test.get("seconds"),
            "source": str(TEST_METRICS.relative_to(ROOT)),
        },
        "target_s": TARGET_S,
        "meets_target": bool(seconds < TARGET_S and (test.get("seconds") or 0) < TARGET_S),
        "machine": {"cpu": platform.machine(), "cpu_model": cpu_model(), "native_bf16": native_bf16()},
        "machine_reference": {"before": before, "after": speed_reference()},
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
