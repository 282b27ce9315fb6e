"""Import LeRobotDataset v3 episodes (one camera) into AcrossVAM clip folders.

Source layout (LeRobotDataset ``codebase_version`` v3.x)::

    ROOT/meta/info.json                          # fps, features, data_path / video_path templates
    ROOT/meta/tasks.parquet                      # task strings (pandas index or "task") and task_index
    ROOT/meta/episodes/chunk-*/file-*.parquet    # one row per episode: episode_index, tasks, length,
                                                 # data/chunk_index, data/file_index,
                                                 # videos/<camera>/{chunk_index,file_index,
                                                 #                  from_timestamp,to_timestamp}
    ROOT/data/chunk-*/file-*.parquet             # one row per frame: observation.state, action,
                                                 # timestamp, frame_index, episode_index, task_index
    ROOT/videos/<camera>/chunk-*/file-*.mp4      # several episodes back to back

An episode's frames lie in its shard from ``from_timestamp`` on: row ``k``'s frame is the one nearest
``from_timestamp + timestamp[k]`` (within half a frame). Only the windows' span is decoded (PyAV,
seeking to the key frame before it) and only the windows' frames are kept. Windows, resize and the
atomic write are those of every importer (``importing.py``); ``observation.state`` becomes
``joints.npy`` (``has_joints``); ``action`` has no place in the clip format and is not kept. Clips
carry no masks.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from acrossvam_core.cluster import ordered_map
from acrossvam_core.data.format import (
    SPLITS,
    WINDOW,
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
    clip_name,
    fit_frames,
    fit_provenance,
    frame_step,
    instruction_flags,
    matching_stride,
    warn_uneven_rate,
    window_indices,
)
from acrossvam_core.data.video import read_video_frames

INFO_PATH = Path("meta") / "info.json"
TASKS_PATH = Path("meta") / "tasks.parquet"
EPISODES_DIR = Path("meta") / "episodes"
STATE = "observation.state"


@dataclass(frozen=True)
class LeRobotSource:
    """An opened LeRobot v3 dataset, for one camera."""

    root: Path
    info: dict[str, Any]
    camera: str
    tasks: dict[int, str]
    episodes: dict[int, dict[str, Any]]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    def shard(self, template_key: str, ep: dict[str, Any], prefix: str) -> Path:
        """The data or video file of episode row ``ep`` from the info.json path template."""
        template = self.info[template_key]
        fields = {"chunk_index": ep[f"{prefix}/chunk_index"], "file_index": ep[f"{prefix}/file_index"]}
        try:
            return self.root / template.format(video_key=self.camera, **fields)
        except (KeyError, IndexError, ValueError) as err:
            where = self.root / INFO_PATH
            raise DataError(f"{where}: cannot fill {template_key} {template!r} ({err!r})") from None


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json``, checked: a v3.x codebase version, a frame rate, features, path templates."""
    path = root / INFO_PATH
    if not path.is_file():
        raise DataError(f"{path}: missing (not a LeRobotDataset folder)")
    info = read_json(path)
    version = info.get("codebase_version")
    if not (isinstance(version, str) and re.fullmatch(r"v3(\.\d+)*", version)):
        raise DataError(f"{path}: codebase_version {version!r}, only LeRobotDataset v3.x can be imported")
    for key, types in (("fps", (int, float)), ("features", (dict,)), ("data_path", (str,))):
        if key not in info:
            raise DataError(f"{path}: missing field {key!r}")
        check_type(info[key], types, key, str(path))
    if not info["fps"] > 0:
        raise DataError(f"{path}: fps must be positive, got {info['fps']}")
    return info


def check_camera(info: dict[str, Any], camera: str, where: Path) -> None:
    """DataError unless ``camera`` is one of the dataset's video features (listing the known ones)."""
    features = info["features"]
    cameras = sorted(k for k, ft in features.items() if isinstance(ft, dict) and ft.get("dtype") == "video")
    if camera in cameras:
        if not isinstance(info.get("video_path"), str):
            raise DataError(f"{where}: field 'video_path' must be a path template string")
        return
    known = ", ".join(cameras) or "none"
    kind = features.get(camera, {}).get("dtype") if isinstance(features.get(camera), dict) else None
    stored = f" ({camera!r} is stored as {kind!r}, not as video)" if kind else ""
    raise DataError(f"{where}: no video camera {camera!r}{stored}; known cameras: {known}")


def parquet_schema(path: Path, what: str) -> pa.Schema:
    """The schema of a parquet file; DataError naming the file if it is missing or unreadable."""
    if not path.is_file():
        raise DataError(f"{path}: missing {what}")
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as err:
        raise DataError(f"{path}: unreadable {what} ({str(err).splitlines()[0]})") from None


def read_table(path: Path, columns: Sequence[str], what: str, filters: Any = None) -> pa.Table:
    """The ``columns`` of a parquet file; DataError naming the file for a missing file or column."""
    missing = [c for c in columns if c not in parquet_schema(path, what).names]
    if missing:
        raise DataError(f"{path}: {what} lacks column(s) {', '.join(missing)}")
    try:
        return pq.read_table(path, columns=list(columns), filters=filters)
    except (pa.ArrowException, OSError) as err:
        raise DataError(f"{path}: unreadable {what} ({str(err).splitlines()[0]})") from None


def read_tasks(root: Path) -> dict[int, str]:
    """task_index → task text from ``meta/tasks.parquet`` (the text is the pandas index or ``task``)."""
    path = root / TASKS_PATH
    schema = parquet_schema(path, "task table")
    text_col = "task"
    if "task" not in schema.names:
        index_cols = (schema.pandas_metadata or {}).get("index_columns", [])
        text_col = next((c for c in index_cols if isinstance(c, str)), "task")
    table = read_table(path, ["task_index", text_col], "task table")
    tasks = dict(zip(table["task_index"].to_pylist(), table[text_col].to_pylist(), strict=True))
    for text in tasks.values():
        check_type(text, (str,), "task", str(path))
        check_text(text, "task", str(path))
    return tasks


def read_episodes(root: Path, camera: str) -> dict[int, dict[str, Any]]:
    """episode_index → its row of the episode tables (the columns the import uses)."""
    video = [f"videos/{camera}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index", *video]
    files = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not files:
        raise DataError(f"{root / EPISODES_DIR}: no episode tables (chunk-*/file-*.parquet)")
    episodes = {}
    for path in files:
        for row in read_table(path, columns, "episode table").to_pylist():
            empty = [c for c in columns if not isinstance(row[c], int | float) or isinstance(row[c], bool)]
            if empty:
                raise DataError(f"{path}: episode {row['episode_index']}: no number in {', '.join(empty)}")
            episodes[int(row["episode_index"])] = row
    return episodes


def open_lerobot(root: str | Path, camera: str) -> LeRobotSource:
    """Read a LeRobot v3 dataset's metadata for ``camera``; every problem is one DataError line."""
    root = Path(root)
    info = read_info(root)
    check_camera(info, camera, root / INFO_PATH)
    return LeRobotSource(root, info, camera, read_tasks(root), read_episodes(root, camera))


def episode_data(src: LeRobotSource, index: int) -> dict[str, np.ndarray]:
    """One episode's rows from its data shard, in frame order: timestamp, task_index, states."""
    ep = src.episodes[index]
    path = src.shard("data_path", ep, "data")
    columns = ["episode_index", "frame_index", "timestamp", "task_index"]
    columns += [STATE] if STATE in parquet_schema(path, "data shard").names else []
    table = read_table(path, columns, "data shard", filters=[("episode_index", "==", index)])
    order = np.argsort(np.asarray(table["frame_index"].to_numpy()), kind="stable")
    if len(order) != ep["length"]:
        raise DataError(
            f"{path}: episode {index} has {len(order)} rows, its episode table says {ep['length']}"
        )
    rows = {c: np.asarray(table[c].to_pylist())[order] for c in ("timestamp", "task_index")}
    if STATE in columns:
        states = np.asarray(table[STATE].to_pylist(), np.float32)[order]
        if states.ndim != 2 or not np.isfinite(states).all():
            raise DataError(f"{path}: episode {index}: {STATE} must be finite rows of equal length")
        rows[STATE] = states
    return rows


def episode_frames(src: LeRobotSource, index: int, timestamps: np.ndarray) -> np.ndarray:
    """The camera's frames of episode ``index`` at the given row timestamps (ascending; seconds from
    the episode start), each the shard's frame nearest ``from_timestamp + timestamp``."""
    ep = src.episodes[index]
    prefix = f"videos/{src.camera}"
    path = src.shard("video_path", ep, prefix)
    start, end = float(ep[f"{prefix}/from_timestamp"]), float(ep[f"{prefix}/to_timestamp"])
    want = start + timestamps.astype(np.float64)
    if len(want) and want[-1] >= end:
        raise DataError(
            f"{path}: episode {index} needs a frame at {want[-1]:.3f} s, past its end {end:.3f} s"
        )
    return read_video_frames(path, want, 0.5 / src.fps)


def split_of(info: dict[str, Any], index: int) -> str:
    """The split whose ``"a:b"`` range in info.json ``splits`` holds episode ``index``; else ``test``."""
    splits = info.get("splits")
    for name, span in (splits if isinstance(splits, dict) else {}).items():
        m = re.fullmatch(r"(\d+):(\d+)", span) if isinstance(span, str) else None
        if name in SPLITS and m and int(m[1]) <= index < int(m[2]):
            return str(name)
    return "test"


def window_instruction(src: LeRobotSource, task_index: np.ndarray, where: str) -> str:
    """The tasks of a window's frames, in order of appearance, joined by ``"; "``."""
    texts = []
    for t in dict.fromkeys(int(i) for i in task_index):
        if t not in src.tasks:
            raise DataError(f"{src.root / TASKS_PATH}: no task_index {t} (used by {where})")
        texts.append(src.tasks[t])
    return "; ".join(texts)


def is_wrist_camera(camera: str) -> bool:
    """A LeRobot camera key naming the wrist (``observation.images.wrist``, ``...wrist_left``) is a
    camera on the arm: its view moves with the gripper."""
    return "wrist" in camera.lower()


def camera_tag(camera: str) -> str:
    """The camera's part of a clip id (``observation.images.front`` → ``front``): clips of two
    cameras of one episode never share an id, so importing a second camera never overwrites."""
    return camera.removeprefix("observation.images.")


def episode_clips(
    src: LeRobotSource, index: int, *, split: str | None, max_windows: int | None, fit: str = "letterbox"
) -> list[tuple[ClipRecord, dict[str, np.ndarray]]]:
    """Cut one episode into 9-frame windows with their records, fitted into 128² by ``fit``."""
    rows = episode_data(src, index)
    where = f"{src.root}: episode {index}"
    windows = window_indices(len(rows["timestamp"]), src.fps, where, max_windows)
    raw = episode_frames(src, index, rows["timestamp"][np.concatenate(windows)])
    fitted, frames = fit_provenance(raw.shape, fit), fit_frames(raw, fit)
    wrist = is_wrist_camera(src.camera)
    ep = src.episodes[index]
    video = src.shard("video_path", ep, f"videos/{src.camera}").relative_to(src.root)
    names = src.info["features"].get(STATE, {}).get("names") if STATE in rows else None
    clips = []
    for w, idx in enumerate(windows):
        instruction = window_instruction(src, rows["task_index"][idx], where)
        arrays = {"frames": np.ascontiguousarray(frames[w * WINDOW : (w + 1) * WINDOW])}
        if STATE in rows:
            arrays["joints"] = np.ascontiguousarray(rows[STATE][idx])
        rec = ClipRecord(
            clip_id=clip_name(src.root.name, camera_tag(src.camera), f"ep{index}", f"w{w:02d}"),
            split=split or split_of(src.info, index),
            robot=str(src.info.get("robot_type") or "unknown"),
            instruction=instruction,
            protocol="standard",
            group=None,
            fps=src.fps,
            frame_stride=matching_stride(src.fps),
            source="lerobot",
            has_masks=False,
            has_joints=STATE in rows,
            flags=instruction_flags(instruction, wrist=wrist),
            provenance={
                "dataset": "LeRobotDataset",
                "codebase_version": src.info["codebase_version"],
                "episode_index": index,
                "view": src.camera,
                "camera": WRIST if wrist else "exterior",
                **fitted,
                "source_frames": [int(i) for i in idx],
                "video": video.as_posix(),
                "from_timestamp": float(ep[f"videos/{src.camera}/from_timestamp"]),
            },
            extra={"frame_step_s": round(frame_step(src.fps), 6)}
            | ({"joints_from": STATE, "joint_names": names} if STATE in rows else {}),
        )
        clips.append((rec, arrays))
    return clips


def import_lerobot(
    root: str | Path,
    out: str | Path,
    *,
    camera: str,
    episodes: Sequence[int] | None = None,
    split: str | None = None,
    max_windows: int | None = None,
    fit: str = "letterbox",
    replace: bool = False,
    progress: bool = True,
    ray: str = "off",
) -> ImportReport:
    """Import ``episodes`` (default: all) of the LeRobot v3 dataset ``root`` into ``out`` (atomically;
    an existing clip id is an error unless ``replace``); ``ray`` decodes the episodes as Ray tasks
    (the clips are written here, in order, with the same bytes)."""
    check_fit(fit)
    src = open_lerobot(root, camera)
    wanted = sorted(src.episodes) if episodes is None else list(episodes)
    unknown = [i for i in wanted if i not in src.episodes]
    if unknown:
        have = f"{min(src.episodes)}..{max(src.episodes)}" if src.episodes else "none"
        raise DataError(
            f"{src.root / EPISODES_DIR}: episode {unknown[0]} not in the dataset (episodes {have})"
        )
    step = warn_uneven_rate(src.fps, str(src.root / INFO_PATH))
    cut = functools.partial(episode_clips, src, split=split, max_windows=max_windows, fit=fit)
    with StagedImport(out, replace=replace) as stage:
        bar = tqdm(wanted, desc="import-lerobot", unit="episode", disable=not progress)
        for index, clips in zip(bar, ordered_map(cut, wanted, ray=ray), strict=True):
            for rec, arrays in clips:
                stage.add(rec, arrays, f"episode {index}")
        info = {
            "name": stage.out.name,
            "created_by": "acrossvam data import-lerobot",
            "source": str(src.root),
        }
        stride = matching_stride(src.fps)
        stage.commit(
            {**info, "view": camera, "fps": src.fps, "frame_stride": stride, "frame_step_s": round(step, 6)}
            | {"fit": fit, "camera": WRIST if is_wrist_camera(camera) else "exterior"}
        )
    return stage.report(len(wanted))
