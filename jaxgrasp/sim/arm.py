"""Arm configurations of a trial: the initial (viewing) pose and, per grasp, IK for the
pre-grasp, the grasp and the lifted pose, plus the joint offsets of the shake.

World frame, meters, radians. A grasp pose T_world_grasp is docs/contracts.md's grasp frame (x =
approach, y = closing, origin at the TCP); the 2F-85 is symmetric under a half turn about the
approach, so each grasp is also tried with y and z flipped and the better reachable one kept.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from jaxgrasp.data.camera import look_at
from jaxgrasp.errors import InputError
from jaxgrasp.sim import kinematics as kin
from jaxgrasp.sim.scene import Scene

# Starting configurations of the IK: the viewing pose, Menagerie's "home", and home turned
# about the base joint both ways (the base joint decides the arm's side; IK from one start
# alone misses solutions across it).
_SEED_BASE_TURNS = (0.0, 0.7, -0.7)
# The pre-grasp, grasp and lift configurations must be close in joint space: the moves
# between them interpolate joint targets, which only approximates the straight tool path
# when they lie on one IK branch.
MAX_JOINT_JUMP = 1.0  # rad
# Damping of the pseudo-inverse that turns the shake's tool offsets into joint offsets (m).
SHAKE_DAMPING = 0.01
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # half turn about the grasp's x (approach)


@dataclass(frozen=True)
class GraspPlan:
    """IK results for N grasps (numpy).

    q_pre, q_grasp, q_lift (N, 7): joint configurations; dq_shake (N, 2, 7): joint offsets
    moving the tool by +shake_amplitude along world y, then z, at the lifted pose.
    reachable (N,): all three poses solved within tolerance on one branch. error_pos (N,) m
    and error_rot (N,) rad: the worst IK error of the three. flipped (N,): solved for the
    grasp turned half a turn about its approach.
    """

    q_pre: np.ndarray
    q_grasp: np.ndarray
    q_lift: np.ndarray
    dq_shake: np.ndarray
    reachable: np.ndarray
    error_pos: np.ndarray
    error_rot: np.ndarray
    flipped: np.ndarray


def view_camera_pose(scene: Scene) -> np.ndarray:
    """T_world_cam (4, 4), OpenCV axes, of the initial view (LayoutConfig.view_*)."""
    lay = scene.config.layout
    el, az = np.deg2rad(lay.view_elevation_deg), np.deg2rad(lay.view_azimuth_deg)
    target = np.asarray(lay.view_target, np.float64)
    eye = target + lay.view_distance * np.array(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    )
    return look_at(eye, target)


def _seeds(scene: Scene, first=None) -> np.ndarray:
    seeds = [] if first is None else [np.asarray(first, np.float64)]
    for turn in _SEED_BASE_TURNS:
        q = scene.q_home.copy()
        q[0] += turn
        seeds.append(q)
    return np.stack(seeds)


@functools.lru_cache(maxsize=8)
def _initial_pose_cached(scene: Scene) -> np.ndarray:
    T = view_camera_pose(scene)
    seeds = _seeds(scene)
    q, ep, er = kin.solve_ik(scene.camera, np.repeat(T[None], len(seeds), 0), seeds)
    rule = scene.config.success
    ok = (ep < rule.ik_position_tol) & (er < rule.ik_angle_tol)
    if not ok.any():
        raise InputError(
            f"the initial view (camera {scene.config.layout.view_distance} m from "
            f"{scene.config.layout.view_target}) is out of the arm's reach; change LayoutConfig"
        )
    best = np.flatnonzero(ok)[np.argmin(np.abs(q[ok] - scene.q_home).sum(axis=1))]
    return q[best].astype(np.float64)


def initial_pose(scene: Scene) -> np.ndarray:
    """The arm's initial configuration (7,): the wrist camera at `view_camera_pose`."""
    return _initial_pose_cached(scene).copy()


def _best(q, ep, er, ref, n_targets, n_starts, rule):
    """Per target, the solution within tolerance nearest `ref` (else the smallest error)."""
    q = q.reshape(n_targets, n_starts, -1)
    ep, er = ep.reshape(n_targets, n_starts), er.reshape(n_targets, n_starts)
    ok = (ep < rule.ik_position_tol) & (er < rule.ik_angle_tol)
    cost = np.abs(q - ref).sum(axis=-1) + np.where(ok, 0.0, 1e3 + 1e3 * (ep + er))
    pick = np.argmin(cost, axis=1)
    idx = np.arange(n_targets)
    return q[idx, pick], ep[idx, pick], er[idx, pick], ok[idx, pick], pick


def _shake_offsets(scene: Scene, q_lift: np.ndarray) -> np.ndarray:
    J = kin.jacobian_np(scene.tcp, q_lift)  # (N, 6, 7)
    amp = scene.config.phases.shake_amplitude
    targets = np.zeros((2, 6))
    targets[0, 1] = targets[1, 2] = amp  # world y, world z; orientation kept
    A = J @ np.swapaxes(J, 1, 2) + SHAKE_DAMPING**2 * np.eye(6)  # (N, 6, 6)
    y = np.linalg.solve(A[:, None], targets[None, :, :, None])[..., 0]  # (N, 2, 6)
    return np.einsum("nji,nkj->nki", J, y)  # dq = J^T (J J^T + d^2 I)^-1 dx, (N, 2, 7)


def plan_grasps(scene: Scene, T_world_grasp) -> GraspPlan:
    """IK for grasps (N, 4, 4) world frame: pre-grasp (pregrasp_offset back along the
    approach), grasp, lift (lift_height up, same orientation). Batched, in JAX."""
    T = np.asarray(T_world_grasp, np.float64).reshape(-1, 4, 4)
    n = len(T)
    rule, ph = scene.config.success, scene.config.phases
    q_view = initial_pose(scene)
    seeds = _seeds(scene, q_view)
    both = np.stack([T, T @ _FLIP], axis=1)  # (N, 2, 4, 4)
    targets = np.repeat(both[:, :, None], len(seeds), axis=2).reshape(-1, 4, 4)
    starts = np.broadcast_to(seeds, (n, 2, len(seeds), 7)).reshape(-1, 7)
    q, ep, er = kin.solve_ik(scene.tcp, targets, starts)
    qg, epg, erg, okg, pick = _best(q, ep, er, q_view, n, 2 * len(seeds), rule)
    flipped = pick >= len(seeds)
    Tg = np.where(flipped[:, None, None], both[:, 1], both[:, 0])
    T_pre, T_lift = Tg.copy(), Tg.copy()
    T_pre[:, :3, 3] -= ph.pregrasp_offset * Tg[:, :3, 0]
    T_lift[:, 2, 3] += ph.lift_height
    q2, ep2, er2 = kin.solve_ik(
        scene.tcp, np.concatenate([T_pre, T_lift]), np.concatenate([qg, qg])
    )
    ok2 = (ep2 < rule.ik_position_tol) & (er2 < rule.ik_angle_tol)
    q_pre, q_lift = q2[:n], q2[n:]
    jump = np.maximum(np.abs(q_pre - qg).max(axis=1), np.abs(q_lift - qg).max(axis=1))
    reachable = okg & ok2[:n] & ok2[n:] & (jump < MAX_JOINT_JUMP)
    return GraspPlan(
        q_pre=q_pre.astype(np.float64), q_grasp=qg.astype(np.float64),
        q_lift=q_lift.astype(np.float64), dq_shake=_shake_offsets(scene, q_lift),
        reachable=reachable,
        error_pos=np.max(np.stack([epg, ep2[:n], ep2[n:]]), axis=0),
        error_rot=np.max(np.stack([erg, er2[:n], er2[n:]]), axis=0),
        flipped=flipped,
    )  # fmt: skip
