"""The grasps and settled placements that the simulation benchmarks execute (bench/sim.py).

Two kinds of worlds, both of the real trial scene (docs/sim_protocol.md), world frame, m:

- `make_worlds`: N grasp executions of one object for the step-rate benchmark: the object at
  random settled poses, a top grasp over each (`top_grasp`), planned by the batched IK, with
  its phase controls (pregrasp, approach, close, lift, hold).
- `sweep_setup`: the simulation half of Table I (eval/table1.py's execution stage): B settled
  placements x G grasps that the planner accepts (`sweep_grasps`), optionally kept in an
  .npz so that a later run (e.g. on another machine) executes the very same grasps;
  `one_program_jobs` pads every object to one hull count for `trials.execute_many`.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import numpy as np

from jaxgrasp.atomic import atomic_path

# A top grasp's rotation: approach straight down (-z), closing along +y, hand axis along +x.
TOP_DOWN = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)
TOP_GRASP_DEPTH_M = 0.025  # the top grasp's TCP below the object's top
SWEEP_CANDIDATES = 1000  # antipodal candidates per object for the sweep, best first
SWEEP_CLOUD_POINTS = 4096  # surface points of the object's mesh the candidates come from
# `many_objects.rollout_many` (one MJX program for all objects) takes objects of >= 2 hulls.
MIN_PADDED_HULLS = 2


def top_grasp(scene, obj7) -> np.ndarray:
    """A top grasp T_world_grasp (4, 4) over the settled object (qpos obj7 (7,)): its TCP
    over the centre of the object's bounding box, 2.5 cm below its top (at least 2 cm above
    the table), closing across its narrower horizontal side."""
    from jaxgrasp.sim.trials import object_pose

    T = object_pose(obj7)
    pts = np.asarray(scene.obj.mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ext = hi[:2] - lo[:2]
    c = 0.5 * (lo + hi)
    yaw = 0.0 if ext[1] <= ext[0] else np.pi / 2  # close along the shorter horizontal side
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    G = np.eye(4)
    G[:3, :3] = Rz @ TOP_DOWN
    G[:3, 3] = [c[0], c[1], max(hi[2] - TOP_GRASP_DEPTH_M, 0.02)]
    return G


def make_worlds(scene, n: int, placements: int, seed: int):
    """n grasp executions: (qpos0 (n, nq), controls (n, T, nu), the schedule's recorded steps
    (list), the share of the top grasps the IK reached). min(n, placements) random placements
    are settled by the C engine (those that fail to settle dropped, unless all do) and tiled
    over the n worlds."""
    from jaxgrasp.sim.arm import plan_grasps
    from jaxgrasp.sim.phases import grasp_controls, schedule
    from jaxgrasp.sim.trials import random_placement, scene_qpos, settle

    rng = np.random.default_rng(seed)
    k = min(n, placements)
    placed = np.stack([random_placement(scene, rng) for _ in range(k)])
    obj7, bad = settle(scene, placed, "c")
    obj7 = obj7[~bad] if (~bad).any() else obj7
    grasps = np.stack([top_grasp(scene, q) for q in obj7])
    plan = plan_grasps(scene, grasps)
    idx = np.resize(np.arange(len(obj7)), n)
    ctrl = grasp_controls(scene, plan)[idx]
    qpos0 = scene_qpos(scene, plan.q_pre[idx], obj7[idx])
    sch = schedule(scene)
    return qpos0, ctrl, list(sch.record), float(plan.reachable.mean())


def sweep_grasps(scene, obj7, per: int, seed: int) -> tuple[np.ndarray, float]:
    """(B, per, 4, 4) world-frame grasps that the planner accepts (`trials.feasible_grasps`)
    for the B placements obj7 (B, 7), as Table I executes them: antipodal candidates on the
    object's surface (`detect_grasps` on SWEEP_CLOUD_POINTS points of its mesh, best first),
    moved with each placement, the first `per` feasible ones (repeated when fewer; with
    none, the top grasp, refused like a real one). Also the share of candidates that were
    feasible (mean over placements)."""
    from jaxgrasp.data.views import complete_cloud
    from jaxgrasp.grasp.detect import DetectConfig, detect_grasps
    from jaxgrasp.sim.trials import feasible_grasps, object_pose

    cloud = complete_cloud(scene.obj.mesh, SWEEP_CLOUD_POINTS).astype(np.float32)
    config = DetectConfig(scorer="antipodal", num=SWEEP_CANDIDATES)
    cands = detect_grasps(cloud, None, config, key=seed).poses  # the object's frame
    out, shares = np.zeros((len(obj7), per, 4, 4)), []
    for b, q in enumerate(obj7):
        world = object_pose(q) @ cands
        ok, _ = feasible_grasps(scene, np.repeat(q[None], len(world), axis=0), world)
        shares.append(ok.mean() if len(ok) else 0.0)
        pick = world[ok][:per] if ok.any() else top_grasp(scene, q)[None]
        out[b] = pick[np.resize(np.arange(len(pick)), per)]
    return out, float(np.mean(shares))


def scene_signature(scene) -> np.ndarray:
    """What a stored sweep setup depends on beyond the object's name: the model's sizes, the
    object's hull count and total mass (float64)."""
    m = scene.model
    return np.array([m.nq, m.nbody, m.ngeom, len(scene.obj.hulls), float(m.body_mass.sum())])


class SweepSetup(NamedTuple):
    """One object's sweep: settled object qpos (B, 7), settle-invalid (B,) bool, grasps
    (B, G, 4, 4) world frame, the share of candidates that were feasible, and the seconds
    the setup took (0 when read from a file)."""

    obj7: np.ndarray
    bad: np.ndarray
    grasps: np.ndarray
    feasible: float
    seconds: float


def _read_setups(cache: str | None) -> dict[str, np.ndarray]:
    if not cache or not os.path.exists(cache):
        return {}
    with np.load(cache) as z:
        return {k: z[k] for k in z.files}


def sweep_setup(scene, name: str, trials: int, per: int, seed: int,
                cache: str | None = None) -> SweepSetup:  # fmt: skip
    """`trials` random placements of object `name` settled by the C engine, then
    `sweep_grasps` (`per` grasps each).

    With `cache` (an .npz), an object already in it for the same trials, grasps, seed and
    scene (`scene_signature`) is read from it instead (seconds 0); a new or changed one is
    computed and stored beside the others. The file is replaced atomically
    (`jaxgrasp.atomic`), so an interrupted run leaves the last whole file."""
    from jaxgrasp.sim.trials import random_placement, settle

    key = f"{name}/{trials}x{per}/seed{seed}"
    stored = _read_setups(cache)
    same_scene = np.array_equal(stored.get(f"{key}/scene", []), scene_signature(scene))
    if f"{key}/grasps" in stored and same_scene:
        feasible = float(stored[f"{key}/feasible"])
        return SweepSetup(stored[f"{key}/obj7"], stored[f"{key}/bad"], stored[f"{key}/grasps"],
                          feasible, 0.0)  # fmt: skip
    t = time.perf_counter()
    rng = np.random.default_rng(seed)  # placements only; candidates draw from `seed`
    placed = np.stack([random_placement(scene, rng) for _ in range(trials)])
    obj7, bad = settle(scene, placed, "c")
    grasps, feasible = sweep_grasps(scene, obj7, per, seed)
    seconds = time.perf_counter() - t
    if cache:
        stored.update({f"{key}/obj7": obj7, f"{key}/bad": bad, f"{key}/grasps": grasps,
                       f"{key}/feasible": np.float64(feasible),
                       f"{key}/scene": scene_signature(scene)})  # fmt: skip
        # compressed (the grasps of 10 objects add up); `atomic.write_npz` does not compress
        with atomic_path(cache) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, **stored)
    return SweepSetup(obj7, bad, grasps, feasible, seconds)


def one_program_jobs(setups) -> tuple[list[tuple], int]:
    """`trials.execute_many` jobs for every object in one MJX program: setups are
    (name, scene, SweepSetup) triples; each object's scene is padded to the largest hull
    count (`scene.padded_scene_for`, at least MIN_PADDED_HULLS). Returns the jobs and that
    count."""
    from jaxgrasp.sim.scene import padded_scene_for

    hulls = max(len(scene.obj.hulls) for _, scene, _ in setups)
    jobs = [(padded_scene_for(name, max(hulls, MIN_PADDED_HULLS)), s.obj7, s.grasps, None, s.bad)
            for name, _, s in setups]  # fmt: skip
    return jobs, hulls
