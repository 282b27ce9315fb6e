"""What every importer (DROID, LeRobot, plain videos) shares: fitting frames into the 128² square,
the window grid and its time step, clip names, the camera kind and the atomic staged write of a
dataset folder.

Fitting: ``letterbox`` (the default) scales the whole frame to fit 128² and pads the rest with black,
so nothing of the scene is cut (a 320×192 DROID frame becomes a 128×77 band); ``crop`` centre-crops
a square first (fills the image, drops the sides: 40% of a 320×192 frame's width).

Time step: windows are sampled at the whole stride whose step is nearest the clip format's 0.15 s
(the step every SimVRS checkpoint was trained at); frames are never interpolated in time. Where that
step differs (5 fps: stride 1, 0.20 s), the import says so once and every record keeps its
``extra.frame_step_s``.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from acrossvam_core.data.format import (
    CLIPS_DIR,
    DATASET_JSON,
    FRAME_DT,
    IMAGE_SIZE,
    WINDOW,
    ClipRecord,
    DataError,
    check_name,
    read_json,
    write_clip,
    write_manifest,
)

log = logging.getLogger("acrossvam")

FITS = ("letterbox", "crop")
WRIST = "wrist"  # provenance["camera"] of a camera carried by the robot (it moves with the gripper)
WRIST_FLAG = "wrist_camera"  # the record flag of such a clip
STEP_TOLERANCE = 1e-3  # seconds: a frame step this close to FRAME_DT counts as the same


@dataclass
class ImportReport:
    """What an import wrote: source episodes (or videos), clips, and those with an empty instruction."""

    episodes: int
    clips: int
    empty_instructions: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # one line each: views, cameras, fit, frame step


def square_resize(frames: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Centre-crop (N, H, W, 3) to a square and resize to ``size``² with area interpolation."""
    import cv2  # here, not at the top: the CLI reads FITS from this module before any import runs

    _, h, w, _ = frames.shape
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = frames[:, y0 : y0 + side, x0 : x0 + side]
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in crop])


def letterbox_box(h: int, w: int, size: int = IMAGE_SIZE) -> tuple[int, int, int, int]:
    """Where an ``h``×``w`` frame lands in the ``size``² letterbox: ``(x0, y0, x1, y1)`` pixels
    (the long side fills ``size``, the short one is scaled alike and centred)."""
    scale = size / max(h, w)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    x0, y0 = (size - nw) // 2, (size - nh) // 2
    return x0, y0, x0 + nw, y0 + nh


def letterbox_resize(frames: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Scale (N, H, W, 3) to fit ``size``² (area interpolation) and pad with black: the whole frame
    is kept, at the cost of the padded bands."""
    import cv2

    n, h, w, c = frames.shape
    x0, y0, x1, y1 = letterbox_box(h, w, size)
    out = np.zeros((n, size, size, c), dtype=frames.dtype)
    for i, f in enumerate(frames):
        out[i, y0:y1, x0:x1] = cv2.resize(f, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    return out


def fit_frames(frames: np.ndarray, fit: str = "letterbox", size: int = IMAGE_SIZE) -> np.ndarray:
    """(N, H, W, 3) → (N, ``size``, ``size``, 3) by ``fit``: ``letterbox`` (pad) or ``crop``."""
    check_fit(fit)
    return letterbox_resize(frames, size) if fit == "letterbox" else square_resize(frames, size)


def fit_provenance(shape: tuple[int, ...], fit: str, size: int = IMAGE_SIZE) -> dict[str, Any]:
    """What a record keeps of the fit: its name, the source frame size and, for a letterbox, the
    image box ``[x0, y0, x1, y1]`` that holds the picture (the rest is padding)."""
    h, w = int(shape[1]), int(shape[2])
    out: dict[str, Any] = {"fit": fit, "source_size": [w, h]}
    if fit == "letterbox":
        out["content_box"] = list(letterbox_box(h, w, size))
    return out


def check_fit(fit: str) -> str:
    """``fit`` if it is one of :data:`FITS`; else DataError."""
    if fit not in FITS:
        raise DataError(f"fit must be one of {', '.join(FITS)}, got {fit!r}")
    return fit


def matching_stride(fps: float, dt: float = FRAME_DT) -> int:
    """The frame stride whose time step is closest to ``dt`` seconds (at least 1)."""
    return max(1, round(fps * dt))


def frame_step(fps: float) -> float:
    """Seconds between two window frames at ``fps`` with the stride :func:`matching_stride` picks."""
    return matching_stride(fps) / fps


def warn_uneven_rate(fps: float, where: str) -> float:
    """Log a warning when no whole stride at ``fps`` gives the clip format's 0.15 s step (the step
    the SimVRS checkpoints were trained at); returns the step used, in seconds. Nothing is resampled
    in time: a longer step means more motion per step than the dynamics saw in training."""
    stride, step = matching_stride(fps), frame_step(fps)
    if abs(step - FRAME_DT) > STEP_TOLERANCE:
        log.warning(
            f"{where}: {fps:g} fps has no whole stride for {FRAME_DT:g} s; using stride {stride} "
            f"({step:.3f} s between window frames, {step / FRAME_DT:.2f}x the {FRAME_DT:g} s step the "
            "SimVRS checkpoints were trained at; frames are not resampled in time)"
        )
    return step


def window_indices(
    n: int, fps: float, where: str, max_windows: int | None = None, hop: int | None = None
) -> list[np.ndarray]:
    """Source frame indices of the 9-frame windows of an ``n``-frame episode at the stride
    :func:`matching_stride` picks, one starting every ``hop`` window steps (default: 9, windows that
    do not overlap; fewer make overlapping training windows); DataError (naming ``where``) if not
    even one window fits."""
    stride = matching_stride(fps)
    span = (WINDOW - 1) * stride + 1
    if hop is not None and not 1 <= hop <= WINDOW:
        raise DataError(f"the window hop must be 1..{WINDOW} steps, got {hop}")
    if n < span:
        raise DataError(f"{where}: {n} frames, a {WINDOW}-frame window at stride {stride} needs {span}")
    starts = list(range(0, n - span + 1, span if hop is None else hop * stride))[:max_windows]
    return [np.arange(s, s + span, stride) for s in starts]


def clip_name(*parts: object) -> str:
    """A clip id from ``parts`` joined by ``-``, characters outside ``[A-Za-z0-9._-]`` replaced by
    ``_``, and checked as one file name."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", "-".join(str(p) for p in parts))
    return check_name(name, "clip name")


def instruction_flags(instruction: str, *, wrist: bool = False) -> tuple[str, ...]:
    """The flags of a mask-free imported clip: ``no_masks``, ``empty_instruction`` where it is, and
    ``wrist_camera`` for a camera that moves with the robot."""
    empty = ("empty_instruction",) if not instruction.strip() else ()
    return ("no_masks", *empty, *((WRIST_FLAG,) if wrist else ()))


def camera_kind(provenance: dict[str, Any], flags: Iterable[str] = ()) -> str:
    """``wrist`` for a clip from a camera on the robot (flag ``wrist_camera`` or provenance
    ``camera: wrist``), else ``static``: figures that assume a still camera (persistence, image
    speed of the gripper) keep the two apart."""
    return WRIST if provenance.get("camera") == WRIST or WRIST_FLAG in flags else "static"


class StagedImport:
    """A dataset folder built beside ``out`` and renamed into place only by :meth:`commit`.

    An existing ``out`` is extended: the stage starts as a hard-linked copy of it, so a failure at
    any point leaves ``out`` exactly as it was and no staging folder behind. A clip id that is
    already in ``out`` (or written twice by one import) is a DataError unless ``replace`` is set:
    nothing is overwritten silently. Use as a context manager.
    """

    def __init__(self, out: str | Path, *, replace: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise DataError(f"{self.out}: exists and is not a dataset folder")
        self.stage = self.out.parent / f".{self.out.name}.import-{uuid.uuid4().hex[:8]}"
        self.replace = replace
        self.clips = 0
        self.empty: list[str] = []
        self._written: set[str] = set()

    def __enter__(self) -> StagedImport:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        if self.out.is_dir():
            shutil.copytree(self.out, self.stage, symlinks=True, copy_function=_link_or_copy)
        else:
            self.stage.mkdir()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)

    def add(self, rec: ClipRecord, arrays: dict[str, np.ndarray], source: str) -> None:
        """Write one clip into the stage; ``source`` names its episode in the empty-instruction list."""
        if rec.clip_id in self._written:
            raise DataError(f"{source}: clip id {rec.clip_id!r} written twice by one import")
        if not self.replace and (self.stage / CLIPS_DIR / rec.clip_id).exists():
            raise DataError(
                f"{self.out}: already holds clip {rec.clip_id!r} (from {source}); import into another "
                "folder, or pass --replace to overwrite it"
            )
        write_clip(self.stage, rec, arrays)
        self._written.add(rec.clip_id)
        self.clips += 1
        if "empty_instruction" in rec.flags and source not in self.empty:
            self.empty.append(source)

    def commit(self, info: dict[str, Any]) -> None:
        """Write the manifest and ``dataset.json`` (``info``, with ``imports``: every import into
        this folder, earlier ones first) and move the stage to ``out``."""
        earlier = _earlier_imports(self.stage / DATASET_JSON)
        entry = {k: v for k, v in info.items() if k != "name"} | {"clips": self.clips}
        write_manifest(self.stage, {**info, "imports": [*earlier, entry]})
        _replace_folder(self.stage, self.out)

    def report(self, episodes: int) -> ImportReport:
        return ImportReport(episodes=episodes, clips=self.clips, empty_instructions=list(self.empty))


def _earlier_imports(path: Path) -> list[Any]:
    """The ``imports`` list of an existing ``dataset.json``; for a folder written before that list
    existed, its one import's fields (what it was created by, from where)."""
    if not path.is_file():
        return []
    old = read_json(path)
    if isinstance(old.get("imports"), list):
        return list(old["imports"])
    skip = ("format", "version", "name", "num_clips")
    return [{k: v for k, v in old.items() if k not in skip}]


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _replace_folder(new: Path, out: Path) -> None:
    """Move the finished folder ``new`` to ``out``; an existing ``out`` is set aside until then."""
    if not out.exists():
        os.replace(new, out)
        return
    old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
    os.replace(out, old)
    try:
        os.replace(new, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)
