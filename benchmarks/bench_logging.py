"""Time logging a test split to .rrd and .mcap (every entity) beside a bare ``rr.log`` loop over the same
images, in the same run; write benchmarks/results/logging.json.

Usage: ``python benchmarks/bench_logging.py [--data DIR --checkpoint CKPT | --from-mcap SESSION.mcap]
[--clips 108] [--out PATH]``.

Records are ready before timing starts (model inference is not timed): built from the real test split
with ``--data``/``--checkpoint``, or read back (bit-exact) from a session's archive with ``--from-mcap``;
when there are fewer than ``--clips``, they are repeated under new clip ids (the JSON says so).
Without either, synthetic records stand in. Each sink is timed once per repeat
(best of ``--repeats``; the repeats interleave the bare loop and every sink, and each repeat's own
ratios are kept too, so a shared machine's load shows as their spread) on the same in-memory records,
so the ratio sink / bare loop is the figure:
``ratio_rerun_sink_to_bare`` is the Rerun sink's images/s (``raw``, the default) over the bare loop's
(target ≥ 0.8). Each image mode (``raw``, ``jpeg``, ``h264``) is also timed through both sinks, with
the .rrd / .mcap size per clip and the viewer-side decoded size per clip (see ``decoded_size_note``).
A machine-speed reference (``benchmarks/_machine.py``) is measured in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_viz.record import DiagnosticRecord
from acrossvam_viz.sinks.images import IMAGE_MODES
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.rerun_layout import error_map
from acrossvam_viz.sinks.rerun_sink import RerunSink, verify_rrd

sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).parent))
from _machine import speed_reference
from synthetic_records import synthetic_record

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "logging.json"


def repeat(base: list[DiagnosticRecord], clips: int) -> list[DiagnosticRecord]:
    k = len(base)
    return [
        dataclasses.replace(base[i % k], clip_id=f"{base[i % k].clip_id}-r{i // k}") for i in range(clips)
    ]


def real_records(data: Path, checkpoint: Path, clips: int) -> tuple[list[DiagnosticRecord], str]:
    from acrossvam_viz.sessions import SessionSpec, iter_records, open_inputs

    inputs = open_inputs(SessionSpec(name="bench", data=data, checkpoint=checkpoint, clips=clips, lpips=True))
    base = list(iter_records(inputs))
    how = f"{len(base)} real test records of {data} (checkpoint {checkpoint})" + (
        f", repeated to {clips} clips under new ids" if len(base) < clips else ""
    )
    return repeat(base, clips), how


def archived_records(mcap: Path, clips: int) -> tuple[list[DiagnosticRecord], str]:
    from acrossvam_viz.sinks.replay import Archive, read_records

    arc = Archive()
    base = list(read_records(mcap, arc))[:clips]
    meta = arc.metadata.get("acrossvam.session", {})
    how = (
        f"{len(base)} real records read back from {mcap} (dataset {meta.get('dataset')}, split "
        f"{meta.get('split')}, checkpoint {meta.get('checkpoint_hash', '?')[:12]})"
        + (f", repeated to {clips} clips under new ids" if len(base) < clips else "")
    )
    return repeat(base, clips), how


def images_of(rec: DiagnosticRecord) -> list[tuple[str, int, np.ndarray]]:
    """(entity, frame, image) for every image the Rerun sink logs, error maps included."""
    c = CONTEXT_FRAMES
    out = [("/context/image", f, rec.frames[f]) for f in range(c)]
    out += [("/ground_truth/image", c + i, im) for i, im in enumerate(rec.future)]
    out += [("/persistence/image", c + i, im) for i, im in enumerate(rec.persistence)]
    out += [("/persistence/error", c + i, im) for i, im in enumerate(error_map(rec.persistence, rec.future))]
    for label, ro in rec.rollouts.items():
        p = ro.prediction
        for leaf, arr in (
            ("image", p.delivered),
            ("raw", p.raw),
            ("fixed_alpha", p.fixed_alpha),
            ("proposal", p.proposal),
            ("alpha", p.alpha),
            ("mask", p.mask),
            ("error", error_map(p.delivered, rec.future)),
        ):
            out += [(f"/prediction/{label}/{leaf}", c + i, im) for i, im in enumerate(arr)]
    return out


def bare_loop(path: Path, images: list[list[tuple[str, int, np.ndarray]]]) -> None:
    """The reference: one stream, one ``rr.log`` per image, nothing else."""
    stream = rr.RecordingStream("bench-bare", recording_id="bare")
    stream.save(str(path))
    for clip, imgs in enumerate(images):
        stream.set_time("clip", sequence=clip)
        for entity, frame, im in imgs:
            stream.set_time("frame", sequence=frame)
            stream.log(entity, rr.Image(im) if im.dtype == np.uint8 else rr.DepthImage(im))
    stream.disconnect()


DECODED_NOTE = (
    "viewer-side decoded bytes per clip: every image entity's frames as the viewer holds them decoded: "
    "RGB streams H*W*3 per frame in every mode (a JPEG or H.264 frame decodes to the same H*W*3 RGB, "
    "estimated so rather than measured in the viewer, whose video decoder may keep an RGBA or YUV "
    "texture); float maps (alpha, mask, error maps) H*W*4 as float32 in raw, H*W*1 as uint8 otherwise"
)


def decoded_bytes(images: list[tuple[str, int, np.ndarray]], mode: str) -> int:
    """What :data:`DECODED_NOTE` says, for one clip's images."""
    float_bytes = 4 if mode == "raw" else 1
    return sum(im.shape[0] * im.shape[1] * (3 if im.ndim == 3 else float_bytes) for _, _, im in images)


def _timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def time_sinks(
    records: list[DiagnosticRecord], images: list[list[tuple[str, int, np.ndarray]]], repeats: int, tmp: Path
) -> dict[str, Any]:
    """The bare loop, then each sink in each image mode, interleaved: each repeat runs all of them once
    (so a load change on the shared machine hits bare and sinks alike); wall (best of the repeats),
    images/s, file size per clip, and each repeat's own sink-to-bare ratios."""
    n_images, clips = sum(len(x) for x in images), len(records)
    close_s: dict[str, list[float]] = {m: [] for m in IMAGE_MODES}

    def rerun_sink(mode: str) -> None:
        sink = RerunSink(tmp / f"{mode}.rrd", session_id="bench", images=mode)  # type: ignore[arg-type]
        for r in records:
            sink.write(r)
        t0 = time.perf_counter()
        sink.close()  # waits for the merge of the per-clip parts (run beside the logging)
        close_s[mode].append(time.perf_counter() - t0)

    def mcap_sink(mode: str) -> None:
        with McapSink(tmp / f"{mode}.mcap", start_ns=0, images=mode) as sink:  # type: ignore[arg-type]
            for r in records:
                sink.write(r)

    def entry(wall: float, file: Path) -> dict[str, Any]:
        return {
            "wall_s": round(wall, 3),
            "images_per_s": round(n_images / wall, 1),
            "clips_per_s": round(clips / wall, 2),
            "file_mb": round(file.stat().st_size / 1e6, 2),
            "file_mb_per_clip": round(file.stat().st_size / 1e6 / clips, 3),
        }

    runs: dict[str, Callable[[], Any]] = {"bare_rr_log": lambda: bare_loop(tmp / "bare.rrd", images)}
    for mode in IMAGE_MODES:
        runs[f"rerun_sink_{mode}"] = functools.partial(rerun_sink, mode)
        runs[f"mcap_sink_{mode}"] = functools.partial(mcap_sink, mode)
    walls: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(repeats):
        for key, fn in runs.items():
            walls[key].append(_timed(fn))
    files = {"bare_rr_log": tmp / "bare.rrd"}
    files |= {f"{kind}_sink_{m}": tmp / f"{m}.{ext}" for m in IMAGE_MODES for kind, ext in RUN_FILES}
    res: dict[str, Any] = {key: entry(min(walls[key]), files[key]) for key in runs}
    for mode in IMAGE_MODES:
        res[f"rerun_sink_{mode}"]["of_which_close_s"] = round(min(close_s[mode]), 3)
        res[f"rerun_sink_{mode}"]["rrd_verify"] = verify_rrd(tmp / f"{mode}.rrd")[1]
        res[f"rerun_sink_{mode}"]["viewer_decoded_mb_per_clip"] = round(
            sum(decoded_bytes(x, mode) for x in images) / 1e6 / clips, 3
        )
        pairs = zip(walls["bare_rr_log"], walls[f"rerun_sink_{mode}"], strict=True)
        res[f"rerun_sink_{mode}"]["ratio_per_repeat"] = [round(b / s, 2) for b, s in pairs]
    return res


RUN_FILES = (("rerun", "rrd"), ("mcap", "mcap"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=None, help="VRS dataset folder (with --checkpoint)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="checkpoint folder (with --data)")
    ap.add_argument("--from-mcap", type=Path, default=None, help="read the records from a session archive")
    ap.add_argument("--clips", type=int, default=108, help="how many clips are logged")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each sink (the best is kept)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the JSON is written")
    args = ap.parse_args()

    if args.from_mcap:
        records, source = archived_records(args.from_mcap, args.clips)
    elif args.data and args.checkpoint:
        records, source = real_records(args.data, args.checkpoint, args.clips)
    else:
        records = [synthetic_record(i) for i in range(args.clips)]
        source = f"{args.clips} synthetic records (tests/synthetic_records.py): no data/checkpoint given"
    images = [images_of(r) for r in records]
    n_images = sum(len(x) for x in images)
    reference = speed_reference()
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench-logging-"))
    try:
        res = time_sinks(records, images, args.repeats, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    bare = res["bare_rr_log"]["wall_s"]
    out = {
        "source": source,
        "clips": len(records),
        "images": n_images,
        "images_per_clip": round(n_images / len(records), 1),
        "image_size": list(records[0].frames.shape[1:3]),
        "what": "rerun_sink_MODE: every entity (images via send_columns, particles, trajectories, scalars, "
        "text, properties) into per-clip recordings, merged into one .rrd (the merge runs beside the "
        "logging, close waits for its tail); mcap_sink_MODE: Foxglove protobuf images/annotations/logs + "
        "JSON channels, zstd chunks; bare_rr_log: one rr.log per raw image (the same images, error maps "
        "precomputed), nothing else. MODE: raw (rr.Image / RawImage), jpeg (quality 90: rr.EncodedImage "
        "/ CompressedImage), h264 (rr.VideoStream / CompressedVideo, libx264 no B-frames); float maps "
        "float32 in raw, uint8 otherwise",
        **res,
        "decoded_size_note": DECODED_NOTE,
        "ratio_rerun_sink_to_bare": round(bare / res["rerun_sink_raw"]["wall_s"], 2),
        "ratio_note": "images/s of the Rerun sink (raw, the default) over those of the bare loop; target 0.8",
        "ratio_per_mode": {m: round(bare / res[f"rerun_sink_{m}"]["wall_s"], 2) for m in IMAGE_MODES},
        "ratio_mcap_sink_to_bare": round(bare / res["mcap_sink_raw"]["wall_s"], 2),
        "statistic": f"min wall seconds over {args.repeats} interleaved repeats (records already in memory); "
        "ratio_per_repeat: each repeat's bare wall over that repeat's sink wall",
        "speed_reference": reference,
        "machine": {
            "cpus": os.cpu_count(),
            "load_avg_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
            "python": platform.python_version(),
            "rerun_sdk": rr.__version__,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
