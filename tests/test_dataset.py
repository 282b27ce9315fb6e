"""AcrossVAM clip folders: writing, reading, validation and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data import DataError, open_dataset
from acrossvam_core.data.format import ClipRecord, write_clip, write_manifest
from acrossvam_core.data.validate import validate_dataset


def _record(clip_id: str, **kw: object) -> ClipRecord:
    base: dict[str, object] = dict(
        clip_id=clip_id,
        split="train",
        robot="panda",
        instruction="move left",
        protocol="standard",
        group=None,
        fps=20.0,
        frame_stride=3,
        source="test",
        provenance={"test": True},
        has_depth=True,
    )
    base.update(kw)
    return ClipRecord(**base)  # type: ignore[arg-type]


def _arrays(rng: np.random.Generator, t: int = 9) -> dict[str, np.ndarray]:
    masks = np.zeros((t, 3, 128, 128), bool)
    masks[:, 1, 20:60, 30:70] = True  # arm
    masks[:, 2, 60:70, 30:70] = True  # gripper
    masks[:, 0] = masks[:, 1] | masks[:, 2]
    return {
        "frames": rng.integers(0, 255, (t, 128, 128, 3), dtype=np.uint8),
        "masks": masks,
        "depth": rng.random((t, 128, 128)).astype(np.float16),
    }


@pytest.fixture()
def tiny_ds(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    for i, split in enumerate(("train", "train", "val", "test")):
        write_clip(tmp_path, _record(f"c{i}", split=split), _arrays(rng))
    write_manifest(tmp_path, {"name": "tiny"})
    return tmp_path


def test_round_trip_and_api(tiny_ds: Path) -> None:
    ds = open_dataset(tiny_ds)
    assert len(ds) == 4 and ds.clip_ids == ["c0", "c1", "c2", "c3"]
    assert [c.clip_id for c in ds.split("train")] == ["c0", "c1"]
    clip = ds["c2"]
    assert (clip.split, clip.robot, clip.protocol, clip.group) == ("val", "panda", "standard", None)
    assert clip.frames.shape == (9, 128, 128, 3) and clip.frames.dtype == np.uint8
    assert clip.masks is not None and clip.masks.dtype == np.bool_
    assert clip.depth is not None and clip.depth.dtype == np.float16
    assert clip.fps == pytest.approx(20 / 3)
    assert validate_dataset(tiny_ds, progress=False).clips == 4


def test_format_id_and_the_legacy_vrs_id(tiny_ds: Path) -> None:
    """Written as ``acrossvam-clips``; a folder whose dataset.json says ``vrs`` v1 (the old id) still
    opens; another id or version is refused in one line."""
    info_path = tiny_ds / "dataset.json"
    info = json.loads(info_path.read_text())
    assert (info["format"], info["version"]) == ("acrossvam-clips", 1)
    info_path.write_text(json.dumps({**info, "format": "vrs"}))
    assert len(open_dataset(tiny_ds)) == 4
    for bad in ({"format": "vrs", "version": 2}, {"format": "meta-vrs"}):
        info_path.write_text(json.dumps({**info, **bad}))
        with pytest.raises(DataError, match="expected 'acrossvam-clips' v1"):
            open_dataset(tiny_ds)


def test_write_rejects_inconsistent_masks(tmp_path: Path) -> None:
    arrays = _arrays(np.random.default_rng(1))
    arrays["masks"][0, 0] = False  # gripper no longer inside robot
    with pytest.raises(DataError, match="gripper mask not inside robot"):
        write_clip(tmp_path, _record("bad"), arrays)
    assert not (tmp_path / "clips").exists(), "a rejected clip must leave nothing behind"


def _one_line(err: BaseException) -> str:
    msg = str(err)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize(
    "damage, expect",
    [
        ("truncate_frames", "frames.npy: unreadable or truncated"),
        ("wrong_dtype", "frames has dtype float32"),
        ("short_clip", "frames has shape (5, 128, 128, 3)"),
        ("missing_field", "missing manifest field(s) robot"),
        ("bad_masks", "gripper mask not inside robot"),
        ("missing_file", "depth.npy: missing array file"),
        ("bad_json", "not valid JSON"),
    ],
)
def test_bad_input_fails_with_one_clear_line(tiny_ds: Path, damage: str, expect: str) -> None:
    clip = tiny_ds / "clips" / "c1"
    manifest = tiny_ds / "manifest.jsonl"
    if damage == "truncate_frames":
        data = (clip / "frames.npy").read_bytes()
        (clip / "frames.npy").write_bytes(data[: len(data) // 2])
    elif damage == "wrong_dtype":
        np.save(clip / "frames.npy", np.zeros((9, 128, 128, 3), np.float32))
    elif damage == "short_clip":
        np.save(clip / "frames.npy", np.zeros((5, 128, 128, 3), np.uint8))
    elif damage == "missing_field":
        lines = manifest.read_text().splitlines()
        rec = json.loads(lines[1])
        del rec["robot"]
        lines[1] = json.dumps(rec)
        manifest.write_text("\n".join(lines) + "\n")
    elif damage == "bad_masks":
        masks = np.load(clip / "masks.npy")
        masks[3, 0] = False
        np.save(clip / "masks.npy", masks)
    elif damage == "missing_file":
        (clip / "depth.npy").unlink()
    elif damage == "bad_json":
        manifest.write_text(manifest.read_text() + "{not json\n")
    with pytest.raises(DataError) as info:
        validate_dataset(tiny_ds, progress=False)
    assert expect in _one_line(info.value)


def test_short_record_rejected(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="need at least 9"):
        _record("x", num_frames=5).check("here")


def test_cli_prints_one_line_without_traceback(tiny_ds: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from acrossvam_viz.cli import main

    (tiny_ds / "clips" / "c0" / "masks.npy").write_bytes(b"garbage")
    assert main(["data", "validate", str(tiny_ds)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith("acrossvam: error:") and "masks.npy" in err and "Traceback" not in err


def test_interrupted_write_leaves_no_clip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    arrays = _arrays(np.random.default_rng(2))
    calls = {"n": 0}
    real_save = np.save

    def flaky_save(*a: object, **k: object) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        real_save(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(np, "save", flaky_save)
    with pytest.raises(KeyboardInterrupt):
        write_clip(tmp_path, _record("c9"), arrays)
    monkeypatch.undo()
    assert list((tmp_path / "clips").iterdir()) == []
    assert write_manifest(tmp_path, {}) == 0
    shutil.rmtree(tmp_path / "clips")
