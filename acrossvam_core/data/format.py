"""AcrossVAM clip folders (format id ``acrossvam-clips``), version 1 (spec: ``docs/clip-format.md``).

A dataset is a folder::

    DATASET/
      dataset.json            # {"format": "acrossvam-clips", "version": 1, "name", "created_by", ...}
      manifest.jsonl          # one ClipRecord per line, sorted by clip_id
      clips/<clip_id>/        # one folder per clip, written atomically
        meta.json             # the clip's ClipRecord (the manifest is rebuilt from these)
        frames.npy            # uint8   (T, 128, 128, 3)
        masks.npy             # bool    (T, 3, 128, 128)  robot, arm, gripper   [absent: no masks]
        depth.npy             # float16 (T, 128, 128) metres                  [optional]
        ee.npy                # float32 (T, E, 3) end-effector positions, world frame, metres [has_states]
        gripper.npy           # float32 (T, E) gripper opening, 0 closed .. 1 open            [has_states]
        joints.npy            # float32 (T, J) joint positions                                [has_joints]
        object_masks.npy      # uint8   (T, 128, 128) object ids, 0 none, i+1 object i        [has_objects]
        objects.npy           # float32 (T, N, 3) object positions, world frame, metres       [has_objects]

This module owns the constants, the record type, the checks and the atomic writer; reading lives in
``dataset.py``. Every expected failure raises :class:`DataError` with one line naming the file.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from acrossvam_core.errors import DataError

FORMAT_NAME = "acrossvam-clips"
# Earlier ids of the same format, still read (never written): "vrs" clashed with Meta's VRS file format.
LEGACY_FORMAT_NAMES = ("vrs",)
FORMAT_VERSION = 1
IMAGE_SIZE = 128
NUM_PARTS = 3
PART_NAMES = ("robot", "arm", "gripper")
CONTEXT_FRAMES = 4
FUTURE_FRAMES = 5
WINDOW = CONTEXT_FRAMES + FUTURE_FRAMES
FRAME_STRIDE = 3
SIM_FPS = 20.0
FRAME_DT = FRAME_STRIDE / SIM_FPS  # seconds between two window frames (0.15 s)
SPLITS = ("train", "val", "test")
PROTOCOLS = ("standard", "counterfactual", "redirect")
# Protocols whose clips come in groups sharing one context (held still, or moving and then redirected).
GROUPED_PROTOCOLS = ("counterfactual", "redirect")
MANIFEST = "manifest.jsonl"
DATASET_JSON = "dataset.json"
CLIPS_DIR = "clips"
ARRAY_FILES = ("frames", "masks", "depth", "ee", "gripper", "joints", "object_masks", "objects")
# The JSON type of every record field (checked on write, open and validate; bool is never a number).
RECORD_TYPES: dict[str, tuple[type, ...]] = {
    "clip_id": (str,),
    "split": (str,),
    "robot": (str,),
    "instruction": (str,),
    "protocol": (str,),
    "group": (str, type(None)),
    "fps": (int, float),
    "frame_stride": (int,),
    "source": (str,),
    "provenance": (dict,),
    "num_frames": (int,),
    "has_masks": (bool,),
    "has_depth": (bool,),
    "has_states": (bool,),
    "has_joints": (bool,),
    "has_objects": (bool,),
    "task": (dict, type(None)),
    "flags": (tuple,),
    "extra": (dict,),
}
# The fields of dataset.json that readers use; other keys are free-form provenance.
INFO_TYPES: dict[str, tuple[type, ...]] = {
    "format": (str,),
    "version": (int,),
    "name": (str,),
    "created_by": (str,),
    "num_clips": (int,),
}
_TYPE_NAMES = {
    str: "a string",
    int: "an integer",
    float: "a number",
    bool: "true or false",
    dict: "an object",
    tuple: "a list of strings",
    list: "a list",
    type(None): "null",
}


def check_type(value: Any, types: tuple[type, ...], field_name: str, where: str) -> None:
    """Raise DataError unless ``value`` is one of ``types`` (a JSON bool is never accepted as a number)."""
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        want = "a number" if float in types else " or ".join(_TYPE_NAMES[t] for t in types)
        shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
        raise DataError(f"{where}: field {field_name!r} must be {want}, got {type(value).__name__} {shown}")


def check_text(value: str, field_name: str, where: str) -> None:
    """Raise DataError for a string that is not valid Unicode (a lone surrogate from a JSON escape)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as err:
        raise DataError(
            f"{where}: field {field_name!r} is not valid Unicode (lone surrogate at character {err.start})"
        ) from None


def check_name(name: object, where: str, what: str = "clip_id") -> str:
    """``name`` if it is safe as one path component: a non-empty string, not ``.`` or ``..``, without
    a path separator or NUL; else DataError. Every name that becomes a path goes through this check."""
    bad = ("/", "\\", "\0") + ((os.altsep,) if os.altsep else ())
    if not isinstance(name, str) or name in ("", ".", "..") or any(c in name for c in bad):
        raise DataError(
            f"{where}: bad {what} {name!r} (must be a non-empty file name, not '.' or '..', "
            "without '/', '\\' or NUL)"
        )
    return name


def check_inside(path: Path, root: Path) -> Path:
    """``path`` if, with symlinks followed, it stays inside the dataset ``root``; else DataError."""
    real = path.resolve()
    if not real.is_relative_to(root.resolve()):
        raise DataError(f"{path}: symlink resolves outside the dataset {root} (to {real})")
    return path


def read_text(path: Path) -> str:
    """A text file as UTF-8; DataError (naming the file) if it is not valid UTF-8."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not valid UTF-8 (byte {err.start})") from None


def read_json(path: Path) -> dict[str, Any]:
    """A UTF-8 JSON object file (``dataset.json``, ``meta.json``, a DROID annotation); else DataError."""
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object")
    return data


@dataclass(frozen=True)
class ClipRecord:
    """One manifest line.

    ``fps`` is the source's native frame rate and ``frame_stride`` the step between window frames
    in source frames, so window frames are ``frame_stride / fps`` seconds apart. ``task`` is the
    structured form of the instruction where the source knows it (SimVRS), e.g.
    ``{"skill": "move", "direction": "left"}``; ``flags`` lists caveats such as ``"empty_instruction"``.
    """

    clip_id: str
    split: str
    robot: str
    instruction: str
    protocol: str
    group: str | None
    fps: float
    frame_stride: int
    source: str
    provenance: dict[str, Any]
    num_frames: int = WINDOW
    has_masks: bool = True
    has_depth: bool = False
    has_states: bool = False
    has_joints: bool = False
    has_objects: bool = False
    task: dict[str, Any] | None = None
    flags: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["flags"] = list(self.flags)
        return d

    @staticmethod
    def from_json(d: dict[str, Any], where: str) -> ClipRecord:
        required = (
            "clip_id",
            "split",
            "robot",
            "instruction",
            "protocol",
            "group",
            "fps",
            "frame_stride",
            "source",
            "provenance",
        )
        missing = [k for k in required if k not in d]
        if missing:
            raise DataError(f"{where}: missing manifest field(s) {', '.join(missing)}")
        known = {f for f in ClipRecord.__dataclass_fields__}
        kwargs = {k: v for k, v in d.items() if k in known}
        flags = d.get("flags", [])
        kwargs["flags"] = tuple(flags) if isinstance(flags, list) else flags
        rec = ClipRecord(**kwargs)
        rec.check(where)
        return rec

    def check(self, where: str) -> None:
        """Raise DataError if a field has the wrong type or is out of its domain."""
        check_name(self.clip_id, where)
        here = f"{where}: clip {self.clip_id}"
        for name, types in RECORD_TYPES.items():
            value = getattr(self, name)
            check_type(value, types, name, here)
            if isinstance(value, str):
                check_text(value, name, here)
        for flag in self.flags:
            check_type(flag, (str,), "flags", here)
            check_text(flag, "flags", here)
        if self.split not in SPLITS:
            raise DataError(f"{where}: clip {self.clip_id}: split {self.split!r} not in {SPLITS}")
        if self.protocol not in PROTOCOLS:
            raise DataError(f"{where}: clip {self.clip_id}: protocol {self.protocol!r} not in {PROTOCOLS}")
        if self.protocol in GROUPED_PROTOCOLS and not self.group:
            raise DataError(f"{where}: clip {self.clip_id}: {self.protocol} clip without a group id")
        if self.num_frames < WINDOW:
            raise DataError(f"{where}: clip {self.clip_id}: {self.num_frames} frames, need at least {WINDOW}")
        if not (math.isfinite(self.fps) and self.fps > 0 and self.frame_stride >= 1):
            raise DataError(
                f"{where}: clip {self.clip_id}: bad fps/frame_stride {self.fps}/{self.frame_stride}"
            )


def expected_shapes(rec: ClipRecord) -> dict[str, tuple[tuple[int | None, ...], np.dtype[Any]]]:
    """Shape (None = any) and dtype per array file for a record."""
    t, s = rec.num_frames, IMAGE_SIZE
    out: dict[str, tuple[tuple[int | None, ...], np.dtype[Any]]] = {
        "frames": ((t, s, s, 3), np.dtype(np.uint8)),
    }
    if rec.has_masks:
        out["masks"] = ((t, NUM_PARTS, s, s), np.dtype(np.bool_))
    if rec.has_depth:
        out["depth"] = ((t, s, s), np.dtype(np.float16))
    if rec.has_states:
        out["ee"] = ((t, None, 3), np.dtype(np.float32))
        out["gripper"] = ((t, None), np.dtype(np.float32))
    if rec.has_joints:
        out["joints"] = ((t, None), np.dtype(np.float32))
    if rec.has_objects:
        out["object_masks"] = ((t, s, s), np.dtype(np.uint8))
        out["objects"] = ((t, None, 3), np.dtype(np.float32))
    return out


def check_layout(
    name: str,
    got_shape: tuple[int, ...],
    got_dtype: np.dtype[Any],
    shape: tuple[int | None, ...],
    dtype: np.dtype[Any],
    where: str,
) -> None:
    """Raise DataError unless an array's (or a ``.npy`` header's) shape and dtype are the expected ones."""
    if got_dtype != dtype:
        raise DataError(f"{where}: {name} has dtype {got_dtype}, expected {dtype}")
    same = len(got_shape) == len(shape) and all(
        w is None or a == w for a, w in zip(got_shape, shape, strict=True)
    )
    if not same:
        want = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
        raise DataError(f"{where}: {name} has shape {tuple(got_shape)}, expected {want}")


def check_array(
    name: str, arr: np.ndarray, shape: tuple[int | None, ...], dtype: np.dtype[Any], where: str
) -> None:
    """Shape and dtype as expected, and every value finite for a float array (depth, states)."""
    check_layout(name, arr.shape, arr.dtype, shape, dtype, where)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise DataError(f"{where}: {name} has {bad} non-finite values (NaN or inf)")


def check_masks(masks: np.ndarray, where: str) -> None:
    """Part consistency: gripper ⊆ robot, arm ⊆ robot, arm ∩ gripper = ∅; some robot pixel somewhere."""
    robot, arm, grip = masks[:, 0], masks[:, 1], masks[:, 2]
    if not robot.any():
        raise DataError(
            f"{where}: robot mask empty in every frame (a clip without masks has has_masks false)"
        )
    if (grip & ~robot).any():
        raise DataError(f"{where}: gripper mask not inside robot mask")
    if (arm & ~robot).any():
        raise DataError(f"{where}: arm mask not inside robot mask")
    if (arm & grip).any():
        raise DataError(f"{where}: arm and gripper masks overlap")


def write_clip(root: str | Path, rec: ClipRecord, arrays: dict[str, np.ndarray]) -> Path:
    """Validate and write one clip atomically (temporary folder, then rename).

    ``arrays`` holds the files named in :data:`ARRAY_FILES` that the record declares. An existing
    clip folder is replaced. Raises DataError on inconsistent input, so no bad clip reaches disk.
    """
    root = Path(root)
    where = f"clip {rec.clip_id}"
    rec.check(where)
    shapes = expected_shapes(rec)
    if set(arrays) != set(shapes):
        raise DataError(f"{where}: arrays {sorted(arrays)} do not match the record's {sorted(shapes)}")
    for name, (shape, dtype) in shapes.items():
        check_array(name, arrays[name], shape, dtype, where)
    if "masks" in arrays:
        check_masks(arrays["masks"], where)
    clips = root / CLIPS_DIR
    clips.mkdir(parents=True, exist_ok=True)
    check_inside(clips, root)
    final = clips / rec.clip_id
    if final.is_symlink():
        raise DataError(f"{final}: clip folder is a symlink; refusing to replace it")
    tmp = clips / f".tmp-{rec.clip_id}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        for name, arr in arrays.items():
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(arr), allow_pickle=False)
        (tmp / "meta.json").write_text(json.dumps(rec.to_json(), indent=1, sort_keys=True), encoding="utf-8")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def clip_done(root: str | Path, clip_id: str) -> bool:
    """True if a complete clip folder exists (used to resume an interrupted generation)."""
    return (Path(root) / CLIPS_DIR / check_name(clip_id, f"{root}") / "meta.json").is_file()


def write_manifest(root: str | Path, info: dict[str, Any]) -> int:
    """Rebuild ``manifest.jsonl`` and ``dataset.json`` from the clip folders; returns the clip count.

    Leftover temporary folders from an interrupted run are removed.
    """
    root = Path(root)
    clips = root / CLIPS_DIR
    records = []
    for d in sorted(clips.iterdir()) if clips.is_dir() else []:
        if d.name.startswith(".tmp-"):
            shutil.rmtree(d, ignore_errors=True)
            continue
        meta = d / "meta.json"
        if meta.is_file():
            rec = read_json(meta)
            if not isinstance(rec.get("clip_id"), str):
                raise DataError(f"{meta}: no clip_id")
            records.append(rec)
    records.sort(key=lambda r: r["clip_id"])
    _atomic_write(root / MANIFEST, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    _atomic_write(
        root / DATASET_JSON,
        json.dumps(
            {"format": FORMAT_NAME, "version": FORMAT_VERSION, **info, "num_clips": len(records)},
            indent=1,
            sort_keys=True,
        ),
    )
    return len(records)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
