"""What a SimVRS clip shows: per-skill samplers of a start state and the instruction(s) it executes.

A standard sampler draws one skill's episode (robot start, objects, look) and its one branch; the
counterfactual sampler draws a shared start and every branch it allows. A sampler raises
:class:`Retry` when its draws cannot make a valid clip, and :mod:`.simulate` draws again.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from . import controllers as C
from . import scene
from .embodiments import RobotConfig

MOVE_DIST = 0.20  # standard move: EE travel over all 27 steps (about 0.12 m during the future frames)
CF_DIST = 0.13  # counterfactual move: EE travel over the 15 future steps
REACH_ABOVE = 0.05  # reach target: this far above the object's top, m
MIN_REACH = 0.18  # standard reach: start at least this far from the target (0.12 counterfactual)
PUSH_GAP, PUSH_DIST, PUSH_APPROACH = 0.045, 0.16, 9  # start gap, push travel (m), descent steps
SKILL_WEIGHTS = {"move": 0.5, "gripper": 0.15, "reach": 0.17, "push": 0.18}
ObjectSampler = Callable[[np.random.Generator, RobotConfig, list[np.ndarray]], list[scene.ObjectSpec]]


class Retry(Exception):
    """This attempt's random draws cannot make a valid clip; draw again."""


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
    # What the recording must show, when not :func:`controllers.check_task` (version 2 samplers).
    check: Callable[[C.Recording, np.ndarray], tuple[bool, dict[str, float]]] | None = None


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
    sample_objects: ObjectSampler = scene.sample_objects,
) -> Episode:
    cfg = world.emb.cfg
    yaw = float(rng.uniform(-cfg.yaw_range, cfg.yaw_range))
    look = scene.sample_look(rng)
    low = [p for p in start if p[2] - cfg.table_z < 0.16]
    objects = sample_objects(rng, cfg, low)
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


def _std_gripper(
    rng: np.random.Generator, world: C.World, sample_objects: ObjectSampler = scene.sample_objects
) -> tuple[Episode, Branch]:
    """Open a closed gripper or close an open one while the arm holds still."""
    action = str(rng.choice(["open", "close"]))
    start = _homes(world) + _offset(rng, world.emb.cfg)
    _, a_from, a_to = _toggle(action == "open")

    def motion(d: mujoco.MjData) -> C.Motion:
        return C.actuate_gripper(world.emb.ee(d), C.STEPS, a_from, a_to)

    return _episode(rng, world, start, action == "open", sample_objects), Branch(
        {"skill": "gripper", "action": action}, motion
    )


def _toggle(closed: bool) -> tuple[str, float, float]:
    """The gripper action that changes a closed (or open) gripper, and its command from and to."""
    return ("open", C.CLOSED, C.OPEN) if closed else ("close", C.OPEN, C.CLOSED)


def _reach_goal(cfg: RobotConfig, obj: scene.ObjectSpec) -> np.ndarray:
    """Base-frame reach target above ``obj`` as placed (on the table), to plan a start from."""
    return np.array([*obj.xy, cfg.table_z + 2 * obj.half_height + REACH_ABOVE])


def _reach_target(world: C.World, d: mujoco.MjData, obj: scene.ObjectSpec, i: int) -> np.ndarray:
    """World-frame reach target above ``obj`` where it is now in ``d``."""
    return _object_world(world, d, i) + np.array([0.0, 0.0, obj.half_height + REACH_ABOVE])


def _std_reach(
    rng: np.random.Generator, world: C.World, sample_objects: ObjectSampler = scene.sample_objects
) -> tuple[Episode, Branch]:
    """Move the (nearest) arm's EE to just above a named object, starting at least MIN_REACH away."""
    cfg = world.emb.cfg
    ep = _episode(rng, world, _homes(world), False, sample_objects)
    i = int(rng.integers(len(ep.objects)))
    obj = ep.objects[i]
    target = _reach_goal(cfg, obj)
    arm = _nearest_arm(world, target)
    for _ in range(50):
        start = _homes(world) + _offset(rng, cfg)
        clear = all(
            np.hypot(*(start[arm][:2] - np.asarray(o.xy))) > 0.08 or start[arm][2] > 0.16 for o in ep.objects
        )
        if np.linalg.norm(start[arm] - target) >= MIN_REACH and clear:
            break
    else:
        raise Retry("no reach start far enough from the object")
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


def _std_push(
    rng: np.random.Generator, world: C.World, sample_objects: ObjectSampler = scene.sample_objects
) -> tuple[Episode, Branch]:
    """Descend behind an object with the gripper closed, then push it PUSH_DIST along a direction."""
    cfg = world.emb.cfg
    ep = _episode(rng, world, _homes(world), True, sample_objects)
    options = [
        (i, d)
        for i in range(len(ep.objects))
        for d in C.PUSH_DIRECTIONS
        if _push_path_clear(ep.objects, i, np.asarray(C.DIRECTIONS[d], float))
    ]
    if not options:
        raise Retry("no clear push path")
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


def sample_counterfactual(rng: np.random.Generator, world: C.World) -> tuple[Episode, list[Branch]]:
    """A shared start near the workspace centre and the candidate branches it allows, ordered so
    the first two are different move directions (then the rest shuffled): feasible moves of
    CF_DIST, toggling the gripper, reaching each object at least 0.12 m away."""
    cfg = world.emb.cfg
    off = _offset(rng, cfg, margin=CF_DIST / 2)
    ep = _episode(rng, world, _homes(world) + off, bool(rng.random() < 0.3))
    grip = C.CLOSED if ep.closed else C.OPEN
    moves = [
        _cf_move(world, d, grip)
        for d in rng.permutation(list(C.DIRECTIONS))
        if _in_box(cfg, off + CF_DIST * np.asarray(C.DIRECTIONS[str(d)], float))
    ]
    others = [_cf_gripper(world, ep.closed)]
    for i, obj in enumerate(ep.objects):
        target = _reach_goal(cfg, obj)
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


def _cf_gripper(world: C.World, closed: bool) -> Branch:
    """Toggle the gripper, its command reaching the other state in 8 of the future steps."""
    action, a_from, a_to = _toggle(closed)
    ramp = np.minimum(np.arange(1, C.FUTURE_STEPS + 1) / 8, 1.0)
    return Branch(
        {"skill": "gripper", "action": action},
        lambda d: C.Motion(
            ee=np.repeat(world.emb.ee(d)[None], C.FUTURE_STEPS, 0), grip=a_from + (a_to - a_from) * ramp
        ),
    )


def _cf_reach(world: C.World, obj: scene.ObjectSpec, i: int, arm: int) -> Branch:
    return Branch(
        {"skill": "reach", "object": obj.name},
        lambda d: C.reach(world.emb.ee(d), arm, _reach_target(world, d, obj, i), C.FUTURE_STEPS, eased=True),
        arm=arm,
        obj=i,
    )


_STANDARD: dict[str, Callable[[np.random.Generator, C.World], tuple[Episode, Branch]]] = {
    "move": _std_move,
    "gripper": _std_gripper,
    "reach": _std_reach,
    "push": _std_push,
}


def sample_standard(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """A skill drawn by SKILL_WEIGHTS among those the robot supports, and its episode and branch."""
    skills = [k for k in SKILL_WEIGHTS if k in world.emb.cfg.skills]
    weights = np.array([SKILL_WEIGHTS[k] for k in skills])
    skill = skills[int(rng.choice(len(skills), p=weights / weights.sum()))]
    return _STANDARD[skill](rng, world)
