"""Scaling on this machine: 1 vs 2 workers for SimVRS generation and for evaluation, and how the
evaluation's cost grows with its work (10, 100 and 1,000 windows).

Writes ``benchmarks/results/scaling.json``:

* ``generation``: the small preset's test split (``--gen-clips`` clips in whole simulation units)
  rendered by ``acrossvam data generate`` with ``--workers 1``, ``--workers 2`` (a process pool) and
  on a local 2-CPU Ray cluster (``--ray auto``; the cluster's start is timed apart), each a fresh
  process writing a fresh folder: wall seconds, the 1-worker / 2-worker ratio, and whether the three
  folders hold the same bytes;
* ``evaluation``: ``run_evaluation`` of ``--checkpoint`` on those clips in this process and on local
  Ray clusters of 1 and 2 CPUs (only the video rows are sharded; trajectory metrics, the particle
  cache, which a warm-up run builds first, and the mask-free path run in this process): seconds,
  the 1-CPU / 2-CPU ratio, and whether every metric is equal;
* ``windows``: one ``run_evaluation`` in this process (one mask seed) over 10, 100 and 1,000 windows
  that repeat the generated clips (the same frames under new clip ids and groups: synthetic work of a
  real shape), its particle cache built in the run: seconds and seconds per window.

Each section records the machine-speed reference (:mod:`_machine`) and the load average before and
after it: another job may share the cores.

    MUJOCO_GL=egl nice .venv/bin/python benchmarks/bench_scaling.py [--gen-clips 9] \\
        [--checkpoint checkpoints/simvrs-default] [--windows 10,100,1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _machine import speed_reference

from acrossvam_core.data import format as fmt
from acrossvam_core.eval.protocol import run_evaluation

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results" / "scaling.json"


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return round(time.perf_counter() - t0, 2), out


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def with_load(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``fn()``'s figures with the load average before and after, and the speed reference."""
    before = [round(v, 2) for v in os.getloadavg()]
    out = fn()
    return {**out, "loadavg_before": before, "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            "machine_reference": speed_reference()}  # fmt: skip


def local_ray(cpus: int) -> float:
    """Start a local Ray cluster of ``cpus`` CPUs; returns its start-up seconds."""
    import ray

    t, _ = timed(
        lambda: ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    )
    return t


def cli(args: list[str]) -> float:
    """Seconds of ``acrossvam ARGS`` in a fresh process (SimVRS rendering leaves an EGL context in its
    process, after which importing ``torch._dynamo`` crashes it: never render in this one)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "acrossvam_viz.cli", "-q", *args], check=True, cwd=ROOT)
    return round(time.perf_counter() - t0, 2)


HEAD_PORT = 6391  # the benchmark's own head, named by address (another cluster may run here too)


def ray_head(cpus: int) -> tuple[subprocess.Popen[str], float]:
    """A local Ray head of ``cpus`` CPUs on :data:`HEAD_PORT` (``ray start --head --block``, its own
    process group) and the seconds it took to come up."""
    cmd = [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--num-cpus", str(cpus),
           "--port", str(HEAD_PORT), "--include-dashboard", "false", "--disable-usage-stats"]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "Ray runtime started" in line:
            break
    else:
        raise RuntimeError("ray start --head exited before the cluster came up")
    return proc, round(time.perf_counter() - t0, 2)


def bench_generation(tmp: Path, clips: int) -> dict[str, Any]:
    base = ["data", "generate", "--preset", "small", "--seed", "0", "--splits", "test", "--clips", str(clips)]
    rows: dict[str, Any] = {}
    for name, extra in (("workers_1", ["--workers", "1"]), ("workers_2", ["--workers", "2"])):
        rows[name] = {"seconds": cli([*base, "--out", str(tmp / name), *extra])}
    head, start = ray_head(2)
    try:
        address = ["--ray", f"127.0.0.1:{HEAD_PORT}"]
        rows["ray_2_cpus"] = {"seconds": cli([*base, "--out", str(tmp / "ray_2"), *address]),
                              "cluster_start_seconds": start}  # fmt: skip
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # `ray start --block` stops its cluster on SIGTERM
        head.wait(timeout=120)
    ref = files(tmp / "workers_1")
    return {
        "data": f"small preset, test split, first {clips} clips (whole simulation units)",
        "how": "`acrossvam data generate` in a fresh process each; Ray: a local 2-CPU head started "
        "first (`ray start --head --num-cpus 2`, timed apart), the command connecting with --ray HOST:PORT",
        **rows,
        "clips": sum(1 for _ in (tmp / "workers_1" / fmt.CLIPS_DIR).iterdir()),
        "ratio_1_over_2_workers": round(rows["workers_1"]["seconds"] / rows["workers_2"]["seconds"], 3),
        "ratio_1_worker_over_ray_2": round(rows["workers_1"]["seconds"] / rows["ray_2_cpus"]["seconds"], 3),
        "identical_bytes": all(files(tmp / n) == ref for n in ("workers_2", "ray_2")),
    }


def metrics_of(out: Path) -> dict[str, Any]:
    m = json.loads((out / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in ("seconds", "test_evaluation")}


def bench_evaluation(tmp: Path, data: Path, ckpt: Path) -> dict[str, Any]:
    import ray

    run_evaluation(data, ckpt, tmp / "warm", progress=False)  # builds the particle cache, loads LPIPS
    rows: dict[str, Any] = {}
    secs, m = timed(lambda: run_evaluation(data, ckpt, tmp / "one", progress=False))
    rows["one_process"] = {"seconds": secs}
    for cpus in (1, 2):
        start = local_ray(cpus)
        secs, _ = timed(
            lambda cpus=cpus: run_evaluation(data, ckpt, tmp / f"ray{cpus}", ray="auto", progress=False)
        )
        ray.shutdown()
        rows[f"ray_{cpus}_cpu"] = {"seconds": secs, "cluster_start_seconds": start}
    same = all(metrics_of(tmp / f"ray{c}") == metrics_of(tmp / "one") for c in (1, 2))
    return {
        "data": f"{data.name}: {m['n_clips']} windows, video rows over {m['video_clips']} clips",
        "checkpoint": str(ckpt.relative_to(ROOT) if ckpt.is_relative_to(ROOT) else ckpt),
        **rows,
        "ratio_1_over_2_cpus": round(rows["ray_1_cpu"]["seconds"] / rows["ray_2_cpu"]["seconds"], 3),
        "ratio_one_process_over_ray_2": round(
            rows["one_process"]["seconds"] / rows["ray_2_cpu"]["seconds"], 3
        ),
        "metrics_equal": same,
    }


def repeated(src: Path, dst: Path, n: int) -> Path:
    """A dataset of ``n`` clips repeating those of ``src`` (hard-linked arrays, new ids and groups)."""
    clips = sorted(p for p in (src / fmt.CLIPS_DIR).iterdir() if (p / "meta.json").is_file())
    for k in range(n):
        folder = clips[k % len(clips)]
        meta = json.loads((folder / "meta.json").read_text())
        rep = k // len(clips)
        meta["clip_id"] = f"{meta['clip_id']}-r{rep:03d}"
        if meta.get("group"):
            meta["group"] = f"{meta['group']}-r{rep:03d}"
        out = dst / fmt.CLIPS_DIR / meta["clip_id"]
        out.mkdir(parents=True)
        for f in folder.iterdir():
            if f.name != "meta.json":
                os.link(f, out / f.name)
        (out / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    info = json.loads((src / fmt.DATASET_JSON).read_text())
    fmt.write_manifest(dst, {k: v for k, v in info.items() if k not in ("format", "version", "num_clips")})
    return dst


def bench_windows(tmp: Path, data: Path, ckpt: Path, sizes: list[int]) -> dict[str, Any]:
    rows = {}
    for n in sizes:
        ds = repeated(data, tmp / f"rep{n}", n)
        secs, m = timed(
            lambda ds=ds, n=n: run_evaluation(ds, ckpt, tmp / f"eval{n}", seeds=(0,), progress=False)
        )
        rows[str(n)] = {"windows": m["n_clips"], "seconds": secs, "seconds_per_window": round(secs / n, 4)}
        shutil.rmtree(ds, ignore_errors=True)
    first, last = rows[str(sizes[0])], rows[str(sizes[-1])]
    return {
        "data": f"the generated clips repeated under new ids ({data.name}); one mask seed, every other row",
        "checkpoint": str(ckpt.relative_to(ROOT) if ckpt.is_relative_to(ROOT) else ckpt),
        "sizes": rows,
        "cost_ratio_last_over_first": round(last["seconds"] / first["seconds"], 2),
        "work_ratio_last_over_first": round(sizes[-1] / sizes[0], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gen-clips", type=int, default=9)
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "simvrs-default")
    ap.add_argument("--windows", default="10,100,1000")
    ap.add_argument(
        "--skip", default="", help="comma list of sections to leave out (generation,evaluation,windows)"
    )
    args = ap.parse_args()
    skip = set(args.skip.split(","))
    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, no GPU used (CPU figures)",
        "niceness": os.nice(0),
    }
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as name:
        tmp = Path(name)
        result["generation"] = with_load(lambda: bench_generation(tmp / "gen", args.gen_clips))
        data = tmp / "gen" / "workers_1"
        if "evaluation" not in skip:
            result["evaluation"] = with_load(lambda: bench_evaluation(tmp / "eval", data, args.checkpoint))
        if "windows" not in skip:
            sizes = [int(x) for x in args.windows.split(",")]
            result["windows"] = with_load(lambda: bench_windows(tmp / "win", data, args.checkpoint, sizes))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
