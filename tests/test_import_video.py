"""Plain-video import: a folder of .mp4 files with NAME.txt instructions or a JSON mapping."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.common.metrics import psnr
from acrossvam_core.data import open_dataset
from acrossvam_core.data.importing import fit_frames
from acrossvam_core.data.validate import validate_dataset
from acrossvam_viz.cli import main
from tests.lerobot_fixture import decode_all, encode_mp4, moving_shapes
from tests.test_cli import _fails_in_one_line

# name: (fps, frames); at 20 fps stride 3 (span 25): 2 windows; at 10 fps stride 2 (span 17): 1 window
VIDEOS = {"pick red": (20, 52), "wave": (10, 20)}
TEXTS = {"pick red": "pick up the red cube\n", "wave": "  "}


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("videos")
    for i, (name, (fps, n)) in enumerate(VIDEOS.items()):
        encode_mp4(src / f"{name}.mp4", moving_shapes(n, seed=i, height=80, width=120), fps)
        (src / f"{name}.txt").write_text(TEXTS[name], encoding="utf-8")
    return src


def test_round_trip(videos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    assert main(["data", "import-video", str(videos), "--out", str(out), "--robot", "ur5e"]) == 0
    captured = capsys.readouterr()
    assert "10 fps has no whole stride" in captured.err and "wave.mp4" in captured.err  # 10 fps: 0.2 s
    assert "imported 3 clips from 2 videos" in captured.out
    ds = open_dataset(out)
    assert [c.clip_id for c in ds] == ["pick_red-w00", "pick_red-w01", "wave-w00"]
    for i, (name, (fps, n)) in enumerate(VIDEOS.items()):
        reference = decode_all(videos / f"{name}.mp4")
        written = moving_shapes(n, seed=i, height=80, width=120)
        for clip in (c for c in ds if c.record.provenance["video"] == f"{name}.mp4"):
            rec, idx = clip.record, clip.record.provenance["source_frames"]
            assert (rec.fps, rec.frame_stride) == (fps, 3 if fps == 20 else 2)
            assert (rec.split, rec.robot, rec.source, rec.has_masks) == ("test", "ur5e", "video", False)
            assert clip.instruction == TEXTS[name].strip()
            assert ("empty_instruction" in rec.flags) == (name == "wave")
            # the importer decodes with OpenCV (as the DROID import); PyAV's decode is the reference
            assert np.min(psnr(clip.frames, fit_frames(reference[idx]))) > 40
            assert np.min(psnr(clip.frames, fit_frames(written[idx]))) > 30
    assert validate_dataset(out, progress=False).clips == 3


def test_mapping_file_replaces_the_txt_files(videos: Path, tmp_path: Path) -> None:
    mapping = tmp_path / "instructions.json"
    mapping.write_text(json.dumps({"pick red.mp4": "grasp it", "wave.mp4": "wave hello"}), encoding="utf-8")
    out = tmp_path / "ds"
    argv = ["-q", "data", "import-video", str(videos), "--out", str(out), "--instructions", str(mapping)]
    assert main([*argv, "--split", "val", "--max-windows", "1"]) == 0
    ds = open_dataset(out)
    assert {c.clip_id: c.instruction for c in ds} == {"pick_red-w00": "grasp it", "wave-w00": "wave hello"}
    assert {c.record.split for c in ds} == {"val"}


def test_errors_are_one_line(videos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    mapping = tmp_path / "instructions.json"
    mapping.write_text(json.dumps({"wave.mp4": "wave"}), encoding="utf-8")
    argv = ["data", "import-video", str(videos), "--out", str(out)]
    _fails_in_one_line([*argv, "--instructions", str(mapping)], capsys, "no instruction for 'pick red.mp4'")
    _fails_in_one_line(["data", "import-video", str(tmp_path), "--out", str(out)], capsys, "no .mp4 files")
    lone = tmp_path / "lone"
    lone.mkdir()
    encode_mp4(lone / "a.mp4", moving_shapes(30, seed=0), 20)
    _fails_in_one_line(["data", "import-video", str(lone), "--out", str(out)], capsys, "a.txt", "missing")
    (lone / "a.txt").write_text("go", encoding="utf-8")
    encode_mp4(lone / "b.mp4", moving_shapes(12, seed=0), 20)
    (lone / "b.txt").write_text("go", encoding="utf-8")
    _fails_in_one_line(["data", "import-video", str(lone), "--out", str(out)], capsys, "b.mp4", "12 frames")
    assert not out.exists()  # a.mp4 imported fine, but nothing is written unless every video does
