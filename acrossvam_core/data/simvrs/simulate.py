"""Simulating one unit of the clip plan: sample, render, verify, and turn the result into clip records.

A unit's draws come from its plan key and an attempt number; an attempt whose episode cannot make
every instruction verifiably true (unreachable start, blocked motion, robot out of view) is
discarded and the next attempt drawn, so the output is still a pure function of the key.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from .. import format as fmt
from . import controllers as C
from . import scene, skills, skills_v2
from .instructions import sample_instruction
from .plan import Unit, clip_id
from .presets import get_preset
from .skills import Branch, Episode, Retry

GENERATOR = "acrossvam simvrs"  # with the preset's version, in every clip's provenance and dataset.json
VERSION = 3  # the newest generator version (``default-v3``); ``default`` makes 2, ``default-v1`` 1
MAX_ATTEMPTS = 8
HELDOUT_FRACTION = 1 / 3  # version 2: test clips phrased from the held-out set
Result = tuple[Branch, C.Recording, dict[str, float]]


def _camera(
    rng: np.random.Generator,
    world: C.World,
    d: mujoco.MjData,
    motions: list[C.Motion],
    n_objects: int,
    version: int,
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
    ranges = scene.CAMERA_V2 if version >= 2 else scene.CameraRanges()
    return scene.sample_camera(rng, world.model, world.emb, np.concatenate(pts), ranges)


def _visible(rec: C.Recording) -> bool:
    """Robot and arm seen in every frame, the gripper in all but at most one."""
    px = np.stack(rec.masks).sum(axis=(2, 3))  # (T, 3) pixels per part
    return bool((px[:, 0] >= 20).all() and (px[:, 1] >= 10).all() and (px[:, 2] >= 3).sum() >= len(px) - 1)


def _verify(world: C.World, branch: Branch, rec: C.Recording) -> tuple[bool, dict[str, float]]:
    """Whether ``rec`` shows ``branch``'s instruction done, with the robot in view; and the checks."""
    if branch.check is not None:
        ok, metrics = branch.check(rec, world.emb.base_R)
    else:
        ok, metrics = C.check_task(branch.task, rec, world.emb.base_R, branch.arm, branch.obj)
    return ok and _visible(rec), metrics


def _reset(world: C.World, ep: Episode) -> tuple[mujoco.MjData, list[np.ndarray]]:
    d, qs, err = world.reset(ep.yaw, ep.objects, ep.look, ep.start, ep.closed)
    if err > 0.01:
        raise Retry(f"start pose unreachable ({err:.3f} m)")
    return d, qs


def _run_standard(
    rng: np.random.Generator, world: C.World, version: int
) -> tuple[Episode, scene.CameraSpec, list[Result]]:
    """Sample one skill's episode, render it from a camera that frames it, and verify it."""
    sample = skills_v2.sample_standard if version >= 2 else skills.sample_standard
    ep, branch = sample(rng, world)
    d, qs = _reset(world, ep)
    motion = branch.motion(d)
    cam = _camera(rng, world, d, [motion], len(ep.objects), version)
    _, rec = world.rollout(d, qs, motion, cam, 0)
    ok, metrics = _verify(world, branch, rec)
    if not ok:
        raise Retry(f"{branch.task} failed: {metrics}")
    return ep, cam, [(branch, rec, metrics)]


def _run_grouped(
    rng: np.random.Generator, world: C.World, size: int, protocol: str, version: int
) -> tuple[Episode, scene.CameraSpec, list[Result]]:
    """Simulate and render the shared context once (held still for ``counterfactual``, moving for
    ``redirect``), snapshot it, then branch: candidates are tried in order until ``size`` of them
    verifiably did what they say."""
    if protocol == "redirect":
        ep, context_of, candidates = skills_v2.sample_redirect(rng, world)
    else:
        if version >= 2:
            ep, candidates = skills_v2.sample_counterfactual(rng, world, pushes=version >= 3)
        else:
            ep, candidates = skills.sample_counterfactual(rng, world)
        grip = C.CLOSED if ep.closed else C.OPEN
        context_of = lambda d: C.hold(world.emb.ee(d), C.CONTEXT_STEPS, grip)  # noqa: E731
    d, qs = _reset(world, ep)
    context = context_of(d)
    shift = context.ee[-1] - context.ee[0]  # the branches start where the context motion ends
    futures = [C.Motion(ee=m.ee + shift, grip=m.grip) for m in (b.motion(d) for b in candidates)]
    cam = _camera(rng, world, d, [context, *futures], len(ep.objects), version)
    qs, ctx = world.rollout(d, qs, context, cam, 0)
    out: list[Result] = []
    for branch in candidates:
        if len(out) == size:
            break
        db = world.snapshot(d)
        _, future = world.rollout(db, qs, branch.motion(db), cam, C.CONTEXT_STEPS)
        rec = ctx.extend(future)
        ok, metrics = _verify(world, branch, rec)
        if ok:
            out.append((branch, rec, metrics))
    if len(out) < size:
        raise Retry(f"only {len(out)} of {size} {protocol} branches worked")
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
    version = get_preset(preset).version
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([*unit.key, 1, attempt])
        try:
            if unit.protocol == "standard":
                ep, cam, results = _run_standard(rng, world, version)
            else:
                ep, cam, results = _run_grouped(rng, world, unit.size, unit.protocol, version)
        except Retry as e:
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
    version = get_preset(preset).version
    heldout = _heldout(unit, k, version)
    instruction = sample_instruction(
        np.random.default_rng([*unit.key, 2, k]), branch.task, bimanual=len(emb.chains) > 1, heldout=heldout
    )
    prov = {
        "generator": GENERATOR,
        "version": version,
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
    if unit.protocol in fmt.GROUPED_PROTOCOLS:
        prov.update(branch=k, context="hold" if unit.protocol == "counterfactual" else "move")
    if version >= 2:
        prov["phrasing"] = "heldout" if heldout else "template"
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
        has_objects=version >= 2,
        task=dict(branch.task),
        flags=("heldout_phrasing",) if heldout else (),
    )
    return record, rec.arrays(objects=version >= 2)


def _heldout(unit: Unit, k: int, version: int) -> bool:
    """Whether clip k of ``unit`` is phrased from the held-out set (version 2 test clips only)."""
    if version < 2 or unit.split != "test":
        return False
    return bool(np.random.default_rng([*unit.key, 3, k]).random() < HELDOUT_FRACTION)
