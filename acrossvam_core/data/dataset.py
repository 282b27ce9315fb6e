"""Reading AcrossVAM clip folders: :func:`open_dataset` returns a sized, indexable :class:`Dataset` of
:class:`Clip`.

The manifest is read and checked in full when the dataset is opened; a clip's arrays are loaded on
first access and checked (dtype, shape, part consistency) before they are returned, so a caller never
sees partial or inconsistent data: it gets the arrays or one :class:`DataError` line naming the file.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any, overload

import numpy as np

from acrossvam_core.data.format import (
    CLIPS_DIR,
    DATASET_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    INFO_TYPES,
    LEGACY_FORMAT_NAMES,
    MANIFEST,
    ClipRecord,
    DataError,
    check_array,
    check_inside,
    check_layout,
    check_masks,
    check_type,
    expected_shapes,
    read_json,
    read_text,
)

_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


class Clip:
    """One clip: manifest fields plus lazily loaded, validated arrays.

    ``frames`` uint8 (T, 128, 128, 3); ``masks`` bool (T, 3, 128, 128) in the order robot, arm, gripper,
    or None for a clip flagged "no masks"; ``depth`` float16 (T, 128, 128) or None; ``ee`` float32
    (T, E, 3), ``gripper`` float32 (T, E) and ``joints`` float32 (T, J) or None.
    """

    def __init__(self, record: ClipRecord, folder: Path, root: Path | None = None) -> None:
        self.record = record
        self.folder = folder
        self.root = root if root is not None else folder.parent.parent

    # Manifest fields -------------------------------------------------------------------------
    @property
    def clip_id(self) -> str:
        return self.record.clip_id

    @property
    def split(self) -> str:
        return self.record.split

    @property
    def robot(self) -> str:
        return self.record.robot

    @property
    def instruction(self) -> str:
        return self.record.instruction

    @property
    def protocol(self) -> str:
        return self.record.protocol

    @property
    def group(self) -> str | None:
        return self.record.group

    @property
    def has_masks(self) -> bool:
        return self.record.has_masks

    @property
    def fps(self) -> float:
        """Window frame rate in Hz (source fps divided by the frame stride)."""
        return self.record.fps / self.record.frame_stride

    # Arrays ------------------------------------------------------------------------------------
    @cached_property
    def frames(self) -> np.ndarray:
        return self._load("frames")

    @cached_property
    def masks(self) -> np.ndarray | None:
        if not self.record.has_masks:
            return None
        masks = self._load("masks")
        check_masks(masks, str(self.folder / "masks.npy"))
        return masks

    @cached_property
    def depth(self) -> np.ndarray | None:
        return self._load("depth") if self.record.has_depth else None

    @cached_property
    def ee(self) -> np.ndarray | None:
        return self._load("ee") if self.record.has_states else None

    @cached_property
    def gripper(self) -> np.ndarray | None:
        return self._load("gripper") if self.record.has_states else None

    @cached_property
    def joints(self) -> np.ndarray | None:
        return self._load("joints") if self.record.has_joints else None

    @cached_property
    def object_masks(self) -> np.ndarray | None:
        """(T, H, W) uint8 object ids (0 none, i + 1 object i), where the source rendered them."""
        return self._load("object_masks") if self.record.has_objects else None

    @cached_property
    def objects(self) -> np.ndarray | None:
        """(T, N, 3) float32 world positions of the clip's N objects."""
        return self._load("objects") if self.record.has_objects else None

    def load_all(self) -> None:
        """Load and check every array the record declares (what ``validate`` does)."""
        for name in expected_shapes(self.record):
            getattr(self, name)

    def _load(self, name: str) -> np.ndarray:
        path = check_inside(self.folder / f"{name}.npy", self.root)
        shape, dtype = expected_shapes(self.record)[name]
        try:
            _check_header(path, name, shape, dtype)
            arr = np.load(path, allow_pickle=False)
        except DataError:
            raise
        except FileNotFoundError:
            raise DataError(f"{path}: missing array file") from None
        except (ValueError, OSError, EOFError) as err:
            raise DataError(f"{path}: unreadable or truncated array ({err})") from None
        check_array(name, arr, shape, dtype, str(path))
        return arr

    def content_digest(self, names: tuple[str, ...] = ("frames", "masks", "depth")) -> str:
        """sha256 (hex) over the bytes of the clip's array files among ``names`` that the record
        declares, each prefixed by its name: changes whenever one of those files changes."""
        h = hashlib.sha256()
        for name in (n for n in names if n in expected_shapes(self.record)):
            path = check_inside(self.folder / f"{name}.npy", self.root)
            h.update(f"{name}\0".encode())
            with path.open("rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
        return h.hexdigest()

    def __repr__(self) -> str:
        return (
            f"Clip({self.clip_id!r}, split={self.split!r}, robot={self.robot!r}, protocol={self.protocol!r})"
        )


class Dataset(Sequence[Clip]):
    """A sized, indexable collection of clips (by position or by clip id)."""

    def __init__(self, root: Path, clips: list[Clip], info: dict[str, Any]) -> None:
        self.root = root
        self._clips = clips
        self._by_id = {c.clip_id: c for c in clips}
        self.info = info

    def __len__(self) -> int:
        return len(self._clips)

    @overload
    def __getitem__(self, key: int | str) -> Clip: ...
    @overload
    def __getitem__(self, key: slice) -> Dataset: ...
    def __getitem__(self, key: int | str | slice) -> Clip | Dataset:
        if isinstance(key, str):
            try:
                return self._by_id[key]
            except KeyError:
                raise KeyError(f"no clip {key!r} in {self.root}") from None
        if isinstance(key, slice):
            return Dataset(self.root, self._clips[key], self.info)
        return self._clips[key]

    def __iter__(self) -> Iterator[Clip]:
        return iter(self._clips)

    def __contains__(self, key: object) -> bool:
        return key in self._by_id if isinstance(key, str) else key in self._clips

    @property
    def clip_ids(self) -> list[str]:
        return [c.clip_id for c in self._clips]

    def split(self, name: str) -> Dataset:
        """The clips of one split (``train``, ``val`` or ``test``), in manifest order."""
        return self.filter(split=name)

    def filter(
        self, *, split: str | None = None, robot: str | None = None, protocol: str | None = None
    ) -> Dataset:
        keep = [
            c
            for c in self._clips
            if (split is None or c.split == split)
            and (robot is None or c.robot == robot)
            and (protocol is None or c.protocol == protocol)
        ]
        return Dataset(self.root, keep, self.info)

    @property
    def robots(self) -> list[str]:
        return sorted({c.robot for c in self._clips})

    def groups(self) -> dict[str, list[Clip]]:
        """Counterfactual groups: group id -> clips sharing the same context."""
        out: dict[str, list[Clip]] = {}
        for c in self._clips:
            if c.group is not None:
                out.setdefault(c.group, []).append(c)
        return out

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self)} clips)"


def _check_header(path: Path, name: str, shape: tuple[int | None, ...], dtype: np.dtype[Any]) -> None:
    """Check a ``.npy`` header's dtype and shape, and that the file holds that many bytes, before
    anything is allocated (a header may claim any shape)."""
    with path.open("rb") as f:
        version = np.lib.format.read_magic(f)
        if version not in _HEADER_READERS:
            raise ValueError(f"unsupported .npy format version {version}")
        got_shape, _, got_dtype = _HEADER_READERS[version](f)
        check_layout(name, got_shape, got_dtype, shape, dtype, str(path))
        need = math.prod(got_shape) * got_dtype.itemsize
        have = path.stat().st_size - f.tell()
    if have < need:
        raise ValueError(f"header says {need} bytes of data, the file holds {have}")


def open_dataset(path: str | Path) -> Dataset:
    """Open an AcrossVAM clip folder (format ``acrossvam-clips``, or its earlier id ``vrs``); raises
    :class:`DataError` (one line) on any format problem."""
    root = Path(path)
    if not root.is_dir():
        raise DataError(f"{root}: not a dataset folder")
    info_path, manifest = root / DATASET_JSON, root / MANIFEST
    info = read_json(info_path) if info_path.is_file() else {}
    for key, types in INFO_TYPES.items():
        if key in info:
            check_type(info[key], types, key, str(info_path))
    known = info.get("format") in (FORMAT_NAME, *LEGACY_FORMAT_NAMES)
    if info and (not known or info.get("version") != FORMAT_VERSION):
        raise DataError(
            f"{info_path}: format {info.get('format')!r} v{info.get('version')!r}, "
            f"expected {FORMAT_NAME!r} v{FORMAT_VERSION}"
        )
    if not manifest.is_file():
        raise DataError(f"{manifest}: missing manifest")
    clips: list[Clip] = []
    seen: set[str] = set()
    for lineno, line in enumerate(read_text(manifest).splitlines(), 1):
        if not line.strip():
            continue
        where = f"{manifest}:{lineno}"
        try:
            raw = json.loads(line)
        except json.JSONDecodeError as err:
            raise DataError(f"{where}: not valid JSON ({err.msg})") from None
        if not isinstance(raw, dict):
            raise DataError(f"{where}: a manifest line must be a JSON object")
        try:
            rec = ClipRecord.from_json(raw, where)
        except TypeError as err:
            raise DataError(f"{where}: bad manifest record ({err})") from None
        if rec.clip_id in seen:
            raise DataError(f"{where}: duplicate clip_id {rec.clip_id!r}")
        seen.add(rec.clip_id)
        folder = check_inside(root / CLIPS_DIR / rec.clip_id, root)
        for name in expected_shapes(rec):
            if not check_inside(folder / f"{name}.npy", root).is_file():
                raise DataError(f"{folder / (name + '.npy')}: missing array file")
        clips.append(Clip(rec, folder, root))
    return Dataset(root, clips, info)
