"""Run every benchmark, then write ``benchmarks/results/summary.json`` with the headline figures.

    .venv/bin/python benchmarks/run_all.py                 # run all, then summarise (~10 min on 2 cores)
    .venv/bin/python benchmarks/run_all.py --summary-only  # summarise the JSON files already there

Each benchmark writes its own JSON under ``benchmarks/results/``; training throughput comes from the
metrics the training command recorded in the committed checkpoint (``checkpoints/simvrs-default``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent
RESULTS = HERE / "results"
ROOT = HERE.parent
SCRIPTS = (
    ["bench_datagen.py"],
    ["bench_rollout.py"],
    ["bench_metrics.py"],
    ["bench_inference.py", "--eval", "--droid", "../shared/real/droid_subset"],
    ["bench_logging.py"],
    ["bench_panel.py", "--also-3d-every-keystroke", "--also-idle-server"],
    ["bench_demo.py", "--fresh-data"],
    ["bench_cli.py"],
)


def _load(name: str) -> dict[str, Any]:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.is_file() else {}


def _get(d: dict[str, Any], *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def summary() -> dict[str, Any]:
    ckpt = ROOT / "checkpoints" / "simvrs-default" / "config.json"
    train = json.loads(ckpt.read_text())["extra"]["metrics"] if ckpt.is_file() else {}
    rollout, inference, logging, panel = (
        _load(n) for n in ("rollout.json", "inference.json", "logging.json", "panel.json")
    )
    return {
        "data_generation": {
            k: v for k, v in _load("datagen.json").items() if k in ("sample", "estimate_default")
        },
        "training": {
            k: train.get(k)
            for k in (
                "codec_steps_per_s",
                "codec_seconds",
                "dynamics_main_seconds",
                "decoder_steps_per_s",
                "decoder_seconds",
                "proposals_steps_per_s",
                "proposals_seconds",
            )
        },
        "dynamics_training_batch64": _get(rollout, "by_text_dim", "384", "training_batch_64"),
        "rollout_5_steps_batch1_ms": _get(inference, "rollout_5_steps"),
        "predict_5_frames_batch1_ms": _get(inference, "predict_5_frames"),
        "evaluation": _get(inference, "evaluation"),
        "droid_tracking": _get(inference, "droid_tracking"),
        "parameters": _get(inference, "parameters"),
        "logging": {
            k: logging.get(k)
            for k in (
                "bare_rr_log",
                "rerun_sink_raw",
                "mcap_sink_raw",
                "ratio_rerun_sink_to_bare",
                "ratio_per_mode",
            )
            if k in logging
        },
        "panel": {
            k: panel.get(k)
            for k in (
                "round_trip",
                "server_compute",
                "server_compute_without_browser",
                "scene_catch_up_after_pause",
                "3d_follows_typing",
                "cached_edits",
            )
            if k in panel
        },
        "demo_seconds_to_panel": _load("demo.json").get("seconds_to_panel"),
        "metrics_500_frames_s": _get(_load("metrics.json"), "seconds"),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--summary-only", action="store_true")
    args = ap.parse_args()
    failed = []
    if not args.summary_only:
        for script in SCRIPTS:
            print(f"== {' '.join(script)}", flush=True)
            if subprocess.call([sys.executable, str(HERE / script[0]), *script[1:]], cwd=ROOT) != 0:
                failed.append(script[0])
    out = summary()
    (RESULTS / "summary.json").write_text(json.dumps(out, indent=1, default=str))
    print(json.dumps(out, indent=1, default=str))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
