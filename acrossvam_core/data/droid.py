"""Import DROID-style episodes into AcrossVAM clip folders.

Source layout (as in DROID's ``droid_subset`` example)::

    SRC/videos/{split}/{episode}/{view}.mp4
    SRC/annotation/{split}/{episode}.json   # texts, states (T, 7), optional joints (T, 8)

Each episode becomes non-overlapping 9-frame windows: centre-cropped to a square, resized to 128²,
sampled at the stride whose time step is closest to SimVRS's 0.15 s. There are no part masks: every
clip carries the explicit "no masks" flag. The instruction is kept verbatim; an empty one stays empty
and is flagged ``empty_instruction``, never invented.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from acrossvam_core.data.format import (
    SPLITS,
    ClipRecord,
    DataError,
    check_text,
    check_type,
    read_json,
)
from acrossvam_core.data.importing import (
    ImportReport,
    StagedImport,
    instruction_flags,
    matching_stride,
    square_resize,
    window_indices,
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


def episode_clips(
    ep: DroidEpisode, *, view: int, split: str | None, max_windows: int | None
) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """Cut one episode into 9-frame windows with their records."""
    ann = read_annotation(ep.annotation)
    frames, fps = read_video(ep.video)
    states, joints = ann["states"], ann["joints"]
    counts = {"video frames": len(frames), "state rows": len(states)}
    if joints is not None:
        counts["joint rows"] = len(joints)
    if len(set(counts.values())) > 1:
        got = ", ".join(f"{v} {k}" for k, v in counts.items())
        raise DataError(f"{ep.annotation}: episode {ep.split}/{ep.episode} has {got}; they must match")
    windows = window_indices(len(frames), fps, str(ep.video), max_windows)
    stride = matching_stride(fps)
    frames = square_resize(frames)
    instruction = ann["texts"][0] if ann["texts"] else ""
    flags = instruction_flags(instruction)
    out_split = split or (ep.split if ep.split in SPLITS else "test")
    clips = []
    for w, idx in enumerate(windows):
        arrays: dict[str, np.ndarray] = {
            "frames": np.ascontiguousarray(frames[idx]),
            "ee": states[idx, None, :3].copy(),
            # DROID's gripper position is 0 open .. 1 closed; the clip format's field is the opening.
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
    src = Path(src)
    episodes = find_episodes(src, view)
    with StagedImport(out) as stage:
        for ep in tqdm(episodes, desc="import-droid", unit="episode", disable=not progress):
            for rec, arrays in episode_clips(ep, view=view, split=split, max_windows=max_windows):
                stage.add(rec, arrays, f"{ep.split}/{ep.episode}")
        info = {"name": stage.out.name, "created_by": "acrossvam data import-droid", "source": str(src)}
        stage.commit({**info, "view": view, "attribution": DROID_CITATION})
    return stage.report(len(episodes))


def read_annotation(path: Path) -> dict[str, Any]:
    """An episode annotation, checked: ``texts`` a list of strings, ``states`` rows of 7 numbers and
    optional ``joints`` rows (as float32 arrays); every failure is one DataError line naming ``path``."""
    ann = read_json(path)
    if "states" not in ann:
        raise DataError(f"{path}: annotation lacks 'states'")
    texts = ann.get("texts") or []
    check_type(texts, (list,), "texts", str(path))
    for text in texts:
        check_type(text, (str,), "texts", str(path))
        check_text(text, "texts", str(path))
    states = _rows(ann["states"], path, "states")
    if not len(states) or states.shape[1] != 7:
        raise DataError(f"{path}: 'states' must be a list of 7-number rows")
    joints = _rows(ann["joints"], path, "joints") if ann.get("joints") else None
    return {**ann, "texts": texts, "states": states, "joints": joints}


def _rows(value: Any, path: Path, name: str) -> np.ndarray:
    """A JSON list of equal-length number rows as float32 (N, D); DataError otherwise."""
    ok = isinstance(value, list) and all(
        isinstance(r, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in r)
        for r in value
    )
    try:
        arr = np.asarray(value, np.float32) if ok else None
    except ValueError:
        arr = None
    if arr is None or arr.ndim != 2:
        raise DataError(f"{path}: {name!r} must be a list of equal-length rows of numbers")
    if not np.isfinite(arr).all():
        raise DataError(f"{path}: {name!r} has non-finite values (NaN or inf)")
    return arr


def _num(stem: str) -> tuple[int, str]:
    return (int(stem), "") if stem.isdigit() else (1 << 30, stem)
