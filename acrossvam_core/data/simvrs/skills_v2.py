"""Generator version 2: samplers on which extrapolation and templates cannot pass for language.

- ``move`` runs at a speed (slow / normal / fast) for a distance (a little / medium / all the way to
  the workspace edge) said in the text, starting at a random step, so it may stop during the future
  frames; constant velocity overshoots a short move and undershoots a long one.
- ``reach`` / ``push`` / ``reach_lift`` scenes hold distractors of the target's colour and of its
  shape at random positions (:func:`scene.sample_objects_with_distractors`): only the full name finds it.
- ``reach_lift`` is two-phase: reach the object, then lift the arm; the turn falls in the future.
- ``redirect`` groups: the context shows the arm moving one way; each branch's instruction sends it
  another way from the context boundary on.
- counterfactual moves go a little / a medium distance / far, said in the text.
- version 3 (``default-v3``) adds counterfactual pushes (:func:`_cf_push`): from the held-still
  context, down behind a named object and along a named direction; one object branch comes third.

Each branch carries its own check (``Branch.check``) of what its motion should show, since a short
move's future displacement is, by design, small.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from ..format import CONTEXT_FRAMES, WINDOW
from . import controllers as C
from . import scene, skills
from .skills import (
    CF_DIST,
    MIN_REACH,
    PUSH_GAP,
    Branch,
    Episode,
    Retry,
    _cf_gripper,
    _cf_reach,
    _homes,
    _in_box,
    _nearest_arm,
    _object_world,
    _offset,
    _push_path_clear,
    _reach_goal,
    _reach_target,
    _std_gripper,
    _std_push,
    _std_reach,
)

SPEED = {"slow": 0.0045, "normal": 0.0075, "fast": 0.011}  # m per control step (20 Hz)
DISTANCE = {"short": 0.07, "medium": 0.15}  # m; "long" runs to the workspace edge
LONG_MIN = 0.22  # a "long" move has at least this much room
CF_DISTANCE = {"short": 0.06, "medium": CF_DIST, "long": 0.19}  # counterfactual move, over 15 steps
MAX_ONSET = 6  # a standard move starts at a step in [0, MAX_ONSET]
REDIRECT_SPEED = (0.006, 0.009)  # m per step of the context motion
CF_PUSH_STEPS = 8  # version 3: future steps from the held EE to the low point behind the object
CF_PUSH_DIST = 0.09  # m the EE pushes in the remaining future steps
SKILL_WEIGHTS = {"move": 0.4, "gripper": 0.12, "reach": 0.16, "push": 0.16, "reach_lift": 0.16}
A, B = CONTEXT_FRAMES - 1, WINDOW - 1  # last context frame, last frame
CTX_STEP, END_STEP = 3 * CONTEXT_FRAMES - 1, 3 * WINDOW - 1  # control steps of frames A and B


def travel(n: int, onset: int, speed: float, dist: float, ramp: int = 3) -> np.ndarray:
    """Distance done after each of ``n`` control steps: rest until ``onset``, speed ramping up over
    ``ramp`` steps, then constant until ``dist`` is covered (then rest)."""
    k = np.arange(n) - onset + 1
    v = speed * np.clip(k / ramp, 0.0, 1.0)
    return np.minimum(np.cumsum(v), dist)


def _move_check(direction: str, expect: float) -> Callable[[C.Recording, np.ndarray], tuple[bool, dict]]:
    """The EE went ``direction`` by about ``expect`` m between the last context frame and the last
    frame (0.6-1.4x, or stayed within 3 cm when the move ended before the future), and little across."""

    def check(rec: C.Recording, base_R: np.ndarray) -> tuple[bool, dict[str, float]]:
        u = base_R @ np.asarray(C.DIRECTIONS[direction], float)
        disp = rec.ee[B] - rec.ee[A]
        along = disp @ u
        across = np.linalg.norm(disp - along[:, None] * u, axis=1)
        m = {"along": float(along.min()), "across": float(across.max()), "expected": expect}
        m["track_err"] = rec.track_err
        if expect < 0.02:
            ok = bool(np.linalg.norm(disp, axis=1).max() <= 0.03)
        else:
            ok = bool(along.min() >= 0.6 * expect - 0.01 and along.max() <= 1.4 * expect + 0.02)
            ok = ok and bool((across <= 0.3 * np.maximum(along, 0.03) + 0.01).all())
        return ok and rec.track_err <= C.MAX_TRACK, m

    return check


def _room(cfg: Any, off: np.ndarray, v: np.ndarray) -> float:
    """How far an EE at home offset ``off`` can travel along base direction ``v`` inside the box."""
    room = np.inf
    for x, d, (lo, hi) in zip(off, v, cfg.workspace, strict=True):
        if d > 0:
            room = min(room, (hi - x) / d)
        elif d < 0:
            room = min(room, (lo - x) / d)
    return float(room)


def _std_move(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """A move of a sampled speed and distance from a random onset step; the gripper holds."""
    cfg = world.emb.cfg
    direction = str(rng.choice(list(C.DIRECTIONS)))
    speed = str(rng.choice(list(SPEED)))
    distance = str(rng.choice(["short", "medium", "long"]))
    v = np.asarray(C.DIRECTIONS[direction], float)
    need = LONG_MIN if distance == "long" else DISTANCE[distance]
    off = _offset(rng, cfg, v, need)
    dist = _room(cfg, off, v) - 0.01 if distance == "long" else need
    if dist < need - 1e-6:
        raise Retry("no room for the move")
    onset = int(rng.integers(MAX_ONSET + 1))
    closed = bool(rng.random() < 0.3)
    grip = C.CLOSED if closed else C.OPEN
    s = travel(C.STEPS, onset, SPEED[speed], dist)
    expect = float(s[END_STEP] - s[CTX_STEP])

    def motion(d: mujoco.MjData) -> C.Motion:
        u = world.emb.base_R @ v
        p0 = world.emb.ee(d)
        return C.Motion(ee=p0[None] + s[:, None, None] * u[None, None], grip=np.full(C.STEPS, grip))

    task = {"skill": "move", "direction": direction, "speed": speed, "distance": distance}
    ep = _episode(rng, world, _homes(world) + off, closed)
    info = {"distance": dist, "speed": SPEED[speed], "onset": onset, "expected_along": expect}
    return ep, Branch(task, motion, info=info, check=_move_check(direction, expect))


def _episode(rng: np.random.Generator, world: C.World, start: np.ndarray, closed: bool) -> Episode:
    """An episode whose objects include distractors of the target's colour and shape."""
    return skills._episode(rng, world, start, closed, scene.sample_objects_with_distractors)


def _std_reach_lift(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """Reach above an object by a step in the future, then lift the arm 8-12 cm."""
    cfg = world.emb.cfg
    ep = _episode(rng, world, _homes(world), False)
    i = int(rng.integers(len(ep.objects)))
    obj = ep.objects[i]
    target = _reach_goal(cfg, obj)
    arm = _nearest_arm(world, target)
    for _ in range(50):
        start = _homes(world) + _offset(rng, cfg)
        if np.linalg.norm(start[arm] - target) >= MIN_REACH and start[arm][2] > target[2] + 0.02:
            break
    else:
        raise Retry("no reach-lift start far enough from the object")
    ep.start = start
    t1 = int(rng.integers(14, 20))  # the reach ends at this control step (a future frame)
    lift = float(rng.uniform(0.08, 0.12))

    def motion(d: mujoco.MjData) -> C.Motion:
        reach = C.reach(world.emb.ee(d), arm, _reach_target(world, d, obj, i), t1, eased=True)
        top = reach.ee[-1]
        up = C.move(top, np.array([0.0, 0.0, 1.0]), lift, C.STEPS - t1, 2, C.OPEN)
        up.ee[:, [a for a in range(len(top)) if a != arm]] = top[[a for a in range(len(top)) if a != arm]]
        return C.concat(reach, up)

    def check(rec: C.Recording, base_R: np.ndarray) -> tuple[bool, dict[str, float]]:
        ee = np.stack(rec.ee)[:, arm]
        obj_p = np.stack(rec.objects)[:, i]
        dist = np.linalg.norm(ee - obj_p, axis=1)
        k = int(np.argmin(dist[A:])) + A  # the frame nearest the object
        m = {"dist_before": float(dist[A]), "dist_min": float(dist[k]), "lift": float(ee[B, 2] - ee[k, 2])}
        m["track_err"] = rec.track_err
        ok = dist[k] <= dist[A] - C.MIN_APPROACH and k < B and m["lift"] >= 0.04
        return bool(ok and rec.track_err <= C.MAX_TRACK), m

    task = {"skill": "reach_lift", "object": obj.name}
    return ep, Branch(task, motion, arm=arm, obj=i, info={"reach_step": t1, "lift": lift}, check=check)


_STANDARD: dict[str, Callable[[np.random.Generator, C.World], tuple[Episode, Branch]]] = {
    "move": _std_move,
    "gripper": functools.partial(_std_gripper, sample_objects=scene.sample_objects_with_distractors),
    "reach": functools.partial(_std_reach, sample_objects=scene.sample_objects_with_distractors),
    "push": functools.partial(_std_push, sample_objects=scene.sample_objects_with_distractors),
    "reach_lift": _std_reach_lift,
}


def sample_standard(rng: np.random.Generator, world: C.World) -> tuple[Episode, Branch]:
    """A skill drawn by SKILL_WEIGHTS among those the robot supports (reach_lift needs reach)."""
    have = set(world.emb.cfg.skills) | ({"reach_lift"} if "reach" in world.emb.cfg.skills else set())
    skills = [k for k in SKILL_WEIGHTS if k in have]
    weights = np.array([SKILL_WEIGHTS[k] for k in skills])
    skill = skills[int(rng.choice(len(skills), p=weights / weights.sum()))]
    return _STANDARD[skill](rng, world)


def _cf_move(world: C.World, direction: str, distance: str, grip: float) -> Branch:
    v = np.asarray(C.DIRECTIONS[direction], float)
    dist = CF_DISTANCE[distance]
    s = C.ramp_profile(C.FUTURE_STEPS, 2) * dist
    expect = float(s[-1])

    def motion(d: mujoco.MjData) -> C.Motion:
        p0, u = world.emb.ee(d), world.emb.base_R @ v
        return C.Motion(ee=p0[None] + s[:, None, None] * u[None, None], grip=np.full(C.FUTURE_STEPS, grip))

    task = {"skill": "move", "direction": direction, "distance": distance}
    return Branch(task, motion, info={"distance": dist}, check=_move_check(direction, expect))


def _cf_push(world: C.World, obj: scene.ObjectSpec, i: int, arm: int, direction: str) -> Branch:
    """From the held-still context, in a straight line down to the low point behind ``obj`` (CF_PUSH_STEPS),
    then push it CF_PUSH_DIST ``direction`` with the gripper closed: which object and which way only
    the text says."""
    v = np.asarray(C.DIRECTIONS[direction], float)
    low = max(obj.half_height, 0.025) + 0.005
    n = CF_PUSH_STEPS

    def motion(d: mujoco.MjData) -> C.Motion:
        u, p0 = world.emb.base_R @ v, world.emb.ee(d)
        behind = _object_world(world, d, i) - u * (obj.half_height + PUSH_GAP)
        behind[2] += low - obj.half_height
        ee = np.repeat(p0[None], C.FUTURE_STEPS, 0)
        ee[:n, arm] = p0[arm] + C.smooth_profile(n)[:, None] * (behind - p0[arm])
        ee[n:, arm] = behind + C.ramp_profile(C.FUTURE_STEPS - n, 2)[:, None] * CF_PUSH_DIST * u
        return C.Motion(ee=ee, grip=np.full(C.FUTURE_STEPS, C.CLOSED))

    task = {"skill": "push", "object": obj.name, "direction": direction}
    return Branch(task, motion, arm=arm, obj=i, info={"distance": CF_PUSH_DIST})


def _cf_pushes(world: C.World, ep: Episode) -> list[Branch]:
    """Push branches of a held-still start: each object and direction whose path is clear, with
    the EE on the side it pushes from (so the way down to the object does not cross it) and the low
    point within 0.25 m."""
    out = []
    for i, obj in enumerate(ep.objects):
        arm = _nearest_arm(world, np.array([*obj.xy, 0.0]))
        for d in C.PUSH_DIRECTIONS:
            v = np.asarray(C.DIRECTIONS[d], float)
            behind = np.asarray(obj.xy) - v[:2] * (obj.half_height + PUSH_GAP)
            side = (ep.start[arm][:2] - np.asarray(obj.xy)) @ v[:2]
            near = np.linalg.norm(ep.start[arm][:2] - behind) <= 0.25
            if side < 0 and near and _push_path_clear(ep.objects, i, v):
                out.append(_cf_push(world, obj, i, arm, d))
    return out


def sample_counterfactual(
    rng: np.random.Generator, world: C.World, pushes: bool = False
) -> tuple[Episode, list[Branch]]:
    """As version 1 (held-still context, the first two branches different move directions), with
    distractor scenes and each move going a little, a medium distance or far (said in the text).
    ``pushes`` (version 3) adds push branches and puts one object branch (a reach or a push) third."""
    cfg = world.emb.cfg
    off = _offset(rng, cfg, margin=CF_DIST / 2)
    ep = _episode(rng, world, _homes(world) + off, bool(rng.random() < 0.3))
    grip = C.CLOSED if ep.closed else C.OPEN
    moves = []
    for d in rng.permutation(list(C.DIRECTIONS)):
        distance = str(rng.choice(list(CF_DISTANCE)))
        v = np.asarray(C.DIRECTIONS[str(d)], float)
        if _in_box(cfg, off + CF_DISTANCE[distance] * v):
            moves.append(_cf_move(world, str(d), distance, grip))
    others = [_cf_gripper(world, ep.closed)]
    for i, obj in enumerate(ep.objects):
        target = _reach_goal(cfg, obj)
        arm = _nearest_arm(world, target)
        if np.linalg.norm(ep.start[arm] - target) >= 0.12:
            others.append(_cf_reach(world, obj, i, arm))
    if pushes and "push" in cfg.skills:
        others += _cf_pushes(world, ep)
    rest = moves[2:] + others
    order = [int(k) for k in rng.permutation(len(rest))]
    if pushes:  # one object branch third (the first that works is kept), the rest after it
        first = [k for k in order if rest[k].obj >= 0]
        order = first[:1] + [k for k in order if k not in first[:1]]
    return ep, moves[:2] + [rest[k] for k in order]


def sample_redirect(
    rng: np.random.Generator, world: C.World
) -> tuple[Episode, Callable[[mujoco.MjData], C.Motion], list[Branch]]:
    """A context in which every EE moves one way at 6-9 mm per step, and branches that each move
    another way (any of the other five directions, the reverse included) over the future steps."""
    cfg = world.emb.cfg
    d_ctx = str(rng.choice(list(C.DIRECTIONS)))
    v_ctx = np.asarray(C.DIRECTIONS[d_ctx], float)
    speed = float(rng.uniform(*REDIRECT_SPEED))
    s_ctx = travel(C.CONTEXT_STEPS, 0, speed, np.inf)
    off = _offset(rng, cfg, v_ctx, float(s_ctx[-1]), margin=0.03)
    mid = off + v_ctx * float(s_ctx[-1])
    ep = _episode(rng, world, _homes(world) + off, bool(rng.random() < 0.3))
    grip = C.CLOSED if ep.closed else C.OPEN
    branches = []
    for d in rng.permutation([k for k in C.DIRECTIONS if k != d_ctx]):
        if _in_box(cfg, mid + CF_DIST * np.asarray(C.DIRECTIONS[str(d)], float)):
            branch = _cf_move(world, str(d), "medium", grip)
            branch.info["context_direction"] = d_ctx
            branch.info["context_speed"] = speed
            branches.append(branch)

    def context(d: mujoco.MjData) -> C.Motion:
        u = world.emb.base_R @ v_ctx
        p0 = world.emb.ee(d)
        return C.Motion(ee=p0[None] + s_ctx[:, None, None] * u[None, None], grip=np.full(len(s_ctx), grip))

    return ep, context, branches
