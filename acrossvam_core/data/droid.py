"""Import DROID-style episodes into the VRS format.

Source layout (as in DROID's ``droid_subset`` example)::

    SRC/videos/{split}/{episode}/{view}.mp4
    SRC/annotation/{split}/{episode}.json   # texts, states (T, 7), optional joints (T, 8)

Each episode becomes non-overlapping 9-frame windows: centre-cropped to a square, resized to 128²,
sampled at the stride whose time step is closest to SimVRS's 0.15 s. There are no part masks: every
clip carries the explicit "no masks" flag. The instruction is kept verbatim; an empty one stays empty
and is flagged ``empty_instruction``, never invented.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from acrossvam_core.data.format import (
    FRAME_DT,
    IMAGE_SIZE,
    SPLITS,
    WINDOW,
    ClipRecord,
    DataError,
    write_clip,
    write_manifest,
)

DROID_CITATION = (
    "DROID: A Large-Scale In-the-Wild Robot Manipulation Dataset (Khazatsky et al., RSS 2024), CC-BY-4.0"
)


@dataclass(frozen=True)
class DroidEpisode:
    split: str
    episode: str
    annotation: Path
    video: Path


def find_episodes(src: Path, view: int) -> list[DroidEpisode]:
    """Every episode under ``src/annotation/*/*.json`` with its ``view`` video."""
    ann_root = src / "annotation"
    if not ann_root.is_dir():
        raise DataError(f"{ann_root}: missing (expected DROID-style annotation/{{split}}/{{episode}}.json)")
    episodes = []
    for ann in sorted(ann_root.glob("*/*.json"), key=lambda p: (p.parent.name, _num(p.stem))):
        video = src / "videos" / ann.parent.name / ann.stem / f"{view}.mp4"
        episodes.append(DroidEpisode(ann.parent.name, ann.stem, ann, video))
    if not episodes:
        raise DataError(f"{ann_root}: no episode annotations found")
    return episodes


def read_video(path: Path, fps_hint: float | None = None) -> tuple[np.ndarray, float]:
    """Decode every frame of an mp4 as RGB uint8 (N, H, W, 3); returns frames and fps."""
    if not path.is_file():
        raise DataError(f"{path}: missing video")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DataError(f"{path}: cannot open video (corrupt or unsupported)")
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or (fps_hint or 0.0)
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    if not frames:
        raise DataError(f"{path}: no decodable frames (corrupt or truncated video)")
    if fps <= 0:
        raise DataError(f"{path}: unknown frame rate")
    return np.stack(frames), fps


def square_resize(frames: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Centre-crop (N, H, W, 3) to a square and resize to ``size``² with area interpolation."""
    _, h, w, _ = frames.shape
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = frames[:, y0 : y0 + side, x0 : x0 + side]
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in crop])


def matching_stride(fps: float, dt: float = FRAME_DT) -> int:
    """The frame stride whose time step is closest to ``dt`` seconds (at least 1)."""
    return max(1, round(fps * dt))


def episode_clips(
    ep: DroidEpisode, *, view: int, split: str | None, max_windows: int | None
) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """Cut one episode into 9-frame windows with their records."""
    ann = read_annotation(ep.annotation)
    frames, fps = read_video(ep.video)
    states = np.asarray(ann["states"], np.float32)
    joints = np.asarray(ann["joints"], np.float32) if ann.get("joints") else None
    n = min(len(frames), len(states), len(joints) if joints is not None else len(states))
    stride = matching_stride(fps)
    span = (WINDOW - 1) * stride + 1
    if n < span:
        raise DataError(f"{ep.video}: {n} frames, a {WINDOW}-frame window at stride {stride} needs {span}")
    frames = square_resize(frames[:n])
    texts = ann.get("texts") or [""]
    instruction = str(texts[0]) if texts else ""
    flags = ("no_masks",) + (("empty_instruction",) if not instruction.strip() else ())
    out_split = split or (ep.split if ep.split in SPLITS else "test")
    starts = list(range(0, n - span + 1, span))[:max_windows]
    clips = []
    for w, s in enumerate(starts):
        idx = np.arange(s, s + span, stride)
        arrays: dict[str, np.ndarray] = {
            "frames": np.ascontiguousarray(frames[idx]),
            "ee": states[idx, None, :3].copy(),
            # DROID's gripper position is 0 open .. 1 closed; the VRS field is the opening.
            "gripper": (1.0 - states[idx, 6:7]).astype(np.float32),
        }
        if joints is not None:
            arrays["joints"] = joints[idx].copy()
        rec = ClipRecord(
            clip_id=f"droid-{ep.split}-{ep.episode}-w{w:02d}",
            split=out_split,
            robot="franka",
            instruction=instruction,
            protocol="standard",
            group=None,
            fps=fps,
            frame_stride=stride,
            source="droid",
            has_masks=False,
            has_depth=False,
            has_states=True,
            has_joints=joints is not None,
            flags=flags,
            provenance={
                "dataset": "DROID",
                "citation": DROID_CITATION,
                "licence": "CC-BY-4.0",
                "episode_id": ann.get("episode_id", ep.episode),
                "source_split": ep.split,
                "view": view,
                "source_frames": [int(i) for i in idx],
                "success": ann.get("success"),
                "video": str(Path("videos") / ep.split / ep.episode / f"{view}.mp4"),
            },
            extra={"states_fields": ["x", "y", "z", "roll", "pitch", "yaw", "gripper_closed"]},
        )
        clips.append((rec, arrays))
    return clips


@dataclass
class ImportReport:
    episodes: int
    clips: int
    empty_instructions: list[str]


def import_droid(
    src: str | Path,
    out: str | Path,
    *,
    view: int = 0,
    split: str | None = None,
    max_windows: int | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import every episode of ``src`` into the dataset folder ``out`` (created or extended)."""
    src, out = Path(src), Path(out)
    episodes = find_episodes(src, view)
    n_clips, empty = 0, []
    for ep in tqdm(episodes, desc="import-droid", unit="episode", disable=not progress):
        clips = episode_clips(ep, view=view, split=split, max_windows=max_windows)
        for rec, arrays in clips:
            write_clip(out, rec, arrays)
            if "empty_instruction" in rec.flags and f"{ep.split}/{ep.episode}" not in empty:
                empty.append(f"{ep.split}/{ep.episode}")
        n_clips += len(clips)
    write_manifest(
        out,
        {
            "name": out.name,
            "created_by": "acrossvam data import-droid",
            "source": str(src),
            "view": view,
            "attribution": DROID_CITATION,
        },
    )
    return ImportReport(episodes=len(episodes), clips=n_clips, empty_instructions=empty)


def read_annotation(path: Path) -> dict[str, Any]:
    """An episode annotation, checked: valid JSON with ``states`` rows of 7 numbers."""
    try:
        ann = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg})") from None
    if not isinstance(ann, dict) or "states" not in ann:
        raise DataError(f"{path}: annotation lacks 'states'")
    states = ann["states"]
    if not states or any(len(s) != 7 for s in states):
        raise DataError(f"{path}: 'states' must be a list of 7-number rows")
    return ann


def _num(stem: str) -> tuple[int, str]:
    return (int(stem), "") if stem.isdigit() else (1 << 30, stem)
