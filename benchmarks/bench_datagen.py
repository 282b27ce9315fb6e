"""SimVRS generation speed on this CPU, and an estimate for the whole default preset.

Writes ``benchmarks/results/datagen.json``:

* ``per_robot``: model build seconds and seconds per clip for each embodiment, measured in this
  process (one worker) on the first ``--units`` units of that robot in the default train plan
  (standard clips and counterfactual groups as the plan mixes them; failed attempts included);
* ``sample``: the first ``--clips`` clips of the default train split generated with ``--workers``
  worker processes through :func:`generate` (clips/s includes every worker building all robots);
* ``estimate_default``: the full default preset's wall time with that many workers, from the
  plan's robot mix, the per-robot seconds per clip and the slow-down the parallel sample showed.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_datagen.py [--clips 40] [--workers 2] [--units 3]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from acrossvam_core.data.format import SPLITS
from acrossvam_core.data.simvrs import ROBOTS, generate
from acrossvam_core.data.simvrs.plan import plan_split
from acrossvam_core.data.simvrs.simulate import simulate_unit

gen = importlib.import_module("acrossvam_core.data.simvrs.generate")
RESULTS = Path(__file__).parent / "results" / "datagen.json"


def bench_robots(units: int) -> dict[str, dict[str, float]]:
    """Build time and seconds per clip per robot, in this process."""
    plan = plan_split("default", 0, "train")
    out: dict[str, dict[str, float]] = {}
    for robot in ROBOTS:
        t = time.perf_counter()
        world = gen._world(robot)
        build = time.perf_counter() - t
        mine = [u for u in plan if u.robot == robot][:units]
        t = time.perf_counter()
        n = sum(len(simulate_unit(world, u, 0, "default")) for u in mine)
        secs = time.perf_counter() - t
        out[robot] = {"build_s": build, "s_per_clip": secs / n, "clips": n}
        world.close()
        del gen._WORLDS[robot]
    return out


def bench_sample(clips: int, workers: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        rep = generate(
            Path(tmp) / "ds",
            preset="default",
            seed=0,
            workers=workers,
            splits=["train"],
            clips=clips,
            progress=False,
        )
    return {
        "clips": rep.written,
        "workers": workers,
        "seconds": rep.seconds,
        "clips_per_s": rep.clips_per_s,
        "worker_s_per_clip_by_robot": rep.robot_seconds,
    }


def estimate(
    per_robot: dict[str, dict[str, float]], sample: dict[str, float], workers: int
) -> dict[str, float]:
    """Full default preset: serial seconds from the plan's robot mix, divided by the workers and
    multiplied by the slow-down seen in the parallel sample (shared cores, llvmpipe threads)."""
    counts: dict[str, int] = {}
    for split in SPLITS:
        for u in plan_split("default", 0, split):
            counts[u.robot] = counts.get(u.robot, 0) + u.size
    serial = sum(n * per_robot[r]["s_per_clip"] for r, n in counts.items())
    builds = sum(v["build_s"] for v in per_robot.values())
    mean_s = serial / sum(counts.values())
    ideal_sample = builds + sample["clips"] * mean_s / workers
    slowdown = max(1.0, sample["seconds"] / ideal_sample)
    total = (builds + serial / workers) * slowdown
    return {
        "clips": sum(counts.values()),
        "serial_clip_seconds": serial,
        "builds_per_worker_s": builds,
        "parallel_slowdown": slowdown,
        "seconds": total,
        "minutes": total / 60,
        "within_45_min": total < 2700,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--units", type=int, default=3, help="plan units per robot for the per-robot timing")
    args = ap.parse_args()
    load0 = os.getloadavg()
    per_robot = bench_robots(args.units)
    sample = bench_sample(args.clips, args.workers)
    result = {
        "machine": {
            "cpu": platform.machine(),
            "cpu_count": os.cpu_count(),
            "loadavg_start": load0,
            "loadavg_end": os.getloadavg(),
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
        },
        "per_robot": per_robot,
        "sample": sample,
        "estimate_default": estimate(per_robot, sample, args.workers),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
