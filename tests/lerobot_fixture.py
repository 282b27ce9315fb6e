"""Small real LeRobotDataset v3 folders and plain videos, built with pyarrow and PyAV for the import tests.

The layout follows LeRobot v0.4.4's own writer (``lerobot_dataset.py``: ``create_empty_dataset_info``,
``_save_episode_data``, ``_save_episode_video``, ``save_episode_tasks``; ``utils.py``: the path
constants and ``get_hf_features_from_features``; ``video_utils.py``: ``get_video_info``), without
importing that package: ``meta/info.json`` with ``codebase_version`` "v3.0", ``fps``, ``features`` and
the ``data_path`` / ``video_path`` templates; ``meta/tasks.parquet`` as pandas writes a frame indexed
by task text (``task_index`` plus the ``__index_level_0__`` index column and pandas metadata);
``meta/episodes/chunk-000/file-000.parquet`` with one row per episode (``episode_index``, ``tasks``,
``length``, ``data/*``, ``dataset_from_index`` / ``dataset_to_index``, ``videos/<key>/*`` with
``from_timestamp`` / ``to_timestamp``, ``meta/episodes/*``, a ``stats/*`` column);
``data/chunk-000/file-000.parquet`` with every frame; ``videos/<key>/chunk-000/file-000.mp4`` holding
both episodes back to back. The second camera's episode 1 sits in ``file-001.mp4`` (from 0 s), as when
LeRobot's file-size limit starts a new shard.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 20
HEIGHT, WIDTH = 96, 128
LENGTHS = (52, 30)  # at 20 fps (stride 3, 25-frame span): 2 windows and 1 window
TASKS = ("pick up the red cube", "push the blue block to the left")
CAMERAS = ("observation.images.front", "observation.images.wrist")
STATE_DIM = 6
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def moving_shapes(n: int, seed: int, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """``n`` RGB frames: a smooth background, a square and a disc moving across it."""
    yy, xx = np.mgrid[0:height, 0:width]
    base = np.stack([xx * 200 // width, yy * 200 // height, np.full_like(xx, 60 + 40 * seed)], -1)
    out = np.empty((n, height, width, 3), np.uint8)
    for k in range(n):
        f = base.copy()
        x0, y0 = (8 + 3 * k) % (width - 24), 10 + (k * 2) % (height - 30)
        f[y0 : y0 + 20, x0 : x0 + 20] = (230, 40, 40)
        disc = (yy - (height - 25)) ** 2 + (xx - (width - 20 - 2 * k) % width) ** 2 < 100
        f[disc] = (40, 60, 230)
        out[k] = f
    return out


def states(episode: int, n: int) -> np.ndarray:
    """Known observation.state rows: ``100·episode + frame + dim/10``."""
    return (100.0 * episode + np.arange(n)[:, None] + np.arange(STATE_DIM)[None, :] / 10).astype(np.float32)


def encode_mp4(path: Path, frames: np.ndarray, fps: int, gop: int = 8) -> None:
    """H.264 (yuv420p, CRF 12, a key frame every ``gop`` frames) with PyAV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps))
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.options = {"crf": "12", "g": str(gop), "keyint_min": str(gop)}
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        container.mux(stream.encode(None))


def camera_frames(camera: int, episode: int) -> np.ndarray:
    return moving_shapes(LENGTHS[episode], seed=2 * camera + episode)


def _features() -> dict[str, dict[str, object]]:
    names = [f"joint_{j}" for j in range(STATE_DIM)]
    video_info = {
        "video.height": HEIGHT,
        "video.width": WIDTH,
        "video.codec": "h264",
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": FPS,
        "video.channels": 3,
        "has_audio": False,
    }
    features: dict[str, dict[str, object]] = {
        "action": {"dtype": "float32", "shape": [STATE_DIM], "names": names},
        "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": names},
    }
    for key in CAMERAS:
        shape = [HEIGHT, WIDTH, 3]
        features[key] = {"dtype": "video", "shape": shape, "names": ["height", "width", "channels"]}
        features[key]["info"] = video_info
    for key, dtype in [("timestamp", "float32")] + [
        (k, "int64") for k in ("frame_index", "episode_index", "index", "task_index")
    ]:
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def write_info(root: Path, **override: object) -> None:
    info = {
        "codebase_version": "v3.0",
        "robot_type": "so100",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": _features(),
        **override,
    }
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4), encoding="utf-8")


def _write_tasks(root: Path) -> None:
    """As ``pd.DataFrame({"task_index": ...}, index=tasks).to_parquet(path)`` writes it."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64"},
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("__index_level_0__", pa.string())],
        metadata={b"pandas": json.dumps(pandas_meta).encode()},
    )
    table = pa.table({"task_index": list(range(len(TASKS))), "__index_level_0__": list(TASKS)}, schema=schema)
    pq.write_table(table, root / "meta" / "tasks.parquet")


def _write_data(root: Path) -> None:
    vec = pa.list_(pa.float32(), STATE_DIM)
    cols: dict[str, list[object]] = {k: [] for k in ("observation.state", "action")}
    ints: dict[str, list[int]] = {k: [] for k in ("frame_index", "episode_index", "index", "task_index")}
    stamps: list[float] = []
    for ep, n in enumerate(LENGTHS):
        s = states(ep, n)
        cols["observation.state"] += s.tolist()
        cols["action"] += (s + 0.5).tolist()
        stamps += (np.arange(n, dtype=np.float32) / FPS).tolist()
        ints["frame_index"] += list(range(n))
        ints["episode_index"] += [ep] * n
        ints["index"] += list(range(sum(LENGTHS[:ep]), sum(LENGTHS[: ep + 1])))
        ints["task_index"] += [ep] * n
    table = pa.table(
        {
            "observation.state": pa.array(cols["observation.state"], vec),
            "action": pa.array(cols["action"], vec),
            "timestamp": pa.array(stamps, pa.float32()),
            **{k: pa.array(v, pa.int64()) for k, v in ints.items()},
        }
    )
    path = root / DATA_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _write_videos_and_episodes(root: Path) -> None:
    """Camera 0: both episodes in file-000; camera 1: episode 0 in file-000, episode 1 in file-001."""
    rows: list[dict[str, object]] = [
        {
            "episode_index": ep,
            "tasks": [TASKS[ep]],
            "length": n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": sum(LENGTHS[:ep]),
            "dataset_to_index": sum(LENGTHS[: ep + 1]),
        }
        for ep, n in enumerate(LENGTHS)
    ]
    for c, key in enumerate(CAMERAS):
        shards = [[0, 1]] if c == 0 else [[0], [1]]
        for file_index, eps in enumerate(shards):
            path = root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=file_index)
            encode_mp4(path, np.concatenate([camera_frames(c, ep) for ep in eps]), FPS)
            t = 0.0
            for ep in eps:
                d = LENGTHS[ep] / FPS
                rows[ep] |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index}
                rows[ep] |= {f"videos/{key}/from_timestamp": t, f"videos/{key}/to_timestamp": t + d}
                t += d
    for ep, row in enumerate(rows):
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        row["stats/observation.state/mean"] = states(ep, LENGTHS[ep]).mean(0).astype(float).tolist()
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)


def build_lerobot(root: Path) -> Path:
    """A LeRobot v3 dataset: 2 episodes (52 and 30 frames at 20 fps), 2 cameras, 2 tasks."""
    write_info(root)
    _write_tasks(root)
    _write_data(root)
    _write_videos_and_episodes(root)
    return root


def decode_all(path: Path) -> np.ndarray:
    """Every frame of a video, decoded with PyAV (the reference the importers are held to)."""
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
