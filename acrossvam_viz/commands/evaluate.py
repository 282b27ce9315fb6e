"""``acrossvam eval`` and ``acrossvam predict``."""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

from acrossvam_core.data.format import PROTOCOLS
from acrossvam_core.data.importing import FITS
from acrossvam_core.errors import UsageError
from acrossvam_core.sources import PARTICLE_SOURCES
from acrossvam_viz.commands.scale_flags import add_decode_arg, add_device_arg, add_ray_arg

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ev = sub.add_parser("eval", help="the paper's evaluation protocol on one split")
    ev.add_argument("--data", required=True, type=Path, help="dataset folder")
    ev.add_argument("--checkpoint", required=True, type=Path, help="checkpoint folder")
    ev.add_argument("--out", required=True, type=Path, help="folder for metrics.json, report.md, plots")
    ev.add_argument(
        "--split", default="test", choices=("train", "val", "test"), help="split to score (select on val)"
    )
    ev.add_argument("--seeds", default="0,1,2", help="blend-mask seeds to average")
    ev.add_argument(
        "--protocol",
        default="standard",
        choices=PROTOCOLS,
        help="clips for the video rows (trajectory metrics cover every protocol)",
    )
    ev.add_argument(
        "--particles",
        default="auto",
        choices=PARTICLE_SOURCES,
        help="auto/proposals: also score the mask-free proposal path with masks withheld; masks: only masks",
    )
    add_device_arg(ev)
    add_ray_arg(ev, "the video rows' clips")
    add_decode_arg(ev)
    ev.set_defaults(func=_eval)

    dr = sub.add_parser(
        "eval-droid", help="does the mask-free gripper track follow DROID's end effector? (Spearman rho)"
    )
    dr.add_argument(
        "--checkpoint", required=True, type=Path, help="checkpoint folder with a proposal encoder"
    )
    dr.add_argument("--src", required=True, type=Path, help="DROID-style folder (annotation/, videos/)")
    dr.add_argument("--out", required=True, type=Path, help="folder for droid_tracking.json and .png")
    dr.add_argument(
        "--views", default=None, help="comma-separated camera views (video file stems; default: all)"
    )
    dr.add_argument(
        "--wrist-views", default="2", help="views that are wrist cameras (reported apart; '' for none)"
    )
    dr.add_argument(
        "--fit",
        default="letterbox",
        choices=FITS,
        help="how frames fit 128², as at import: letterbox (pad) or crop (centre square)",
    )
    dr.set_defaults(func=_eval_droid)

    pr = sub.add_parser("predict", help="predict one clip's future frames, masks and particles")
    pr.add_argument("--checkpoint", required=True, type=Path, help="checkpoint folder")
    pr.add_argument("--data", required=True, type=Path, help="dataset folder")
    pr.add_argument("--clip", required=True, help="clip id (see the manifest)")
    pr.add_argument("--out", required=True, type=Path, help="folder for the frames, masks and particles")
    pr.add_argument("--instruction", default=None, help="instead of the clip's own instruction")
    pr.add_argument(
        "--particles",
        default="auto",
        choices=PARTICLE_SOURCES,
        help="particle source: auto (masks when the clip has them, else proposals), masks, proposals",
    )
    add_device_arg(pr)
    add_decode_arg(pr)
    pr.set_defaults(func=_predict)


def _num(value: float | None, spec: str, unit: str = "") -> str:
    """A figure as ``spec`` formats it, or ``n/a`` where it is undefined (None or NaN; see report.md)."""
    return f"{value:{spec}}{unit}" if value is not None and math.isfinite(value) else "n/a"


def _eval(args: argparse.Namespace) -> int:
    from acrossvam_core.cluster import check_ray
    from acrossvam_core.eval.protocol import run_evaluation
    from acrossvam_core.runtime import resolve_device

    seeds = tuple(int(s) for s in args.seeds.split(",") if s.strip())
    m = run_evaluation(
        args.data,
        args.checkpoint,
        args.out,
        split=args.split,
        seeds=seeds,
        protocol=args.protocol,
        particles=args.particles,
        device=resolve_device(args.device),
        ray=check_ray(args.ray),
        decode=args.decode,
    )
    rows = m["rows"]
    log.info(
        f"evaluated {m['n_clips']} windows of {args.data} ({args.split}) in {m['seconds']} s, decoded in "
        f"{m['decode_precision']} -> {args.out}"
    )
    for name in ("persistence", "raw_generation", "learned_mask"):
        r = rows[name]
        log.info(
            f"  {name:15s} PSNR {_num(r['psnr'], '.3f')}  SSIM {_num(r['ssim'], '.4f')}  "
            f"LPIPS {_num(r['lpips'], '.4f')}  motion PSNR {_num(r['motion_psnr'], '.3f')}"
        )
    for proto, t in m["trajectory"].items():
        gap = m["language"][proto]["shuffled"]["gap_pct"]
        log.info(
            f"  trajectory {proto:14s} reduction {_num(t['reduction_pct'], '+.1f', '%')}  "
            f"shuffled-text gap {_num(gap, '+.1f', '%')}"
        )
    if "proposal_path" in m:
        pp = m["proposal_path"]
        for proto, t in pp["trajectory"].items():
            log.info(
                f"  proposals  {proto:14s} reduction {_num(t['reduction_pct'], '+.1f', '%')} (masks withheld)"
            )
        log.info(
            f"  proposals  identity switches per clip {_num(pp['identity']['switches_per_clip'], '.3f')}"
        )
    log.info(f"  report: {args.out / 'report.md'}")
    return 0


def _eval_droid(args: argparse.Namespace) -> int:
    from acrossvam_core.eval.real_tracking import gripper_speed_correlation, write_tracking_report
    from acrossvam_core.model.world_model import load_checkpoint

    result = gripper_speed_correlation(
        load_checkpoint(args.checkpoint).model,
        args.src,
        views=_ints(args.views, "--views") if args.views is not None else None,
        fit=args.fit,
        wrist_views=_ints(args.wrist_views, "--wrist-views"),
    )
    path = write_tracking_report(result, args.out)
    for view, v in result["views"].items():
        where = "headline" if v["in_headline"] else "reported apart: the gripper moves with this camera"
        log.info(f"view {view} ({v['camera']} camera; {where})")
        for name, e in v["episodes"].items():
            log.info(
                f"  {name:10s} {e['frames']:4d} frames, gripper seen {e['seen_steps']:3d}/{e['steps']:3d} "
                f"steps  rho track {_num(e['spearman_rho'], '+.3f')}  frame difference "
                f"{_num(e['frame_difference_rho'], '+.3f')} (all steps "
                f"{_num(e['frame_difference_rho_all_steps'], '+.3f')})"
            )
        log.info(
            f"  within-episode ranks: track {_num(v['within_episode_rank_rho'], '+.3f')}, frame difference "
            f"{_num(v['frame_difference_within_episode_rank_rho'], '+.3f')} (all steps "
            f"{_num(v['frame_difference_within_episode_rank_rho_all_steps'], '+.3f')}); track ahead in "
            f"{v['episodes_track_beats_frame_difference']} of {v['episodes_compared']} episodes; "
            f"pooled raw: track {_num(v['pooled_rho'], '+.3f')}, "
            f"frame difference {_num(v['frame_difference_pooled_rho'], '+.3f')}"
        )
    log.info(f"  wrote {path} and {path.with_suffix('.png')}")
    return 0


def _ints(text: str, option: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{option} takes comma-separated integers, got {text!r}") from None


def _predict(args: argparse.Namespace) -> int:
    import numpy as np
    from PIL import Image

    from acrossvam_core.data import open_dataset
    from acrossvam_core.inference import InferenceSession, decode_dtype, precision_name
    from acrossvam_core.model.world_model import load_checkpoint
    from acrossvam_core.runtime import resolve_device

    dtype = decode_dtype(args.decode)
    ds = open_dataset(args.data)
    if args.clip not in ds:
        raise FileNotFoundError(f"no clip {args.clip!r} in {args.data}")
    clip = ds[args.clip]
    device = resolve_device(args.device)
    session = InferenceSession(load_checkpoint(args.checkpoint, device=device).model, decode=dtype)
    ctx = session.encode(clip, args.particles)
    text = clip.instruction if args.instruction is None else args.instruction
    p = session.predict(text)[0]
    args.out.mkdir(parents=True, exist_ok=True)
    # The scene's objects where the clip has them: every slot (padding has presence 0) and its name.
    arrays: dict[str, np.ndarray] = {}
    if p.objects is not None:
        arrays = {"objects": p.objects, "object_names": np.array(ctx.object_names)}
    np.savez_compressed(
        args.out / "prediction.npz",
        allow_pickle=False,
        **arrays,
        delivered=p.delivered,
        raw=p.raw,
        mask=p.mask,
        alpha=p.alpha,
        proposal=p.proposal,
        fixed_alpha=p.fixed_alpha,
        particles=p.geometry,
        particle_fields=np.array(["px", "py", "sx", "sy", "d", "q"]),
    )
    strip = np.concatenate(
        [
            np.concatenate(list(x), axis=1)
            for x in (
                clip.frames[4:],
                p.delivered,
                p.raw,
                (np.repeat(p.mask[..., None], 3, -1) * 255).astype(np.uint8),
            )
        ],
        axis=0,
    )
    Image.fromarray(strip).save(args.out / "prediction.png")
    (args.out / "prediction.json").write_text(
        json.dumps(
            {
                "clip_id": clip.clip_id,
                "instruction": text,
                "rows": ["ground truth", "delivered", "raw", "mask"],
                "particles": ctx.sourced.source if ctx.sourced else "masks",
                "objects": list(ctx.object_names) if p.objects is not None else [],
                "decode_precision": precision_name(dtype),
            },
            indent=1,
        )
    )
    if ctx.sourced is not None:
        log.info(f"{clip.clip_id}: {ctx.sourced.note}")
    log.info(
        f"wrote {args.out / 'prediction.npz'} and {args.out / 'prediction.png'} for {clip.clip_id} ({text!r})"
    )
    return 0
