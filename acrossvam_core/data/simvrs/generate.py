"""The SimVRS generation job: presets, the clip plan, per-unit simulation, worker pool, resume, manifest.

A split is planned as a sequence of *units*: a standard clip, or a counterfactual group of 3-4
clips that share one simulated context and branch into different instructions. The plan and every
unit's random draws come from ``np.random.SeedSequence`` keyed by (seed, preset, split, clip
index), so a clip's bytes never depend on which other splits were generated, on ``clips=`` caps
or on the worker count. Workers write clips themselves through :func:`format.write_clip`
(atomic); clips already on disk are skipped, so an interrupted run resumes where it stopped.

Usage: ``python -m acrossvam_core.data.simvrs.generate OUT --preset small --workers 2``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco
import numpy as np
from tqdm import tqdm

from .. import format as fmt
from . import controllers as C
from . import scene
from .embodiments import ROBOTS, RobotConfig
from .instructions import sample_instruction

GENERATOR = "acrossvam simvrs"
VERSION = 1


@dataclass(frozen=True)
class Preset:
    """Clips per split (a cap: a counterfactual group is never cut, so a split may end up to two
    clips short of it) and the robots drawn from (balanced, in shuffled rounds)."""

    name: str
    counts: dict[str, int]
    robots: tuple[str, ...]


PRESETS: dict[str, Preset] = {
    "small": Preset("small", {"train": 12, "val": 6, "test": 9}, ("panda", "ur5e", "jaco", "aloha")),
    "default": Preset("default", {"train": 2100, "val": 105, "test": 105}, ROBOTS),
}


@dataclass(frozen=True)
class Unit:
    """One piece of work: ``size`` consecutive clips of a split starting at ``index``."""

    split: str
    index: int
    size: int
    protocol: str
    group: str | None
    robot: str
    key: tuple[int, ...]  # SeedSequence entropy of the unit's random draws

    def clip_ids(self) -> list[str]:
        return [clip_id(self.split, self.index + k) for k in range(self.size)]


def clip_id(split: str, index: int) -> str:
    return f"{split}-{index:05d}"


def _key(seed: int, preset: str, split: str, *rest: int) -> list[int]:
    return [int(seed), zlib.crc32(preset.encode()), fmt.SPLITS.index(split), *rest]


def plan_split(
    preset: str, seed: int, split: str, holdout_robot: str | None = None, clips: int | None = None
) -> list[Unit]:
    """The split's units, in clip order. The layout repeats a cycle of one counterfactual group of
    g in {3, 4} clips followed by 2g standard clips (1/3 counterfactual); robots rotate through
    shuffled rounds; ``holdout_robot`` is left out of train and val."""
    p = _preset(preset)
    if split not in fmt.SPLITS:
        raise ValueError(f"unknown split {split!r} (expected one of {', '.join(fmt.SPLITS)})")
    cap = p.counts[split] if clips is None else min(int(clips), p.counts[split])
    robots = [r for r in p.robots if split == "test" or r != holdout_robot]
    units: list[Unit] = []
    index, cycle, n_groups = 0, 0, 0
    while index < cap:
        g = 3 + int(np.random.default_rng(_key(seed, preset, split, 0, cycle)).integers(2))
        for size, cf in [(g, True)] + [(1, False)] * (2 * g):
            if index + size > cap:
                return units
            u = len(units)
            order = np.random.default_rng(_key(seed, preset, split, 1, u // len(robots))).permutation(
                len(robots)
            )
            units.append(
                Unit(
                    split=split,
                    index=index,
                    size=size,
                    protocol="counterfactual" if cf else "standard",
                    group=f"{split}-cf-{n_groups:04d}" if cf else None,
                    robot=robots[order[u % len(robots)]],
                    key=tuple(_key(seed, preset, split, 2, index)),
                )
            )
            n_groups += cf
            index += size
        cycle += 1
    return units


def _preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
    return PRESETS[name]


# -- sampling one unit --------------------------------------------------------------------------
MOVE_DIST = 0.20  # standard move: EE travel over all 27 steps (about 0.12 m during the future frames)
CF_DIST = 0.13  # counterfactual move: EE travel over the 15 future steps
REACH_ABOVE = 0.05  # reach target: this far above the object's top, m
MIN_REACH = 0.18  # standard reach: start at least this far from the target (0.12 counterfactual)
PUSH_GAP, PUSH_DIST, PUSH_APPROACH = 0.045, 0.16, 9  # start gap, push travel (m), descent steps
MAX_ATTEMPTS = 8
SKILL_WEIGHTS = {"move": 0.5, "gripper": 0.15, "reach": 0.17, "push": 0.18}


@dataclass
class Episode:
    """A unit's start state, all in the base frame: what :meth:`World.reset` needs."""

    yaw: float
    look: scene.Look
    objects: list[scene.ObjectSpec]
    start: np.ndarray  # (E, 3) EE start positions
    closed: bool


@dataclass
class Branch:
    """One instruction to execute: ``motion(d)`` builds the world-frame motion from the state it
    starts in; ``arm``/``obj`` say which EE/object :func:`controllers.check_task` looks at."""

    task: dict[str, Any]
    motion: Callable[[mujoco.MjData], C.Motion]
    arm: int = 0
    obj: int = -1
    info: dict[str, Any] = field(default_factory=dict)


def _homes(world: C.World) -> np.ndarray:
    return np.stack(world.emb.home_base)


def _offset(
    rng: np.random.Generator,
    cfg: RobotConfig,
    v: Sequence[float] | np.ndarray = (0, 0, 0),
    dist: float = 0.0,
    margin: float = 0.0,
) -> np.ndarray:
    """An EE start offset from home inside the workspace box (shrunk by ``margin`` per side) such
    that travelling ``dist`` along base direction ``v`` stays inside it."""
    lo = np.array([b[0] for b in cfg.workspace]) + margin
    hi = np.array([b[1] for b in cfg.workspace]) - margin
    step = np.asarray(v, float) * dist
    lo, hi = lo - np.minimum(step, 0), hi - np.maximum(step, 0)
    return rng.uniform(lo, np.maximum(hi, lo))


def _in_box(cfg: RobotConfig, off: np.ndarray) -> bool:
    return all(lo - 1e-9 <= x <= hi + 1e-9 for x, (lo, hi) in zip(off, cfg.workspace, strict=True))


def _episode(
    rng: np.random.Generator,
    world: C.World,
    start: np.ndarray,
    closed: bool,
    objects: list[scene.ObjectSpec] | None = None,
) -> Episode:
    cfg = world.emb.cfg
    yaw = float(rng.uniform(-cfg.yaw_range, cfg.yaw_range))
    look = scene.sample_look(rng)
    if objects is None:
        low = [p for p in start if p[2] - cfg.table_z < 0.16]
        objects = scene.sample_objects(rng, cfg, low)
    return Episode(yaw=yaw, look=look, objects=objects, start=start, closed=closed)


def _nearest_arm(world: C.World, p_base: np.ndarray) -> int:
    return int(np.argmin([np.linalg.norm((h - p_base)[:2]) for h in world.emb.home_base]))


def _object_world(world: C.World, d: mujoco.MjData, i: int) -> np.ndarray:
    return scene.object_positions(world.model, d, i + 1)[i].copy()


def _std_move(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """Translate every EE MOVE_DIST along a base-frame direction; the gripper holds its state."""
    direction = str(rng.choice(list(C.DIRECTIONS)))
    v = np.asarray(C.DIRECTIONS[direction], float)
    start = _homes(world) + _offset(rng, world.emb.cfg, v, MOVE_DIST)
    closed = bool(rng.random() < 0.3)
    grip = C.CLOSED if closed else C.OPEN

    def motion(d: mujoco.MjData) -> C.Motion:
        return C.move(world.emb.ee(d), world.emb.base_R @ v, MOVE_DIST, C.STEPS, 4, grip)

    task = {"skill": "move", "direction": direction}
    return _episode(rng, world, start, closed), Branch(task, motion, info={"distance": MOVE_DIST})


def _std_gripper(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """Open a closed gripper or close an open one while the arm holds still."""
    action = str(rng.choice(["open", "close"]))
    start = _homes(world) + _offset(rng, world.emb.cfg)
    a_from, a_to = (C.CLOSED, C.OPEN) if action == "open" else (C.OPEN, C.CLOSED)

    def motion(d: mujoco.MjData) -> C.Motion:
        return C.actuate_gripper(world.emb.ee(d), C.STEPS, a_from, a_to)

    return _episode(rng, world, start, action == "open"), Branch(
        {"skill": "gripper", "action": action}, motion
    )


def _reach_target(world: C.World, d: mujoco.MjData, obj: scene.ObjectSpec, i: int) -> np.ndarray:
    return _object_world(world, d, i) + np.array([0.0, 0.0, obj.half_height + REACH_ABOVE])


def _std_reach(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """Move the (nearest) arm's EE to just above a named object, starting at least MIN_REACH away."""
    cfg = world.emb.cfg
    ep = _episode(rng, world, _homes(world), False)
    i = int(rng.integers(len(ep.objects)))
    obj = ep.objects[i]
    target = np.array([*obj.xy, cfg.table_z + 2 * obj.half_height + REACH_ABOVE])
    arm = _nearest_arm(world, target)
    for _ in range(50):
        start = _homes(world) + _offset(rng, cfg)
        clear = all(
            np.hypot(*(start[arm][:2] - np.asarray(o.xy))) > 0.08 or start[arm][2] > 0.16 for o in ep.objects
        )
        if np.linalg.norm(start[arm] - target) >= MIN_REACH and clear:
            break
    else:
        raise _Retry("no reach start far enough from the object")
    ep.start = start

    def motion(d: mujoco.MjData) -> C.Motion:
        return C.reach(world.emb.ee(d), arm, _reach_target(world, d, obj, i), C.STEPS, eased=True)

    return ep, Branch({"skill": "reach", "object": obj.name}, motion, arm=arm, obj=i)


def _push_path_clear(objects: list[scene.ObjectSpec], i: int, v: np.ndarray) -> bool:
    """No other object near the segment the pushed object and the gripper sweep."""
    o = objects[i]
    a = np.asarray(o.xy) - v[:2] * (o.half_height + PUSH_GAP)
    b = np.asarray(o.xy) + v[:2] * (PUSH_DIST + 0.03)
    for j, other in enumerate(objects):
        if j == i:
            continue
        p = np.asarray(other.xy)
        t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        if np.linalg.norm(p - (a + t * (b - a))) < o.half_height + other.half_height + 0.05:
            return False
    return True


def _std_push(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """Descend behind an object with the gripper closed, then push it PUSH_DIST along a direction."""
    cfg = world.emb.cfg
    ep = _episode(rng, world, _homes(world), True)
    options = [
        (i, d)
        for i in range(len(ep.objects))
        for d in C.PUSH_DIRECTIONS
        if _push_path_clear(ep.objects, i, np.asarray(C.DIRECTIONS[d], float))
    ]
    if not options:
        raise _Retry("no clear push path")
    i, direction = options[int(rng.integers(len(options)))]
    obj, v = ep.objects[i], np.asarray(C.DIRECTIONS[direction], float)
    low = max(obj.half_height, 0.025) + 0.005
    behind = np.array([*obj.xy, cfg.table_z + low]) - v * (obj.half_height + PUSH_GAP)
    arm = _nearest_arm(world, behind)
    start = _homes(world).copy()
    start[arm] = behind + np.array([*rng.uniform(-0.02, 0.02, 2), 0.12])
    ep.start = start

    def motion(d: mujoco.MjData) -> C.Motion:
        u = world.emb.base_R @ v
        p = _object_world(world, d, i)
        b = p - u * (obj.half_height + PUSH_GAP) + np.array([0.0, 0.0, low - obj.half_height])
        return C.push(world.emb.ee(d), arm, b, u, PUSH_DIST, C.STEPS, PUSH_APPROACH)

    task = {"skill": "push", "object": obj.name, "direction": direction}
    return ep, Branch(task, motion, arm=arm, obj=i, info={"distance": PUSH_DIST})


class _Retry(Exception):
    """This attempt's random draws cannot make a valid clip; draw again."""


def _cf_episode(rng: np.random.Generator, world: C.World) -> tuple[Episode, list[Branch]]:
    """A shared start near the workspace centre and the candidate branches it allows, ordered so
    the first two are different move directions (then the rest shuffled): feasible moves of
    CF_DIST, toggling the gripper, reaching each object at least 0.12 m away."""
    cfg, emb = world.emb.cfg, world.emb
    off = _offset(rng, cfg, margin=CF_DIST / 2)
    ep = _episode(rng, world, _homes(world) + off, bool(rng.random() < 0.3))
    grip = C.CLOSED if ep.closed else C.OPEN
    moves = [
        _cf_move(world, d, grip)
        for d in rng.permutation(list(C.DIRECTIONS))
        if _in_box(cfg, off + CF_DIST * np.asarray(C.DIRECTIONS[str(d)], float))
    ]
    action = "open" if ep.closed else "close"
    a_from, a_to = (C.CLOSED, C.OPEN) if ep.closed else (C.OPEN, C.CLOSED)
    others = [
        Branch(
            {"skill": "gripper", "action": action},
            lambda d: C.Motion(
                ee=np.repeat(emb.ee(d)[None], C.FUTURE_STEPS, 0),
                grip=a_from + (a_to - a_from) * np.minimum(np.arange(1, C.FUTURE_STEPS + 1) / 8, 1.0),
            ),
        )
    ]
    for i, obj in enumerate(ep.objects):
        target = np.array([*obj.xy, cfg.table_z + 2 * obj.half_height + REACH_ABOVE])
        arm = _nearest_arm(world, target)
        if np.linalg.norm(ep.start[arm] - target) >= 0.12:
            others.append(_cf_reach(world, obj, i, arm))
    rest = moves[2:] + others
    order = rng.permutation(len(rest))
    return ep, moves[:2] + [rest[k] for k in order]


def _cf_move(world: C.World, direction: str, grip: float) -> Branch:
    v = np.asarray(C.DIRECTIONS[str(direction)], float)
    return Branch(
        {"skill": "move", "direction": str(direction)},
        lambda d: C.move(world.emb.ee(d), world.emb.base_R @ v, CF_DIST, C.FUTURE_STEPS, 2, grip),
        info={"distance": CF_DIST},
    )


def _cf_reach(world: C.World, obj: scene.ObjectSpec, i: int, arm: int) -> Branch:
    return Branch(
        {"skill": "reach", "object": obj.name},
        lambda d: C.reach(world.emb.ee(d), arm, _reach_target(world, d, obj, i), C.FUTURE_STEPS, eased=True),
        arm=arm,
        obj=i,
    )


# -- simulating one unit ------------------------------------------------------------------------
_STANDARD = {"move": _std_move, "gripper": _std_gripper, "reach": _std_reach, "push": _std_push}
Result = tuple[Branch, C.Recording, dict[str, float]]


def _camera(
    rng: np.random.Generator, world: C.World, d: mujoco.MjData, motions: list[C.Motion], n_objects: int
) -> scene.CameraSpec:
    """A random view that frames the robot now, the hand around every EE target of ``motions``
    and the objects."""
    pts = [scene.robot_points(world.model, d, world.emb)]
    # The hand and wrist extend up to ~0.1 m around the EE site, more upward (toward the wrist).
    envelope = np.array(
        [[0, 0, 0.15], [0.08, 0, 0], [-0.08, 0, 0], [0, 0.08, 0], [0, -0.08, 0], [0, 0, -0.03]]
    )
    for m in motions:
        ee = m.ee.reshape(-1, 3)
        pts += [ee + off for off in envelope]
    objs = scene.object_positions(world.model, d, n_objects)
    pts += [objs + np.array([0.0, 0.0, dz]) for dz in (-0.04, 0.04)]
    return scene.sample_camera(rng, world.model, world.emb, np.concatenate(pts))


def _visible(rec: C.Recording) -> bool:
    """Robot and arm seen in every frame, the gripper in all but at most one."""
    px = np.stack(rec.masks).sum(axis=(2, 3))  # (T, 3) pixels per part
    return bool((px[:, 0] >= 20).all() and (px[:, 1] >= 10).all() and (px[:, 2] >= 3).sum() >= len(px) - 1)


def _reset(world: C.World, ep: Episode) -> tuple[mujoco.MjData, list[np.ndarray]]:
    d, qs, err = world.reset(ep.yaw, ep.objects, ep.look, ep.start, ep.closed)
    if err > 0.01:
        raise _Retry(f"start pose unreachable ({err:.3f} m)")
    return d, qs


def _run_standard(rng: np.random.Generator, world: C.World) -> tuple[Episode, scene.CameraSpec, list[Result]]:
    skills = [k for k in SKILL_WEIGHTS if k in world.emb.cfg.skills]
    weights = np.array([SKILL_WEIGHTS[k] for k in skills])
    skill = skills[int(rng.choice(len(skills), p=weights / weights.sum()))]
    ep, branch = _STANDARD[skill](rng, world)
    d, qs = _reset(world, ep)
    motion = branch.motion(d)
    cam = _camera(rng, world, d, [motion], len(ep.objects))
    _, rec = world.rollout(d, qs, motion, cam, 0)
    ok, metrics = C.check_task(branch.task, rec, world.emb.base_R, branch.arm, branch.obj)
    if not (ok and _visible(rec)):
        raise _Retry(f"{branch.task} failed: {metrics}")
    return ep, cam, [(branch, rec, metrics)]


def _run_counterfactual(
    rng: np.random.Generator, world: C.World, size: int
) -> tuple[Episode, scene.CameraSpec, list[Result]]:
    """Simulate and render the held-still context once, snapshot it, then branch: candidates are
    tried in order until ``size`` of them verifiably did what they say."""
    ep, candidates = _cf_episode(rng, world)
    d, qs = _reset(world, ep)
    context = C.hold(world.emb.ee(d), C.CONTEXT_STEPS, C.CLOSED if ep.closed else C.OPEN)
    cam = _camera(rng, world, d, [context] + [b.motion(d) for b in candidates], len(ep.objects))
    qs, ctx = world.rollout(d, qs, context, cam, 0)
    out: list[Result] = []
    for branch in candidates:
        if len(out) == size:
            break
        db = world.snapshot(d)
        _, future = world.rollout(db, qs, branch.motion(db), cam, C.CONTEXT_STEPS)
        rec = ctx.extend(future)
        ok, metrics = C.check_task(branch.task, rec, world.emb.base_R, branch.arm, branch.obj)
        if ok and _visible(rec):
            out.append((branch, rec, metrics))
    if len(out) < size:
        raise _Retry(f"only {len(out)} of {size} counterfactual branches worked")
    return ep, cam, out


def _r(x: Any, nd: int = 5) -> Any:
    """JSON-ready copy with floats rounded (numpy scalars and arrays become Python values)."""
    if isinstance(x, dict):
        return {str(k): _r(v, nd) for k, v in x.items()}
    if isinstance(x, list | tuple | np.ndarray):
        return [_r(v, nd) for v in x]
    if isinstance(x, float | np.floating):
        return round(float(x), nd)
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


def simulate_unit(world: C.World, unit: Unit, seed: int, preset: str) -> list[tuple[fmt.ClipRecord, dict]]:
    """All clips of ``unit`` as (record, arrays). Draws again (a new attempt, still deterministic)
    whenever a sampled episode cannot make every instruction verifiably true."""
    why = ""
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([*unit.key, 1, attempt])
        try:
            if unit.protocol == "standard":
                ep, cam, results = _run_standard(rng, world)
            else:
                ep, cam, results = _run_counterfactual(rng, world, unit.size)
        except _Retry as e:
            why = str(e)
            continue
        return [_clip(unit, k, seed, preset, attempt, world, ep, cam, res) for k, res in enumerate(results)]
    raise fmt.DataError(
        f"simvrs {unit.robot}: no valid clip for {clip_id(unit.split, unit.index)} "
        f"after {MAX_ATTEMPTS} attempts (last: {why})"
    )


def _clip(
    unit: Unit,
    k: int,
    seed: int,
    preset: str,
    attempt: int,
    world: C.World,
    ep: Episode,
    cam: scene.CameraSpec,
    res: Result,
) -> tuple[fmt.ClipRecord, dict]:
    branch, rec, metrics = res
    emb = world.emb
    instruction = sample_instruction(
        np.random.default_rng([*unit.key, 2, k]), branch.task, bimanual=len(emb.chains) > 1
    )
    prov = {
        "generator": GENERATOR,
        "version": VERSION,
        "seed": int(seed),
        "preset": preset,
        "split": unit.split,
        "index": unit.index + k,
        "attempt": attempt,
        "camera": cam.to_json(),
        "base_rotation": _r(emb.base_R, 6),
        "base_position": _r(emb.base_pos, 6),
        "image_size": fmt.IMAGE_SIZE,
        "control_hz": fmt.SIM_FPS,
        "mask_parts": list(fmt.PART_NAMES),
        "objects": [o.to_json() for o in ep.objects],
        "look": ep.look.to_json(),
        "ee_start_base": _r(ep.start, 4),
        "gripper_start": "closed" if ep.closed else "open",
        "arm": branch.arm,
        "motion": _r(branch.info),
        "checks": _r(metrics),
    }
    if unit.protocol == "counterfactual":
        prov.update(branch=k, context="hold")
    record = fmt.ClipRecord(
        clip_id=clip_id(unit.split, unit.index + k),
        split=unit.split,
        robot=unit.robot,
        instruction=instruction,
        protocol=unit.protocol,
        group=unit.group,
        fps=fmt.SIM_FPS,
        frame_stride=fmt.FRAME_STRIDE,
        source="simvrs",
        provenance=prov,
        has_masks=True,
        has_depth=True,
        has_states=True,
        has_joints=True,
        task=dict(branch.task),
    )
    return record, rec.arrays()


# -- the job ------------------------------------------------------------------------------------
_WORLDS: dict[str, C.World] = {}  # per process: the compiled scene of the robot in use


def _world(robot: str) -> C.World:
    """The robot's world, built on first use. Only one is kept (a world holds ~100-300 MB of meshes
    and GL buffers); jobs are sorted by robot, so each worker builds each robot about once."""
    if robot not in _WORLDS:
        for other in list(_WORLDS):
            _WORLDS.pop(other).close()
        _WORLDS[robot] = C.World(robot)
    return _WORLDS[robot]


@dataclass(frozen=True)
class UnitResult:
    split: str
    robot: str
    written: int
    skipped: int
    seconds: float


def _run_unit(job: tuple[str, Unit, int, str]) -> UnitResult:
    """Worker entry: simulate a unit unless all its clips exist; write only the missing ones."""
    out, unit, seed, preset = job
    todo = [not fmt.clip_done(out, cid) for cid in unit.clip_ids()]
    if not any(todo):
        return UnitResult(unit.split, unit.robot, 0, unit.size, 0.0)
    t = time.perf_counter()
    clips = simulate_unit(_world(unit.robot), unit, seed, preset)
    for (record, arrays), need in zip(clips, todo, strict=True):
        if need:
            fmt.write_clip(out, record, arrays)
    return UnitResult(unit.split, unit.robot, sum(todo), unit.size - sum(todo), time.perf_counter() - t)


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class GenerateReport:
    """What a :func:`generate` call did. ``clips_per_s`` counts written clips per wall second;
    ``robot_seconds`` is the mean worker time per written clip, per robot (includes model builds)."""

    out: Path
    preset: str
    seed: int
    workers: int
    planned: int
    written: int
    skipped: int
    seconds: float
    clips_per_s: float
    per_split: dict[str, int]
    per_robot: dict[str, int]
    robot_seconds: dict[str, float]
    manifest_clips: int


def _check_target(out: Path, preset: str, seed: int, holdout: str | None) -> None:
    """Refuse to mix clips of another preset/seed/holdout into an existing dataset folder."""
    meta = out / fmt.DATASET_JSON
    if not meta.is_file():
        return
    try:
        info = json.loads(meta.read_text())
    except (OSError, ValueError) as e:
        raise fmt.DataError(f"{meta}: unreadable ({e})") from e
    have = (info.get("preset"), info.get("seed"), info.get("holdout_robot"))
    if have != (preset, seed, holdout):
        raise fmt.DataError(
            f"{out} holds preset/seed/holdout {have}, not {(preset, seed, holdout)}; use another folder"
        )


def _execute(jobs: list[tuple[str, Unit, int, str]], workers: int, progress: bool) -> list[UnitResult]:
    bar = tqdm(total=sum(j[1].size for j in jobs), desc="simvrs", unit="clip", disable=not progress)
    results: list[UnitResult] = []
    try:
        if workers <= 1:
            it: Any = map(_run_unit, jobs)
            for r in it:
                results.append(r)
                bar.update(r.written + r.skipped)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init) as pool:
                for r in pool.imap_unordered(_run_unit, jobs, chunksize=1):
                    results.append(r)
                    bar.update(r.written + r.skipped)
    finally:
        bar.close()
    return results


def generate(
    out: Path | str,
    preset: str = "small",
    seed: int = 0,
    workers: int = 1,
    splits: Sequence[str] | None = None,
    clips: int | None = None,
    holdout_robot: str | None = None,
    progress: bool = True,
) -> GenerateReport:
    """Generate (or resume) a SimVRS dataset in ``out`` and rebuild its manifest.

    ``splits`` picks a subset of train/val/test; ``clips`` caps EACH split at that many clips (the
    first ones of the full preset's split, identical bytes); ``holdout_robot`` keeps one robot out
    of train and val (test keeps every robot). ``workers`` > 1 runs a spawn-context process pool.
    """
    p = _preset(preset)
    splits = list(fmt.SPLITS if splits is None else splits)
    bad = [s for s in splits if s not in fmt.SPLITS]
    if bad or not splits:
        raise ValueError(f"bad splits {bad or splits!r} (expected a subset of {', '.join(fmt.SPLITS)})")
    if holdout_robot is not None and holdout_robot not in p.robots:
        raise ValueError(f"holdout robot {holdout_robot!r} not in preset {preset!r} ({', '.join(p.robots)})")
    if clips is not None and clips < 1:
        raise ValueError(f"clips must be >= 1, got {clips}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    _check_target(out, preset, seed, holdout_robot)
    out.mkdir(parents=True, exist_ok=True)
    units = [u for s in splits for u in plan_split(preset, seed, s, holdout_robot, clips)]
    t0 = time.perf_counter()
    jobs = sorted(units, key=lambda u: (u.robot, fmt.SPLITS.index(u.split), u.index))
    results = _execute([(str(out), u, seed, preset) for u in jobs], workers, progress)
    seconds = time.perf_counter() - t0
    info = {
        "name": f"simvrs-{preset}",
        "preset": preset,
        "seed": seed,
        "created_by": "acrossvam data generate",
        "robots": list(p.robots),
        "holdout_robot": holdout_robot,
        "generator": GENERATOR,
        "generator_version": VERSION,
    }
    n_manifest = fmt.write_manifest(out, info)
    return _report(out, preset, seed, workers, units, results, seconds, n_manifest)


def _report(
    out: Path,
    preset: str,
    seed: int,
    workers: int,
    units: list[Unit],
    results: list[UnitResult],
    seconds: float,
    n_manifest: int,
) -> GenerateReport:
    per_split: dict[str, int] = {}
    per_robot: dict[str, int] = {}
    for u in units:
        per_split[u.split] = per_split.get(u.split, 0) + u.size
        per_robot[u.robot] = per_robot.get(u.robot, 0) + u.size
    secs: dict[str, list[float]] = {}
    for r in results:
        if r.written:
            secs.setdefault(r.robot, []).append(r.seconds / r.written)
    written = sum(r.written for r in results)
    return GenerateReport(
        out=out,
        preset=preset,
        seed=seed,
        workers=workers,
        planned=sum(per_split.values()),
        written=written,
        skipped=sum(r.skipped for r in results),
        seconds=seconds,
        clips_per_s=written / max(seconds, 1e-9),
        per_split=per_split,
        per_robot=dict(sorted(per_robot.items())),
        robot_seconds={k: float(np.mean(v)) for k, v in sorted(secs.items())},
        manifest_clips=n_manifest,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m acrossvam_core.data.simvrs.generate OUT [--preset ...]``."""
    ap = argparse.ArgumentParser(description="Generate the SimVRS simulated robot-video benchmark.")
    ap.add_argument("out", type=Path)
    ap.add_argument("--preset", default="small", choices=sorted(PRESETS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--splits", default=None, help="comma-separated subset of train,val,test")
    ap.add_argument("--clips", type=int, default=None, help="cap per split")
    ap.add_argument("--holdout-robot", default=None)
    args = ap.parse_args(argv)
    rep = generate(
        args.out,
        preset=args.preset,
        seed=args.seed,
        workers=args.workers,
        splits=args.splits.split(",") if args.splits else None,
        clips=args.clips,
        holdout_robot=args.holdout_robot,
    )
    tqdm.write(
        f"{rep.written} written, {rep.skipped} skipped, {rep.manifest_clips} in manifest, "
        f"{rep.seconds:.1f} s ({rep.clips_per_s:.2f} clips/s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
