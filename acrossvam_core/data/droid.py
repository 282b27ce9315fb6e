"""Import DROID-style episodes into AcrossVAM clip folders.

Source layout (as in DROID's ``droid_subset`` example)::

    SRC/videos/{split}/{episode}/{view}.mp4
    SRC/annotation/{split}/{episode}.json   # texts, states (T, 7), optional joints (T, 8)

Every view of every episode (``views``: all the source has, by default) becomes non-overlapping
9-frame windows: letterboxed into 128² (``fit="crop"``: centre-cropped instead), sampled at the whole
stride whose time step is closest to SimVRS's 0.15 s (DROID's 5 fps: stride 1, 0.20 s per step,
warned about and kept in each record's ``extra.frame_step_s``; frames are not interpolated in time).
Clip ids carry the view (``droid-{split}-{episode}-v{view}-w{NN}``), so views never share an id and
importing a second view into a folder never touches the first. DROID's view 2 is the wrist camera:
its clips are flagged ``wrist_camera`` with ``camera: wrist`` in their provenance, and figures that
assume a still camera keep them apart. There are no part masks: every clip carries the explicit
"no masks" flag. The instruction is kept verbatim; an empty one stays empty and is flagged
``empty_instruction``, never invented. The import is atomic (:class:`StagedImport`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from acrossvam_core.cluster import ordered_map
from acrossvam_core.data.format import (
    SPLITS,
    ClipRecord,
    DataError,
    check_text,
    check_type,
    read_json,
)
from acrossvam_core.data.importing import (
    WRIST,
    ImportReport,
    StagedImport,
    check_fit,
    fit_frames,
    fit_provenance,
    frame_step,
    instruction_flags,
    matching_stride,
    warn_uneven_rate,
    window_indices,
)

DROID_CITATION = (
    "DROID: A Large-Scale In-the-Wild Robot Manipulation Dataset (Khazatsky et al., RSS 2024), CC-BY-4.0"
)
# DROID's camera order: two exterior (static) cameras, then the wrist camera.
DROID_WRIST_VIEWS = (2,)


@dataclass(frozen=True)
class DroidEpisode:
    split: str
    episode: str
    annotation: Path
    video: Path
    view: int = 0


@dataclass(frozen=True)
class DroidOptions:
    """How episodes become clips: ``split`` (None: the source's) or, per episode, ``assign``
    (``(split, episode)`` pairs, an episode named ``episode`` or ``source_split/episode``; it wins
    over ``split``), at most ``max_windows`` per episode and view, one train-split window every
    ``train_hop`` steps (None: non-overlapping; val and test windows never overlap), the ``fit``
    into 128² (``letterbox`` or ``crop``) and which views are wrist cameras."""

    split: str | None = None
    max_windows: int | None = None
    fit: str = "letterbox"
    wrist_views: tuple[int, ...] = DROID_WRIST_VIEWS
    assign: tuple[tuple[str, str], ...] = ()
    train_hop: int | None = None

    def __post_init__(self) -> None:
        check_fit(self.fit)
        for split in (self.split, *(s for s, _ in self.assign)):
            if split is not None and split not in SPLITS:
                raise DataError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
        if self.max_windows is not None and self.max_windows < 1:
            raise DataError(f"max_windows must be at least 1, got {self.max_windows}")

    def camera(self, view: int) -> str:
        """``wrist`` or ``exterior``: the kind of camera a view is."""
        return WRIST if view in self.wrist_views else "exterior"

    def split_of(self, ep: DroidEpisode) -> str:
        """The split an episode's clips go to: its ``assign`` entry, else ``split``, else the
        source's split (``test`` for a source split the format does not have)."""
        for split, name in self.assign:
            if name in (ep.episode, f"{ep.split}/{ep.episode}"):
                return split
        return self.split or (ep.split if ep.split in SPLITS else "test")


def parse_assign(specs: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """``SPLIT=EP[,EP...]`` specs (``--assign val=train/5``) as ``(split, episode)`` pairs; an
    episode named twice is a DataError."""
    pairs: list[tuple[str, str]] = []
    for spec in specs:
        split, sep, names = spec.partition("=")
        if not sep or not names.strip():
            raise DataError(f"--assign {spec!r}: expected SPLIT=EPISODE[,EPISODE...], e.g. test=val/199")
        pairs += [(split.strip(), n.strip()) for n in names.split(",") if n.strip()]
    seen = [n for _, n in pairs]
    twice = sorted({n for n in seen if seen.count(n) > 1})
    if twice:
        raise DataError(f"--assign names episode(s) {', '.join(twice)} more than once")
    return tuple(pairs)


def check_assigned(opts: DroidOptions, episodes: Sequence[DroidEpisode]) -> None:
    """Every episode ``opts.assign`` names exists in the source, and a bare name is not ambiguous
    (the same episode name under two source splits): DataError naming it otherwise."""
    for _, name in opts.assign:
        hits = {(ep.split, ep.episode) for ep in episodes if name in (ep.episode, f"{ep.split}/{ep.episode}")}
        if not hits:
            raise DataError(f"--assign names episode {name!r}, which the source does not have")
        if len(hits) > 1:
            where = ", ".join(f"{s}/{e}" for s, e in sorted(hits))
            raise DataError(f"--assign episode {name!r} is ambiguous ({where}): name it as SPLIT/EPISODE")


def find_views(src: Path) -> list[int]:
    """Every view (integer video stem) under ``src/videos/{split}/{episode}/``, sorted."""
    views = {int(v.stem) for v in (src / "videos").glob("*/*/*.mp4") if v.stem.isdigit()}
    if not views:
        raise DataError(f"{src / 'videos'}: no {{split}}/{{episode}}/{{view}}.mp4 videos found")
    return sorted(views)


def source_views(src: Path, views: Sequence[int] | None) -> list[int]:
    """``views`` (default: all of :func:`find_views`), each checked to have a video for every
    episode before anything is decoded; DataError naming the first missing file otherwise."""
    chosen = sorted(dict.fromkeys(views)) if views is not None else find_views(src)
    if not chosen:
        raise DataError(f"{src}: no views asked for")
    for view in chosen:
        for ep in find_episodes(src, view):
            if not ep.video.is_file():
                raise DataError(f"{ep.video}: missing video (view {view} of episode {ep.split}/{ep.episode})")
    return chosen


def find_episodes(src: Path, view: int) -> list[DroidEpisode]:
    """Every episode under ``src/annotation/*/*.json`` with its ``view`` video."""
    ann_root = src / "annotation"
    if not ann_root.is_dir():
        raise DataError(f"{ann_root}: missing (expected DROID-style annotation/{{split}}/{{episode}}.json)")
    episodes = []
    for ann in sorted(ann_root.glob("*/*.json"), key=lambda p: (p.parent.name, _num(p.stem))):
        video = src / "videos" / ann.parent.name / ann.stem / f"{view}.mp4"
        episodes.append(DroidEpisode(ann.parent.name, ann.stem, ann, video, view))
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


def episode_clips(ep: DroidEpisode, opts: DroidOptions) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """Cut one episode's view into 9-frame windows with their records."""
    ann = read_annotation(ep.annotation)
    frames, fps = read_video(ep.video)
    states, joints = ann["states"], ann["joints"]
    counts = {"video frames": len(frames), "state rows": len(states)}
    if joints is not None:
        counts["joint rows"] = len(joints)
    if len(set(counts.values())) > 1:
        got = ", ".join(f"{v} {k}" for k, v in counts.items())
        raise DataError(
            f"{ep.annotation}: episode {ep.split}/{ep.episode} has {got}; they must match (view {ep.view})"
        )
    out_split = opts.split_of(ep)
    hop = opts.train_hop if out_split == "train" else None
    windows = window_indices(len(frames), fps, str(ep.video), opts.max_windows, hop)
    fit = fit_provenance(frames.shape, opts.fit)
    frames = fit_frames(frames, opts.fit)
    instruction = ann["texts"][0] if ann["texts"] else ""
    camera = opts.camera(ep.view)
    flags = instruction_flags(instruction, wrist=camera == WRIST)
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
            clip_id=droid_clip_id(ep, w),
            split=out_split,
            robot="franka",
            instruction=instruction,
            protocol="standard",
            group=None,
            fps=fps,
            frame_stride=matching_stride(fps),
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
                "view": ep.view,
                "camera": camera,
                **fit,
                "source_frames": [int(i) for i in idx],
                "success": ann.get("success"),
                "video": str(Path("videos") / ep.split / ep.episode / f"{ep.view}.mp4"),
            },
            extra={
                "states_fields": ["x", "y", "z", "roll", "pitch", "yaw", "gripper_closed"],
                "frame_step_s": round(frame_step(fps), 6),
            },
        )
        clips.append((rec, arrays))
    return clips


def droid_clip_id(ep: DroidEpisode, window: int) -> str:
    """``droid-{split}-{episode}-v{view}-w{NN}``: unique per view, so views never overwrite each
    other and a session caching by clip id never hands back another view's context."""
    return f"droid-{ep.split}-{ep.episode}-v{ep.view}-w{window:02d}"


def import_droid(
    src: str | Path,
    out: str | Path,
    *,
    views: Sequence[int] | None = None,
    split: str | None = None,
    max_windows: int | None = None,
    fit: str = "letterbox",
    wrist_views: Sequence[int] = DROID_WRIST_VIEWS,
    replace: bool = False,
    progress: bool = True,
    ray: str = "off",
    assign: Sequence[tuple[str, str]] = (),
    train_hop: int | None = None,
) -> ImportReport:
    """Import ``views`` (default: every view the source has) of every episode of ``src`` into the
    dataset folder ``out`` (created or extended, atomically; an existing clip id is an error unless
    ``replace``). ``split``, ``assign``, ``max_windows``, ``train_hop``, ``fit`` and ``wrist_views``:
    :class:`DroidOptions`.
    ``ray`` (``auto`` or a cluster address) decodes the episodes as Ray tasks; the clips are written
    here, in the same order, with the same bytes."""
    src = Path(src)
    opts = DroidOptions(
        split=split,
        max_windows=max_windows,
        fit=fit,
        wrist_views=tuple(wrist_views),
        assign=tuple(assign),
        train_hop=train_hop,
    )
    chosen = source_views(src, views)
    jobs = [ep for view in chosen for ep in find_episodes(src, view)]
    check_assigned(opts, jobs)
    steps: dict[float, float] = {}
    decoded = ordered_map(functools.partial(episode_clips, opts=opts), jobs, ray=ray)
    with StagedImport(out, replace=replace) as stage:
        bar = tqdm(jobs, desc="import-droid", unit="episode-view", disable=not progress)
        for ep, clips in zip(bar, decoded, strict=True):
            fps = clips[0][0].fps
            if fps not in steps:
                steps[fps] = warn_uneven_rate(fps, str(src))
            for rec, arrays in clips:
                stage.add(rec, arrays, f"{ep.split}/{ep.episode} view {ep.view}")
        info = {"name": stage.out.name, "created_by": "acrossvam data import-droid", "source": str(src)}
        stage.commit(
            {
                **info,
                "views": chosen,
                "cameras": {str(v): opts.camera(v) for v in chosen},
                "fit": opts.fit,
                "frame_step_s": sorted({round(s, 6) for s in steps.values()}),
                "attribution": DROID_CITATION,
            }
        )
    report = stage.report(len({(ep.split, ep.episode) for ep in jobs}))
    wrist = [v for v in chosen if opts.camera(v) == WRIST]
    report.notes.append(
        f"views {', '.join(map(str, chosen))}"
        + (f" (wrist camera: {', '.join(map(str, wrist))}, flagged wrist_camera)" if wrist else "")
        + f"; {opts.fit} into 128²; "
        + ", ".join(f"{step:.3f} s per step at {fps:g} fps" for fps, step in sorted(steps.items()))
    )
    return report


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
