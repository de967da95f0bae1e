"""Grasp trials: reset (placement + settling), perception, and grasp execution.

`random_placement` and `settle` are the reset; `execute_grasps(scene, object_qpos, grasps,
valid, impl)` is the execution half: grasps given in the world frame -> outcomes, for B
trials x G grasps at once (IK batched in JAX; the rollout one mujoco.rollout call on threads
for impl "c", one jitted vmap of a scan for "jax" / "warp"). The whole trial loop (reset,
the wrist camera's view, a perception step, execution) is `trial_loop`.
docs/sim_protocol.md describes the protocol.

The arm is not driven from the initial pose to each pre-grasp: it is put there (qpos set)
once IK and the collision check pass, then every move (approach, lift, shake) runs on the
Gen3's joint servos. The free-space move would take ~2 s of simulation per grasp and decides
nothing the collision check at the pre-grasp does not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from jaxgrasp.data.scene import PlacementConfig, place_on_table
from jaxgrasp.sim import engines
from jaxgrasp.sim.arm import GraspPlan, initial_pose, plan_grasps
from jaxgrasp.sim.config import check_impl
from jaxgrasp.sim.many_objects import rollout_many
from jaxgrasp.sim.outcomes import Outcomes, classify, measure_states
from jaxgrasp.sim.phases import PHASES, grasp_controls, schedule
from jaxgrasp.sim.scene import Scene

# The object starts this far above the table (m) and drops onto it while settling, so no
# hull starts inside the table.
SETTLE_DROP = 0.002


def object_qpos(T_world_obj) -> np.ndarray:
    """Free-joint qpos (..., 7) [x, y, z, qw, qx, qy, qz] of object poses (..., 4, 4)."""
    T = np.asarray(T_world_obj, np.float64)
    flat = T.reshape(-1, 4, 4)
    out = np.zeros((len(flat), 7))
    for i, t in enumerate(flat):
        out[i, :3] = t[:3, 3]
        mujoco.mju_mat2Quat(out[i, 3:], t[:3, :3].ravel())
    return out.reshape(T.shape[:-2] + (7,))


def object_pose(qpos7) -> np.ndarray:
    """Object poses (..., 4, 4) of free-joint qpos (..., 7)."""
    q = np.asarray(qpos7, np.float64)
    flat = q.reshape(-1, 7)
    out = np.tile(np.eye(4), (len(flat), 1, 1))
    for i, x in enumerate(flat):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, x[3:] / np.linalg.norm(x[3:]))
        out[i, :3, :3], out[i, :3, 3] = mat.reshape(3, 3), x[:3]
    return out.reshape(q.shape[:-1] + (4, 4))


def random_placement(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """T_world_obj (4, 4): a stable resting pose at a random position and yaw on the table
    (jaxgrasp.data.scene.place_on_table), raised so the lowest hull point is SETTLE_DROP up."""
    lay = scene.config.layout
    cfg = PlacementConfig(xy_center=lay.object_center, xy_range=lay.object_range)
    T = place_on_table(scene.obj.mesh, rng, cfg)
    lowest = min(float((h @ T[2, :3]).min()) for h in scene.obj.hulls) + T[2, 3]
    T[2, 3] += SETTLE_DROP - lowest
    return T


def scene_qpos(scene: Scene, arm: np.ndarray, obj7: np.ndarray) -> np.ndarray:
    """Full qpos rows (B, nq): the model's qpos0 with the arm joints `arm` (B, 7) and the
    object's free joint `obj7` (B, 7: position, wxyz quaternion); the rest at qpos0."""
    q = np.tile(scene.model.qpos0, (len(arm), 1))
    q[:, scene.arm_qpos] = arm
    q[:, scene.obj_qpos : scene.obj_qpos + 7] = obj7
    return q


def settle(scene: Scene, T_world_obj, impl: str = "c") -> tuple[np.ndarray, np.ndarray]:
    """Drop objects at poses (B, 4, 4) onto the table with the arm still at the initial pose.

    Returns the settled free-joint qpos (B, 7) and invalid (B,) (the settling blew up).
    """
    T = np.asarray(T_world_obj, np.float64).reshape(-1, 4, 4)
    q_view = initial_pose(scene)
    qpos0 = scene_qpos(scene, np.tile(q_view, (len(T), 1)), object_qpos(T))
    n = schedule_settle_steps(scene)
    ctrl = np.zeros((len(T), n, scene.model.nu))
    ctrl[:, :, scene.arm_act] = q_view
    ctrl[:, :, scene.grip_act] = scene.grip_open
    out = engines.rollout(scene, qpos0, np.zeros((len(T), scene.model.nv)), ctrl, [n], impl)
    obj = out.qpos[:, 0, scene.obj_qpos : scene.obj_qpos + 7]
    return obj, out.invalid


def schedule_settle_steps(scene: Scene) -> int:
    return max(1, int(round(scene.config.phases.settle / scene.config.physics.timestep)))


def _stay(plan: GraspPlan, run: np.ndarray, q_view: np.ndarray) -> GraspPlan:
    """The plan with rows not run replaced by "stay at the initial pose" (fixed shapes)."""
    keep = run[:, None]
    q = lambda x: np.where(keep, x, q_view)
    return GraspPlan(q(plan.q_pre), q(plan.q_grasp), q(plan.q_lift),
                     np.where(keep[:, None], plan.dq_shake, 0.0), plan.reachable,
                     plan.error_pos, plan.error_rot, plan.flipped)  # fmt: skip


def feasible_grasps(scene: Scene, obj_qpos, grasps) -> tuple[np.ndarray, GraspPlan]:
    """What a motion planner would accept before trying grasps (N, 4, 4) (world frame) on
    objects at free-joint qpos (N, 7): IK reaches the pre-grasp, grasp and lifted poses, and
    the arm at the pre-grasp touches neither the table nor the object. (ok (N,), plan).

    A real system asks its planner for each ranked grasp and moves on to the next when none
    is found; the trials and Table I do the same so that their precisions measure the
    grasps, not the arm's reach (docs/sim_protocol.md).
    """
    grasps = np.asarray(grasps, np.float64).reshape(-1, 4, 4)
    if len(grasps) == 0:
        return np.zeros(0, bool), plan_grasps(scene, np.tile(np.eye(4), (1, 1, 1)))
    plan = plan_grasps(scene, grasps)
    start = measure_states(
        scene, scene_qpos(scene, plan.q_pre, np.asarray(obj_qpos).reshape(-1, 7))
    )
    ok = plan.reachable & ~(start.robot_table | start.robot_object)
    return ok, plan


@dataclass(frozen=True)
class Execution:
    """Outcomes of B x G grasps (arrays (B, G) flattened to (B * G,) in `outcomes`) and the
    IK plan; seconds spent in IK, the rollout and the measurements."""

    outcomes: Outcomes
    plan: GraspPlan
    shape: tuple[int, int]
    seconds: dict[str, float]


@dataclass(frozen=True)
class _Prepared:
    """One object's grasps planned, their first states and controls (`_prepare`)."""

    scene: Scene
    grasps: np.ndarray  # (B * G, 4, 4)
    shape: tuple[int, int]
    valid: np.ndarray  # (B * G,)
    plan: GraspPlan
    qpos0: np.ndarray  # (B * G, nq) at the pre-grasp
    start: object  # measure_states of qpos0
    run: np.ndarray  # (B * G,) rows simulated for real
    bad_start: np.ndarray
    rows: np.ndarray  # rows handed to the engine
    start_q: np.ndarray  # (len(rows), nq)
    ctrl: np.ndarray  # (len(rows), T, nu)
    record: tuple[int, ...]
    seconds_ik: float


def _prepare(scene: Scene, obj_qpos, grasps, valid, impl: str, settle_invalid) -> _Prepared:
    grasps = np.asarray(grasps, np.float64)
    B, G = grasps.shape[:2]
    valid = np.ones((B, G), bool) if valid is None else np.asarray(valid, bool)
    obj7 = np.repeat(np.asarray(obj_qpos, np.float64).reshape(B, 7), G, axis=0)
    t0 = time.perf_counter()
    plan = plan_grasps(scene, grasps.reshape(-1, 4, 4))
    t1 = time.perf_counter()
    qpos0 = scene_qpos(scene, plan.q_pre, obj7)
    start = measure_states(scene, qpos0)
    bad_start = np.zeros(B, bool) if settle_invalid is None else np.asarray(settle_invalid, bool)
    bad_start = np.repeat(bad_start, G)
    run = valid.ravel() & plan.reachable & ~(start.robot_table | start.robot_object) & ~bad_start
    rows = np.flatnonzero(run) if impl == "c" else np.arange(B * G)
    run_plan = plan if impl == "c" else _stay(plan, run, initial_pose(scene))
    ctrl = grasp_controls(scene, run_plan)[rows]
    start_q = scene_qpos(scene, run_plan.q_pre, obj7)[rows]  # padded rows start at rest too
    return _Prepared(scene, grasps.reshape(-1, 4, 4), (B, G), valid.ravel(), plan, qpos0, start,
                     run, bad_start, rows, start_q, ctrl, tuple(schedule(scene).record),
                     t1 - t0)  # fmt: skip


def _finish(p: _Prepared, out, seconds_rollout: float) -> Execution:
    """The outcomes of a prepared object's grasps from its rollout (None: no row ran)."""
    n = len(p.qpos0)
    qpos_ends = np.repeat(p.qpos0[:, None], len(PHASES), axis=1)
    invalid = np.zeros(n, bool)
    if out is not None:
        qpos_ends[p.rows], invalid[p.rows] = out.qpos, out.invalid
    invalid = (invalid & p.run) | p.bad_start
    t2 = time.perf_counter()
    ends = {ph: measure_states(p.scene, np.where(p.run[:, None], qpos_ends[:, i], p.qpos0))
            for i, ph in enumerate(PHASES)}  # fmt: skip
    outcomes = classify(p.scene, p.start, ends, invalid, p.plan.reachable, p.valid,
                        p.grasps[:, :3, 3])  # fmt: skip
    seconds = {"ik": p.seconds_ik, "rollout": seconds_rollout,
               "measure": time.perf_counter() - t2}  # fmt: skip
    return Execution(outcomes, p.plan, p.shape, seconds)


def execute_grasps(scene: Scene, obj_qpos, grasps, valid=None, impl: str = "c",
                   settle_invalid=None) -> Execution:  # fmt: skip
    """Execute grasps (B, G, 4, 4) (world frame) on objects at free-joint qpos (B, 7).

    valid (B, G) bool marks real grasps (padding is "no_grasp"); settle_invalid (B,) marks
    trials whose settling blew up (all their grasps are "invalid", none is run). Rows that
    are unreachable or collide at the pre-grasp are not simulated; for impl "jax"/"warp" they
    are padded with a still arm so the jitted shapes stay fixed. The outcome does not depend
    on the impl (up to MJX's float32 arithmetic).
    """
    check_impl(impl)
    p = _prepare(scene, obj_qpos, grasps, valid, impl, settle_invalid)
    t = time.perf_counter()
    out = None
    if len(p.rows):
        out = engines.rollout(scene, p.start_q, np.zeros((len(p.rows), scene.model.nv)),
                              p.ctrl, p.record, impl)  # fmt: skip
    return _finish(p, out, time.perf_counter() - t)


def execute_many(jobs) -> list[Execution]:
    """`execute_grasps` with impl "jax" for several objects at once: jobs are (scene,
    obj_qpos, grasps, valid, settle_invalid) tuples whose scenes are of one structure
    (objects padded to one hull count: `scene.padded_scene_for`). Every object's grasps are
    planned apart, then all their rows go through one MJX program in one batch
    (`many_objects.rollout_many`), which a sweep over objects compiles once. Each Execution's
    "rollout" seconds are the shared rollout's."""
    preps = [_prepare(scene, o, g, v, "jax", b) for scene, o, g, v, b in jobs]
    if not preps:
        return []
    record = preps[0].record
    if any(p.record != record for p in preps):
        raise ValueError("execute_many: the scenes' phase schedules differ")
    which = np.concatenate([np.full(len(p.rows), i) for i, p in enumerate(preps)])
    nv = preps[0].scene.model.nv
    t = time.perf_counter()
    out = rollout_many([p.scene for p in preps],
                               np.concatenate([p.start_q for p in preps]),
                               np.zeros((len(which), nv)),
                               np.concatenate([p.ctrl for p in preps]), which, record)  # fmt: skip
    seconds = time.perf_counter() - t
    results, at = [], 0
    for p in preps:
        part = engines.Rollout(out.qpos[at : at + len(p.rows)], out.qvel[at : at + len(p.rows)],
                               out.invalid[at : at + len(p.rows)])  # fmt: skip
        at += len(p.rows)
        results.append(_finish(p, part, seconds))
    return results


def precompile_executions(jobs, impl: str = "jax") -> float:
    """Compile ahead, in parallel, the rollouts that `execute_grasps` will run: jobs are
    (scene, B * G) pairs, the grasp count of each later call (impl "jax"/"warp" simulate
    every row, padded or not, so the shapes are known before planning). Returns the wall
    seconds (0 for impl "c")."""
    return engines.precompile([(scene, rows, schedule(scene).record) for scene, rows in jobs],
                              impl)  # fmt: skip


def trial_rng(seed: int, trial: int) -> np.random.Generator:
    """The random generator of trial `trial` of run `seed` (placement, then sensor noise)."""
    return np.random.default_rng([int(seed), int(trial)])
