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
        assert {c.protocol for c in clips} == {"standard", "counterfactual", "redirect"}, split
    ids = ds.clip_ids
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    for c in ds:
        rec = c.record
        assert rec.source == "simvrs" and rec.fps == 20.0 and rec.frame_stride == 3
        assert rec.has_masks and rec.has_depth and rec.has_states and rec.task and c.instruction
        prov = rec.provenance
        assert prov["generator"] == "acrossvam simvrs" and prov["version"] == 2 and prov["preset"] == "small"
        assert rec.has_objects and prov["phrasing"] in ("template", "heldout")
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


def test_groups_share_their_context(ds: Dataset) -> None:
    """Counterfactual groups (>= 3 clips, held-still context) and redirect groups (>= 2, the arm
    already moving one way in the context, every branch going another way) share bit-identical
    context frames and states and diverge in the future."""
    groups = ds.groups()
    assert {c[0].protocol for c in groups.values()} == {"counterfactual", "redirect"}
    for gid, clips in groups.items():
        proto = clips[0].protocol
        assert len(clips) >= (3 if proto == "counterfactual" else 2), gid
        assert len({c.robot for c in clips}) == 1 and len({c.split for c in clips}) == 1
        assert {c.protocol for c in clips} == {proto}
        assert len({json.dumps(c.record.task, sort_keys=True) for c in clips}) == len(clips), gid
        ref = clips[0]
        for c in clips[1:]:
            for name in ("frames", "masks", "depth", "ee", "gripper", "joints", "object_masks", "objects"):
                a, b = getattr(ref, name)[:CONTEXT_FRAMES], getattr(c, name)[:CONTEXT_FRAMES]
                assert a.tobytes() == b.tobytes(), (gid, c.clip_id, name)
        for a, b in combinations(clips, 2):
            assert not np.array_equal(a.frames[CONTEXT_FRAMES:], b.frames[CONTEXT_FRAMES:]), (
                a.clip_id,
                b.clip_id,
            )
        ctx_move = np.linalg.norm(ref.ee[A] - ref.ee[0], axis=-1).min()
        if proto == "counterfactual":
            assert ctx_move < 0.01, gid
        else:
            assert ctx_move > 0.04, gid
            before = ref.record.provenance["motion"]["context_direction"]
            assert all(c.record.task["direction"] != before for c in clips), gid


def _check_move(c: object, task: dict, prov: dict) -> None:
    """The EE went the instructed way by about the planned distance (version 2: a short move may end
    before the future frames, then the EE holds)."""
    R = np.asarray(prov["base_rotation"], float)
    u = R @ np.asarray(DIRS[task["direction"]], float)
    disp = (c.ee[B] - c.ee[A]).astype(float)  # type: ignore[attr-defined]
    along = disp @ u
    across = np.linalg.norm(disp - along[:, None] * u, axis=1)
    expected = prov["checks"].get("expected", 0.1)
    if expected < 0.02:
        assert np.linalg.norm(disp, axis=1).max() <= 0.03, (prov["index"], task, disp)
        return
    assert (along > 0.5 * expected - 0.01).all(), (prov["index"], task, disp)
    assert (across < 0.5 * np.maximum(along, 0.03) + 0.01).all(), (prov["index"], task, disp)
    if along.min() > 0.03:
        dominant = np.abs(disp @ R).argmax(axis=1)  # largest base-frame axis
        assert (dominant == np.abs(DIRS[task["direction"]]).argmax()).all(), prov["index"]


def test_instructions_true_of_future(ds: Dataset) -> None:
    seen = set()
    for c in ds:
        task, prov = c.record.task, c.record.provenance
        assert task is not None
        seen.add(task["skill"])
        names = [o["name"] for o in prov["objects"]]
        if task["skill"] == "move":
            _check_move(c, task, prov)
        elif task["skill"] == "gripper":
            change = float(np.mean(c.gripper[B] - c.gripper[A]))
            assert change > 0.1 if task["action"] == "open" else change < -0.1, (c.clip_id, change)
        elif task["skill"] in ("reach", "reach_lift"):
            chk = prov["checks"]
            after = chk["dist_after"] if task["skill"] == "reach" else chk["dist_min"]
            assert after < chk["dist_before"] - 0.03, c.clip_id
            assert task["skill"] == "reach" or chk["lift"] >= 0.04, c.clip_id
        elif task["skill"] == "push":
            assert prov["checks"]["object_along"] > 0.02, c.clip_id
        if "object" in task:
            assert names.count(task["object"]) == 1
            colour, shape = task["object"].split()
            others = [o for o in prov["objects"] if o["name"] != task["object"]]
            # Distractors: another object of the target's colour or of its shape.
            assert any(o["colour"] == colour or o["shape"] == shape for o in others), (c.clip_id, names)
    assert {"move", "gripper"} <= seen


def test_object_masks_and_positions(ds: Dataset) -> None:
    """Version 2 clips carry object label maps (disjoint from the robot, one id per object) and the
    objects' world positions; a pushed object moves, others hold still."""
    for c in ds:
        om, pos, n = c.object_masks, c.objects, len(c.record.provenance["objects"])
        assert om is not None and om.shape == (WINDOW, IMAGE_SIZE, IMAGE_SIZE) and om.dtype == np.uint8
        assert pos is not None and pos.shape == (WINDOW, n, 3) and pos.dtype == np.float32
        assert om.max() <= n and not ((om > 0) & c.masks[:, 0]).any()  # type: ignore[index]
        seen = [(om == i + 1).any() for i in range(n)]
        assert sum(seen) >= n - 1, (c.clip_id, seen)  # at most one object hidden behind the robot
        moved = np.linalg.norm(pos[B] - pos[A], axis=-1)
        task = c.record.task or {}
        if task.get("skill") != "push":
            assert moved.max() < 0.02, (c.clip_id, moved)


def test_heldout_phrasing_only_in_test(ds: Dataset) -> None:
    """Train and val instructions come from the templates; held-out phrasings (flagged) only in
    test, and no held-out verb or modifier appears in any training instruction."""
    import itertools

    from acrossvam_core.data.simvrs import instructions as ins

    heldout_words = {
        w
        for words in (*ins.HELDOUT_SPEED_WORDS.values(), *ins.HELDOUT_DISTANCE_WORDS.values())
        for w in words
    }
    heldout_words |= {"drift", "carry", "guide", "steer", "unclench", "clench", "hover", "press", "drive"}
    heldout_words |= {"bump", "elevate"}
    n_heldout = 0
    for c in ds:
        task, text = c.record.task, c.instruction
        held = "heldout_phrasing" in c.record.flags
        assert held == (c.record.provenance["phrasing"] == "heldout")
        options = set(itertools.chain(*(ins.paraphrases(task, b, held) for b in (False, True))))
        assert text in options, (c.clip_id, text)
        assert ins.parse_instruction(text) == ins.canonical_task(task)
        if c.split != "test":
            assert not held and not any(w in text.split() or w in text for w in heldout_words), text
        n_heldout += held
    assert n_heldout >= 1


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
    n = {"standard": 0, "counterfactual": 0, "redirect": 0}
    for u in full:
        n[u.protocol] += u.size
    total = sum(n.values())
    assert total >= 2000 and 0.26 <= n["counterfactual"] / total <= 0.32, n
    assert 0.3 <= n["redirect"] / total <= 0.36, n
    assert {u.robot for u in full} == set(ROBOTS) and PRESETS["default"].counts["test"] >= 200
    v1 = [u.protocol for u in plan("default-v1", 3, "train")]
    assert set(v1) == {"standard", "counterfactual"}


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


# sha256 over depth, ee, frames, gripper, joints, masks (.npy bytes, in that order) of the first two
# test clips of preset `small`, seed 0, written by generator version 1 (commit be6a134, before
# version 2 existed). Regenerate: check out that commit and hash `generate(out, "small", 0,
# splits=["test"], clips=3)` (the first unit, a counterfactual group of three).
V1_GOLDEN = {
    "test-00000": "8ce9da845bbe0b7dded5b40f449c4c7910c3be6aa1c476be7954ef7d4ad00456",
    "test-00001": "58fc7a76dedb83c67b8df33a0f8e9661f20477ff282d07bd78b6f7b44324c183",
}


def test_version_1_reproducible_by_name(tmp_path: Path) -> None:
    """`small-v1` writes the arrays version 1 wrote as `small`, byte for byte."""
    import hashlib

    out = tmp_path / "v1"
    generate(out, preset="small-v1", seed=0, workers=2, splits=["test"], clips=3, progress=False)
    info = json.loads((out / "dataset.json").read_text())
    assert info["generator_version"] == 1 and info["preset"] == "small-v1"
    for cid, want in V1_GOLDEN.items():
        folder = out / "clips" / cid
        names = ("depth", "ee", "frames", "gripper", "joints", "masks")
        assert sorted(p.stem for p in folder.glob("*.npy")) == list(names)
        digest = hashlib.sha256(b"".join((folder / f"{n}.npy").read_bytes() for n in names)).hexdigest()
        assert digest == want, cid
        meta = json.loads((folder / "meta.json").read_text())
        assert meta["provenance"]["version"] == 1 and not meta["has_objects"] and meta["task"]


def test_version_3_adds_counterfactual_pushes(tmp_path: Path) -> None:
    """`small-v3`: a held-still group whose third branch pushes a named object a named way (which
    object and which way only the text says); the object moved that way, the others held still."""
    out = tmp_path / "v3"
    generate(out, preset="small-v3", seed=0, workers=1, splits=["val"], clips=3, progress=False)
    assert json.loads((out / "dataset.json").read_text())["generator_version"] == 3
    ds = open_dataset(out)
    group = [c for c in ds if c.protocol == "counterfactual"]
    assert len(group) == 3 and len({c.record.group for c in group}) == 1
    push = [c for c in group if (c.record.task or {}).get("skill") == "push"]
    assert len(push) == 1, [c.record.task for c in group]
    c = push[0]
    task, prov = c.record.task, c.record.provenance
    assert c.objects is not None and task is not None
    R = np.asarray(prov["base_rotation"], float)
    u = R @ np.asarray(DIRS[task["direction"]], float)
    i = [o["name"] for o in prov["objects"]].index(task["object"])
    moved = c.objects[B] - c.objects[A]
    assert float(moved[i] @ u) > 0.02, moved[i]
    assert np.delete(np.linalg.norm(moved, axis=-1), i).max() < 0.01
    assert np.abs(c.ee[: A + 1] - c.ee[0]).max() < 0.01  # the context holds still
