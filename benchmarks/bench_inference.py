"""Inference latency from a cached session, and the full evaluation's wall time.

Writes ``benchmarks/results/inference.json``:

* ``predict_5_frames``: ``InferenceSession.predict`` for one clip and one instruction, batch 1, with
  the context encoded and the text embedding cached (rollout + render + prior/refiner + blend mask):
  p50 / p95 ms over ``--runs``;
* ``rollout_5_steps``: the particle rollout alone, same conditions;
* ``evaluation``: ``run_evaluation`` on the dataset's test split with 3 mask seeds (``--eval``), with
  the headline metrics it computed;
* ``droid_tracking``: the mask-free gripper track against DROID's end effector (``--droid SRC``);
* ``parameters``: trainable parameters of the future-prediction stack and the proposal encoder.

    .venv/bin/python benchmarks/bench_inference.py --checkpoint checkpoints/simvrs-default \
        --data data/simvrs-default [--runs 100] [--eval]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint

OUT = Path(__file__).parent / "results" / "inference.json"


def _timed(fn, runs: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
    fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    q = statistics.quantiles(times, n=20)
    return {"p50_ms": round(statistics.median(times), 2), "p95_ms": round(q[18], 2), "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, default=Path("checkpoints/simvrs-default"))
    ap.add_argument("--data", type=Path, default=Path("data/simvrs-default"))
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--eval", action="store_true", help="also time the full test-split evaluation")
    ap.add_argument("--droid", type=Path, default=None, help="also time and score the DROID tracking check")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    ds = open_dataset(args.data)
    clip = ds.split("test")[0]
    session = InferenceSession(load_checkpoint(args.checkpoint).model)
    session.encode(clip)
    session.predict(clip.instruction)
    result: dict[str, object] = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
        "checkpoint": str(args.checkpoint),
        "clip": clip.clip_id,
        "predict_5_frames": _timed(lambda: session.predict(clip.instruction), args.runs),
        "rollout_5_steps": _timed(lambda: session.rollout(clip.instruction), args.runs * 3),
    }
    if args.eval:
        from acrossvam_core.eval.protocol import run_evaluation

        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            m = run_evaluation(args.data, args.checkpoint, Path(tmp), split="test", progress=False)
            result["evaluation"] = {
                "seconds": round(time.perf_counter() - t, 1),
                "windows": m["n_clips"],
                "video_clips": m["video_clips"],
                "mask_seeds": 3,
                # The headline figures the README quotes, as this run computed them.
                "video": {
                    r: {k: m["rows"][r][k] for k in ("psnr", "ssim", "lpips", "motion_psnr")}
                    for r in ("persistence", "raw_generation", "learned_mask")
                },
                "trajectory_reduction_pct": {p: t["reduction_pct"] for p, t in m["trajectory"].items()},
                "shuffled_gap_pct": {p: g["shuffled"]["gap_pct"] for p, g in m["language"].items()},
                "proposal_path": {
                    "trajectory_reduction_pct": {
                        p: t["reduction_pct"] for p, t in m["proposal_path"]["trajectory"].items()
                    },
                    "identity": m["proposal_path"]["identity"],
                }
                if "proposal_path" in m
                else None,
            }
    if args.droid is not None and args.droid.is_dir():
        from acrossvam_core.eval.real_tracking import gripper_speed_correlation

        t = time.perf_counter()
        d = gripper_speed_correlation(session.model, args.droid, views=[0], progress=False)["views"]["0"]
        result["droid_tracking"] = {
            "seconds": round(time.perf_counter() - t, 1),
            "episode_rho": {k: e["spearman_rho"] for k, e in d["episodes"].items()},
            "pooled_rho": d["pooled_rho"],
            "pooled_within_episode_rank_rho": d["within_episode_rank_rho"],
            "frame_difference_within_episode_rank_rho": d["frame_difference_within_episode_rank_rho"],
        }
    from acrossvam_core.model.summary import model_summary

    summ = model_summary(session.model.config)
    result["parameters"] = {
        "future_prediction_trainable": summ["future_prediction_trainable"],
        "proposal_encoder_trainable": summ["proposal_encoder_trainable"],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
