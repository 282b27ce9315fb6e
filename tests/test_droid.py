"""DROID import on the fixture episodes (real clips, CC-BY-4.0)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data import DataError, open_dataset
from acrossvam_core.data.droid import import_droid
from acrossvam_core.data.validate import validate_dataset
from tests.conftest import DROID_FIXTURE


def test_all_six_episodes_import_as_valid_clips(droid_dataset: Path) -> None:
    report = validate_dataset(droid_dataset, progress=False)
    ds = open_dataset(droid_dataset)
    episodes = {c.record.provenance["episode_id"] for c in ds}
    assert episodes == {0, 1, 2, 3, 199, 899}
    assert report.clips == len(ds) and report.clips_without_masks == len(ds)
    for clip in ds:
        assert clip.masks is None and not clip.has_masks and "no_masks" in clip.record.flags
        assert clip.frames.shape == (9, 128, 128, 3) and clip.frames.dtype == np.uint8
        assert clip.ee is not None and clip.ee.shape == (9, 1, 3)
        # 5 fps source: stride 1 (0.2 s) is the closest to SimVRS's 0.15 s window step.
        assert clip.record.frame_stride == 1 and clip.record.fps == pytest.approx(5.0)
        assert clip.record.provenance["licence"] == "CC-BY-4.0"


def test_empty_instruction_is_kept_and_flagged(droid_dataset: Path) -> None:
    ds = open_dataset(droid_dataset)
    ep0 = [c for c in ds if c.record.provenance["episode_id"] == 0]
    assert ep0 and all(c.instruction == "" and "empty_instruction" in c.record.flags for c in ep0)
    ep899 = [c for c in ds if c.record.provenance["episode_id"] == 899]
    assert all(c.instruction == "Move the banana to the right" for c in ep899)
    assert all("empty_instruction" not in c.record.flags for c in ep899)


def test_windows_follow_the_source_frames(droid_dataset: Path) -> None:
    ds = open_dataset(droid_dataset)
    clip = ds["droid-val-899-w01"]
    idx = clip.record.provenance["source_frames"]
    assert idx == list(range(9, 18))


def test_corrupt_video_fails_clearly(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(DROID_FIXTURE, src)
    video = src / "videos" / "train" / "1" / "0.mp4"
    video.chmod(0o644)
    video.write_bytes(video.read_bytes()[:300])
    with pytest.raises(DataError, match=r"train/1/0\.mp4"):
        import_droid(src, tmp_path / "out", progress=False)
