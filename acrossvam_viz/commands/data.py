"""``acrossvam data …``: generate SimVRS, import DROID, LeRobot v3 and plain videos, validate, and draw
contact sheets."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from acrossvam_core.data.format import SPLITS
from acrossvam_core.data.importing import FITS
from acrossvam_core.data.simvrs.presets import PRESETS as SIMVRS_PRESETS
from acrossvam_core.errors import UsageError
from acrossvam_viz.commands.scale_flags import add_ray_arg

log = logging.getLogger("acrossvam")

if TYPE_CHECKING:
    from acrossvam_core.data.importing import ImportReport
    from acrossvam_core.data.simvrs import GenerateReport


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    data = sub.add_parser("data", help="make, import and check AcrossVAM clip folders")
    dsub = data.add_subparsers(dest="data_command", required=True, metavar="ACTION")

    gen = dsub.add_parser("generate", help="render the SimVRS benchmark with MuJoCo")
    gen.add_argument("--out", required=True, type=Path, help="dataset folder to create or resume")
    gen.add_argument(
        "--preset",
        default="small",
        choices=tuple(SIMVRS_PRESETS),
        help="small: 27 clips, 4 robots; default: 2,414 (generator version 2); -v1 / -v3: that version",
    )
    gen.add_argument(
        "--seed", type=int, default=0, help="generator seed: the same seed renders the same bytes"
    )
    gen.add_argument("--workers", type=int, default=2, help="worker processes")
    gen.add_argument("--splits", default=None, help=f"comma-separated subset of {','.join(SPLITS)}")
    gen.add_argument("--clips", type=int, default=None, help="at most this many clips per split")
    gen.add_argument("--holdout-robot", default=None, help="keep this embodiment out of train/val")
    add_ray_arg(gen, "the simulation units (instead of --workers)")
    gen.set_defaults(func=_generate)

    _register_import_droid(dsub)

    ler = dsub.add_parser("import-lerobot", help="import LeRobotDataset v3 episodes, one camera (no masks)")
    ler.add_argument("root", type=Path, help="LeRobot v3 dataset folder (meta/info.json, data/, videos/)")
    ler.add_argument("--out", required=True, type=Path, help="dataset folder to write (made atomically)")
    ler.add_argument("--camera", required=True, help="video feature key, e.g. observation.images.top")
    ler.add_argument("--episodes", default=None, help="comma-separated episode indices (default: all)")
    ler.add_argument("--split", default=None, choices=SPLITS, help="put every clip in this split")
    ler.add_argument("--max-windows", type=int, default=None, help="at most this many windows per episode")
    _fit_and_replace(ler)
    ler.set_defaults(func=_import_lerobot)

    vid = dsub.add_parser("import-video", help="import a folder of .mp4 files with instructions (no masks)")
    vid.add_argument("src", type=Path, help="folder of NAME.mp4 files, each with NAME.txt beside it")
    vid.add_argument("--out", required=True, type=Path, help="dataset folder to write (made atomically)")
    vid.add_argument(
        "--instructions",
        type=Path,
        default=None,
        help='JSON file {"NAME.mp4": "instruction", ...} used instead of the .txt files',
    )
    vid.add_argument("--split", default="test", choices=SPLITS, help="split of every clip")
    vid.add_argument("--robot", default="unknown", help="embodiment name recorded in every clip")
    vid.add_argument("--max-windows", type=int, default=None, help="at most this many windows per video")
    _fit_and_replace(vid)
    vid.set_defaults(func=_import_video)

    val = dsub.add_parser("validate", help="check every clip of a dataset")
    val.add_argument("dataset", type=Path, help="dataset folder (manifest.jsonl, clips/)")
    val.set_defaults(func=_validate)

    show = dsub.add_parser("show", help="contact sheet of one clip (frames, masks, instruction)")
    show.add_argument("dataset", type=Path, help="dataset folder (manifest.jsonl, clips/)")
    show.add_argument("--clip", required=True, help="clip id")
    show.add_argument("--out", required=True, type=Path, help="PNG file to write")
    show.set_defaults(func=_show)


def _fit_and_replace(parser: argparse.ArgumentParser) -> None:
    """The options every importer shares: how frames fit 128², whether clips may be replaced, and a
    Ray cluster to decode the sources on."""
    parser.add_argument(
        "--fit",
        default="letterbox",
        choices=FITS,
        help="letterbox: scale the whole frame and pad; crop: centre-crop a square (drops the sides)",
    )
    parser.add_argument(
        "--replace", action="store_true", help="overwrite clips already in --out (default: refuse)"
    )
    add_ray_arg(parser, "the source episodes")


def _generate(args: argparse.Namespace) -> int:
    from acrossvam_core.cluster import check_ray
    from acrossvam_core.data.simvrs import generate

    splits = args.splits.split(",") if args.splits else None
    report = generate(
        args.out,
        preset=args.preset,
        seed=args.seed,
        workers=args.workers,
        splits=splits,
        clips=args.clips,
        holdout_robot=args.holdout_robot,
        ray=check_ray(args.ray),
    )
    print_generate_report(report)
    return 0


def print_generate_report(report: GenerateReport) -> None:
    log.info(
        f"SimVRS {report.preset} (seed {report.seed}) in {report.out}: {report.written} clips written, "
        f"{report.skipped} already there, {report.manifest_clips} in the manifest "
        f"({report.seconds:.1f} s, {report.clips_per_s:.2f} clips/s with {report.workers} workers)"
    )
    log.info(f"  splits {report.per_split}")
    log.info(f"  robots {report.per_robot}")


def _register_import_droid(dsub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    imp = dsub.add_parser("import-droid", help="import DROID-style episodes (no masks)")
    imp.add_argument("src", type=Path, help="folder with videos/ and annotation/")
    imp.add_argument("--out", required=True, type=Path, help="dataset folder to write (made atomically)")
    imp.add_argument(
        "--views", default=None, help="comma-separated camera views (video file stems; default: all)"
    )
    imp.add_argument("--wrist-views", default="2", help="views that are wrist cameras (flagged; '' for none)")
    imp.add_argument("--split", default=None, choices=SPLITS, help="put every clip in this split")
    imp.add_argument(
        "--assign",
        action="append",
        default=[],
        metavar="SPLIT=EP[,EP]",
        help="put these episodes (EPISODE or SOURCE_SPLIT/EPISODE) in SPLIT, over --split and the "
        "source's split; repeat per split, e.g. --assign val=train/3 --assign test=val/199,val/899",
    )
    imp.add_argument("--max-windows", type=int, default=None, help="at most this many windows per episode")
    imp.add_argument(
        "--train-hop",
        type=int,
        default=None,
        help="start a train-split window every HOP steps (1..9; default 9: windows do not overlap); "
        "overlapping windows give more training clips; val and test windows never overlap",
    )
    _fit_and_replace(imp)
    imp.set_defaults(func=_import_droid)


def _import_droid(args: argparse.Namespace) -> int:
    from acrossvam_core.data.droid import import_droid, parse_assign

    rep = import_droid(
        args.src,
        args.out,
        views=_int_list(args.views, "--views") if args.views is not None else None,
        split=args.split,
        max_windows=args.max_windows,
        fit=args.fit,
        wrist_views=_int_list(args.wrist_views, "--wrist-views"),
        replace=args.replace,
        ray=_ray(args),
        assign=parse_assign(args.assign),
        train_hop=args.train_hop,
    )
    _log_import(rep, args.out, "episodes")
    return 0


def _import_lerobot(args: argparse.Namespace) -> int:
    from acrossvam_core.data.lerobot import import_lerobot

    episodes = _int_list(args.episodes, "--episodes") if args.episodes is not None else None
    rep = import_lerobot(
        args.root,
        args.out,
        camera=args.camera,
        episodes=episodes,
        split=args.split,
        max_windows=args.max_windows,
        fit=args.fit,
        replace=args.replace,
        ray=_ray(args),
    )
    _log_import(rep, args.out, f"episodes of camera {args.camera}")
    return 0


def _import_video(args: argparse.Namespace) -> int:
    from acrossvam_core.data.video import import_videos

    rep = import_videos(
        args.src,
        args.out,
        instructions=args.instructions,
        split=args.split,
        robot=args.robot,
        max_windows=args.max_windows,
        fit=args.fit,
        replace=args.replace,
        ray=_ray(args),
    )
    _log_import(rep, args.out, "videos")
    return 0


def _log_import(rep: ImportReport, out: Path, what: str) -> None:
    log.info(f"imported {rep.clips} clips from {rep.episodes} {what} into {out} (no masks)")
    for note in rep.notes:
        log.info(f"  {note}")
    for name in rep.empty_instructions:
        log.info(f"  {name}: empty instruction, kept empty and flagged 'empty_instruction'")


def _ray(args: argparse.Namespace) -> str:
    from acrossvam_core.cluster import check_ray

    return check_ray(args.ray)


def _int_list(text: str, option: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{option} takes comma-separated integers, got {text!r}") from None


def _validate(args: argparse.Namespace) -> int:
    from acrossvam_core.data.validate import validate_dataset

    for line in validate_dataset(args.dataset).lines():
        log.info(line)
    return 0


def _show(args: argparse.Namespace) -> int:
    from acrossvam_core.data.dataset import open_dataset
    from acrossvam_core.data.sheet import save_contact_sheet

    ds = open_dataset(args.dataset)
    if args.clip not in ds:
        raise FileNotFoundError(f"no clip {args.clip!r} in {args.dataset}")
    log.info(f"wrote {save_contact_sheet(ds[args.clip], args.out)}")
    return 0
