"""Plain robot videos as clips, and the PyAV decoder the LeRobot import seeks with.

Source layout for :func:`import_videos`::

    SRC/NAME.mp4        # one episode per file, any frame rate and size
    SRC/NAME.txt        # its instruction (UTF-8; surrounding whitespace stripped)

or, instead of the ``.txt`` files, one JSON object mapping each video's file name (``"NAME.mp4"``) to
its instruction. Every video must have an instruction entry (an empty string is kept and flagged
``empty_instruction``); ``.txt`` files are ignored when a mapping is given.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import av
import numpy as np
from tqdm import tqdm

from acrossvam_core.cluster import ordered_map
from acrossvam_core.data.droid import read_video
from acrossvam_core.data.format import ClipRecord, DataError, check_text, read_json, read_text
from acrossvam_core.data.importing import (
    ImportReport,
    StagedImport,
    check_fit,
    clip_name,
    fit_frames,
    fit_provenance,
    instruction_flags,
    matching_stride,
    warn_uneven_rate,
    window_indices,
)


def read_video_frames(path: Path, times: np.ndarray, slack: float) -> np.ndarray:
    """For each of ``times`` (seconds, ascending), the frame of ``path`` nearest it and at most ``slack``
    away, as RGB uint8 (N, H, W, 3). Seeks to the key frame before the first time and decodes only up
    to the last; only the frames kept are converted, so memory follows ``len(times)``."""
    if not path.is_file():
        raise DataError(f"{path}: missing video shard")
    want = np.asarray(times, np.float64)
    best: list[np.ndarray | None] = [None] * len(want)
    off = np.full(len(want), np.inf)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base or 0) or 1.0
            container.seek(max(0, int((want[0] - slack) / tb)), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = frame.time
                if t is None:
                    continue
                if t > want[-1] + slack:
                    break
                close = np.flatnonzero((np.abs(want - t) <= slack) & (np.abs(want - t) < off))
                if len(close):
                    rgb = frame.to_ndarray(format="rgb24")
                    for k in close:
                        best[k], off[k] = rgb, abs(want[k] - t)
    except (av.FFmpegError, IndexError) as err:
        raise DataError(f"{path}: cannot decode video ({getattr(err, 'strerror', None) or err})") from None
    if not np.isfinite(off).all():
        first = want[~np.isfinite(off)][0]
        raise DataError(f"{path}: no video frame within {slack:.3f} s of {first:.3f} s")
    return np.stack([b for b in best if b is not None])


def find_videos(src: Path, instructions: Path | None) -> list[tuple[Path, str]]:
    """Every ``*.mp4`` directly in ``src`` (sorted by name) with its instruction."""
    if not src.is_dir():
        raise DataError(f"{src}: not a folder of videos")
    videos = sorted(src.glob("*.mp4"))
    if not videos:
        raise DataError(f"{src}: no .mp4 files")
    mapping = read_json(instructions) if instructions is not None else None
    out = []
    for video in videos:
        if mapping is not None:
            if video.name not in mapping:
                raise DataError(f"{instructions}: no instruction for {video.name!r}")
            text, where = mapping[video.name], str(instructions)
            if not isinstance(text, str):
                raise DataError(f"{where}: instruction for {video.name!r} must be a string")
        else:
            txt = video.with_suffix(".txt")
            if not txt.is_file():
                raise DataError(f"{txt}: missing instruction for {video.name}")
            text, where = read_text(txt), str(txt)
        check_text(text, "instruction", where)
        out.append((video, text.strip()))
    return out


def video_clips(
    video: Path,
    instruction: str,
    *,
    split: str,
    robot: str,
    max_windows: int | None,
    fit: str = "letterbox",
) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """Cut one video into 9-frame windows (no masks, no states), fitted into 128² by ``fit``."""
    frames, fps = read_video(video)
    step = warn_uneven_rate(fps, str(video))
    windows = window_indices(len(frames), fps, str(video), max_windows)
    fitted = fit_provenance(frames.shape, fit)
    frames = fit_frames(frames, fit)
    clips = []
    for w, idx in enumerate(windows):
        rec = ClipRecord(
            clip_id=clip_name(video.stem, f"w{w:02d}"),
            split=split,
            robot=robot,
            instruction=instruction,
            protocol="standard",
            group=None,
            fps=fps,
            frame_stride=matching_stride(fps),
            source="video",
            has_masks=False,
            flags=instruction_flags(instruction),
            provenance={"video": video.name, **fitted, "source_frames": [int(i) for i in idx]},
            extra={"frame_step_s": round(step, 6)},
        )
        clips.append((rec, {"frames": np.ascontiguousarray(frames[idx])}))
    return clips


def _cut_video(job: tuple[Path, str], **options: Any) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """:func:`video_clips` of one (video, instruction) pair (a Ray task with ``ray``)."""
    return video_clips(*job, **options)


def import_videos(
    src: str | Path,
    out: str | Path,
    *,
    instructions: str | Path | None = None,
    split: str = "test",
    robot: str = "unknown",
    max_windows: int | None = None,
    fit: str = "letterbox",
    replace: bool = False,
    progress: bool = True,
    ray: str = "off",
) -> ImportReport:
    """Import every video of ``src`` into the dataset folder ``out`` (created or extended, atomically;
    an existing clip id is an error unless ``replace``); ``ray`` decodes the videos as Ray tasks (the
    clips are written here, in order, with the same bytes)."""
    src = Path(src)
    check_fit(fit)
    videos = find_videos(src, Path(instructions) if instructions is not None else None)
    cut = functools.partial(_cut_video, split=split, robot=robot, max_windows=max_windows, fit=fit)
    with StagedImport(out, replace=replace) as stage:
        bar = tqdm(videos, desc="import-video", unit="video", disable=not progress)
        for (video, _), clips in zip(bar, ordered_map(cut, videos, ray=ray), strict=True):
            for rec, arrays in clips:
                stage.add(rec, arrays, video.name)
        info = {"name": stage.out.name, "created_by": "acrossvam data import-video", "source": str(src)}
        stage.commit({**info, "fit": fit})
    return stage.report(len(videos))
