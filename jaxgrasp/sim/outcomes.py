"""The success rule and failure causes, measured on recorded states.

Every engine hands back the same few states per grasp (the start and the end of each phase);
they are measured here with MuJoCo's C engine (mj_fwdPosition, mj_geomDistance), so the rule
is applied identically whatever stepped them. The rule is SuccessRule's
(docs/sim_protocol.md); causes, checked in this order:

  invalid                a non-finite state, or a speed / position blow-up, at any step
                         (of the grasp, or of the settling before it)
  unreachable            IK failed for the pre-grasp, the grasp or the lifted pose
  collision_on_approach  the robot touches the table or the object at the pre-grasp; or, at
                         the end of the approach, the TCP is held off its target by more than
                         approach_block (the hand ran into the table or the object) or the
                         object has been pushed more than approach_push
  empty_close            after the close the object is not touching both finger pads
  dropped                closed on it, but at the end of the hold it is not lifted off the
                         table, not touching both pads, or has slipped max_slip or more
  no_grasp               the detector returned fewer grasps than the trial tries (checked
                         right after invalid)
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from jaxgrasp.sim.scene import Scene

CAUSES = (
    "invalid", "unreachable", "collision_on_approach", "empty_close", "dropped", "no_grasp",
)  # fmt: skip
_DISTMAX = 0.05  # m: mj_geomDistance gives up beyond this (pads farther away do not touch)


@dataclass(frozen=True)
class StateMeasure:
    """Per state: object com (3,) world; T_world_tcp (4, 4); whether each pad touches the
    object (2,); the object's lowest hull point z; robot-table and robot-object contact."""

    com: np.ndarray
    T_tcp: np.ndarray
    pads: np.ndarray
    lowest: np.ndarray
    robot_table: np.ndarray
    robot_object: np.ndarray


def _robot_contacts(scene: Scene, data: mujoco.MjData) -> tuple[bool, bool]:
    robot = set(scene.robot_geoms.tolist())
    obj = set(scene.object_geoms.tolist())
    table = obj_hit = False
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if g2 in robot:
            g1, g2 = g2, g1
        if g1 not in robot:
            continue
        table |= g2 == scene.table_geom
        obj_hit |= g2 in obj
    return table, obj_hit


def measure_states(scene: Scene, qpos: np.ndarray) -> StateMeasure:
    """Measure states qpos (..., nq) (positions suffice: contact is geometry)."""
    m, rule = scene.model, scene.config.success
    flat = np.asarray(qpos, np.float64).reshape(-1, m.nq)
    n = len(flat)
    com, T, pads = np.zeros((n, 3)), np.tile(np.eye(4), (n, 1, 1)), np.zeros((n, 2), bool)
    lowest, r_table, r_obj = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
    hulls = [np.asarray(h) for h in scene.obj.hulls]
    d = mujoco.MjData(m)
    for i, q in enumerate(flat):
        if not np.isfinite(q).all():
            lowest[i] = np.nan
            continue
        d.qpos[:] = q
        mujoco.mj_fwdPosition(m, d)
        com[i] = d.xipos[scene.object_body]
        T[i, :3, :3] = d.site_xmat[scene.tcp_site].reshape(3, 3)
        T[i, :3, 3] = d.site_xpos[scene.tcp_site]
        for k, pad in enumerate(scene.pad_geoms):
            dist = min(mujoco.mj_geomDistance(m, d, pad, int(g), _DISTMAX, None)
                       for g in scene.object_geoms)  # fmt: skip
            pads[i, k] = dist < rule.touch_distance
        R, p = d.xmat[scene.object_body].reshape(3, 3), d.xpos[scene.object_body]
        lowest[i] = min(float((h @ R[2]).min()) for h in hulls) + p[2]
        r_table[i], r_obj[i] = _robot_contacts(scene, d)
    shape = np.shape(qpos)[:-1]
    return StateMeasure(
        com.reshape(shape + (3,)), T.reshape(shape + (4, 4)), pads.reshape(shape + (2,)),
        lowest.reshape(shape), r_table.reshape(shape), r_obj.reshape(shape),
    )  # fmt: skip


@dataclass(frozen=True)
class Outcomes:
    """Per grasp (N,): success, cause (str, None for a success), and what decided it:
    approach_push (m, object com moved by the end of the approach), pads_closed (N, 2) and
    pads_end (N, 2) pad contacts after the close / at the end, lift (m, com rise at the end),
    slip (m, com motion in the TCP frame between the end of the close and the end)."""

    success: np.ndarray
    cause: np.ndarray
    approach_push: np.ndarray
    pads_closed: np.ndarray
    pads_end: np.ndarray
    lift: np.ndarray
    slip: np.ndarray


def _in_tcp(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.einsum("nji,nj->ni", T[:, :3, :3], p - T[:, :3, 3])


def classify(scene: Scene, start: StateMeasure, ends: dict[str, StateMeasure], invalid,
             reachable, valid, tcp_target) -> Outcomes:  # fmt: skip
    """Apply the rule. start: the measured initial states (N,); ends: phase name -> measured
    states at that phase's end (N,); invalid, reachable, valid (N,) bool (valid: a grasp
    was given); tcp_target (N, 3): where the approach should bring the TCP (world)."""
    rule = scene.config.success
    app, close, end = ends["approach"], ends["close"], ends["hold"]
    push = np.linalg.norm(app.com - start.com, axis=-1)
    pre_collision = start.robot_table | start.robot_object
    blocked = np.linalg.norm(app.T_tcp[:, :3, 3] - tcp_target, axis=-1) > rule.approach_block
    approach_collision = blocked | (push > rule.approach_push)
    closed_on = close.pads.all(axis=-1)
    lift = end.com[:, 2] - start.com[:, 2]
    slip = np.linalg.norm(_in_tcp(end.T_tcp, end.com) - _in_tcp(close.T_tcp, close.com), axis=-1)
    held = (
        end.pads.all(axis=-1)
        & (end.lowest > rule.touch_distance)
        & (lift >= rule.min_lift)
        & (slip < rule.max_slip)
    )
    cause = np.full(len(push), None, dtype=object)
    ladder = [
        (np.asarray(invalid, bool), "invalid"),
        (~np.asarray(valid, bool), "no_grasp"),
        (~np.asarray(reachable, bool), "unreachable"),
        (pre_collision | approach_collision, "collision_on_approach"),
        (~closed_on, "empty_close"),
        (~held, "dropped"),
    ]
    for mask, name in reversed(ladder):
        cause[mask] = name
    return Outcomes(
        success=np.array([c is None for c in cause]), cause=cause, approach_push=push,
        pads_closed=close.pads, pads_end=end.pads, lift=lift, slip=slip,
    )  # fmt: skip
