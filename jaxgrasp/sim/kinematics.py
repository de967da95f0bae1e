"""Forward and inverse kinematics of the arm, in JAX, read from the compiled MjModel.

`Chain` is the chain of bodies from the world to a frame (the tool centre point site, the
wrist camera) with the arm's hinge joints on it, taken from the model's body_pos / body_quat /
jnt_axis, so `forward` gives exactly MuJoCo's poses. `solve_ik` is batched damped least squares
(Nakamura & Hanafusa 1986; Buss 2004): q <- q + J^T (J J^T + lambda^2 I)^-1 e with the
geometric Jacobian J (6 x 7) and the pose error e (position; rotation vector of
R_target R^T), joint limits clamped after each step, run from several starting
configurations; everything is written for one problem and vmapped. World frame, meters,
radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

# DLS damping (m): keeps steps bounded near singularities; small enough that converged
# solutions are exact to well under a millimetre.
IK_DAMPING = 0.03
IK_ITERATIONS = 150
IK_MAX_STEP = 0.3  # rad per iteration (largest joint change)
# Rotation errors count as position errors of this lever arm (m per rad): a 1 deg error is
# weighed like ~3.5 mm, the tool's size.
IK_ROTATION_WEIGHT = 0.2
IK_CHUNK = 64  # problems per compiled IK call (batches are padded to a multiple)


@dataclass(frozen=True, eq=False)  # hashed by identity: a static argument of jit
class Chain:
    """Fixed transforms and hinge joints from the world to one frame (numpy, float64).

    pos (L, 3), quat (L, 4) (w, x, y, z): each body's pose in its parent. joint (L,) int: the
    index into q of the hinge on that body, -1 for none. axis (L, 3), anchor (L, 3): the
    hinge's axis and position in its body. tip (4, 4): the frame in the last body.
    lower / upper (n,): joint limits (+-inf for unlimited joints).
    """

    pos: np.ndarray
    quat: np.ndarray
    joint: np.ndarray
    axis: np.ndarray
    anchor: np.ndarray
    tip: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


def _pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    T[:3, :3] = mat.reshape(3, 3)
    T[:3, 3] = pos
    return T


def make_chain(model: mujoco.MjModel, body: int, joints: list[int], tip: np.ndarray) -> Chain:
    """The chain from the world to frame `tip` (4, 4) of body id `body`.

    joints: the hinge joint ids that q indexes, in order; every joint on the chain must be
    one of them (anything else is a bug in the scene).
    """
    bodies = []
    b = body
    while b != 0:
        bodies.append(b)
        b = int(model.body_parentid[b])
    bodies = bodies[::-1]
    index = {j: i for i, j in enumerate(joints)}
    jnt, axis, anchor = [], [], []
    for b in bodies:
        ids = [j for j in range(model.njnt) if model.jnt_bodyid[j] == b]
        if len(ids) > 1 or (ids and ids[0] not in index):
            raise ValueError(f"body {model.body(b).name}: joints {ids} are not the arm's")
        if ids and model.jnt_type[ids[0]] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"body {model.body(b).name}: only hinge joints are supported")
        jnt.append(index[ids[0]] if ids else -1)
        axis.append(model.jnt_axis[ids[0]] if ids else np.zeros(3))
        anchor.append(model.jnt_pos[ids[0]] if ids else np.zeros(3))
    lim = model.jnt_limited[joints].astype(bool)
    rng = model.jnt_range[joints]
    return Chain(
        pos=np.asarray(model.body_pos[bodies], np.float64),
        quat=np.asarray(model.body_quat[bodies], np.float64),
        joint=np.asarray(jnt, np.int32),
        axis=np.asarray(axis, np.float64),
        anchor=np.asarray(anchor, np.float64),
        tip=np.asarray(tip, np.float64),
        lower=np.where(lim, rng[:, 0], -np.inf),
        upper=np.where(lim, rng[:, 1], np.inf),
    )


def site_chain(model: mujoco.MjModel, site: str, joints: list[int]) -> Chain:
    sid = model.site(site).id
    tip = _pose(model.site_pos[sid], model.site_quat[sid])
    return make_chain(model, int(model.site_bodyid[sid]), joints, tip)


def camera_chain(model: mujoco.MjModel, camera: str, joints: list[int]) -> Chain:
    """Chain to a MuJoCo camera, its tip turned to OpenCV axes (x right, y down, z forward):
    MuJoCo cameras look along -z with y up."""
    cid = model.camera(camera).id
    tip = _pose(model.cam_pos[cid], model.cam_quat[cid]) @ np.diag([1.0, -1.0, -1.0, 1.0])
    return make_chain(model, int(model.cam_bodyid[cid]), joints, tip)


def _quat_mat(q):
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _axis_angle(axis, angle):
    k = jnp.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)


def forward(chain: Chain, q: Float[Array, " n"]):
    """(T_world_tip (4, 4), joint axes (n, 3) and anchors (n, 3) in the world)."""
    n = len(chain.lower)
    R, p = jnp.eye(3), jnp.zeros(3)
    axes, anchors = [None] * n, [None] * n
    for i in range(len(chain.joint)):
        p = p + R @ chain.pos[i]
        R = R @ _quat_mat(chain.quat[i])
        k = int(chain.joint[i])
        if k >= 0:
            a = jnp.asarray(chain.axis[i])
            c = p + R @ chain.anchor[i]
            axes[k], anchors[k] = R @ a, c
            Rj = _axis_angle(a, q[k])
            p = c + R @ (Rj @ (-jnp.asarray(chain.anchor[i])))
            R = R @ Rj
    p = p + R @ chain.tip[:3, 3]
    R = R @ chain.tip[:3, :3]
    T = jnp.eye(4).at[:3, :3].set(R).at[:3, 3].set(p)
    return T, jnp.stack(axes), jnp.stack(anchors)


def jacobian(chain: Chain, q) -> tuple[Float[Array, "4 4"], Float[Array, "6 n"]]:
    """(T_world_tip, geometric Jacobian (6, n): rows linear velocity, angular velocity)."""
    T, axes, anchors = forward(chain, q)
    lin = jnp.cross(axes, T[:3, 3] - anchors)
    return T, jnp.concatenate([lin.T, axes.T], axis=0)


def rotation_vector(R: Float[Array, "3 3"]) -> Float[Array, " 3"]:
    """The rotation vector (axis * angle, |angle| <= pi) of a rotation matrix."""
    cos = jnp.clip((jnp.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    skew = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    small = angle < 1e-4
    near_pi = angle > jnp.pi - 1e-3
    # Near pi the skew part vanishes: the axis is the column of (R + I) / 2 of largest norm.
    B = (R + jnp.eye(3)) / 2.0
    col = B[:, jnp.argmax(jnp.diag(B))]
    axis_pi = col / jnp.maximum(jnp.linalg.norm(col), 1e-12)
    sin = jnp.where(small, 1.0, jnp.sin(angle))
    generic = skew * (angle / (2.0 * sin))
    return jnp.where(small, skew / 2.0, jnp.where(near_pi, axis_pi * angle, generic))


def pose_error(T, T_target) -> tuple[Float[Array, " 3"], Float[Array, " 3"]]:
    """(position error, rotation vector of R_target R^T), world frame."""
    return T_target[:3, 3] - T[:3, 3], rotation_vector(T_target[:3, :3] @ T[:3, :3].T)


def _solve_one(chain: Chain, T_target, q0, iterations: int):
    w = jnp.array([1.0, 1.0, 1.0] + [IK_ROTATION_WEIGHT] * 3)
    lower, upper = jnp.asarray(chain.lower), jnp.asarray(chain.upper)

    def step(_, q):
        T, J = jacobian(chain, q)
        dp, dr = pose_error(T, T_target)
        e = w * jnp.concatenate([dp, dr])
        Jw = w[:, None] * J
        A = Jw @ Jw.T + IK_DAMPING**2 * jnp.eye(6)
        dq = Jw.T @ jnp.linalg.solve(A, e)
        dq = dq * jnp.minimum(1.0, IK_MAX_STEP / (jnp.max(jnp.abs(dq)) + 1e-12))
        return jnp.clip(q + dq, lower, upper)

    q = jax.lax.fori_loop(0, iterations, step, q0)
    T, _, _ = forward(chain, q)
    dp, dr = pose_error(T, T_target)
    return q, jnp.linalg.norm(dp), jnp.linalg.norm(dr)


@partial(jax.jit, static_argnums=(0, 3))
def _solve_batch(chain, T_targets, q0s, iterations):
    one = lambda T, q0: _solve_one(chain, T, q0, iterations)
    return jax.vmap(one)(T_targets, q0s)


def solve_ik(chain: Chain, T_targets, q0s, iterations: int = IK_ITERATIONS):
    """Batched DLS IK: for each target (N, 4, 4) from each start (N, n): (q (N, n),
    position error (N,) m, rotation error (N,) rad), float32 numpy arrays."""
    T = np.asarray(T_targets, np.float32).reshape(-1, 4, 4)
    q0 = np.asarray(q0s, np.float32).reshape(len(T), -1)
    n = len(T)
    size = -(-n // IK_CHUNK) * IK_CHUNK  # one compiled shape: chunks of IK_CHUNK
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], size - n, axis=0)])
    T, q0 = pad(T), pad(q0)
    outs = [_solve_batch(chain, jnp.asarray(T[a : a + IK_CHUNK]), jnp.asarray(q0[a : a + IK_CHUNK]),
                         int(iterations)) for a in range(0, size, IK_CHUNK)]  # fmt: skip
    q, ep, er = (np.concatenate([np.asarray(o[i]) for o in outs])[:n] for i in range(3))
    return q, ep, er


def forward_np(chain: Chain, q) -> np.ndarray:
    """T_world_tip (..., 4, 4) float64 numpy of configurations q (..., n)."""
    q = np.asarray(q, np.float32)
    flat = jnp.asarray(q.reshape(-1, q.shape[-1]))
    out = np.asarray(_fk_batch(chain, flat), np.float64)
    return out.reshape(q.shape[:-1] + (4, 4))


@partial(jax.jit, static_argnums=0)
def _fk_batch(chain, q):
    return jax.vmap(lambda x: forward(chain, x)[0])(q)


@partial(jax.jit, static_argnums=0)
def _jac_batch(chain, q):
    return jax.vmap(lambda x: jacobian(chain, x)[1])(q)


def jacobian_np(chain: Chain, q) -> np.ndarray:
    """Geometric Jacobians (..., 6, n) at configurations q (..., n), numpy."""
    q = np.asarray(q, np.float32)
    flat = jnp.asarray(q.reshape(-1, q.shape[-1]))
    return np.asarray(_jac_batch(chain, flat)).reshape(q.shape[:-1] + (6, q.shape[-1]))
