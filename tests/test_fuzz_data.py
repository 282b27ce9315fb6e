"""Untrusted datasets and checkpoints (issue #19): every bad input is one DataError/CheckpointError line
(exit 2 from the CLI), and nothing on disk is deleted or left half-written."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from acrossvam_core.data import DataError, open_dataset
from acrossvam_core.data.droid import import_droid
from acrossvam_core.data.format import ClipRecord, clip_done, write_clip, write_manifest
from acrossvam_core.data.validate import validate_dataset
from acrossvam_core.model.checkpoint import CheckpointError, read_config, save_checkpoint
from acrossvam_core.model.config import get_preset
from acrossvam_core.model.dynamics import ParticleDynamics
from tests.conftest import DROID_FIXTURE
from tests.test_dataset import _arrays, _record

COMMITTED = Path(__file__).resolve().parents[1] / "checkpoints" / "simvrs-default"


def _one_line(err: BaseException) -> str:
    msg = str(err)
    assert msg and "\n" not in msg
    return msg


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), to show nothing was deleted or changed."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from acrossvam_viz.cli import main

    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err[-1] if err else ""


def _edit_record(root: Path, clip: str, **fields: Any) -> None:
    """Change fields of one manifest line (and nothing else)."""
    path = root / "manifest.jsonl"
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        rec = json.loads(line)
        if rec["clip_id"] == clip:
            rec.update(fields)
            lines[i] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture()
def ds(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    for i, split in enumerate(("train", "val", "test")):
        write_clip(root, _record(f"c{i}", split=split, has_states=True), _arrays_states(rng))
    write_manifest(root, {"name": "fuzz"})
    (root / "keep.txt").write_text("not part of any clip")
    return root


def _arrays_states(rng: np.random.Generator) -> dict[str, np.ndarray]:
    arrays = _arrays(rng)
    arrays["ee"] = rng.random((9, 1, 3)).astype(np.float32)
    arrays["gripper"] = rng.random((9, 1)).astype(np.float32)
    return arrays


# 1. Names that become paths; symlinks out of the dataset ------------------------------------------
@pytest.mark.parametrize("clip_id", [".", "..", "", "a/b", "..\\x", "a\0b", "/etc"])
def test_unsafe_clip_ids_are_refused_and_nothing_is_deleted(ds: Path, clip_id: str) -> None:
    before = _snapshot(ds)
    with pytest.raises(DataError, match="bad clip_id") as info:
        write_clip(ds, _record(clip_id), _arrays(np.random.default_rng(1)))
    _one_line(info.value)
    assert _snapshot(ds) == before
    with pytest.raises(DataError, match="bad clip_id"):
        clip_done(ds, clip_id)
    _edit_record(ds, "c1", clip_id=clip_id)
    with pytest.raises(DataError, match="bad clip_id"):
        open_dataset(ds)


def test_symlinked_clip_folder_outside_the_dataset_is_refused(
    ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.move(ds / "clips" / "c1", outside / "c1")
    (ds / "clips" / "c1").symlink_to(outside / "c1")
    with pytest.raises(DataError, match="symlink resolves outside the dataset") as info:
        open_dataset(ds)
    assert "clips/c1" in _one_line(info.value)
    code, line = _cli(["data", "validate", str(ds)], capsys)
    assert code == 2 and "symlink resolves outside the dataset" in line
    with pytest.raises(DataError, match="symlink"):  # never replaced through the link either
        write_clip(ds, _record("c1"), _arrays(np.random.default_rng(1)))
    assert sorted(p.name for p in (outside / "c1").iterdir()) == sorted(
        ["depth.npy", "ee.npy", "frames.npy", "gripper.npy", "masks.npy", "meta.json"]
    )


def test_symlinked_array_file_outside_is_refused_inside_is_fine(ds: Path, tmp_path: Path) -> None:
    depth = ds / "clips" / "c1" / "depth.npy"
    inside = ds / "shared-depth.npy"
    shutil.move(depth, inside)
    depth.symlink_to(inside)  # a link that stays inside the dataset is allowed
    assert validate_dataset(ds, progress=False).clips == 3
    outside = tmp_path / "depth.npy"
    shutil.move(inside, outside)
    depth.unlink()
    depth.symlink_to(outside)
    with pytest.raises(DataError, match=r"depth\.npy: symlink resolves outside"):
        validate_dataset(ds, progress=False)


# 2. Non-finite depth and states, empty masks, zero clips -------------------------------------------
@pytest.mark.parametrize(
    ("name", "value"), [("depth", np.nan), ("depth", np.inf), ("ee", np.nan), ("gripper", -np.inf)]
)
def test_non_finite_depth_and_states_are_refused(ds: Path, name: str, value: float) -> None:
    path = ds / "clips" / "c1" / f"{name}.npy"
    arr = np.load(path)
    arr.flat[5] = value
    np.save(path, arr)
    with pytest.raises(DataError, match=f"{name}.npy: {name} has 1 non-finite values") as info:
        validate_dataset(ds, progress=False)
    _one_line(info.value)
    arrays = _arrays_states(np.random.default_rng(3))
    arrays[name].flat[0] = value
    with pytest.raises(DataError, match="non-finite"):
        write_clip(ds, _record("c9", has_states=True), arrays)
    assert not (ds / "clips" / "c9").exists()


def test_all_empty_masks_where_masks_are_claimed(ds: Path) -> None:
    np.save(ds / "clips" / "c2" / "masks.npy", np.zeros((9, 3, 128, 128), bool))
    with pytest.raises(DataError, match=r"masks\.npy: robot mask empty in every frame") as info:
        validate_dataset(ds, progress=False)
    _one_line(info.value)


def test_eval_of_an_empty_split_is_one_line(
    ds: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for clip in ("c0", "c1"):  # keep only the test clip, then ask for the (now empty) val split
        _edit_record(ds, clip, split="train")
    argv = ["eval", "--data", str(ds), "--checkpoint", str(COMMITTED), "--out", str(tmp_path / "out")]
    code, line = _cli([*argv, "--split", "val"], capsys)
    assert code == 2 and "split 'val' has 0 clips: nothing to score (clips: train 2, val 0, test 1)" in line
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_undefined_metrics_are_null_in_metrics_json_and_explained_in_the_report(tmp_path: Path) -> None:
    """A static clip (persistence error 0): the reduction is undefined -> null / n/a, never NaN."""
    from acrossvam_core.eval.protocol import run_evaluation

    root = tmp_path / "static"
    write_clip(root, _record("s0", split="test"), _arrays(np.random.default_rng(0)))
    write_manifest(root, {"name": "static"})
    out = tmp_path / "out"
    run_evaluation(root, COMMITTED, out, seeds=(0,), particles="masks", progress=False)
    text = (out / "metrics.json").read_text()

    def refuse(const: str) -> None:
        raise AssertionError(f"metrics.json holds {const}")

    metrics = json.loads(text, parse_constant=refuse)
    assert metrics["trajectory"]["standard"]["persistence_error"] == 0.0
    assert metrics["trajectory"]["standard"]["reduction_pct"] is None
    report = (out / "report.md").read_text()
    assert "nan%" not in report and "+nan" not in report
    assert "| standard | 1 | 0.0000 |" in report and "n/a: not computed or undefined" in report


# 3. Headers, encodings, lone surrogates -------------------------------------------------------------
def _write_header(path: Path, descr: str, shape: tuple[int, ...], payload: bytes = b"") -> None:
    with path.open("wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
        f.write(payload)


@pytest.mark.parametrize(
    ("name", "descr", "shape", "expect"),
    [
        ("frames", "|u1", (9, 128, 128, 3 * 10**7), "frames has shape (9, 128, 128, 30000000)"),
        ("ee", "<f4", (9, 10**9, 3), "header says 108000000000 bytes of data"),
        ("depth", "<f8", (9, 128, 128), "depth has dtype float64, expected float16"),
        ("masks", "|O", (9, 3, 128, 128), "masks has dtype object"),
    ],
)
def test_npy_header_is_checked_before_allocating(
    ds: Path, name: str, descr: str, shape: tuple[int, ...], expect: str
) -> None:
    _write_header(ds / "clips" / "c1" / f"{name}.npy", descr, shape, b"\0" * 64)
    with pytest.raises(DataError) as info:
        validate_dataset(ds, progress=False)
    assert f"c1/{name}.npy" in _one_line(info.value) and expect in str(info.value)


@pytest.mark.parametrize("file", ["manifest.jsonl", "dataset.json", "clips/c1/meta.json"])
def test_non_utf8_files_name_the_file(ds: Path, file: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = ds / file
    path.write_bytes(b"\xff\xfe" + path.read_bytes())
    with pytest.raises(DataError, match="not valid UTF-8") as info:
        if file.endswith("meta.json"):
            write_manifest(ds, {"name": "x"})  # rebuilding the manifest reads every meta.json
        else:
            open_dataset(ds)
    assert str(path) in _one_line(info.value)
    if file == "manifest.jsonl":
        code, line = _cli(["data", "validate", str(ds)], capsys)
        assert code == 2 and f"{path}: not valid UTF-8" in line


def test_lone_surrogate_instruction_is_refused_at_load_and_sanitised_by_the_tower(ds: Path) -> None:
    from acrossvam_core.model.text import RandomLabelTower, build_text_tower

    _edit_record(ds, "c1", instruction="move \ud800 left")  # json.dumps writes the escape "\ud800"
    assert "\\ud800" in (ds / "manifest.jsonl").read_text()
    with pytest.raises(DataError, match="field 'instruction' is not valid Unicode") as info:
        open_dataset(ds)
    assert "clip c1" in _one_line(info.value)
    minilm = build_text_tower("minilm")
    vec = minilm.encode(["move \ud800 left"])  # raised TypeError inside the tokenizer before
    assert vec.shape == (1, 384) and np.isfinite(vec).all()
    np.testing.assert_array_equal(vec, minilm.encode(["move \ufffd left"]))
    rand = RandomLabelTower(dim=8)
    np.testing.assert_array_equal(rand.encode(["a\udc80"]), rand.encode(["a\ufffd"]))


# 4. Field types in the manifest and dataset.json ---------------------------------------------------
@pytest.mark.parametrize(
    ("fields", "expect"),
    [
        ({"has_masks": "false"}, "field 'has_masks' must be true or false, got str 'false'"),
        ({"flags": "no_masks"}, "field 'flags' must be a list of strings, got str 'no_masks'"),
        ({"flags": ["ok", 3]}, "field 'flags' must be a string, got int 3"),
        ({"group": [1]}, "field 'group' must be a string or null, got list [1]"),
        ({"instruction": ["move left"]}, "field 'instruction' must be a string"),
        ({"fps": True}, "field 'fps' must be a number, got bool True"),
        ({"fps": "20"}, "field 'fps' must be a number"),
        ({"num_frames": 9.0}, "field 'num_frames' must be an integer, got float 9.0"),
        ({"frame_stride": None}, "field 'frame_stride' must be an integer"),
        ({"provenance": "sim"}, "field 'provenance' must be an object"),
        ({"task": 1}, "field 'task' must be an object or null"),
        ({"extra": []}, "field 'extra' must be an object"),
        ({"split": 1}, "field 'split' must be a string"),
    ],
)
def test_manifest_field_types(ds: Path, fields: dict[str, Any], expect: str) -> None:
    _edit_record(ds, "c1", **fields)
    with pytest.raises(DataError) as info:
        validate_dataset(ds, progress=False)
    msg = _one_line(info.value)
    assert "manifest.jsonl:2: clip c1" in msg and expect in msg


@pytest.mark.parametrize(
    ("fields", "expect"),
    [
        ({"version": "1"}, "field 'version' must be an integer"),
        ({"name": 3}, "field 'name' must be a string"),
    ],
)
def test_dataset_json_field_types(ds: Path, fields: dict[str, Any], expect: str) -> None:
    path = ds / "dataset.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))
    with pytest.raises(DataError, match=expect) as info:
        open_dataset(ds)
    assert str(path) in _one_line(info.value)


def test_record_types_are_checked_on_write_too(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="field 'has_masks' must be true or false"):
        write_clip(tmp_path, _record("x", has_masks=1), _arrays(np.random.default_rng(0)))
    assert not (tmp_path / "clips" / "x").exists()
    assert isinstance(_record("ok"), ClipRecord)


# 5. DROID: mismatched counts, typed annotation, atomic import --------------------------------------
def _droid_src(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    shutil.copytree(DROID_FIXTURE, src)
    for p in src.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return src


def _edit_annotation(src: Path, rel: str, **fields: Any) -> Path:
    path = src / "annotation" / rel
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))
    return path


def test_droid_mismatched_counts_are_refused(tmp_path: Path) -> None:
    src = _droid_src(tmp_path)
    ann = json.loads((src / "annotation" / "train" / "2.json").read_text())
    _edit_annotation(src, "train/2.json", states=ann["states"][:-3])
    with pytest.raises(DataError) as info:
        import_droid(src, tmp_path / "out", progress=False)
    msg = _one_line(info.value)
    assert "episode train/2 has 137 video frames, 134 state rows; they must match" in msg
    assert not (tmp_path / "out").exists() and os.listdir(tmp_path) == ["src"]


@pytest.mark.parametrize(
    ("fields", "expect"),
    [
        ({"texts": "Move the banana"}, "field 'texts' must be a list, got str"),
        ({"texts": [3]}, "field 'texts' must be a string, got int 3"),
        ({"states": [[0.0] * 7, "x"]}, "'states' must be a list of equal-length rows of numbers"),
        ({"states": [[float("nan")] * 7] * 33}, "'states' has non-finite values"),
    ],
)
def test_droid_annotation_types(tmp_path: Path, fields: dict[str, Any], expect: str) -> None:
    src = _droid_src(tmp_path)
    path = _edit_annotation(src, "val/199.json", **fields)
    with pytest.raises(DataError, match=expect) as info:
        import_droid(src, tmp_path / "out", progress=False)
    assert str(path) in _one_line(info.value)


def test_droid_non_utf8_annotation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _droid_src(tmp_path)
    path = src / "annotation" / "train" / "3.json"
    path.write_bytes(path.read_bytes().replace(b'"texts"', b'"t\xe9xts"'))
    code, line = _cli(["data", "import-droid", str(src), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and f"{path}: not valid UTF-8" in line
    assert not (tmp_path / "out").exists()


def test_failed_droid_import_leaves_an_existing_dataset_as_it_was(
    tmp_path: Path, droid_dataset: Path
) -> None:
    out = tmp_path / "out"
    shutil.copytree(droid_dataset, out)
    (out / ".cache").mkdir()
    (out / ".cache" / "note").write_text("kept")
    before = _snapshot(out)
    src = _droid_src(tmp_path)
    video = src / "videos" / "val" / "899" / "0.mp4"  # the last episode fails, after five were written
    video.write_bytes(video.read_bytes()[:300])
    with pytest.raises(DataError, match=r"val/899/0\.mp4"):
        import_droid(src, out, split="test", replace=True, progress=False)
    assert _snapshot(out) == before
    assert sorted(os.listdir(tmp_path)) == ["out", "src"], "no staging folder is left behind"
    # The same clips again: refused (nothing is overwritten silently), the folder as it was.
    shutil.rmtree(src / "videos" / "val" / "899")
    (src / "annotation" / "val" / "899.json").unlink()
    with pytest.raises(DataError, match=r"already holds clip 'droid-train-0-v0-w00'.*--replace"):
        import_droid(src, out, split="test", max_windows=1, progress=False)
    assert _snapshot(out) == before
    # With replace, a successful import into the same folder extends it and keeps what was there.
    report = import_droid(src, out, split="test", max_windows=1, replace=True, progress=False)
    ds = open_dataset(out)
    assert report.episodes == 5 and len(ds) == len(open_dataset(droid_dataset))
    assert (out / ".cache" / "note").read_text() == "kept" and ds["droid-val-899-v0-w00"].split == "val"
    assert ds["droid-train-0-v0-w00"].split == "test"
    assert sorted(os.listdir(tmp_path)) == ["out", "src"]


# 6. The particle cache follows the clips' file contents --------------------------------------------
def test_particle_cache_is_rebuilt_after_masks_change(ds: Path) -> None:
    from acrossvam_core.common.cache import build_particle_cache
    from acrossvam_core.model.geometry import mask_geometry
    from acrossvam_core.model.world_model import build_model

    codec = build_model(get_preset("tiny")).codec
    folder = ds / ".cache"
    first = build_particle_cache(open_dataset(ds), codec, "h", folder, progress=False)
    again = build_particle_cache(open_dataset(ds), codec, "h", folder, progress=False)
    np.testing.assert_array_equal(first.geometry, again.geometry)
    assert len(list(folder.glob("*.npz"))) == 1
    path = ds / "clips" / "c1" / "masks.npy"
    masks = np.load(path)
    masks = np.roll(masks, 17, axis=-1)  # same clip ids, new geometry
    np.save(path, masks)
    ds2 = open_dataset(ds)
    rebuilt = build_particle_cache(ds2, codec, "h", folder, progress=False)
    i = rebuilt.index(["c1"])[0]
    np.testing.assert_array_equal(rebuilt.geometry[i], mask_geometry(masks, ds2["c1"].depth))
    assert not np.array_equal(rebuilt.geometry[i], first.geometry[i])


# 7. Checkpoints --------------------------------------------------------------------------------------
def _saved(tmp_path: Path, fill: float | None = None) -> Path:
    config = get_preset("tiny")
    torch.manual_seed(0)
    model = ParticleDynamics(config.dynamics)
    if fill is not None:
        with torch.no_grad():
            for p in model.parameters():
                p.fill_(fill)
    return save_checkpoint(tmp_path / "ck", {"dynamics": model}, config, {})


def test_committed_checkpoint_loads_and_a_legacy_one_too(tmp_path: Path) -> None:
    """The committed checkpoint records and passes its weights hash; a folder written before the
    hash existed (the same files without it) is still accepted."""
    import shutil

    from acrossvam_core.model.world_model import load_checkpoint

    _, doc = read_config(COMMITTED)
    assert len(doc["weights_sha256"]) == 64
    loaded = load_checkpoint(COMMITTED)
    assert loaded.model.config.name == "default" and len(loaded.hash) == 64
    legacy = tmp_path / "legacy"
    shutil.copytree(COMMITTED, legacy)
    config = json.loads((legacy / "config.json").read_text())
    del config["weights_sha256"]
    (legacy / "config.json").write_text(json.dumps(config))
    assert load_checkpoint(legacy).model.config == loaded.model.config  # its hash covers the config file


def test_flipped_weight_bytes_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from acrossvam_core.model.checkpoint import load_checkpoint

    folder = _saved(tmp_path)
    assert len(read_config(folder)[1]["weights_sha256"]) == 64
    load_checkpoint(folder)
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-5] ^= 0x40  # a bit inside the last tensor's data: still a valid safetensors file
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256 differs from the weights_sha256") as info:
        load_checkpoint(folder)
    assert str(weights) in _one_line(info.value)


@pytest.mark.parametrize("recorded", [True, False])
def test_non_finite_weights_are_refused(tmp_path: Path, recorded: bool) -> None:
    from acrossvam_core.model.checkpoint import load_checkpoint

    folder = _saved(tmp_path, fill=float("nan"))
    if not recorded:  # as an older checkpoint without weights_sha256
        path = folder / "config.json"
        doc = json.loads(path.read_text())
        del doc["weights_sha256"]
        path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"tensor 'dynamics\..*' has non-finite values") as info:
        load_checkpoint(folder)
    _one_line(info.value)


def test_tiny_config_beside_default_weights_names_the_tensor(
    tmp_path: Path, ds: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from acrossvam_core.model.world_model import load_checkpoint

    folder = tmp_path / "mixed"
    shutil.copytree(COMMITTED, folder)
    path = folder / "config.json"
    doc = json.loads(path.read_text())
    doc["config"] = get_preset("tiny").to_dict()
    path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"tensor '[^']+' has shape \(.*\), but the model") as info:
        load_checkpoint(folder)
    assert "model.safetensors" in _one_line(info.value)
    argv = ["eval", "--data", str(ds), "--checkpoint", str(folder), "--out", str(tmp_path / "out")]
    code, line = _cli(argv, capsys)
    assert code == 2 and "weights and config do not match" in line
    assert not (tmp_path / "out" / "metrics.json").exists()
