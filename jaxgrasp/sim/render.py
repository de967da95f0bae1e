"""Offscreen frames of a grasp execution (MuJoCo's OpenGL renderer, no window needed).

The physics scene (`scene.build_scene`) discards the Menagerie models' visual geoms and
collides through hulls and capsules. Frames are drawn from a twin model compiled from the
same spec with the visual geoms kept (the Gen3's and the 2F-85's meshes), the object's
surface mesh added as a visual geom, the collision geoms hidden, two lights and a gradient
sky. The twin has the same bodies and joints in the same order, so any qpos of the physics
model is a qpos of the twin. The frame is the scene's world frame (z up, table top z = 0,
meters); the view is MuJoCo's orbit camera (`OrbitCamera`).

OpenGL: `render_qpos` makes its own offscreen context from MUJOCO_GL ("egl", "osmesa",
"glfw"); unset, it uses glfw when a display is there and OSMesa (software, CPU only;
Debian's libosmesa6) when not. `configure_offscreen_gl` sets MUJOCO_GL the same way for a
process that has not imported mujoco yet, so that `mujoco.Renderer` works too. When no
context can be made, `RenderUnavailable` says why and what to install.
"""

from __future__ import annotations

import functools
import os
import sys
from dataclasses import dataclass

import numpy as np

from jaxgrasp.errors import InputError

GL_ENV = "MUJOCO_GL"
GL_BACKENDS = ("egl", "osmesa", "glfw")
PHASE_FRAMES = ("pre-grasp", "before close", "closed", "lifted", "after shake")
# The twin's offscreen framebuffer (pixels): the largest frame `render_qpos` can make.
MAX_WIDTH, MAX_HEIGHT = 1280, 960
OBJECT_RGBA = (0.85, 0.55, 0.2, 1.0)  # the object's surface in the frames


class RenderUnavailable(RuntimeError):
    """No OpenGL context for offscreen rendering (the message says which backend failed)."""


def _has_display() -> bool:
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def gl_backend() -> str:
    """The OpenGL backend `render_qpos` uses: MUJOCO_GL when set, else glfw with a display
    and osmesa without one (Linux)."""
    value = os.environ.get(GL_ENV, "").strip().lower()
    if value:
        return value
    return "glfw" if _has_display() else "osmesa"


def configure_offscreen_gl() -> str:
    """Set MUJOCO_GL for offscreen frames when it is unset and there is no display (osmesa),
    before mujoco is first imported (mujoco reads it once, at import); returns the backend.

    Call it first in a notebook or script. When mujoco is already imported, MUJOCO_GL is left
    as it is (`render_qpos` picks its own context anyway).
    """
    if not os.environ.get(GL_ENV) and "mujoco" not in sys.modules and not _has_display():
        os.environ[GL_ENV] = "osmesa"
    return gl_backend()


def _context_class(backend: str):
    if backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "egl":
        from mujoco.egl import GLContext
    elif backend in ("glfw", "glx", "1", "true", "on", "enable", "enabled"):
        from mujoco.glfw import GLContext
    else:
        raise RenderUnavailable(
            f"{GL_ENV}={backend!r}: MuJoCo rendering is disabled or the backend is unknown "
            f"(use one of {', '.join(GL_BACKENDS)})"
        )
    return GLContext


def _hint(backend: str) -> str:
    return (
        f"MuJoCo cannot make an offscreen OpenGL context with {GL_ENV}={backend}: set "
        f"{GL_ENV}=osmesa (software, needs libOSMesa: Debian/Ubuntu libosmesa6) or "
        f"{GL_ENV}=egl (GPU drivers) before mujoco is first imported"
    )


@dataclass(frozen=True)
class OrbitCamera:
    """MuJoCo's free (orbit) camera, world frame: it looks at `lookat` (3,) m from
    `distance` m; azimuth (deg) about world z of its viewing direction, elevation (deg) of
    that direction, negative = looking down. None for lookat: the object's position."""

    lookat: tuple[float, float, float] | None = None
    distance: float = 0.9
    azimuth: float = 130.0
    elevation: float = -20.0


def _add_visuals(spec, scene) -> None:
    import mujoco

    body = spec.body("object")
    for geom in body.geoms:
        geom.group = 3  # hulls: hidden with the other collision geoms
    mesh = scene.obj.mesh
    spec.add_mesh(
        name="object_surface",
        uservert=np.asarray(mesh.vertices, np.float32).ravel(),
        userface=np.asarray(mesh.faces, np.int32).ravel(),
    )
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname="object_surface",
        contype=0,
        conaffinity=0,
        group=2,
        density=0.0,
        rgba=list(OBJECT_RGBA),
    )
    spec.worldbody.add_light(
        pos=[0.4, -0.6, 1.6],
        dir=[-0.25, 0.35, -1.0],
        diffuse=[0.6, 0.6, 0.6],
        specular=[0.2, 0.2, 0.2],
        castshadow=True,
    )
    spec.worldbody.add_light(
        pos=[-0.6, 0.8, 1.4], dir=[0.35, -0.45, -1.0], diffuse=[0.35, 0.35, 0.35], castshadow=False
    )
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.85, 0.9, 0.95],
        rgb2=[0.45, 0.5, 0.6],
        width=256,
        height=256,
    )
    spec.visual.global_.offwidth, spec.visual.global_.offheight = MAX_WIDTH, MAX_HEIGHT


@functools.lru_cache(maxsize=4)
def render_model(scene):
    """The twin MjModel of `scene` for frames (see the module docstring), cached per scene."""
    from jaxgrasp.sim.scene import build_spec

    spec, _ = build_spec(scene.obj, scene.config)
    spec.compiler.discardvisual = False
    _add_visuals(spec, scene)
    model = spec.compile()
    ref = scene.model
    same = (
        model.nq == ref.nq
        and model.nbody == ref.nbody
        and all(model.joint(j).name == ref.joint(j).name for j in range(ref.njnt))
    )
    if not same:
        raise RuntimeError("render model: its joints differ from the physics model's")
    return model


class _Offscreen:
    """An OpenGL context, MuJoCo's render context and scene for one model and frame size."""

    def __init__(self, model, width: int, height: int):
        import mujoco

        backend = gl_backend()
        try:
            self.gl = _context_class(backend)(width, height)
            self.gl.make_current()
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except RenderUnavailable:
            raise
        except Exception as e:  # ImportError, RuntimeError, mujoco.FatalError, GLError ...
            raise RenderUnavailable(f"{_hint(backend)} ({type(e).__name__}: {e})") from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
        self.model, self.rect = model, mujoco.MjrRect(0, 0, width, height)
        self.scn = mujoco.MjvScene(model, maxgeom=10_000)
        self.opt, self.pert = mujoco.MjvOption(), mujoco.MjvPerturb()
        # the table plane (0) and the visual meshes (2); not the slab under the table top (1,
        # coplanar with the plane: it flickers through it) nor the collision geoms (3)
        self.opt.geomgroup[:] = [1, 0, 1, 0, 0, 0]
        self.data = mujoco.MjData(model)

    def render(self, qpos: np.ndarray, cam) -> np.ndarray:
        import mujoco

        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            self.opt,
            self.pert,
            cam,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self.scn,
        )
        mujoco.mjr_render(self.rect, self.scn, self.con)
        rgb = np.empty((self.rect.height, self.rect.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, self.rect, self.con)
        return rgb[::-1].copy()

    def close(self) -> None:
        """Free the contexts now and drop them. The first import of MuJoCo's GL module (in
        `_context_class`) leaves the frames that ran it referenced, this object's
        construction among them; a context kept with it would be deleted only at exit, when
        its __del__ can no longer reach OpenGL ("Exception ignored in GLContext.__del__")."""
        con, gl = self.con, self.gl
        self.con = self.gl = self.scn = self.data = None
        con.free()
        gl.free()


def _mjv_camera(camera: OrbitCamera, default_lookat):
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE.value
    cam.lookat[:] = default_lookat if camera.lookat is None else camera.lookat
    cam.distance, cam.azimuth, cam.elevation = camera.distance, camera.azimuth, camera.elevation
    return cam


def render_qpos(
    scene, qpos, camera: OrbitCamera = OrbitCamera(), width: int = 480, height: int = 360
) -> np.ndarray:
    """RGB frames (K, height, width, 3) uint8 of the scene at qpos (K, nq) of `scene.model`.

    RenderUnavailable when no OpenGL context can be made (see the module docstring).
    """
    qpos = np.atleast_2d(np.asarray(qpos, np.float64))
    if qpos.shape[1] != scene.model.nq:
        raise InputError(f"qpos: expected shape (K, {scene.model.nq}), got {qpos.shape}")
    if not (0 < width <= MAX_WIDTH and 0 < height <= MAX_HEIGHT):
        raise InputError(f"frame size {width} x {height}: at most {MAX_WIDTH} x {MAX_HEIGHT}")
    model = render_model(scene)
    off = _Offscreen(model, int(width), int(height))
    try:
        o = scene.obj_qpos
        frames = [off.render(q, _mjv_camera(camera, q[o : o + 3])) for q in qpos]
    finally:
        off.close()
    return np.stack(frames)


@dataclass(frozen=True)
class GraspFrames:
    """Frames of one grasp's execution. images (K, H, W, 3) uint8; steps (K,) the simulation
    step of each frame (0 = at the pre-grasp, before the first step); times (K,) s; labels
    (K,) str; qpos (K, nq) the states drawn."""

    images: np.ndarray
    steps: np.ndarray
    times: np.ndarray
    labels: tuple[str, ...]
    qpos: np.ndarray


def phase_steps(scene) -> dict[str, int]:
    """Step of each of PHASE_FRAMES: 0, then the end of the approach, close, lift and hold."""
    from jaxgrasp.sim.phases import schedule

    ends = schedule(scene).ends
    keys = ("approach", "close", "lift", "hold")
    return dict(zip(PHASE_FRAMES, [0, *(ends[k] for k in keys)], strict=True))


def grasp_frames(
    scene,
    obj_qpos,
    T_world_grasp,
    steps=None,
    camera: OrbitCamera | None = None,
    width: int = 480,
    height: int = 360,
) -> GraspFrames:
    """Execute one grasp (world frame, 4 x 4) on the object at free-joint qpos (7,) as a trial
    does (`trials.execute_grasps`: IK, then the phases of docs/sim_protocol.md on MuJoCo's C
    engine, the same controls and start) and render frames at `steps` (ints in 0..total
    steps; default PHASE_FRAMES: at the pre-grasp, before the close, closed, lifted, after
    the shake). camera: None looks at the object from the side, framing the lift.

    InputError when IK cannot reach the grasp; RenderUnavailable without OpenGL (checked
    before the simulation runs).
    """
    from jaxgrasp.sim import engines
    from jaxgrasp.sim.arm import plan_grasps
    from jaxgrasp.sim.phases import grasp_controls, schedule
    from jaxgrasp.sim.trials import scene_qpos

    total = schedule(scene).total
    named = phase_steps(scene)
    if steps is None:
        labels, want = list(named), np.array(list(named.values()))
    else:
        want = np.asarray(steps, np.int64).reshape(-1)
        if want.size == 0 or want.min() < 0 or want.max() > total:
            raise InputError(f"steps: expected integers in 0..{total}, got {want.tolist()}")
        labels = [f"step {s}" for s in want]
    obj7 = np.asarray(obj_qpos, np.float64).reshape(7)
    T = np.asarray(T_world_grasp, np.float64).reshape(1, 4, 4)
    lift = scene.config.phases.lift_height
    if camera is None:
        camera = OrbitCamera(lookat=tuple(obj7[:3] + [0.0, 0.0, lift / 2]))
    # an OpenGL context first: fail before the IK and the rollout when there is none
    _Offscreen(render_model(scene), 8, 8).close()
    plan = plan_grasps(scene, T)
    if not plan.reachable[0]:
        raise InputError(
            f"grasp not reachable: IK error {plan.error_pos[0] * 1e3:.1f} mm, "
            f"{np.degrees(plan.error_rot[0]):.1f} deg"
        )
    q0 = scene_qpos(scene, plan.q_pre[:1], obj7[None])[0]
    record = sorted({int(s) for s in want if s > 0} | {total})
    out = engines.rollout(
        scene, q0[None], np.zeros((1, scene.model.nv)), grasp_controls(scene, plan), record, "c"
    )
    at = {s: out.qpos[0, i] for i, s in enumerate(record)}
    qpos = np.stack([q0 if s == 0 else at[int(s)] for s in want])
    images = render_qpos(scene, qpos, camera, width, height)
    dt = scene.config.physics.timestep
    return GraspFrames(images, want, want * dt, tuple(labels), qpos)


def frame_strip(frames: GraspFrames, title: str = "", height_in: float = 2.6):
    """A matplotlib Figure (no pyplot) of the frames side by side, each titled by its label
    and time."""
    from matplotlib.figure import Figure

    k = len(frames.images)
    h, w = frames.images.shape[1:3]
    fig = Figure(figsize=(height_in * w / h * k, height_in + 0.6), layout="constrained")
    for i in range(k):
        ax = fig.add_subplot(1, k, i + 1)
        ax.imshow(frames.images[i])
        ax.set_title(f"{frames.labels[i]}\nt = {frames.times[i]:.2f} s", fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title)
    return fig
