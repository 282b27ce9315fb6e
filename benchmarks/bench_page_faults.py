"""Minor page faults per 5-frame predict, with and without ``runtime.keep_freed_memory`` (the panel
process applies it), each in a fresh process; writes ``benchmarks/results/page_faults.json``.

    .venv/bin/python benchmarks/bench_page_faults.py --checkpoint CKPT --data DIR

The saving depends on the machine's glibc and kernel: record the figure rather than assume it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_runtime import PROBE  # the test's probe: one definition of the measurement


def faults(ckpt: str, data: str, apply: bool) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, ckpt, data, "1" if apply else "0"],
        capture_output=True, text=True, check=True, timeout=600,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="checkpoints/simvrs-default")
    parser.add_argument("--data", default="data/simvrs-demo-v2")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "page_faults.json")
    args = parser.parse_args()
    runs = {
        name: [faults(args.checkpoint, args.data, apply)["faults"] for _ in range(args.repeats)]
        for name, apply in (("plain", False), ("keep_freed_memory", True))
    }
    result = {
        "checkpoint": args.checkpoint,
        "data": args.data,
        "faults_per_predict": runs,
        "ratio_kept_to_plain": min(runs["keep_freed_memory"]) / max(min(runs["plain"]), 1.0),
        "loadavg": os.getloadavg(),
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
