"""The MuJoCo scene: a Kinova Gen3 with a Robotiq 2F-85 at the side of a table, one object.

Built with mujoco.MjSpec from the Menagerie models (through the `mujoco-menagerie` package,
which reads MENAGERIE_ROOT or downloads them): kinova_gen3/gen3.xml, and
robotiq_2f85_v4/mjx_2f85.xml (the 2F-85 with primitive collision geoms made for MJX) attached
at the Gen3's bracelet_link. World frame: z up, table top z = 0, meters.

Mount: Menagerie's kinova_gen3 README mounts the 2F-85's `base` body directly on
bracelet_link at pos (0, 0, -0.06149039), quat (0, -1, 1, 0), without Robotiq's coupling (the
Gen3's tool interface is built in). That quat is the base's whole orientation; the v4 base body
carries its own quat (1, 0, 0, -1), so the attachment frame is quat_readme * base_quat^-1
(= (0, 0, 1, 0)). The tool centre point (TCP) site is then put where docs/contracts.md's grasp frame
has it: midway between the two pad boxes' centres of the open hand (read from the compiled
model), x = approach (the base's z, palm to fingertips), y = closing direction (the base's x,
pad to pad), z = x cross y.

Collision filtering (contype / conaffinity bits): TABLE 1, OBJECT 2, ROBOT 4. The robot
collides with the table and the object, never with itself (the trial's short joint-space
moves do not fold the arm; the Menagerie Gen3 has no self-collision exclusions to reuse); the
Gen3's base, shoulder and first half-arm links never touch either (they stay above
z = 0.13 m and within 0.3 m of the base axis, the objects start 0.4 m away) and are excluded.
The other links collide as bounding capsules of their Menagerie meshes (`_link_capsules`);
the gripper keeps mjx_2f85's primitives. Visual geoms are discarded (the camera model renders
the object itself).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.sim import kinematics as kin
from jaxgrasp.sim.config import MJX_CAPS, SimConfig
from jaxgrasp.sim.objects import SimObject

ARM_ROBOT, ARM_MODEL = "kinova_gen3", "gen3"
GRIPPER_ROBOT, GRIPPER_MODEL = "robotiq_2f85_v4", "mjx_2f85"
ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 8))
MOUNT_BODY = "bracelet_link"
# Menagerie kinova_gen3/README.md, "Robotiq 2F-85": the base's pose in bracelet_link.
MOUNT_POS = (0.0, 0.0, -0.06149039)
MOUNT_QUAT = (0.0, -1.0, 1.0, 0.0)
GRIPPER_PREFIX = "gripper/"
PADS = ("left_finger_pad", "right_finger_pad")
CAMERA = "wrist"  # the Gen3's wrist camera in bracelet_link (Menagerie gen3.xml)
TCP_SITE = "tcp"
OBJECT_BODY, OBJECT_JOINT = "object", "object_free"
TABLE_GEOM = "table"
TABLE, OBJECT, ROBOT = 1, 2, 4
COLLIDING_LINKS = (
    "half_arm_2_link",
    "forearm_link",
    "spherical_wrist_1_link",
    "spherical_wrist_2_link",
    "bracelet_link",
)
# Grasp frame in the 2F-85 base frame: columns x = base z, y = base x, z = base y.
R_BASE_GRASP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
DEFAULT_CONFIG = SimConfig()


@dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene and the indices a trial needs.

    model: the MjModel (one for every impl). arm_qpos / arm_dof (7,): the Gen3 joints' qpos
    and dof addresses; obj_qpos / obj_dof: the free joint's first qpos (7 values: position,
    quat w x y z) and dof (6) addresses. arm_act (7,), grip_act: actuator indices;
    grip_open / grip_closed: the gripper command range. robot_geoms, pad_geoms (left, right),
    object_geoms, table_geom: geom ids. tcp: the TCP chain (FK/IK), camera: the wrist
    camera's chain in OpenCV axes. q_home (7,): Menagerie's "home" keyframe.
    """

    model: mujoco.MjModel
    obj: SimObject
    config: SimConfig
    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    obj_qpos: int
    obj_dof: int
    arm_act: np.ndarray
    grip_act: int
    grip_open: float
    grip_closed: float
    robot_geoms: np.ndarray
    pad_geoms: tuple[int, int]
    object_geoms: np.ndarray
    table_geom: int
    object_body: int
    tcp_site: int
    tcp: kin.Chain
    camera: kin.Chain
    q_home: np.ndarray


def _menagerie_spec(robot: str, entry: str) -> mujoco.MjSpec:
    try:
        import mujoco_menagerie
    except ImportError:
        raise InputError(
            "the MuJoCo Menagerie models are missing: pip install mujoco-menagerie, and set "
            "MENAGERIE_ROOT to a Menagerie checkout (or let the package download them)"
        ) from None
    try:
        return mujoco_menagerie.get(robot).spec(entry)
    except mujoco_menagerie.MenagerieError as e:
        raise InputError(
            f"cannot load Menagerie model {robot}/{entry}: {e}; set MENAGERIE_ROOT to a "
            "folder holding kinova_gen3 and robotiq_2f85_v4, or allow the download"
        ) from None
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read Menagerie model {robot}/{entry}: {e}") from None


def _quat_mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, np.float64), np.asarray(b, np.float64))
    return out


def _unit(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return q / np.linalg.norm(q)


def _mount_gripper(arm: mujoco.MjSpec, gripper: mujoco.MjSpec) -> None:
    base = gripper.body("base")
    qb = _unit(base.quat)
    frame_quat = _quat_mul(_unit(MOUNT_QUAT), qb * np.array([1.0, -1.0, -1.0, -1.0]))
    frame = arm.body(MOUNT_BODY).add_frame(pos=list(MOUNT_POS), quat=list(frame_quat))
    frame.attach_body(base, GRIPPER_PREFIX, "")


def _set_options(spec: mujoco.MjSpec, cfg: SimConfig) -> None:
    ph = cfg.physics
    opt = spec.option
    opt.timestep = ph.timestep
    opt.integrator = {
        "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        "euler": mujoco.mjtIntegrator.mjINT_EULER,
    }[ph.integrator]
    cone = mujoco.mjtCone
    opt.cone = cone.mjCONE_ELLIPTIC if ph.cone == "elliptic" else cone.mjCONE_PYRAMIDAL
    opt.impratio = ph.impratio
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = ph.iterations
    opt.ls_iterations = ph.ls_iterations
    # No silent reset of a diverged state by the C engine: NaNs must reach the outcome check.
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    for name in MJX_CAPS:  # MJX's contact caps; the C engine ignores them
        cap = getattr(ph, f"mjx_{name}")
        if cap > -1:
            spec.add_numeric(name=name, data=[float(cap)])


def _capsule_along(points: np.ndarray, c: np.ndarray, axis: np.ndarray):
    t = (points - c) @ axis
    rho = np.linalg.norm((points - c) - t[:, None] * axis, axis=1)
    r = float(rho.max())
    reach = np.sqrt(np.maximum(r * r - rho * rho, 0.0))
    t1, t0 = float((t - reach).max()), float((t + reach).min())
    if t1 < t0:
        t0 = t1 = (t0 + t1) / 2
    volume = np.pi * r * r * (t1 - t0) + 4.0 / 3.0 * np.pi * r**3
    return volume, r, c + t0 * axis, c + t1 * axis


def _fit_capsule(points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(radius, end0, end1) of a capsule bounding all points (each within radius of the
    segment): of the three principal axes, the one giving the least volume."""
    c = points.mean(axis=0)
    axes = np.linalg.svd(points - c, full_matrices=False)[2]
    best = min((_capsule_along(points, c, a) for a in axes), key=lambda x: x[0])
    return best[1], best[2], best[3]


def _link_capsules(spec: mujoco.MjSpec) -> None:
    """Replace each colliding Gen3 link's collision mesh by its bounding capsule.

    MJX compiles one collision function per distinct mesh pair, and the link hulls (319-1041
    vertices) are far over its 32-vertex guidance; Menagerie's own MJX models (mjx_2f85,
    mjx_panda) use primitives the same way. A bounding capsule is conservative: it can only
    report a collision early.
    """
    model = spec.compile()
    for link in COLLIDING_LINKS:
        body = spec.body(link)
        for geom in list(body.geoms):
            if geom.type != mujoco.mjtGeom.mjGEOM_MESH or not (geom.contype or geom.conaffinity):
                continue
            g = _geom_id(model, link)
            mid = model.geom_dataid[g]
            a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            pts = _geom_points(model, g, model.mesh_vert[a : a + n])
            r, p0, p1 = _fit_capsule(pts)
            spec.delete(geom)
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*p0, *p1], size=[r, 0, 0],
                contype=ROBOT, conaffinity=0, group=3, rgba=[0.8, 0.8, 0.8, 0.3],
            )  # fmt: skip


def _geom_id(model: mujoco.MjModel, link: str) -> int:
    """The id of link's one colliding mesh geom (Menagerie's Gen3 has one per link)."""
    b = model.body(link).id
    mesh = mujoco.mjtGeom.mjGEOM_MESH
    ids = [
        g for g in range(model.ngeom)
        if model.geom_bodyid[g] == b and model.geom_type[g] == mesh and model.geom_contype[g]
    ]  # fmt: skip
    return ids[0]


def _geom_points(model, g, vert) -> np.ndarray:
    """Mesh vertices (mesh frame) in the geom's body frame."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, model.geom_quat[g])
    return np.asarray(vert, np.float64) @ mat.reshape(3, 3).T + model.geom_pos[g]


def _robot_collisions(spec: mujoco.MjSpec, cfg: SimConfig) -> None:
    """Collision bits, friction and condim of the arm and gripper geoms; gravcomp."""
    ph = cfg.physics
    for body in spec.bodies:
        name = body.name
        if name in ("world", OBJECT_BODY):
            continue
        if ph.gravcomp:
            body.gravcomp = 1.0
        for geom in body.geoms:
            if not (geom.contype or geom.conaffinity):
                continue
            if name.startswith(GRIPPER_PREFIX) or name in COLLIDING_LINKS:
                geom.contype, geom.conaffinity = ROBOT, 0
            else:
                geom.contype, geom.conaffinity = 0, 0
    for pad in PADS:
        geom = spec.geom(GRIPPER_PREFIX + pad)
        geom.priority = 1
        geom.friction = list(ph.pad_friction)
        geom.condim = ph.pad_condim


def _add_table(spec: mujoco.MjSpec, cfg: SimConfig) -> None:
    sx, sy = (s / 2 for s in cfg.layout.table_size)
    # A plane collides as an infinite half-space (the cheapest MJX pair with a hull); the
    # table's edges are 0.5 m from any object. The slab below is for the viewer only.
    spec.worldbody.add_geom(
        name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[sx, sy, 0.01],
        contype=TABLE, conaffinity=OBJECT | ROBOT, friction=list(cfg.physics.object_friction),
        condim=3, rgba=[0.55, 0.45, 0.35, 1.0],
    )  # fmt: skip
    spec.worldbody.add_geom(
        name="table_slab", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[sx, sy, cfg.layout.table_thickness / 2], pos=[0, 0, -cfg.layout.table_thickness / 2],
        contype=0, conaffinity=0, group=1, rgba=[0.55, 0.45, 0.35, 1.0],
    )  # fmt: skip


def _add_object(spec: mujoco.MjSpec, obj: SimObject, cfg: SimConfig) -> None:
    body = spec.worldbody.add_body(name=OBJECT_BODY, pos=[0, 0, 0.5])
    body.add_freejoint(name=OBJECT_JOINT)
    body.explicitinertial = True
    body.mass = obj.mass
    body.ipos = list(obj.com)
    body.fullinertia = [*np.diag(obj.inertia), obj.inertia[0, 1], obj.inertia[0, 2],
                        obj.inertia[1, 2]]  # fmt: skip
    ph = cfg.physics
    for i, hull in enumerate(obj.hulls):
        name = f"object_hull_{i}"
        spec.add_mesh(name=name, uservert=np.asarray(hull, np.float32).ravel().tolist())
        body.add_geom(
            name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=OBJECT,
            conaffinity=TABLE | ROBOT, friction=list(ph.object_friction), condim=ph.object_condim,
            density=0.0, group=3, rgba=[0.3, 0.6, 0.3, 1.0],
        )  # fmt: skip


def _remove_keyframes(spec: mujoco.MjSpec) -> np.ndarray:
    home = np.asarray(spec.key("home").qpos, np.float64)[: len(ARM_JOINTS)]
    for key in list(spec.keys):
        spec.delete(key)
    return home


def _add_tcp_site(spec: mujoco.MjSpec) -> None:
    """The TCP site on the gripper base, midway between the open pads' centres."""
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    base = model.body(GRIPPER_PREFIX + "base").id
    R, p = data.xmat[base].reshape(3, 3), data.xpos[base]
    centres = [R.T @ (data.geom_xpos[model.geom(GRIPPER_PREFIX + g).id] - p) for g in PADS]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_BASE_GRASP.ravel())
    spec.body(GRIPPER_PREFIX + "base").add_site(
        name=TCP_SITE, pos=list((centres[0] + centres[1]) / 2), quat=list(quat), size=[0.005] * 3,
        group=4,
    )  # fmt: skip


def build_spec(obj: SimObject, cfg: SimConfig = DEFAULT_CONFIG) -> tuple[mujoco.MjSpec, np.ndarray]:
    """(MjSpec of the scene, the Gen3's "home" configuration (7,))."""
    arm = _menagerie_spec(ARM_ROBOT, ARM_MODEL)
    gripper = _menagerie_spec(GRIPPER_ROBOT, GRIPPER_MODEL)
    home = _remove_keyframes(arm)
    arm.body("base_link").pos = list(cfg.layout.arm_base)
    _mount_gripper(arm, gripper)
    _set_options(arm, cfg)
    _add_table(arm, cfg)
    _add_object(arm, obj, cfg)
    _robot_collisions(arm, cfg)
    _link_capsules(arm)
    _add_tcp_site(arm)
    arm.compiler.discardvisual = True
    return arm, home


def _ids(model: mujoco.MjModel, names, kind) -> np.ndarray:
    return np.array([model.__getattribute__(kind)(n).id for n in names], np.int64)


def build_scene(obj: SimObject, cfg: SimConfig = DEFAULT_CONFIG) -> Scene:
    """Compile the scene of `obj` (see the module docstring)."""
    spec, home = build_spec(obj, cfg)
    try:
        model = spec.compile()
    except ValueError as e:
        raise InputError(f"{obj.name}: MuJoCo cannot compile the scene: {e}") from None
    joints = [model.joint(n).id for n in ARM_JOINTS]
    robot = [
        g for g in range(model.ngeom)
        if model.geom_contype[g] & ROBOT and model.body_rootid[model.geom_bodyid[g]] != 0
    ]  # fmt: skip
    obj_body = model.body(OBJECT_BODY).id
    grip = model.actuator(GRIPPER_PREFIX + "fingers_actuator").id
    return Scene(
        model=model, obj=obj, config=cfg,
        arm_qpos=model.jnt_qposadr[joints].astype(np.int64),
        arm_dof=model.jnt_dofadr[joints].astype(np.int64),
        obj_qpos=int(model.jnt_qposadr[model.joint(OBJECT_JOINT).id]),
        obj_dof=int(model.jnt_dofadr[model.joint(OBJECT_JOINT).id]),
        arm_act=_ids(model, ARM_JOINTS, "actuator"),
        grip_act=grip,
        grip_open=float(model.actuator_ctrlrange[grip, 0]),
        grip_closed=float(model.actuator_ctrlrange[grip, 1]),
        robot_geoms=np.array(robot, np.int64),
        pad_geoms=tuple(int(model.geom(GRIPPER_PREFIX + p).id) for p in PADS),
        object_geoms=np.flatnonzero(model.geom_bodyid == obj_body),
        table_geom=int(model.geom(TABLE_GEOM).id),
        object_body=obj_body,
        tcp_site=int(model.site(TCP_SITE).id),
        tcp=kin.site_chain(model, TCP_SITE, joints),
        camera=kin.camera_chain(model, CAMERA, joints),
        q_home=home,
    )  # fmt: skip


@functools.lru_cache(maxsize=8)
def scene_for(name: str, cfg: SimConfig = DEFAULT_CONFIG) -> Scene:
    """The scene of object `name` (built-in, procedural or YCB id), cached per name and cfg."""
    from jaxgrasp.sim.objects import sim_object

    obj = sim_object(name, cfg.physics)
    return build_scene(obj, cfg)


@functools.lru_cache(maxsize=16)
def padded_scene_for(name: str, hulls: int, cfg: SimConfig = DEFAULT_CONFIG) -> Scene:
    """`scene_for(name)` with the object padded to `hulls` hulls (`objects.pad_hulls`): scenes
    of one hull count share one structure, so `many_objects.rollout_many` steps them together."""
    from jaxgrasp.sim.objects import pad_hulls, sim_object

    return build_scene(pad_hulls(sim_object(name, cfg.physics), hulls), cfg)
