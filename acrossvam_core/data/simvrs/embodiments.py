"""Robot models for SimVRS: building them from shipped XMLs and driving them kinematically.

Seven robosuite arms (each with its usual gripper, from ``robosuite==1.5.2``'s asset folder) and the
bimanual ViperX ALOHA (from ``gym-aloha==0.1.5``) are composed with ``mujoco.MjSpec``. Neither
package is imported (their ``__init__`` pulls in dependencies that are not installed); only their
XML and mesh files are read. robosuite arms have torque motors only, so arms are played back
kinematically from damped-least-squares IK while grippers (with their tendons and linkages) and the
objects are simulated.
"""

from __future__ import annotations

import importlib.util
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..format import DataError

Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]

TABLE_TOP = 0.8  # m, world height of the table surface the robosuite arms stand on
# EE start/motion boxes as offsets from each arm's home EE position (base frame, metres).
ROBOSUITE_WORKSPACE: Box = ((-0.14, 0.14), (-0.24, 0.24), (-0.15, 0.15))
ALOHA_WORKSPACE: Box = ((-0.08, 0.2), (-0.14, 0.14), (-0.16, 0.1))


@dataclass(frozen=True)
class RobotConfig:
    """Static description of one embodiment.

    ``home`` is the base-frame EE position every clip's start is drawn around (None: the EE where
    ``q0`` puts it; bimanual: y is mirrored to each arm's side). ``sign`` maps a gripper command
    ``a`` (-1 open .. +1 closed) to each gripper actuator: ``ctrl = mid + sign * half_range * a``
    (robosuite's conventions, checked by finger distance). ``workspace`` is the box of EE offsets
    from home (base frame) starts and motions stay in; ``object_region`` the base-frame xy box
    objects are placed in; ``cam_azimuth`` is relative to the robot heading (180 = from the front).
    """

    name: str
    q0: tuple[float, ...]
    sign: tuple[float, ...]
    arm: str | None = None
    gripper: str | None = None
    rot_w: float = 0.5
    home: tuple[float, float, float] | None = (0.48, 0.0, 0.23)
    workspace: Box = ROBOSUITE_WORKSPACE
    object_region: tuple[tuple[float, float], tuple[float, float]] = ((0.36, 0.62), (-0.24, 0.24))
    table_z: float = 0.0  # base-frame height of the table surface
    yaw_range: float = np.radians(25.0)  # random base yaw, +-
    cam_azimuth: tuple[float, float] = (125.0, 235.0)
    cam_elevation: tuple[float, float] = (-42.0, -22.0)
    frame_bodies: tuple[str, ...] = ()  # bodies the camera must frame (default: whole robot)
    skills: tuple[str, ...] = ("move", "gripper", "reach", "push")
    fit_gripper_range: bool = False  # see Embodiment._fit_servo_range


_PI = float(np.pi)
ROBOT_CONFIGS: dict[str, RobotConfig] = {
    c.name: c
    for c in (
        RobotConfig(
            "panda",
            arm="panda",
            gripper="panda_gripper",
            sign=(-1, 1),
            q0=(0, _PI / 16, 0, -_PI / 2 - _PI / 3, 0, _PI - 0.2, _PI / 4),
        ),
        RobotConfig(
            "sawyer",
            arm="sawyer",
            gripper="rethink_gripper",
            sign=(1, -1),
            q0=(0, -1.18, 0, 2.18, 0, 0.57, -1.57),
        ),
        RobotConfig(
            "iiwa", arm="iiwa", gripper="robotiq_gripper_140", sign=(1, -1), q0=(0, 0.65, 0, -1.89, 0, 0.6, 0)
        ),
        RobotConfig(
            "ur5e",
            arm="ur5e",
            gripper="robotiq_gripper_85",
            sign=(1, 1),
            q0=(-0.47, -1.735, 2.48, -2.275, -1.59, -1.991),
        ),
        RobotConfig(
            "xarm7", arm="xarm7", gripper="xarm7_gripper", sign=(1,), q0=(0, 0, 0, 1.2252, 0, 1.2252, 0)
        ),
        RobotConfig(
            "kinova3",
            arm="kinova3",
            gripper="robotiq_gripper_85",
            sign=(1, 1),
            q0=(0, 0.65, 0, 1.89, 0, 0.6, -1.5708),
        ),
        # The Jaco's "closed" hand still leaves ~14 cm between thumb and fingers: objects slip
        # through instead of being pushed, so it has no push skill.
        RobotConfig(
            "jaco",
            arm="jaco",
            gripper="jaco_three_finger_gripper",
            sign=(-1, -1, -1),
            q0=(3.192, 3.68, 0, 1.17, 0.05, 3.76, 3.142),
            skills=("move", "gripper", "reach"),
            fit_gripper_range=True,
        ),
        # ALOHA's 6-DOF arms point sideways; holding full EE orientation forces big wrist swings, so
        # track position only. Base frame: x = +y world, y = -x world, origin between the arms.
        RobotConfig(
            "aloha",
            sign=(-1, 1),
            q0=(0, -0.96, 1.16, 0, -0.3, 0) * 2,
            rot_w=0.0,
            home=(0.05, 0.16, 0.24),
            workspace=ALOHA_WORKSPACE,
            object_region=((-0.05, 0.25), (-0.2, 0.2)),
            yaw_range=0.0,
            cam_azimuth=(-40.0, 40.0),
            cam_elevation=(-55.0, -35.0),
            frame_bodies=("vx300s_left/lower_forearm_link", "vx300s_right/lower_forearm_link"),
        ),
    )
}
ROBOTS: tuple[str, ...] = tuple(ROBOT_CONFIGS)


@dataclass(frozen=True)
class RobotParts:
    """Names inside the composed spec that the runtime needs."""

    roots: tuple[str, ...]  # one robot root body per arm
    grippers: tuple[str, ...]  # gripper root body per arm
    sites: tuple[str, ...]  # EE site per arm
    base_body: str | None  # body whose quaternion carries the random base yaw (None: fixed)
    base_pos: tuple[float, float, float]  # base-frame origin, world
    base_R: np.ndarray = field(default_factory=lambda: np.eye(3))  # base frame at zero yaw


def package_dir(name: str) -> str:
    """Folder of an installed package, found without importing it."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise DataError(f"package {name!r} is not installed (SimVRS reads its model files)")
    return os.path.dirname(spec.origin)


def load_robosuite_xml(path: str) -> mujoco.MjSpec:
    """A robosuite XML as an MjSpec, fixing what MuJoCo 4 rejects.

    robotiq_gripper_85 defines mesh ``robotiq_arg2f_base_link`` twice (keep the first) and
    xarm7_gripper puts ``group`` on a ``<default>``; asset paths become absolute because
    ``from_string`` has no model directory.
    """
    root = ET.parse(path).getroot()
    comp = root.find("compiler")
    meshdir = comp.attrib.pop("meshdir", "") if comp is not None else ""
    seen: set[str | None] = set()
    for parent in list(root.iter()):
        for el in list(parent):
            if el.tag == "mesh":
                if el.get("name") in seen:
                    parent.remove(el)
                    continue
                seen.add(el.get("name"))
            if el.tag in ("mesh", "texture", "hfield") and el.get("file"):
                sub = meshdir if el.tag == "mesh" else ""
                el.set("file", os.path.normpath(os.path.join(os.path.dirname(path), sub, el.get("file", ""))))
            if el.tag == "default":
                el.attrib.pop("group", None)
    return mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))


def build_robot_spec(cfg: RobotConfig) -> tuple[mujoco.MjSpec, RobotParts]:
    """A fresh spec holding only the robot (scenery is added by :mod:`.scene`)."""
    return _build_aloha() if cfg.arm is None else _build_robosuite(cfg)


def _build_robosuite(cfg: RobotConfig) -> tuple[mujoco.MjSpec, RobotParts]:
    """Arm + gripper; the base stands on the table at the world origin, facing +x."""
    assets = os.path.join(package_dir("robosuite"), "models", "assets")
    arm = load_robosuite_xml(os.path.join(assets, "robots", str(cfg.arm), "robot.xml"))
    grip = load_robosuite_xml(os.path.join(assets, "grippers", f"{cfg.gripper}.xml"))
    groot = grip.worldbody.first_body()
    gname = groot.name  # attach renames in place
    arm.body("right_hand").add_frame().attach_body(groot, "gripper0_", "")
    for g in arm.geoms:  # collision meshes (group 0) -> hidden group 3
        if g.group == 0:
            g.group = 3
    spec = mujoco.MjSpec()
    arm.option.integrator = spec.option.integrator  # else attach warns about the mismatch
    spec.worldbody.add_frame(pos=[0, 0, TABLE_TOP]).attach_body(arm.worldbody.first_body(), "robot0_", "")
    p = "robot0_gripper0_"  # prefixes nest
    return spec, RobotParts(
        roots=("robot0_base",),
        grippers=(p + gname,),
        sites=(p + "grip_site",),
        base_body="robot0_base",
        base_pos=(0.0, 0.0, TABLE_TOP),
    )


def _build_aloha() -> tuple[mujoco.MjSpec, RobotParts]:
    """gym-aloha's bimanual ViperX scene without its red box, lights and keyframe."""
    path = os.path.join(package_dir("gym_aloha"), "assets", "bimanual_viperx_transfer_cube.xml")
    spec = mujoco.MjSpec.from_file(path)
    spec.delete(spec.body("box"))
    for k in list(spec.keys):  # keyframe size would mismatch
        spec.delete(k)
    for light in list(spec.lights):  # the scene module adds randomised lights
        spec.delete(light)
    for side in ("left", "right"):  # EE site between the finger tips
        spec.body(f"vx300s_{side}/gripper_link").add_site(name=f"{side}_ee", pos=[0.11, 0, 0])
    base_R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    return spec, RobotParts(
        roots=("vx300s_left", "vx300s_right"),
        grippers=("vx300s_left/gripper_link", "vx300s_right/gripper_link"),
        sites=("left_ee", "right_ee"),
        base_body=None,
        base_pos=(0.0, 0.5, 0.0),
        base_R=base_R,
    )


@dataclass
class Chain:
    """One arm's IK chain: actuated hinges from the root to (not below) the gripper root."""

    site: int
    jids: np.ndarray
    qadr: np.ndarray
    dadr: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    limited: np.ndarray


def quat_from_mat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Embodiment:
    """A compiled model's robot bookkeeping: geom groups for masks, IK chains, gripper actuators.

    Arms are kinematic: :meth:`substep` writes the arm joints, then ``mj_step`` simulates the
    gripper joints and free objects. The base yaw is a model field (``body_quat``) so one compiled
    model serves every clip.
    """

    def __init__(self, model: mujoco.MjModel, cfg: RobotConfig, parts: RobotParts) -> None:
        self.model, self.cfg, self.parts = model, cfg, parts
        m = model
        roots = [self._body(n) for n in parts.roots]
        self._groots = [self._body(n) for n in parts.grippers]
        self.robot_geom = self._geom_mask(roots)  # indexed by geom id; [-1] = background
        self.grip_geom = self._geom_mask(self._groots)
        self.frame_geom = self._geom_mask([self._body(n) for n in cfg.frame_bodies] or roots)
        self.chains = [self._chain(r, s) for r, s in zip(roots, parts.sites, strict=True)]
        self.arm_servo = self._arm_servos()
        self.grip_act, self.grip_act_joint = self._gripper_actuators()
        lo, hi = m.actuator_ctrlrange[self.grip_act].T
        sign = np.tile(np.asarray(cfg.sign, float), len(self._groots))
        if len(sign) != len(self.grip_act):
            raise DataError(f"{cfg.name}: {len(self.grip_act)} gripper actuators, {len(sign)} signs")
        self.g_mid, self.g_half = (lo + hi) / 2, sign * (hi - lo) / 2
        self.grip_qadr = np.array(
            [m.jnt_qposadr[j] for j in range(m.njnt) if self._in_gripper(m.jnt_bodyid[j])], int
        )
        self.grip_dadr = np.array(
            [m.jnt_dofadr[j] for j in range(m.njnt) if self._in_gripper(m.jnt_bodyid[j])], int
        )
        self._base_quat0 = m.body_quat[self._body(parts.base_body)].copy() if parts.base_body else None
        self.base_R = parts.base_R.copy()
        self.base_pos = np.asarray(parts.base_pos, float)
        self.q_open: np.ndarray | None = None  # gripper-actuated joint positions, set by calibrate
        self.q_closed: np.ndarray | None = None

    # -- structure -------------------------------------------------------------------------------
    def _body(self, name: str | None) -> int:
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name or "")
        if bid < 0:
            raise DataError(f"{self.cfg.name}: body {name!r} not in the model")
        return int(bid)

    def _under(self, b: int, tops: list[int]) -> bool:
        """Is body ``b`` in one of the subtrees rooted at ``tops``?"""
        while b > 0 and b not in tops:
            b = int(self.model.body_parentid[b])
        return b > 0

    def _in_gripper(self, b: int) -> bool:
        """Strictly below a gripper root (ALOHA's wrist_rotate sits ON the root and is an arm joint)."""
        return self._under(int(self.model.body_parentid[b]), self._groots)

    def _geom_mask(self, tops: list[int]) -> np.ndarray:
        m = self.model
        return np.array([self._under(int(m.geom_bodyid[g]), tops) for g in range(m.ngeom)] + [False])

    def _actuated_joints(self) -> set[int]:
        m = self.model
        return {
            int(m.actuator_trnid[a, 0])
            for a in range(m.nu)
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        }

    def _chain(self, root: int, site: str) -> Chain:
        """Actuated hinges under ``root`` not strictly below the gripper (Sawyer's head_pan is skipped)."""
        m, actuated = self.model, self._actuated_joints()
        j = np.array(
            [
                j
                for j in range(m.njnt)
                if self._under(int(m.jnt_bodyid[j]), [root])
                and not self._in_gripper(int(m.jnt_bodyid[j]))
                and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
                and j in actuated
            ],
            int,
        )
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
        if sid < 0 or len(j) == 0:
            raise DataError(f"{self.cfg.name}: no EE site {site!r} or no arm joints")
        return Chain(
            site=int(sid),
            jids=j,
            qadr=m.jnt_qposadr[j].copy(),
            dadr=m.jnt_dofadr[j].copy(),
            lo=m.jnt_range[j, 0].copy(),
            hi=m.jnt_range[j, 1].copy(),
            limited=m.jnt_limited[j].astype(bool),
        )

    def _arm_servos(self) -> list[tuple[int, int, int]]:
        """(actuator, chain, joint index) of position servos on arm joints (ALOHA): they get
        ctrl = held q so they push nothing; robosuite torque motors stay at 0."""
        m, out = self.model, []
        for a in range(m.nu):
            if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or m.actuator_biastype[a] == 0:
                continue
            for ci, c in enumerate(self.chains):
                hit = np.flatnonzero(c.jids == m.actuator_trnid[a, 0])
                if len(hit):
                    out.append((a, ci, int(hit[0])))
        return out

    def _gripper_actuators(self) -> tuple[np.ndarray, np.ndarray]:
        """Actuators whose joint (or first tendon joint, xArm's 'split') is inside a gripper."""
        m, acts, joints = self.model, [], []
        for a in range(m.nu):
            j = int(m.actuator_trnid[a, 0])
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_TENDON:
                j = int(m.wrap_objid[m.tendon_adr[j]])
            if self._in_gripper(int(m.jnt_bodyid[j])):
                acts.append(a)
                joints.append(j)
        return np.array(acts, int), np.array(joints, int)

    # -- runtime ---------------------------------------------------------------------------------
    def set_base_yaw(self, yaw: float) -> None:
        """Rotate the robot about its base (a model field) and update :attr:`base_R`."""
        R = yaw_matrix(yaw)
        self.base_R = R @ self.parts.base_R
        if self._base_quat0 is not None:
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, quat_from_mat(R), self._base_quat0)
            self.model.body_quat[self._body(self.parts.base_body)] = q
        elif yaw != 0.0:
            raise DataError(f"{self.cfg.name}: the base of this robot cannot be rotated")

    def to_world(self, p_base: np.ndarray) -> np.ndarray:
        return self.base_pos + self.base_R @ np.asarray(p_base, float)

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        return self.base_R.T @ (np.asarray(p_world, float) - self.base_pos)

    def gripper_ctrl(self, a: float) -> np.ndarray:
        """Actuator controls for command ``a`` (-1 open .. +1 closed)."""
        return self.g_mid + self.g_half * float(np.clip(a, -1.0, 1.0))

    def hold_arm(self, d: mujoco.MjData, qs: list[np.ndarray]) -> None:
        for c, q in zip(self.chains, qs, strict=True):
            d.qpos[c.qadr], d.qvel[c.dadr] = q, 0.0

    def substep(self, d: mujoco.MjData, qs: list[np.ndarray], gctrl: np.ndarray) -> None:
        """Hold the arm kinematically at ``qs``; simulate gripper + objects one physics step."""
        d.ctrl[:] = 0.0
        self.hold_arm(d, qs)
        for a, ci, k in self.arm_servo:
            d.ctrl[a] = qs[ci][k]
        d.ctrl[self.grip_act] = gctrl
        mujoco.mj_step(self.model, d)

    def arm_q(self, d: mujoco.MjData) -> list[np.ndarray]:
        return [d.qpos[c.qadr].copy() for c in self.chains]

    def ee(self, d: mujoco.MjData) -> np.ndarray:
        """(E, 3) world EE site positions."""
        return np.stack([d.site_xpos[c.site] for c in self.chains])

    def joints(self, d: mujoco.MjData) -> np.ndarray:
        """(J,) arm joint positions, chains concatenated."""
        return np.concatenate([d.qpos[c.qadr] for c in self.chains])

    def opening(self, d: mujoco.MjData) -> np.ndarray:
        """(E,) gripper opening, 0 closed .. 1 open, from the calibrated actuated-joint positions."""
        if self.q_open is None or self.q_closed is None:
            raise DataError(f"{self.cfg.name}: gripper not calibrated")
        q = d.qpos[self.model.jnt_qposadr[self.grip_act_joint]]
        span = self.q_open - self.q_closed
        frac = np.clip((q - self.q_closed) / np.where(np.abs(span) < 1e-9, 1.0, span), 0.0, 1.0)
        return frac.reshape(len(self.chains), -1).mean(axis=1)

    def ik(
        self,
        d: mujoco.MjData,
        c: Chain,
        q: np.ndarray,
        target_p: np.ndarray,
        target_quat: np.ndarray,
        iters: int = 3,
        lam: float = 0.05,
        rest: np.ndarray | None = None,
        k_null: float = 0.1,
    ) -> np.ndarray:
        """Damped least squares on the EE site: position plus ``rot_w``-weighted orientation, and for
        redundant arms a null-space pull toward ``rest``. Leaves ``d`` at the returned q."""
        m, rw = self.model, self.cfg.rot_w
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        cur, neg, qerr, err_r = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(3)
        q = q.copy()
        for _ in range(iters):
            d.qpos[c.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jp, jr, c.site)
            e = target_p - d.site_xpos[c.site]
            J = jp[:, c.dadr]
            if rw > 0:
                mujoco.mju_mat2Quat(cur, d.site_xmat[c.site])
                mujoco.mju_negQuat(neg, cur)
                mujoco.mju_mulQuat(qerr, target_quat, neg)  # world-frame rotation error
                mujoco.mju_quat2Vel(err_r, qerr, 1.0)
                e, J = np.concatenate([e, rw * err_r]), np.vstack([J, rw * jr[:, c.dadr]])
            Jp = J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(len(e)))
            dq = Jp @ e
            if rest is not None:
                dq += (np.eye(len(q)) - Jp @ J) @ (k_null * (rest - q))
            q = np.where(c.limited, np.clip(q + dq, c.lo, c.hi), q + dq)
        d.qpos[c.qadr] = q
        mujoco.mj_kinematics(m, d)
        return q

    # -- preparation -----------------------------------------------------------------------------
    def prepare(self, settle_open: int = 750, settle_closed: int = 1000) -> mujoco.MjData:
        """Neutral state every clip starts from (zero base yaw, arm at home with the EE pointing
        down, gripper open and settled). Also records the settled open/closed gripper joint states,
        which calibrate :meth:`opening` and let a clip start with a closed gripper without waiting."""
        m, d = self.model, mujoco.MjData(self.model)
        self.set_base_yaw(0.0)
        # qpos0 = 0 can violate slide limits (ALOHA fingers stay stuck there): clip first.
        for j in np.flatnonzero(
            m.jnt_limited.astype(bool) & (m.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE))
        ):
            d.qpos[m.jnt_qposadr[j]] = np.clip(d.qpos[m.jnt_qposadr[j]], *m.jnt_range[j])
        sizes = np.cumsum([len(c.qadr) for c in self.chains])[:-1]
        qs = [q.astype(float) for q in np.split(np.asarray(self.cfg.q0, float), sizes)]
        self.hold_arm(d, qs)
        mujoco.mj_kinematics(m, d)
        down = self._down_quats(d)
        if self.cfg.home is not None:
            for i, (c, qd) in enumerate(zip(self.chains, down, strict=True)):
                home = np.asarray(self.cfg.home, float)
                if len(self.chains) > 1:  # bimanual: mirror y to the side the arm is on
                    home[1] *= np.sign(self.to_base(d.site_xpos[c.site])[1])
                qs[i] = self.ik(d, c, qs[i], self.to_world(home), qd, iters=300)
        self.q_home = qs
        self.home_quats = down
        mujoco.mj_kinematics(m, d)
        self.home_base = [self.to_base(p) for p in self.ee(d)]
        for _ in range(settle_open):
            self.substep(d, qs, self.gripper_ctrl(-1.0))
        closed = mujoco.MjData(m)
        mujoco.mj_copyData(closed, m, d)
        for _ in range(settle_closed):
            self.substep(closed, qs, self.gripper_ctrl(1.0))
        self._grip_state = {
            False: (d.qpos[self.grip_qadr].copy(), d.qvel[self.grip_dadr].copy()),
            True: (closed.qpos[self.grip_qadr].copy(), closed.qvel[self.grip_dadr].copy()),
        }
        adr = m.jnt_qposadr[self.grip_act_joint]
        self.q_open, self.q_closed = d.qpos[adr].copy(), closed.qpos[adr].copy()
        self._fit_servo_range()
        return d

    def _fit_servo_range(self) -> None:
        """With ``cfg.fit_gripper_range``: position servos whose joint cannot reach the whole ctrl
        range (Jaco's fingers stop at 0.33 of 1.51 rad) would saturate early in a ramp, so map
        open/closed to the reached positions. (Not for Robotiq: its linkage needs the full range.)"""
        m, q_open, q_closed = self.model, self.q_open, self.q_closed
        if not self.cfg.fit_gripper_range or q_open is None or q_closed is None:
            return
        for k, a in enumerate(self.grip_act):
            servo = m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_biastype[a] != 0
            if servo and abs(q_open[k] - q_closed[k]) > 1e-4:
                self.g_mid[k] = (q_open[k] + q_closed[k]) / 2
                self.g_half[k] = (q_closed[k] - q_open[k]) / 2

    def _down_quats(self, d: mujoco.MjData) -> list[np.ndarray]:
        """Per chain: world orientation with the EE z axis pointing down, keeping the current yaw."""
        out = []
        for c in self.chains:
            x = d.site_xmat[c.site].reshape(3, 3)[:, 0] * np.array([1.0, 1.0, 0.0])
            x = x / max(float(np.linalg.norm(x)), 1e-9)
            z = np.array([0.0, 0.0, -1.0])
            out.append(quat_from_mat(np.column_stack([x, np.cross(z, x), z])))
        return out

    def start_quats(self) -> list[np.ndarray]:
        """:attr:`home_quats` (zero yaw) turned by the current base yaw."""
        yaw_q = quat_from_mat(self.base_R @ self.parts.base_R.T)
        out = []
        for q in self.home_quats:
            r = np.zeros(4)
            mujoco.mju_mulQuat(r, yaw_q, q)
            out.append(r)
        return out

    def set_gripper_state(self, d: mujoco.MjData, closed: bool) -> None:
        """Put the gripper joints in their settled open or closed state."""
        qpos, qvel = self._grip_state[closed]
        d.qpos[self.grip_qadr], d.qvel[self.grip_dadr] = qpos, qvel
