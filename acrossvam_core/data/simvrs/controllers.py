"""Scripted differential-IK controllers for the SimVRS skills, and the simulation loop that runs them.

A clip is 27 control steps at 20 Hz; a frame is recorded after every third step (9 frames, the
first four are context, the last five future). A *motion* gives, per control step, a world EE
target per arm and a gripper command; :meth:`World.rollout` tracks it with a few damped-least-
squares iterations per step, interpolates the joints over the physics substeps and simulates the
gripper and objects. :func:`check_task` verifies afterwards that the instruction is true of the
future frames, so a clip whose motion was blocked (joint limits, a collision) is never written.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from ..format import CONTEXT_FRAMES, FRAME_STRIDE, SIM_FPS, WINDOW
from . import scene
from .embodiments import ROBOT_CONFIGS, Embodiment, build_robot_spec

STEPS = WINDOW * FRAME_STRIDE  # 27 control steps per clip
CONTEXT_STEPS = CONTEXT_FRAMES * FRAME_STRIDE  # 12: steps whose frames are context
FUTURE_STEPS = STEPS - CONTEXT_STEPS  # 15
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "left": (0, 1, 0),
    "right": (0, -1, 0),
    "forward": (1, 0, 0),
    "backward": (-1, 0, 0),
    "up": (0, 0, 1),
    "down": (0, 0, -1),
}  # base frame: x forward (away from the robot), y left, z up
PUSH_DIRECTIONS = ("left", "right", "forward", "backward")
OPEN, CLOSED = -1.0, 1.0  # gripper commands


@dataclass
class Motion:
    """Per-control-step targets: ``ee`` (n, E, 3) world positions, ``grip`` (n,) commands."""

    ee: np.ndarray
    grip: np.ndarray

    def __post_init__(self) -> None:
        if len(self.ee) != len(self.grip):
            raise ValueError(f"motion has {len(self.ee)} EE targets but {len(self.grip)} gripper commands")


def ramp_profile(n: int, ramp: int) -> np.ndarray:
    """Fraction of the path done after each of ``n`` steps: speed rises linearly over the first
    ``ramp`` steps, then stays constant (so motion is visible from the first frames)."""
    v = np.minimum(np.arange(1, n + 1) / max(ramp, 1), 1.0)
    s = np.cumsum(v)
    return s / s[-1]


def smooth_profile(n: int) -> np.ndarray:
    """Smoothstep fraction after each of ``n`` steps (starts and ends at rest)."""
    x = np.arange(1, n + 1) / n
    return x * x * (3 - 2 * x)


def hold(p0: np.ndarray, n: int, grip: float) -> Motion:
    return Motion(ee=np.repeat(p0[None], n, 0), grip=np.full(n, grip))


def move(p0: np.ndarray, u: np.ndarray, dist: float, n: int, ramp: int, grip: float) -> Motion:
    """Every arm translates ``dist`` along world direction ``u``."""
    s = ramp_profile(n, ramp)
    return Motion(ee=p0[None] + s[:, None, None] * dist * u[None, None], grip=np.full(n, grip))


def actuate_gripper(p0: np.ndarray, n: int, a_from: float, a_to: float) -> Motion:
    """The arm holds still while the gripper command moves linearly from ``a_from`` to ``a_to``."""
    return Motion(ee=np.repeat(p0[None], n, 0), grip=a_from + (a_to - a_from) * ramp_profile(n, 1))


def reach(p0: np.ndarray, arm: int, target: np.ndarray, n: int, eased: bool) -> Motion:
    """Arm ``arm`` goes in a straight line to ``target`` (the others hold); gripper open."""
    s = smooth_profile(n) if eased else ramp_profile(n, 2)
    ee = np.repeat(p0[None], n, 0)
    ee[:, arm] = p0[arm] + s[:, None] * (target - p0[arm])
    return Motion(ee=ee, grip=np.full(n, OPEN))


def push(
    p0: np.ndarray, arm: int, behind: np.ndarray, u: np.ndarray, dist: float, n: int, approach: int
) -> Motion:
    """Arm ``arm`` descends from ``p0`` to ``behind`` (the low point behind the object) in
    ``approach`` steps, then pushes ``dist`` along ``u``; the gripper stays closed."""
    ee = np.repeat(p0[None], n, 0)
    ee[:approach, arm] = p0[arm] + smooth_profile(approach)[:, None] * (behind - p0[arm])
    ee[approach:, arm] = behind + ramp_profile(n - approach, 3)[:, None] * dist * u
    return Motion(ee=ee, grip=np.full(n, CLOSED))


def concat(*motions: Motion) -> Motion:
    return Motion(ee=np.concatenate([m.ee for m in motions]), grip=np.concatenate([m.grip for m in motions]))


@dataclass
class Recording:
    """What was recorded during a rollout, one entry per frame."""

    rgb: list[np.ndarray] = field(default_factory=list)
    depth: list[np.ndarray] = field(default_factory=list)
    masks: list[np.ndarray] = field(default_factory=list)
    ee: list[np.ndarray] = field(default_factory=list)
    gripper: list[np.ndarray] = field(default_factory=list)
    joints: list[np.ndarray] = field(default_factory=list)
    objects: list[np.ndarray] = field(default_factory=list)  # (n_obj, 3) world positions
    object_masks: list[np.ndarray] = field(default_factory=list)  # (H, W) uint8: 0 none, i + 1 object i
    track_err: float = 0.0  # worst EE distance from its target after a step, m

    def extend(self, other: Recording) -> Recording:
        out = Recording(track_err=max(self.track_err, other.track_err))
        for k in ("rgb", "depth", "masks", "ee", "gripper", "joints", "objects", "object_masks"):
            setattr(out, k, getattr(self, k) + getattr(other, k))
        return out

    def arrays(self, objects: bool = False) -> dict[str, np.ndarray]:
        """The clip's array files in format dtypes; ``objects`` adds the object label maps and
        positions (generator version 2)."""
        extra: dict[str, np.ndarray] = {}
        if objects:
            extra = {
                "object_masks": np.stack(self.object_masks).astype(np.uint8),
                "objects": np.stack(self.objects).astype(np.float32),
            }
        return extra | {
            "frames": np.stack(self.rgb).astype(np.uint8),
            "masks": np.stack(self.masks).astype(bool),
            "depth": np.stack(self.depth).astype(np.float16),
            "ee": np.stack(self.ee).astype(np.float32),
            "gripper": np.stack(self.gripper).astype(np.float32),
            "joints": np.stack(self.joints).astype(np.float32),
        }


class World:
    """One robot's compiled scene, runtime bookkeeping, neutral start state and renderer.

    Built once per robot per worker process; :meth:`reset` turns it into a clip's start state by
    writing model fields (base yaw, objects, lights) and a fresh copy of the neutral data.
    """

    def __init__(self, robot: str) -> None:
        cfg = ROBOT_CONFIGS[robot]
        spec, parts = build_robot_spec(cfg)
        scene.add_scene(spec, cfg)
        self.model = spec.compile()
        self.emb = Embodiment(self.model, cfg, parts)
        self.d0 = self.emb.prepare()
        self.renderer = scene.FrameRenderer(self.model)
        self.scratch = mujoco.MjData(self.model)
        self.nsub = round(1.0 / SIM_FPS / self.model.opt.timestep)
        self.n_objects = 0

    def reset(
        self,
        yaw: float,
        objects: list[scene.ObjectSpec],
        look: scene.Look,
        start_base: np.ndarray,
        closed: bool,
        settle: int = 40,
    ) -> tuple[mujoco.MjData, list[np.ndarray], float]:
        """Start state: arm IK'd to ``start_base`` ((E, 3) base frame, EE pointing down), gripper
        settled open/closed, objects resting on the table. Returns data, arm q and the IK error."""
        m, emb = self.model, self.emb
        emb.set_base_yaw(yaw)
        scene.apply_scene(m, emb.cfg, objects, look)
        self.n_objects = len(objects)
        d = mujoco.MjData(m)
        mujoco.mj_copyData(d, m, self.d0)
        self.quats = emb.start_quats()
        targets = [emb.to_world(p) for p in start_base]
        qs = [
            emb.ik(d, c, qh, t, qt, iters=200, rest=qh)
            for c, qh, qt, t in zip(emb.chains, emb.q_home, self.quats, targets, strict=True)
        ]
        err = float(
            max(np.linalg.norm(d.site_xpos[c.site] - t) for c, t in zip(emb.chains, targets, strict=True))
        )
        emb.set_gripper_state(d, closed)
        scene.place_objects(m, d, emb, objects)
        mujoco.mj_forward(m, d)
        g = emb.gripper_ctrl(CLOSED if closed else OPEN)
        for _ in range(settle):
            emb.substep(d, qs, g)
        emb.hold_arm(d, qs)
        mujoco.mj_kinematics(m, d)
        return d, qs, err

    def rollout(
        self, d: mujoco.MjData, qs: list[np.ndarray], motion: Motion, cam: scene.CameraSpec, t0: int
    ) -> tuple[list[np.ndarray], Recording]:
        """Track ``motion`` from global control step ``t0``; record a frame after every step whose
        global index ``t`` has ``(t + 1) % FRAME_STRIDE == 0``. Mutates ``d``; returns the final q."""
        m, emb, rec = self.model, self.emb, Recording()
        for k in range(len(motion.grip)):
            q_new = []
            for i, (c, q, qh) in enumerate(zip(emb.chains, qs, emb.q_home, strict=True)):
                self.scratch.qpos[:] = d.qpos
                q_new.append(emb.ik(self.scratch, c, q, motion.ee[k, i], self.quats[i], rest=qh))
            g = emb.gripper_ctrl(float(motion.grip[k]))
            for s in range(1, self.nsub + 1):  # joint-space interpolation over the substeps
                emb.substep(d, [a + (b - a) * s / self.nsub for a, b in zip(qs, q_new, strict=True)], g)
            qs = q_new
            emb.hold_arm(d, qs)
            mujoco.mj_kinematics(m, d)
            rec.track_err = max(rec.track_err, float(np.abs(emb.ee(d) - motion.ee[k]).max()))
            if (t0 + k + 1) % FRAME_STRIDE == 0:
                self._record(d, cam, rec)
        return qs, rec

    def _record(self, d: mujoco.MjData, cam: scene.CameraSpec, rec: Recording) -> None:
        frame = self.renderer.render(d, cam)
        rec.rgb.append(frame.rgb)
        rec.depth.append(frame.depth)
        rec.masks.append(scene.part_masks(frame.geom, self.emb))
        rec.ee.append(self.emb.ee(d).copy())
        rec.gripper.append(self.emb.opening(d))
        rec.joints.append(self.emb.joints(d))
        rec.objects.append(scene.object_positions(self.model, d, self.n_objects))
        rec.object_masks.append(
            scene.object_labels(frame.geom, scene.object_geom_ids(self.model, self.n_objects))
        )

    def snapshot(self, d: mujoco.MjData) -> mujoco.MjData:
        out = mujoco.MjData(self.model)
        mujoco.mj_copyData(out, self.model, d)
        return out

    def close(self) -> None:
        self.renderer.close()


MIN_MOVE = 0.08  # m the EE must travel the instructed way over the future frames
MIN_GRIP = 0.15  # change of the opening (0..1) over the future frames
MIN_APPROACH = 0.04  # m the EE must get closer to a reached object
MIN_PUSH = 0.025  # m the pushed object must travel the instructed way
MAX_TRACK = 0.02  # m worst EE tracking error


def check_task(
    task: dict[str, Any], rec: Recording, base_R: np.ndarray, arm: int = 0, obj: int = -1
) -> tuple[bool, dict[str, float]]:
    """Is the instruction true of the future frames? Measured between the last context frame and
    the last frame: EE displacement along the direction (dominant over the other axes) for
    ``move``, opening change for ``gripper``, distance to the object for ``reach``, object
    displacement for ``push``. Returns (ok, measurements)."""
    a, b = CONTEXT_FRAMES - 1, WINDOW - 1
    skill, metrics = task["skill"], {"track_err": rec.track_err}
    if skill in ("move", "push"):
        u = base_R @ np.asarray(DIRECTIONS[task["direction"]], float)
    if skill == "move":
        disp = rec.ee[b] - rec.ee[a]  # (E, 3)
        along = disp @ u
        across = np.linalg.norm(disp - along[:, None] * u, axis=1)
        metrics.update(along=float(along.min()), across=float(across.max()))
        ok = along.min() >= MIN_MOVE and (across <= 0.3 * along).all()
    elif skill == "gripper":
        change = float(np.mean(rec.gripper[b] - rec.gripper[a]))
        metrics["opening_change"] = change
        ok = change >= MIN_GRIP if task["action"] == "open" else change <= -MIN_GRIP
    elif skill == "reach":
        da = float(np.linalg.norm(rec.ee[a][arm] - rec.objects[a][obj]))
        db = float(np.linalg.norm(rec.ee[b][arm] - rec.objects[b][obj]))
        metrics.update(dist_before=da, dist_after=db)
        ok = db <= da - MIN_APPROACH
    elif skill == "push":
        disp = rec.objects[b][obj] - rec.objects[a][obj]
        along = float(disp @ u)
        metrics.update(object_along=along, object_across=float(np.linalg.norm(disp - along * u)))
        ok = along >= MIN_PUSH and metrics["object_across"] <= along
    else:
        raise ValueError(f"unknown skill {skill!r}")
    return bool(ok and rec.track_err <= MAX_TRACK), metrics
