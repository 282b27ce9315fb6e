"""SimVRS scenery and rendering: table, coloured objects, lights, third-person camera, RGB/depth/masks.

Everything a clip randomises (object colours, shapes, sizes and poses, table and floor tints,
lights, field of view, camera pose) is a model or data field, so one compiled model per robot
serves every clip: :func:`add_scene` adds fixed slots at build time, :func:`apply_scene` fills them.
Rendering uses MuJoCo's classic OpenGL renderer (``MUJOCO_GL=egl``) with shadows, reflections and
multisampling off (otherwise a 128x128 frame costs ~0.8 s on CPU instead of a few tens of ms).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from ..format import IMAGE_SIZE, DataError
from .embodiments import TABLE_TOP, Embodiment, RobotConfig

G = mujoco.mjtGeom
MAX_OBJECTS = 4
SIZE_RANGE = (0.025, 0.04)  # object half-size / radius, m
MIN_GAP = 0.12  # min centre distance between objects, m
HIDDEN_GROUP = 5  # geom group that is never drawn
PARK = np.array([0.0, 0.0, -20.0])  # where unused object slots wait (gravity-compensated)
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.12, 0.65, 0.2),
    "blue": (0.12, 0.3, 0.9),
    "yellow": (0.95, 0.82, 0.1),
    "purple": (0.55, 0.2, 0.8),
    "orange": (1.0, 0.5, 0.05),
    "cyan": (0.1, 0.78, 0.82),
}
SHAPES: dict[str, int] = {"cube": G.mjGEOM_BOX, "sphere": G.mjGEOM_SPHERE, "cylinder": G.mjGEOM_CYLINDER}
TABLE_TONES = (
    (0.55, 0.4, 0.28),
    (0.62, 0.5, 0.36),
    (0.45, 0.33, 0.24),
    (0.6, 0.6, 0.58),
    (0.42, 0.44, 0.47),
    (0.7, 0.66, 0.58),
)


def _park(i: int) -> np.ndarray:
    """Parking spot of object slot ``i`` (vector sum, not list concatenation)."""
    return PARK + np.array([float(i), 0.0, 0.0])


def add_scene(spec: mujoco.MjSpec, cfg: RobotConfig) -> None:
    """Add fast-render settings, sky, floor, table (robosuite arms), two lights and object slots."""
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    q = spec.visual.quality
    q.offsamples, q.shadowsize = 0, 0
    spec.visual.global_.offwidth = spec.visual.global_.offheight = IMAGE_SIZE
    # Fixed statistics: the compiler would include the parked object slots in the extent, and the
    # clip planes are relative to it (near = znear * extent).
    spec.stat.extent, spec.stat.center = 2.0, [0.3, 0.0, 0.5]
    spec.visual.map.znear, spec.visual.map.zfar = 0.01, 10.0
    _add_sky_and_floor(spec, floor_z=-0.75 if cfg.arm is None else 0.0)
    L = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    spec.worldbody.add_light(name="key", type=L, pos=[0, 0, 3], dir=[0.3, 0.3, -1], castshadow=False)
    spec.worldbody.add_light(name="fill", type=L, pos=[0, 0, 3], dir=[-0.3, -0.2, -1], castshadow=False)
    if cfg.arm is not None:
        _add_table(spec.worldbody)
    _add_object_slots(spec.worldbody)


def _add_sky_and_floor(spec: mujoco.MjSpec, floor_z: float) -> None:
    """Gradient skybox (no black void above the horizon) and a checker floor whose tint varies."""
    T, B = mujoco.mjtTexture, mujoco.mjtBuiltin
    spec.add_texture(
        name="sky",
        type=T.mjTEXTURE_SKYBOX,
        builtin=B.mjBUILTIN_GRADIENT,
        width=64,
        height=64,
        rgb1=[0.62, 0.68, 0.75],
        rgb2=[0.25, 0.27, 0.3],
    )
    spec.add_texture(
        name="grid",
        type=T.mjTEXTURE_2D,
        builtin=B.mjBUILTIN_CHECKER,
        width=256,
        height=256,
        rgb1=[0.5, 0.5, 0.5],
        rgb2=[0.4, 0.4, 0.4],
    )
    mat = spec.add_material(name="floor", texrepeat=[8, 8])
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.worldbody.add_geom(
        name="floor", type=G.mjGEOM_PLANE, size=[5, 5, 0.05], pos=[0, 0, floor_z], material="floor"
    )


def _add_object_slots(wb: mujoco.MjsBody) -> None:
    """MAX_OBJECTS free bodies with one geom each, compiled at the largest size so bounding volumes
    stay conservative. They start parked: gravity-compensated, hidden, collision-free
    (:func:`apply_scene` activates the ones a clip uses)."""
    s = SIZE_RANGE[1]
    for i in range(MAX_OBJECTS):
        # Explicit inertia; ipos MUST be given (left unset it silently becomes `pos`).
        b = wb.add_body(
            name=f"obj{i}",
            pos=_park(i),
            mass=0.05,
            inertia=[0.05 * s * s / 2] * 3,
            ipos=[0, 0, 0],
            explicitinertial=True,
            gravcomp=1.0,
        )
        b.add_freejoint(name=f"obj{i}_free")
        b.add_geom(
            name=f"obj{i}_geom",
            type=G.mjGEOM_BOX,
            size=[s, s, s],
            rgba=[1, 1, 1, 1],
            friction=[0.6, 0.005, 0.0001],
            condim=4,
            group=HIDDEN_GROUP,
            contype=0,
            conaffinity=0,
        )


def _add_table(wb: mujoco.MjsBody) -> None:
    """A box table with legs; the robot base stands near its -x edge at the world origin."""
    cx, hx, hy = 0.4, 0.55, 0.7
    tb = wb.add_body(name="table", pos=[cx, 0, 0])
    tb.add_geom(name="table_top", type=G.mjGEOM_BOX, size=[hx, hy, 0.025], pos=[0, 0, TABLE_TOP - 0.025])
    for sx, sy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        tb.add_geom(
            name=f"table_leg{sx}{sy}",
            type=G.mjGEOM_BOX,
            size=[0.025, 0.025, TABLE_TOP / 2 - 0.025],
            pos=[sx * (hx - 0.05), sy * (hy - 0.05), TABLE_TOP / 2 - 0.025],
            rgba=[0.3, 0.22, 0.15, 1],
        )


@dataclass(frozen=True)
class ObjectSpec:
    """One object: ``name`` is what instructions call it ("red cube"); ``xy`` is in the base frame."""

    colour: str
    shape: str
    size: float
    xy: tuple[float, float]
    yaw: float
    rgb: tuple[float, float, float]

    @property
    def name(self) -> str:
        return f"{self.colour} {self.shape}"

    @property
    def half_height(self) -> float:
        return self.size

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "colour": self.colour,
            "shape": self.shape,
            "size": round(self.size, 4),
            "xy_base": [round(v, 4) for v in self.xy],
            "yaw": round(self.yaw, 4),
            "rgb": [round(v, 3) for v in self.rgb],
        }


@dataclass(frozen=True)
class Look:
    """Colours and lights of one clip."""

    table_rgb: tuple[float, float, float]
    floor_rgb: tuple[float, float, float]
    key_dir: tuple[float, float, float]
    key_diffuse: float
    fill_diffuse: float
    ambient: float
    head_diffuse: float

    def to_json(self) -> dict[str, Any]:
        return {
            k: (round(v, 4) if isinstance(v, float) else [round(x, 4) for x in v])
            for k, v in asdict(self).items()
        }


def sample_objects(
    rng: np.random.Generator, cfg: RobotConfig, avoid: list[np.ndarray], avoid_r: float = 0.08
) -> list[ObjectSpec]:
    """2-4 objects with distinct colours, placed in the base-frame object region without overlaps
    and away from the base-frame xy points in ``avoid`` (e.g. below a low start EE)."""
    n = int(rng.integers(2, MAX_OBJECTS + 1))
    colours = [list(COLOURS)[i] for i in rng.permutation(len(COLOURS))[:n]]
    out: list[ObjectSpec] = []
    for colour in colours:
        xy = _free_xy(rng, cfg, out, avoid, avoid_r)
        rgb = np.clip(np.asarray(COLOURS[colour]) + rng.uniform(-0.05, 0.05, 3), 0, 1)
        out.append(
            ObjectSpec(
                colour=colour,
                shape=str(rng.choice(list(SHAPES))),
                size=float(rng.uniform(*SIZE_RANGE)),
                xy=(float(xy[0]), float(xy[1])),
                yaw=float(rng.uniform(-np.pi, np.pi)),
                rgb=_rgb(rgb),
            )
        )
    return out


def _free_xy(
    rng: np.random.Generator,
    cfg: RobotConfig,
    placed: list[ObjectSpec],
    avoid: list[np.ndarray],
    avoid_r: float,
) -> np.ndarray:
    """A base-frame xy in the object region, MIN_GAP from every placed object and ``avoid_r`` from
    every point of ``avoid``."""
    (x0, x1), (y0, y1) = cfg.object_region
    for _ in range(200):
        xy = rng.uniform((x0, y0), (x1, y1))
        if all(np.hypot(*(xy - o.xy)) >= MIN_GAP for o in placed) and all(
            np.hypot(*(xy - a[:2])) >= avoid_r for a in avoid
        ):
            return xy
    raise DataError("could not place the objects without overlaps")


def sample_objects_with_distractors(
    rng: np.random.Generator, cfg: RobotConfig, avoid: list[np.ndarray], avoid_r: float = 0.08
) -> list[ObjectSpec]:
    """Version 2: 3-4 objects with distinct names, the first of which has a distractor of the same
    colour and one of the same shape, so neither word alone finds it ("red cube" beside a red sphere
    and a blue cube); the order is shuffled and positions are random."""
    colours, shapes = list(COLOURS), list(SHAPES)
    c0, s0 = colours[int(rng.integers(len(colours)))], shapes[int(rng.integers(len(shapes)))]
    other_c = [c for c in colours if c != c0]
    other_s = [x for x in shapes if x != s0]
    names = [
        (c0, s0),
        (c0, other_s[int(rng.integers(len(other_s)))]),
        (other_c[int(rng.integers(len(other_c)))], s0),
    ]
    if rng.random() < 0.5:
        free = [(c, x) for c in colours for x in shapes if (c, x) not in names]
        names.append(free[int(rng.integers(len(free)))])
    out: list[ObjectSpec] = []
    for k in rng.permutation(len(names)):
        colour, shape = names[int(k)]
        xy = _free_xy(rng, cfg, out, avoid, avoid_r)
        rgb = np.clip(np.asarray(COLOURS[colour]) + rng.uniform(-0.05, 0.05, 3), 0, 1)
        out.append(
            ObjectSpec(
                colour=colour,
                shape=shape,
                size=float(rng.uniform(*SIZE_RANGE)),
                xy=(float(xy[0]), float(xy[1])),
                yaw=float(rng.uniform(-np.pi, np.pi)),
                rgb=_rgb(rgb),
            )
        )
    return out


def _rgb(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def sample_look(rng: np.random.Generator) -> Look:
    """Table/floor tints and light levels in a range where the scene stays well exposed."""
    tone = np.asarray(TABLE_TONES[int(rng.integers(len(TABLE_TONES)))]) * rng.uniform(0.9, 1.1)
    grey = float(rng.uniform(0.75, 1.1))
    az, el = rng.uniform(-np.pi, np.pi), rng.uniform(np.radians(35), np.radians(75))
    key = (float(np.cos(az) * np.cos(el)), float(np.sin(az) * np.cos(el)), float(-np.sin(el)))
    return Look(
        table_rgb=_rgb(np.clip(tone, 0, 1)),
        floor_rgb=_rgb(np.clip(grey * rng.uniform(0.92, 1.05, 3), 0, 1)),
        key_dir=key,
        key_diffuse=float(rng.uniform(0.45, 0.75)),
        fill_diffuse=float(rng.uniform(0.1, 0.3)),
        ambient=float(rng.uniform(0.25, 0.4)),
        head_diffuse=float(rng.uniform(0.25, 0.45)),
    )


def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise DataError(f"scene element {name!r} missing from the model")
    return int(i)


def apply_scene(m: mujoco.MjModel, cfg: RobotConfig, objects: list[ObjectSpec], look: Look) -> None:
    """Write a clip's objects (shape, size, colour; unused slots parked, hidden, collision-free),
    tints and lights into model fields. Every field a clip may change is set, so clips never leak
    into each other."""
    O = mujoco.mjtObj
    for i in range(MAX_OBJECTS):
        g, b = _id(m, O.mjOBJ_GEOM, f"obj{i}_geom"), _id(m, O.mjOBJ_BODY, f"obj{i}")
        if i < len(objects):
            o = objects[i]
            m.geom_type[g] = SHAPES[o.shape]
            m.geom_size[g] = [o.size, o.size, o.size]
            m.geom_rgba[g] = [*o.rgb, 1.0]
            group, collide, gravcomp = 0, 1, 0.0
        else:
            group, collide, gravcomp = HIDDEN_GROUP, 0, 1.0
        m.geom_group[g], m.body_gravcomp[b] = group, gravcomp
        # body_contype/conaffinity aggregate the geoms' at compile time; the broadphase reads them.
        m.geom_contype[g] = m.geom_conaffinity[g] = m.body_contype[b] = m.body_conaffinity[b] = collide
    table = "table_top" if cfg.arm is not None else "table"
    m.geom_rgba[_id(m, O.mjOBJ_GEOM, table)] = [*look.table_rgb, 1.0]
    m.mat_rgba[_id(m, O.mjOBJ_MATERIAL, "floor")] = [*look.floor_rgb, 1.0]
    key, fill = _id(m, O.mjOBJ_LIGHT, "key"), _id(m, O.mjOBJ_LIGHT, "fill")
    m.light_dir[key] = look.key_dir
    m.light_dir[fill] = [-look.key_dir[0], -look.key_dir[1], look.key_dir[2]]
    m.light_diffuse[key], m.light_diffuse[fill] = [look.key_diffuse] * 3, [look.fill_diffuse] * 3
    m.light_specular[key], m.light_specular[fill] = [0.2] * 3, [0.05] * 3
    m.vis.headlight.ambient[:] = [look.ambient] * 3
    m.vis.headlight.diffuse[:] = [look.head_diffuse] * 3
    m.vis.headlight.specular[:] = [0.1] * 3


def place_objects(m: mujoco.MjModel, d: mujoco.MjData, emb: Embodiment, objects: list[ObjectSpec]) -> None:
    """Put the objects resting on the table (free-joint qpos) and the unused slots in the park."""
    for i in range(MAX_OBJECTS):
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free")
        qa, da = m.jnt_qposadr[j], m.jnt_dofadr[j]
        if i < len(objects):
            o = objects[i]
            pos = emb.to_world(np.array([o.xy[0], o.xy[1], emb.cfg.table_z + o.half_height + 1e-4]))
            yaw = o.yaw
        else:
            pos, yaw = _park(i), 0.0
        d.qpos[qa : qa + 7] = [*pos, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        d.qvel[da : da + 6] = 0.0


def object_positions(m: mujoco.MjModel, d: mujoco.MjData, n: int) -> np.ndarray:
    """(n, 3) world positions of the first n object slots."""
    return np.stack([d.xpos[_id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}")] for i in range(n)])


@dataclass(frozen=True)
class CameraSpec:
    """A free camera (MuJoCo convention: azimuth/elevation in degrees, world frame)."""

    azimuth: float
    elevation: float
    distance: float
    lookat: tuple[float, float, float]
    fovy: float

    def to_json(self) -> dict[str, Any]:
        return {
            "azimuth": round(self.azimuth, 3),
            "elevation": round(self.elevation, 3),
            "distance": round(self.distance, 4),
            "lookat": [round(v, 4) for v in self.lookat],
            "fovy": round(self.fovy, 3),
        }

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam


def robot_points(m: mujoco.MjModel, d: mujoco.MjData, emb: Embodiment) -> np.ndarray:
    """Corners of the oriented boxes of the geoms the camera must frame, in the current pose."""
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    pts = []
    for g in np.flatnonzero(emb.frame_geom[:-1]):
        if m.geom_group[g] >= 3:
            continue
        R, c, h = d.geom_xmat[g].reshape(3, 3), m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        pts.append(d.geom_xpos[g] + (c + corners * h) @ R.T)
    return np.concatenate(pts)


def fit_camera(
    points: np.ndarray, azimuth: float, elevation: float, fovy: float, margin: float = 0.86
) -> tuple[np.ndarray, float]:
    """Look at the centre of ``points``' box and back off until every point is inside ``margin``
    of the half field of view (square image)."""
    look = (points.min(0) + points.max(0)) / 2
    a, e = np.radians(azimuth), np.radians(elevation)
    f = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # view direction, as mjv
    u = np.array([-np.sin(e) * np.cos(a), -np.sin(e) * np.sin(a), np.cos(e)])
    r, t = np.cross(f, u), np.tan(np.radians(fovy) / 2)
    rel = points - look
    for dist in np.arange(0.5, 6.0, 0.02):
        z = rel @ f + dist
        if (
            (z > 0.05).all()
            and (np.abs(rel @ r) <= margin * t * z).all()
            and (np.abs(rel @ u) <= margin * t * z).all()
        ):
            return look, float(dist)
    raise DataError("camera could not frame the scene")


@dataclass(frozen=True)
class CameraRanges:
    """How far a clip's camera pose varies beyond the robot's azimuth/elevation ranges (degrees),
    its field of view and the push-back factor after fitting. Version 1 is the default; version 2
    widens every range (:data:`CAMERA_V2`)."""

    widen_azimuth: float = 0.0
    widen_elevation: float = 0.0
    fovy: tuple[float, float] = (40.0, 50.0)
    push_back: tuple[float, float] = (1.0, 1.15)


CAMERA_V2 = CameraRanges(widen_azimuth=8.0, widen_elevation=3.0, fovy=(36.0, 54.0), push_back=(1.0, 1.25))


def sample_camera(
    rng: np.random.Generator,
    m: mujoco.MjModel,
    emb: Embodiment,
    points: np.ndarray,
    ranges: CameraRanges = CameraRanges(),
) -> CameraSpec:
    """A third-person view: azimuth (relative to the robot heading) and elevation from the robot's
    ranges (widened by ``ranges``), fov and distance (fitted to ``points``, then pushed back) from
    ``ranges``, small look jitter."""
    heading = float(np.degrees(np.arctan2(emb.base_R[1, 0], emb.base_R[0, 0])))
    (a0, a1), (e0, e1) = emb.cfg.cam_azimuth, emb.cfg.cam_elevation
    wa, we = ranges.widen_azimuth, ranges.widen_elevation
    az = float(rng.uniform(a0 - wa, a1 + wa)) + heading
    el = float(rng.uniform(e0 - we, e1 + we))
    fovy = float(rng.uniform(*ranges.fovy))
    look, dist = fit_camera(points, az, el, fovy)
    look = look + rng.uniform(-0.02, 0.02, 3)
    m.vis.global_.fovy = fovy
    return CameraSpec(
        azimuth=az,
        elevation=el,
        distance=dist * float(rng.uniform(*ranges.push_back)),
        lookat=(float(look[0]), float(look[1]), float(look[2])),
        fovy=fovy,
    )


_GL: Any = None  # one offscreen OpenGL context per process, shared by every model's renderer


def _gl_context() -> Any:
    global _GL
    if _GL is None:
        _GL = mujoco.GLContext(IMAGE_SIZE, IMAGE_SIZE)
    _GL.make_current()
    return _GL


@dataclass
class Frame:
    """One rendered view: RGB, metric depth and the per-pixel geom id (-1 = none)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres
    geom: np.ndarray  # (H, W) int32


class FrameRenderer:
    """RGB + depth from one pass and geom ids from a segmentation pass, at IMAGE_SIZE square."""

    def __init__(self, m: mujoco.MjModel, max_geom: int = 4000) -> None:
        _gl_context()
        self.m, self.size = m, IMAGE_SIZE
        self.ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        self.ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(m, maxgeom=max_geom)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[3:] = 0  # robosuite collision meshes and hidden slots
        self.opt.sitegroup[:] = 0
        self.rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._rgb = np.empty((self.size, self.size, 3), np.uint8)
        self._depth = np.empty((self.size, self.size), np.float32)

    def render(self, d: mujoco.MjData, cam: CameraSpec) -> Frame:
        _gl_context()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.ctx)
        self.m.vis.global_.fovy = cam.fovy
        mujoco.mjv_updateScene(self.m, d, self.opt, None, cam.mjv(), mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self.rect, self.scene, self.ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth, self.rect, self.ctx)
        rgb, depth = np.flipud(self._rgb).copy(), self._linear_depth(np.flipud(self._depth))
        flags = self.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self.rect, self.scene, self.ctx)
            mujoco.mjr_readPixels(self._rgb, None, self.rect, self.ctx)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        return Frame(rgb=rgb, depth=depth, geom=self._geom_ids(np.flipud(self._rgb)))

    def _linear_depth(self, buf: np.ndarray) -> np.ndarray:
        """Depth-buffer values (0 near .. 1 far) to metres along the view axis."""
        extent = self.m.stat.extent
        near, far = self.m.vis.map.znear * extent, self.m.vis.map.zfar * extent
        c = -0.5 * (-(far + near) / (far - near)) - 0.5
        dcoef = -0.5 * (-(2 * far * near) / (far - near))
        return (dcoef / (buf.astype(np.float64) + c)).astype(np.float32)

    def _geom_ids(self, seg: np.ndarray) -> np.ndarray:
        """Segmentation colours (scene geom index + 1) to model geom ids, -1 where no geom."""
        s = seg.astype(np.int64)
        segid = s[..., 0] + (s[..., 1] << 8) + (s[..., 2] << 16)
        n = self.scene.ngeom
        lut = np.full(n + 1, -1, np.int32)
        for k in range(n):
            g = self.scene.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segid, 0, n)]

    def close(self) -> None:
        _gl_context()
        self.ctx.free()


def part_masks(geom: np.ndarray, emb: Embodiment) -> np.ndarray:
    """(3, H, W) bool masks in format order (robot, arm, gripper) from a geom-id image."""
    robot, grip = emb.robot_geom[geom], emb.grip_geom[geom]
    return np.stack([robot, robot & ~grip, grip & robot])


def object_labels(geom: np.ndarray, object_geoms: np.ndarray) -> np.ndarray:
    """(H, W) uint8 object ids from a geom-id image: 0 where no object is seen, i + 1 where object
    slot i is (``object_geoms`` (n,) holds the slots' geom ids)."""
    lut = np.zeros(max(int(geom.max()), int(object_geoms.max(initial=0))) + 2, np.uint8)
    lut[object_geoms + 1] = np.arange(1, len(object_geoms) + 1, dtype=np.uint8)
    return lut[geom + 1]


def object_geom_ids(m: mujoco.MjModel, n: int) -> np.ndarray:
    """(n,) geom ids of the first n object slots."""
    return np.array([_id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}_geom") for i in range(n)], np.int64)
