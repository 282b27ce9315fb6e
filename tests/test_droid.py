"""DROID import on the fixture episodes (real clips, CC-BY-4.0)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data import DataError, open_dataset
from acrossvam_core.data.droid import import_droid, read_video
from acrossvam_core.data.importing import (
    camera_kind,
    fit_frames,
    letterbox_box,
    letterbox_resize,
    square_resize,
)
from acrossvam_core.data.validate import validate_dataset
from acrossvam_viz.cli import main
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
    clip = ds["droid-val-899-v0-w01"]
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


# Views, fitting, frame step and atomicity ------------------------------------------------------------
def _copy_source(src: Path, tmp_path: Path) -> Path:
    out = Path(shutil.copytree(src, tmp_path / "src"))
    for p in out.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_every_view_by_default_with_the_view_in_ids_and_the_wrist_flagged(
    droid_three_views: Path, tmp_path: Path
) -> None:
    report = import_droid(droid_three_views, tmp_path / "ds", max_windows=2, progress=False)
    ds = open_dataset(tmp_path / "ds")
    assert report.episodes == 2 and report.clips == len(ds) == 2 * 3 * 2
    assert "droid-val-199-v0-w00" in ds and "droid-val-199-v1-w00" in ds and "droid-val-199-v2-w01" in ds
    for clip in ds:
        view = clip.record.provenance["view"]
        assert f"-v{view}-" in clip.clip_id
        wrist = view == 2
        assert (clip.record.provenance["camera"] == "wrist") == wrist
        assert ("wrist_camera" in clip.record.flags) == wrist
        assert camera_kind(clip.record.provenance, clip.record.flags) == ("wrist" if wrist else "static")
    # The three views of one window hold the three different videos (no view stands in for another).
    v0, v1, v2 = (ds[f"droid-val-199-v{v}-w00"].frames for v in range(3))
    assert np.abs(v0.astype(int) - v1[:, :, ::-1]).mean() < 3 and np.abs(v0.astype(int) - v1).mean() > 10
    assert np.abs(v0.astype(int) - v2).mean() > 10
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["views"] == [0, 1, 2] and info["cameras"] == {"0": "exterior", "1": "exterior", "2": "wrist"}


def test_a_second_view_never_overwrites_the_first(droid_three_views: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    import_droid(droid_three_views, out, views=[0], progress=False)
    before = _files(out / "clips")
    import_droid(droid_three_views, out, views=[1], progress=False)
    after = _files(out / "clips")
    assert {k: after[k] for k in before} == before, "view 0's clips are untouched"
    ds = open_dataset(out)
    assert len(ds) == 2 * (6 + 3) and {c.record.provenance["view"] for c in ds} == {0, 1}
    imports = json.loads((out / "dataset.json").read_text())["imports"]
    assert [i["views"] for i in imports] == [[0], [1]]
    # The same view again: refused in one line, the folder as it was (also with other windows cut).
    snapshot = _files(out)
    with pytest.raises(DataError, match=r"already holds clip 'droid-train-0-v1-w00'.*--replace"):
        import_droid(droid_three_views, out, views=[1], split="test", progress=False)
    assert _files(out) == snapshot and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_letterbox_geometry() -> None:
    assert letterbox_box(192, 320) == (0, 25, 128, 102)  # DROID's 320×192: a 128×77 band
    assert letterbox_box(320, 192) == (25, 0, 102, 128)
    assert letterbox_box(64, 64) == (0, 0, 128, 128)
    frames = np.full((2, 192, 320, 3), 200, np.uint8)
    frames[:, :, :40] = 10  # a dark strip at the left edge: the letterbox keeps it, the crop drops it
    box = fit_frames(frames)
    assert box.shape == (2, 128, 128, 3)
    assert (box[:, :25] == 0).all() and (box[:, 102:] == 0).all()
    assert (box[:, 25:102, 20:] == 200).all() and (box[:, 25:102, :15] == 10).all()
    crop = fit_frames(frames, "crop")
    assert (crop == 200).all() and np.array_equal(crop, square_resize(frames))
    with pytest.raises(DataError, match="fit must be one of letterbox, crop"):
        fit_frames(frames, "stretch")


def test_imported_frames_are_letterboxed_by_default_and_cropped_on_request(
    droid_three_views: Path, tmp_path: Path
) -> None:
    import_droid(droid_three_views, tmp_path / "box", views=[0], max_windows=1, progress=False)
    import_droid(droid_three_views, tmp_path / "crop", views=[0], max_windows=1, fit="crop", progress=False)
    source, _ = read_video(droid_three_views / "videos" / "val" / "199" / "0.mp4")
    box, crop = (open_dataset(tmp_path / n)["droid-val-199-v0-w00"] for n in ("box", "crop"))
    idx = box.record.provenance["source_frames"]
    prov = box.record.provenance
    assert (prov["fit"], prov["content_box"]) == ("letterbox", [0, 25, 128, 102])
    assert prov["source_size"] == [320, 192]
    np.testing.assert_array_equal(box.frames, letterbox_resize(source[idx]))
    assert (box.frames[:, :25] == 0).all() and (box.frames[:, 102:] == 0).all()
    assert box.frames[:, 25:102].mean() > 20
    assert crop.record.provenance["fit"] == "crop" and "content_box" not in crop.record.provenance
    np.testing.assert_array_equal(crop.frames, square_resize(source[idx]))


def test_frame_step_is_recorded_and_warned_about(
    droid_three_views: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main(["data", "import-droid", str(droid_three_views), "--out", str(out), "--views", "0"]) == 0
    captured = capsys.readouterr()
    err = captured.err
    assert "views 0; letterbox into 128²; 0.200 s per step at 5 fps" in captured.out
    assert err.count("acrossvam: warning:") == 1, "one warning per frame rate, not per episode"
    assert "5 fps has no whole stride for 0.15 s; using stride 1 (0.200 s between window frames" in err
    ds = open_dataset(out)
    assert {c.record.extra["frame_step_s"] for c in ds} == {0.2}
    assert json.loads((out / "dataset.json").read_text())["frame_step_s"] == [0.2]


def test_a_failing_view_leaves_nothing_half_written(
    droid_three_views: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _copy_source(droid_three_views, tmp_path)
    out = tmp_path / "ds"
    (src / "videos" / "val" / "199" / "2.mp4").unlink()  # one view of one episode missing
    argv = ["data", "import-droid", str(src), "--out", str(out)]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("acrossvam: error: ") and "val/199/2.mp4: missing video (view 2" in line
    assert not out.exists()
    # An existing folder, and a corrupt video met after other episodes were written: as it was.
    import_droid(src, out, views=[0], progress=False)
    before = _files(out)
    video = src / "videos" / "val" / "199" / "1.mp4"
    video.write_bytes(video.read_bytes()[:300])
    with pytest.raises(DataError, match=r"val/199/1\.mp4"):
        import_droid(src, out, views=[1], progress=False)
    assert _files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "src"], "no staging folder is left behind"
