"""Inference latency from a cached session, and the full evaluation's wall time.

Writes ``benchmarks/results/inference.json``:

* ``predict_5_frames``: ``InferenceSession.predict`` for one clip and one instruction, batch 1, with
  the context encoded and the text embedding cached (rollout + render + warp + prior/refiner + blend
  mask): p50 / p95 ms over ``--runs``, and its ratio to the machine-speed reference;
* ``predict_5_frames_by_prior``: the same for each ``--compare`` checkpoint too (e.g. the DensePrior
  and the DiffPrior decoders on one dynamics), keyed by checkpoint, with its ``decoder.prior``; with
  ``--diff-latency`` also the checkpoint's decoder with a DiffPrior in place of its prior (the dense
  network's weights plus an untrained flow-time embedding: the latency of 2 Euler steps, not a
  trained model's frames);
* the decode precision is ``--decode auto``'s (bf16 where the CPU has it natively, else fp32), as the
  CLI, the panel and ``acrossvam eval`` decode;
* ``machine_reference``: the fixed torch workload (benchmarks/_machine.py) before and after;
* ``rollout_5_steps``: the particle rollout alone, same conditions;
* ``evaluation``: ``run_evaluation`` on the dataset's test split with 3 mask seeds (``--eval``), with
  the headline metrics it computed;
* ``droid_tracking``: the mask-free gripper track against DROID's end effector (``--droid SRC``);
* ``parameters``: trainable parameters of the future-prediction stack and the proposal encoder.

    .venv/bin/python benchmarks/bench_inference.py --checkpoint checkpoints/simvrs-default \
        --data data/simvrs-default [--runs 100] [--eval] [--compare runs/diff/checkpoint ...]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from _machine import speed_reference  # benchmarks/ is on sys.path when run as a script

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession, decode_dtype, precision_name
from acrossvam_core.model.decoder import MotionAppearanceDecoder
from acrossvam_core.model.world_model import AcrossVAM, load_checkpoint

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


def _with_diff_prior(model: AcrossVAM) -> AcrossVAM:
    """A copy of ``model`` whose decoder's prior is a 2-step DiffPrior holding the dense prior's
    weights (the flow-time embedding untrained): for timing only."""
    cfg = dataclasses.replace(model.config.decoder, prior="diff")
    other = copy.deepcopy(model)
    other.config = dataclasses.replace(model.config, decoder=cfg)
    dec = MotionAppearanceDecoder(cfg)
    dec.load_state_dict(model.decoder.state_dict(), strict=False)
    other.decoder = dec.eval().requires_grad_(False)
    return other


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, default=Path("checkpoints/simvrs-default"))
    ap.add_argument("--data", type=Path, default=Path("data/simvrs-default"))
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--eval", action="store_true", help="also time the full test-split evaluation")
    ap.add_argument("--droid", type=Path, default=None, help="also time and score the DROID tracking check")
    ap.add_argument(
        "--compare", type=Path, nargs="*", default=[], help="more checkpoints to time predict_5_frames on"
    )
    ap.add_argument(
        "--diff-latency", action="store_true", help="also time the decode with a 2-step DiffPrior prior"
    )
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    decode = decode_dtype("auto")
    ds = open_dataset(args.data)
    clip = ds.split("test")[0]
    before = speed_reference()

    def predict_timing(model: AcrossVAM) -> tuple[InferenceSession, dict[str, object]]:
        sess = InferenceSession(model, decode=decode)
        sess.encode(clip)
        sess.predict(clip.instruction)
        timing: dict[str, object] = _timed(lambda: sess.predict(clip.instruction), args.runs)
        timing["p50_over_reference"] = round(float(timing["p50_ms"]) / before["ms_median"], 2)
        timing["decoder_prior"] = sess.model.config.decoder.prior
        return sess, timing

    model = load_checkpoint(args.checkpoint).model
    session, main_timing = predict_timing(model)
    result: dict[str, object] = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
        "decode_precision": precision_name(decode),
        "checkpoint": str(args.checkpoint),
        "clip": clip.clip_id,
        "predict_5_frames": main_timing,
        "rollout_5_steps": _timed(lambda: session.rollout(clip.instruction), args.runs * 3),
    }
    if args.compare or args.diff_latency:
        by_prior = {str(args.checkpoint): main_timing}
        by_prior.update({str(c): predict_timing(load_checkpoint(c).model)[1] for c in args.compare})
        if args.diff_latency:
            by_prior["diff_prior_untrained"] = predict_timing(_with_diff_prior(model))[1]
        result["predict_5_frames_by_prior"] = by_prior
    if args.eval:
        from acrossvam_core.eval.protocol import run_evaluation

        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            m = run_evaluation(
                args.data, args.checkpoint, Path(tmp), split="test", progress=False, decode="auto"
            )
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
    result["machine_reference"] = {"before": before, "after": speed_reference()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
