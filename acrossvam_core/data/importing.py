"""What every importer (DROID, LeRobot, plain videos) shares: the square resize, the window grid, clip
names and the atomic staged write of a dataset folder."""

from __future__ import annotations

import logging
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from acrossvam_core.data.format import (
    FRAME_DT,
    IMAGE_SIZE,
    WINDOW,
    ClipRecord,
    DataError,
    check_name,
    write_clip,
    write_manifest,
)

log = logging.getLogger("acrossvam")


@dataclass
class ImportReport:
    """What an import wrote: source episodes (or videos), clips, and those with an empty instruction."""

    episodes: int
    clips: int
    empty_instructions: list[str] = field(default_factory=list)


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


def warn_uneven_rate(fps: float, where: str) -> None:
    """Log a warning when no whole stride at ``fps`` gives the clip format's 0.15 s step."""
    stride = matching_stride(fps)
    if abs(stride - fps * FRAME_DT) > 1e-6:
        log.warning(
            f"{where}: {fps:g} fps has no whole stride for {FRAME_DT:g} s; using stride {stride} "
            f"({stride / fps:.3f} s between window frames)"
        )


def window_indices(n: int, fps: float, where: str, max_windows: int | None = None) -> list[np.ndarray]:
    """Source frame indices of the non-overlapping 9-frame windows of an ``n``-frame episode at the
    stride :func:`matching_stride` picks; DataError (naming ``where``) if not even one window fits."""
    stride = matching_stride(fps)
    span = (WINDOW - 1) * stride + 1
    if n < span:
        raise DataError(f"{where}: {n} frames, a {WINDOW}-frame window at stride {stride} needs {span}")
    starts = list(range(0, n - span + 1, span))[:max_windows]
    return [np.arange(s, s + span, stride) for s in starts]


def clip_name(*parts: object) -> str:
    """A clip id from ``parts`` joined by ``-``, characters outside ``[A-Za-z0-9._-]`` replaced by
    ``_``, and checked as one file name."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", "-".join(str(p) for p in parts))
    return check_name(name, "clip name")


def instruction_flags(instruction: str) -> tuple[str, ...]:
    """The flags of a mask-free imported clip: ``no_masks``, and ``empty_instruction`` where it is."""
    return ("no_masks",) + (("empty_instruction",) if not instruction.strip() else ())


class StagedImport:
    """A dataset folder built beside ``out`` and renamed into place only by :meth:`commit`.

    An existing ``out`` is extended: the stage starts as a hard-linked copy of it, so a failure at
    any point leaves ``out`` exactly as it was and no staging folder behind. Use as a context manager.
    """

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise DataError(f"{self.out}: exists and is not a dataset folder")
        self.stage = self.out.parent / f".{self.out.name}.import-{uuid.uuid4().hex[:8]}"
        self.clips = 0
        self.empty: list[str] = []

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
        write_clip(self.stage, rec, arrays)
        self.clips += 1
        if "empty_instruction" in rec.flags and source not in self.empty:
            self.empty.append(source)

    def commit(self, info: dict[str, Any]) -> None:
        """Write the manifest and ``dataset.json`` (``info``) and move the stage to ``out``."""
        write_manifest(self.stage, info)
        _replace_folder(self.stage, self.out)

    def report(self, episodes: int) -> ImportReport:
        return ImportReport(episodes=episodes, clips=self.clips, empty_instructions=list(self.empty))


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
