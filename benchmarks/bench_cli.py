"""``acrossvam --help`` and every subcommand's ``--help``: wall time of a fresh process, median of 5.

Building the parser must import no heavy module (torch, mujoco, rerun, viser): the target is under
1 s for each. Writes ``benchmarks/results/cli.json`` with the machine-speed reference of the same run.

    .venv/bin/python benchmarks/bench_cli.py
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import speed_reference

OUT = Path(__file__).parent / "results" / "cli.json"
TARGET_S = 1.0
COMMANDS = (
    [],
    ["data"],
    ["data", "generate"],
    ["train"],
    ["eval"],
    ["predict"],
    ["log"],
    ["panel"],
    ["demo"],
)


def wall_time(argv: list[str], repeats: int = 5) -> float:
    """Median seconds of ``acrossvam ARGV --help`` in a new interpreter."""
    exe = Path(sys.executable).parent / "acrossvam"
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([str(exe), *argv, "--help"], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ref = speed_reference()
    rows = {" ".join(["acrossvam", *argv, "--help"]): round(wall_time(argv), 3) for argv in COMMANDS}
    worst = max(rows.values())
    result = {
        "what": "wall time of `acrossvam … --help` in a fresh process, median of 5",
        "seconds": rows,
        "top_level_seconds": rows["acrossvam --help"],
        "worst_seconds": worst,
        "target_seconds": TARGET_S,
        "meets_target": worst < TARGET_S,
        "top_level_per_reference": round(rows["acrossvam --help"] * 1e3 / ref["ms_median"], 1),
        "machine_reference": ref,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
