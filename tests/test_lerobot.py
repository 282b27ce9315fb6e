"""LeRobotDataset v3 import on a small real folder built per the v3 layout (``tests/lerobot_fixture.py``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.common.metrics import psnr
from acrossvam_core.data import open_dataset
from acrossvam_core.data.importing import fit_frames
from acrossvam_core.data.validate import validate_dataset
from acrossvam_viz.cli import main
from tests.lerobot_fixture import (
    CAMERAS,
    FPS,
    LENGTHS,
    TASKS,
    build_lerobot,
    camera_frames,
    decode_all,
    states,
    write_info,
)
from tests.test_cli import _fails_in_one_line

FRONT, WRIST = CAMERAS


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_lerobot(tmp_path_factory.mktemp("lerobot") / "so100_demo")


@pytest.fixture(scope="module")
def imported(lerobot_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lerobot-out") / "ds"
    assert (
        main(["-q", "data", "import-lerobot", str(lerobot_root), "--out", str(out), "--camera", FRONT]) == 0
    )
    return out


@pytest.fixture
def broken(lerobot_root: Path, tmp_path: Path) -> Path:
    """A copy of the fixture dataset to damage."""
    return Path(shutil.copytree(lerobot_root, tmp_path / "so100_demo"))


def test_round_trip_frames_states_and_instructions(lerobot_root: Path, imported: Path) -> None:
    ds = open_dataset(imported)
    assert [c.clip_id for c in ds] == [
        "so100_demo-front-ep0-w00",
        "so100_demo-front-ep0-w01",
        "so100_demo-front-ep1-w00",
    ]
    shard = decode_all(lerobot_root / f"videos/{FRONT}/chunk-000/file-000.mp4")
    assert len(shard) == sum(LENGTHS)
    for clip in ds:
        rec = clip.record
        ep, idx = rec.provenance["episode_index"], rec.provenance["source_frames"]
        # 20 fps: stride 3 is exactly the format's 0.15 s step.
        assert (rec.fps, rec.frame_stride, rec.source, rec.robot) == (FPS, 3, "lerobot", "so100")
        assert idx == list(range(idx[0], idx[0] + 25, 3))
        assert clip.instruction == TASKS[ep] and rec.split == "train"
        assert not rec.has_masks and clip.masks is None and "no_masks" in rec.flags
        assert rec.provenance["view"] == FRONT and rec.provenance["video"].endswith("file-000.mp4")
        # the same frames decoded with PyAV from the whole shard, resized the same way: identical
        start = sum(LENGTHS[:ep])
        np.testing.assert_array_equal(clip.frames, fit_frames(shard[[start + i for i in idx]]))
        # and close to what was encoded (H.264 CRF 12)
        written = fit_frames(camera_frames(0, ep)[idx])
        assert np.min(psnr(clip.frames, written)) > 30
        assert clip.joints is not None
        np.testing.assert_array_equal(clip.joints, states(ep, LENGTHS[ep])[idx])
        assert rec.extra["joints_from"] == "observation.state"
    assert validate_dataset(imported, progress=False).clips == 3
    info = json.loads((imported / "dataset.json").read_text())
    assert (info["format"], info["view"], info["fps"], info["frame_stride"]) == (
        "acrossvam-clips",
        FRONT,
        20,
        3,
    )


def test_episode_subset_from_a_second_shard(lerobot_root: Path, tmp_path: Path) -> None:
    """``--episodes 1`` of the wrist camera, whose episode 1 is the only one in file-001.mp4."""
    out = tmp_path / "ds"
    argv = ["-q", "data", "import-lerobot", str(lerobot_root), "--out", str(out), "--camera", WRIST]
    assert main([*argv, "--episodes", "1"]) == 0
    ds = open_dataset(out)
    assert [c.clip_id for c in ds] == ["so100_demo-wrist-ep1-w00"]
    clip = ds["so100_demo-wrist-ep1-w00"]
    assert clip.record.provenance["camera"] == "wrist" and "wrist_camera" in clip.record.flags
    assert clip.record.provenance["video"] == f"videos/{WRIST}/chunk-000/file-001.mp4"
    shard = decode_all(lerobot_root / clip.record.provenance["video"])
    np.testing.assert_array_equal(clip.frames, fit_frames(shard[clip.record.provenance["source_frames"]]))
    assert clip.instruction == TASKS[1]


def _argv(root: Path, out: Path, camera: str = FRONT) -> list[str]:
    return ["data", "import-lerobot", str(root), "--out", str(out), "--camera", camera]


def test_missing_info_json(broken: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (broken / "meta" / "info.json").unlink()
    _fails_in_one_line(_argv(broken, tmp_path / "out"), capsys, "meta/info.json", "missing")
    assert not (tmp_path / "out").exists()


def test_unknown_camera_lists_the_known(
    lerobot_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = _fails_in_one_line(_argv(lerobot_root, tmp_path / "out", "top"), capsys, "'top'", FRONT, WRIST)
    assert "info.json" in line
    line = _fails_in_one_line(_argv(lerobot_root, tmp_path / "out", "action"), capsys, "not as video")
    assert not (tmp_path / "out").exists()


def test_not_v3(broken: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_info(broken, codebase_version="v2.1")
    _fails_in_one_line(_argv(broken, tmp_path / "out"), capsys, "codebase_version 'v2.1'", "v3")


def test_missing_shard_leaves_the_output_as_it_was(
    broken: Path, imported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = Path(shutil.copytree(imported, tmp_path / "existing"))
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    (broken / f"videos/{WRIST}/chunk-000/file-001.mp4").unlink()
    _fails_in_one_line(_argv(broken, out, WRIST), capsys, "file-001.mp4", "missing video shard")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing", "so100_demo"]  # no staging folder
    (broken / "data/chunk-000/file-000.parquet").unlink()
    _fails_in_one_line(_argv(broken, out), capsys, "file-000.parquet", "missing data shard")


def test_episode_not_in_the_dataset(
    lerobot_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [*_argv(lerobot_root, tmp_path / "out"), "--episodes", "0,7"]
    _fails_in_one_line(argv, capsys, "episode 7 not in the dataset", "0..1")
    _fails_in_one_line([*argv[:-1], "0,x"], capsys, "--episodes", "'0,x'")
    assert not (tmp_path / "out").exists()


def test_uneven_rate_is_warned(broken: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """At 25 fps no whole stride gives 0.15 s: stride 4 (0.16 s) is used, recorded and warned about.
    Episode 1 (30 frames) is too short for the 33-frame span, so only episode 0 is imported."""
    write_info(broken, fps=25)
    argv = [*_argv(broken, tmp_path / "out"), "--episodes", "0"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "acrossvam: warning:" in err and "stride 4" in err
    assert open_dataset(tmp_path / "out")["so100_demo-front-ep0-w00"].record.frame_stride == 4
