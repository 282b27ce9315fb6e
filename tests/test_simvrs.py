"""SimVRS generator: the small preset rendered once per session (2 workers), then checked.

Checks the format (shapes, dtypes, mask parts), that instructions are true of the future frames,
the counterfactual protocol (shared context, diverging futures), determinism (same seed -> same
bytes, independent of worker count and of which splits are generated) and resume.
"""

from __future__ import annotations

import json
import shutil
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data.dataset import Dataset, open_dataset
from acrossvam_core.data.format import CONTEXT_FRAMES, IMAGE_SIZE, SPLITS, WINDOW, DataError
from acrossvam_core.data.simvrs import PRESETS, ROBOTS, GenerateReport, generate
from acrossvam_core.data.simvrs.instructions import paraphrases
from acrossvam_core.data.simvrs.plan import plan_split

DIRS = {
    "left": (0, 1, 0),
    "right": (0, -1, 0),
    "forward": (1, 0, 0),
    "backward": (-1, 0, 0),
    "up": (0, 0, 1),
    "down": (0, 0, -1),
}
A, B = CONTEXT_FRAMES - 1, WINDOW - 1  # last context frame, last frame


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, GenerateReport]:
    out = tmp_path_factory.mktemp("simvrs") / "small"
    report = generate(out, preset="small", seed=0, workers=2, progress=False)
    return out, report


@pytest.fixture(scope="module")
def ds(small: tuple[Path, GenerateReport]) -> Dataset:
    return open_dataset(small[0])


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_report_and_manifest(small: tuple[Path, GenerateReport], ds: Dataset) -> None:
    out, rep = small
    assert rep.written == rep.planned == rep.manifest_clips == len(ds) <= 30
    assert rep.skipped == 0 and rep.clips_per_s > 0
    info = json.loads((out / "dataset.json").read_text())
    assert (
        info["name"] == "simvrs-small"
        and info["seed"] == 0
        and info["created_by"] == "acrossvam data generate"
    )
    assert set(info["robots"]) <= set(ROBOTS) and info["holdout_robot"] is None
    assert len(ds.robots) >= 3
    for split in SPLITS:
        clips = ds.split(split)
        assert {c.protocol for c in clips} == {"standard", "counterfactual"}, split
    ids = ds.clip_ids
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    for c in ds:
        rec = c.record
        assert rec.source == "simvrs" and rec.fps == 20.0 and rec.frame_stride == 3
        assert rec.has_masks and rec.has_depth and rec.has_states and rec.task and c.instruction
        prov = rec.provenance
        assert prov["generator"] == "acrossvam simvrs" and prov["version"] == 1 and prov["preset"] == "small"
        assert np.allclose(
            np.asarray(prov["base_rotation"]) @ np.asarray(prov["base_rotation"]).T, np.eye(3), atol=1e-5
        )
        assert {"azimuth", "elevation", "distance", "lookat", "fovy"} <= set(prov["camera"])
        assert (c.group is None) == (c.protocol == "standard")


def test_shapes_and_dtypes(ds: Dataset) -> None:
    s = IMAGE_SIZE
    for c in ds:
        n_arms = 2 if c.robot == "aloha" else 1
        assert c.frames.shape == (WINDOW, s, s, 3) and c.frames.dtype == np.uint8
        assert c.masks is not None and c.masks.shape == (WINDOW, 3, s, s) and c.masks.dtype == np.bool_
        assert c.depth is not None and c.depth.shape == (WINDOW, s, s) and c.depth.dtype == np.float16
        assert np.isfinite(c.depth).all() and (c.depth > 0).all()
        assert c.ee is not None and c.ee.shape == (WINDOW, n_arms, 3) and c.ee.dtype == np.float32
        assert c.gripper is not None and c.gripper.shape == (WINDOW, n_arms) and c.gripper.dtype == np.float32
        assert ((c.gripper >= 0) & (c.gripper <= 1)).all()
        assert c.joints is not None and c.joints.shape[0] == WINDOW and c.joints.dtype == np.float32
        assert c.frames.std() > 10  # not a blank image


def test_masks_consistent_and_visible(ds: Dataset) -> None:
    nonempty = []
    for c in ds:
        m = c.masks
        assert m is not None
        robot, arm, grip = m[:, 0], m[:, 1], m[:, 2]
        assert not (grip & ~robot).any() and not (arm & grip).any() and not (arm & ~robot).any()
        assert ((arm | grip) == robot).all()  # arm = robot minus gripper
        nonempty.append(m.any(axis=(2, 3)))  # (T, 3)
    frac = np.concatenate(nonempty).mean(axis=0)
    assert (frac >= 0.9).all(), frac


def test_counterfactual_groups(ds: Dataset) -> None:
    groups = ds.groups()
    assert groups and len(groups) >= len(SPLITS)
    for gid, clips in groups.items():
        assert len(clips) >= 3, gid
        assert len({c.robot for c in clips}) == 1 and len({c.split for c in clips}) == 1
        assert len({json.dumps(c.record.task, sort_keys=True) for c in clips}) == len(clips), gid
        ref = clips[0]
        for c in clips[1:]:
            for name in ("frames", "masks", "depth", "ee", "gripper", "joints"):
                a, b = getattr(ref, name)[:CONTEXT_FRAMES], getattr(c, name)[:CONTEXT_FRAMES]
                assert a.tobytes() == b.tobytes(), (gid, c.clip_id, name)
        for a, b in combinations(clips, 2):
            assert not np.array_equal(a.frames[CONTEXT_FRAMES:], b.frames[CONTEXT_FRAMES:]), (
                a.clip_id,
                b.clip_id,
            )


def test_instructions_true_of_future(ds: Dataset) -> None:
    seen = set()
    for c in ds:
        task, prov = c.record.task, c.record.provenance
        assert task is not None
        seen.add(task["skill"])
        R = np.asarray(prov["base_rotation"], float)
        if task["skill"] == "move":
            u = R @ np.asarray(DIRS[task["direction"]], float)
            disp = (c.ee[B] - c.ee[A]).astype(float)  # (E, 3) world
            along = disp @ u
            across = np.linalg.norm(disp - along[:, None] * u, axis=1)
            assert (along > 0.05).all() and (across < 0.5 * along).all(), (c.clip_id, task, disp)
            dominant = np.abs(disp @ R).argmax(axis=1)  # largest base-frame axis
            assert (dominant == np.abs(DIRS[task["direction"]]).argmax()).all(), c.clip_id
        elif task["skill"] == "gripper":
            change = float(np.mean(c.gripper[B] - c.gripper[A]))
            assert change > 0.1 if task["action"] == "open" else change < -0.1, (c.clip_id, change)
        elif task["skill"] == "reach":
            chk = prov["checks"]
            assert chk["dist_after"] < chk["dist_before"] - 0.03, c.clip_id
            assert task["object"] in {o["name"] for o in prov["objects"]}
        elif task["skill"] == "push":
            assert prov["checks"]["object_along"] > 0.02, c.clip_id
            assert task["object"] in {o["name"] for o in prov["objects"]}
    assert {"move", "gripper"} <= seen


def test_same_seed_same_bytes_and_resume(small: tuple[Path, GenerateReport], tmp_path: Path) -> None:
    """Val regenerated alone in-process (workers=1, capped) matches the 2-worker run byte for byte;
    after deleting one clip folder a rerun writes only that clip, identical again."""
    out = tmp_path / "again"
    rep = generate(out, preset="small", seed=0, workers=1, splits=["val"], clips=4, progress=False)
    assert rep.written >= 3 and set(rep.per_split) == {"val"}
    clips = sorted((out / "clips").iterdir())
    for folder in clips:
        assert _files(folder) == _files(small[0] / "clips" / folder.name), folder.name
    victim = clips[1]
    before = {f.name: (f / "meta.json").stat().st_mtime_ns for f in clips if f != victim}
    shutil.rmtree(victim)
    rep2 = generate(out, preset="small", seed=0, workers=1, splits=["val"], clips=4, progress=False)
    assert (rep2.written, rep2.skipped) == (1, rep.written - 1)
    assert _files(victim) == _files(small[0] / "clips" / victim.name)
    assert {f.name: (f / "meta.json").stat().st_mtime_ns for f in clips if f != victim} == before


def test_split_alone_equals_split_with_others(small: tuple[Path, GenerateReport], tmp_path: Path) -> None:
    out = tmp_path / "test_only"
    rep = generate(out, preset="small", seed=0, workers=2, splits=["test"], progress=False)
    assert rep.written == small[1].per_split["test"]
    for folder in sorted((out / "clips").iterdir()):
        assert _files(folder) == _files(small[0] / "clips" / folder.name), folder.name


def test_refuses_to_mix_seeds(small: tuple[Path, GenerateReport]) -> None:
    with pytest.raises(DataError, match="seed"):
        generate(small[0], preset="small", seed=1, progress=False)
    with pytest.raises(ValueError, match="preset"):
        generate(small[0], preset="nope", progress=False)


def test_plan_holdout_caps_and_ratio() -> None:
    plan = plan_split
    for split in ("train", "val"):
        assert "jaco" not in {u.robot for u in plan("default", 0, split, holdout_robot="jaco")}
    assert "jaco" in {u.robot for u in plan("default", 0, "test", holdout_robot="jaco")}
    assert plan("default", 0, "test", holdout_robot="jaco") == plan("default", 0, "test")
    full = plan("default", 3, "train")
    capped = plan("default", 3, "train", clips=50)
    assert capped == full[: len(capped)] and 47 <= sum(u.size for u in capped) <= 50
    n = {"standard": 0, "counterfactual": 0}
    for u in full:
        n[u.protocol] += u.size
    assert sum(n.values()) >= 2000 and 0.3 <= n["counterfactual"] / sum(n.values()) <= 0.36
    assert {u.robot for u in full} == set(ROBOTS) and PRESETS["default"].counts["test"] >= 100


def test_paraphrases() -> None:
    for task in (
        {"skill": "move", "direction": "left"},
        {"skill": "gripper", "action": "close"},
        {"skill": "reach", "object": "red cube"},
        {"skill": "push", "object": "blue sphere", "direction": "forward"},
    ):
        texts = paraphrases(task)
        assert len(set(texts)) >= 4, task
    assert all("left" in t for t in paraphrases({"skill": "move", "direction": "left"}))
    assert all("red cube" in t for t in paraphrases({"skill": "reach", "object": "red cube"}))
    with pytest.raises(ValueError):
        paraphrases({"skill": "move", "direction": "sideways"})
