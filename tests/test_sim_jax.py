"""MJX (impl "jax") and MuJoCo's C engine (impl "c") give the same outcome on the same trial.

MJX on a CPU is slow (~30 ms a step for this scene, ~1 min to compile), so the trial here is
the centred top grasp of the box with every phase shortened (~0.5 s of simulation, 260
steps): the same scene, IK, controls and success rule as a full trial.
"""

import contextlib
from functools import partial

import numpy as np
import pytest

from jaxgrasp.sim import engines, many_objects, trials
from jaxgrasp.sim.config import PhaseConfig, SimConfig, SuccessRule
from jaxgrasp.sim.phases import schedule
from jaxgrasp.sim.scene import scene_for

SHORT = SimConfig(
    phases=PhaseConfig(
        settle=0.1, pregrasp=0.02, approach=0.06, approach_move=0.05, pregrasp_offset=0.01,
        close=0.2, close_ramp=0.1, lift=0.16, lift_move=0.12, lift_height=0.03, hold=0.08,
        shake=0.04, shake_amplitude=0.0002, shake_hz=25.0,
    ),
    success=SuccessRule(min_lift=0.015),
)  # fmt: skip
TOP_DOWN = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


@pytest.mark.slow
def test_jax_and_c_give_the_same_outcome(menagerie_root):
    scene = scene_for("box", SHORT)
    T = np.eye(4)
    T[2, 3] = trials.SETTLE_DROP
    obj, bad = trials.settle(scene, T[None], impl="c")
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = TOP_DOWN, [0.0, 0.0, 0.095]
    c = trials.execute_grasps(scene, obj, G[None, None], impl="c").outcomes
    # MJX's rollout compiled ahead (as a sweep does); the execution then uses that executable
    assert trials.precompile_executions([(scene, 1)], "c") == 0.0
    assert trials.precompile_executions([(scene, 1)], "jax") > 0.0
    run = engines._mjx_runner(scene, "jax", schedule(scene).record, "early")
    assert list(run.compiled) == [(1, schedule(scene).total)]
    j = trials.execute_grasps(scene, obj, G[None, None], impl="jax").outcomes
    assert run.jitted._cache_size() == 0  # nothing traced or compiled at the call
    assert c.success[0] and j.success[0]
    assert list(c.cause) == list(j.cause) == [None]
    np.testing.assert_allclose(j.lift, c.lift, atol=2e-3)
    np.testing.assert_allclose(j.slip, c.slip, atol=2e-3)
    np.testing.assert_array_equal(j.pads_end, c.pads_end)


@pytest.mark.slow
def test_early_exit_linesearch_gives_mjx_own_bits(menagerie_root):
    """MJX's solver traced with the early-exit line search steps the same states, bit for
    bit, as with MJX's own fixed-length one (worlds in contact: the box pinched and lifted)."""
    import jax
    from mujoco import mjx

    from jaxgrasp.sim.arm import plan_grasps
    from jaxgrasp.sim.phases import grasp_controls

    scene = scene_for("box", SHORT)
    T = np.eye(4)
    T[2, 3] = trials.SETTLE_DROP
    obj, _ = trials.settle(scene, T[None], impl="c")
    G = np.tile(np.eye(4), (2, 1, 1))
    G[:, :3, :3] = TOP_DOWN
    G[:, :3, 3] = [[0.0, 0.0, 0.095], [0.0, 0.01, 0.09]]
    plan = plan_grasps(scene, G)
    ctrl = grasp_controls(scene, plan)
    q0 = trials.scene_qpos(scene, plan.q_pre, np.repeat(obj, 2, axis=0))
    start = ctrl.shape[1] - 40  # into the lift: pads, object and table in contact
    mid = engines.rollout(scene, q0, np.zeros((2, scene.model.nv)), ctrl[:, :start], [start])
    qp, qv, c = mid.qpos[:, 0], mid.qvel[:, 0], ctrl[:, start : start + 12]

    mx = engines.mjx_model(scene, "jax")
    own = str(jax.make_jaxpr(lambda d: mjx.step(mx, d))(mjx.make_data(mx)))
    with engines.early_exit_linesearch():  # a new function: traced anew
        patched = str(jax.make_jaxpr(lambda d: mjx.step(mx, d))(mjx.make_data(mx)))
    assert patched.count("while[") == own.count("while[") + 1  # the line search's scan
    assert patched.count("scan[") == own.count("scan[") - 1

    mjx_own = engines.rollout(scene, qp, qv, c, [6, 12], "jax", linesearch="mjx")
    early = engines.rollout(scene, qp, qv, c, [6, 12], "jax", linesearch="early")
    for f in ("qpos", "qvel", "invalid"):
        np.testing.assert_array_equal(getattr(early, f), getattr(mjx_own, f))
    assert np.isfinite(early.qpos).all() and not early.invalid.any()
    assert np.abs(early.qvel).max() > 1e-3  # the worlds move: pads and object in contact


def _three_piece_block():
    """A 6 x 5 x 8 cm block in three convex pieces side by side along x, of 8, 12 and 6
    vertices (a box, a box with a chamfered top, a wedge): hulls of unequal sizes, one under
    the box's 8 vertices (MJX swaps that box-mesh pair)."""
    import trimesh

    from jaxgrasp.sim.objects import sim_object_from_hulls

    w, h = 0.025, 0.04

    def prism(x0, x1, top_inset=0.0):
        lo = [[x, y, -h] for x in (x0, x1) for y in (-w, w)]
        if not top_inset:
            return np.array(lo + [[x, y, h] for x in (x0, x1) for y in (-w, w)])
        mid = [[x, y, h - 0.01] for x in (x0, x1) for y in (-w, w)]
        top = [[x, y, h] for x in (x0, x1) for y in (-w + top_inset, w - top_inset)]
        return np.array(lo + mid + top)

    wedge = np.array([[x, y, z] for y in (-w, w) for x, z in ((0.01, -h), (0.03, -h),
                                                               (0.01, h))])  # fmt: skip
    hulls = [prism(-0.03, -0.01), prism(-0.01, 0.01, top_inset=0.008), wedge]
    mesh = trimesh.util.concatenate([trimesh.convex.convex_hull(v) for v in hulls])
    return sim_object_from_hulls("three_pieces", mesh, hulls)


@pytest.mark.slow
def test_batched_hulls_give_mjx_own_contacts(menagerie_root):
    """MJX's collision with the object's hulls batched (one call per collision function)
    gives MJX's per-mesh contacts, in MJX's order, on states of a real pinch and lift."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver as cd

    from jaxgrasp.sim import hull_batch
    from jaxgrasp.sim.arm import plan_grasps
    from jaxgrasp.sim.phases import grasp_controls
    from jaxgrasp.sim.scene import build_scene

    scene = build_scene(_three_piece_block(), SHORT)
    T = np.eye(4)
    T[2, 3] = 0.04 + trials.SETTLE_DROP
    obj, _ = trials.settle(scene, T[None], impl="c")
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = TOP_DOWN, obj[0, :3] + [0.0, 0.0, 0.015]
    plan = plan_grasps(scene, G[None])
    ctrl = grasp_controls(scene, plan)
    q0 = trials.scene_qpos(scene, plan.q_pre, obj)
    ends = list(schedule(scene).record)
    out = engines.rollout(scene, q0, np.zeros((1, scene.model.nv)), ctrl, ends)
    qpos = jnp.asarray(out.qpos[0], jnp.float32)  # after each phase: pads on the pieces

    mx = engines.mjx_model(scene, "jax")
    keys = list(cd._geom_groups(mx))
    plan_ = hull_batch._plan(mx, keys, cd)
    assert len({tag for tag, _, _ in plan_.values()}) == 3  # plane, capsule and box pairs
    assert len(plan_) == 3 * 3 - 1  # every hull group but the wedge's box pair (alone)

    def contacts(q):
        d = mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q))
        c = cd.collision(mx, d)._impl.contact
        return c.dist, c.pos, c.frame, c.geom

    own = jax.jit(jax.vmap(contacts))(qpos)
    with hull_batch.batched_hulls():
        batched = jax.jit(jax.vmap(contacts))(qpos)
    np.testing.assert_array_equal(batched[3], own[3])  # the same pairs in the same slots
    for a, b in zip(batched[:3], own[:3], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    geom = np.asarray(own[3])
    pads = np.isin(geom, scene.pad_geoms).any(axis=-1) & (np.asarray(own[0]) < 0)
    assert pads.any()  # the comparison covers pad contacts on the pieces


@pytest.mark.slow
def test_rollout_many_steps_each_object_as_its_own_scene(menagerie_root):
    """One compiled MJX program for several objects (`rollout_many`: hulls padded to
    one count, the object's data per world) treats each world as the object's own scene: on
    a state of a pinch and lift of the box padded to the block's hull count, the same
    contacts and accelerations as the box's own MJX model; and the program steps both
    worlds."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from jaxgrasp.sim import hull_batch
    from jaxgrasp.sim.arm import plan_grasps
    from jaxgrasp.sim.objects import pad_hulls, sim_object
    from jaxgrasp.sim.phases import grasp_controls
    from jaxgrasp.sim.scene import build_scene

    block = _three_piece_block()
    box = pad_hulls(sim_object("box"), len(block.hulls))
    assert len(box.hulls) == 3 and box.mass == sim_object("box").mass
    scenes = [build_scene(block, SHORT), build_scene(box, SHORT)]
    starts, ctrls = [], []
    for scene in scenes:
        half = -np.concatenate(scene.obj.hulls)[:, 2].min()
        T = np.eye(4)
        T[2, 3] = half + trials.SETTLE_DROP
        obj, _ = trials.settle(scene, T[None], impl="c")
        G = np.eye(4)
        G[:3, :3], G[:3, 3] = TOP_DOWN, obj[0, :3] + [0.0, 0.0, half - 0.025]
        plan = plan_grasps(scene, G[None])
        assert plan.reachable.all()
        ctrl = grasp_controls(scene, plan)
        q0 = trials.scene_qpos(scene, plan.q_pre, obj)
        start = ctrl.shape[1] - 40  # into the lift: pads, object and table in contact
        mid = engines.rollout(scene, q0, np.zeros((1, scene.model.nv)), ctrl[:, :start],
                              [start])  # fmt: skip
        starts.append((mid.qpos[:, 0], mid.qvel[:, 0]))
        ctrls.append(ctrl[:, start : start + 12])

    def forward(mx, data, q, v):  # MJX's forward pass, the hulls' data from `data` if given
        d = mjx.make_data(mx).replace(qpos=q, qvel=v)
        with hull_batch.hull_data(run.mesh_ids, data) if data else contextlib.nullcontext():
            d = mjx.forward(mx, d)
        c = d._impl.contact
        return c.dist, c.pos, c.frame, c.geom, d.qacc

    run = many_objects.many_runner(tuple(scenes), (6, 12))
    assert "body_mass" in run.tables and "geom_rbound" in run.tables
    # World 1, the padded box, through the block's model with the box's fields and hulls
    # gathered by a traced index (world 0 gathers the model's own values).
    q, v = (jnp.asarray(x[0], jnp.float32) for x in starts[1])
    with hull_batch.batched_hulls():
        own = jax.jit(partial(forward, engines.mjx_model(scenes[1], "jax"), None))(q, v)
        many = jax.jit(lambda q, v, k: forward(*run.world(k), q, v))(q, v, jnp.int32(1))
    np.testing.assert_array_equal(many[3], own[3])  # the same pairs in the same slots
    for a, b in zip(many[:3], own[:3], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(many[4], own[4], rtol=1e-4, atol=1e-2)
    assert (np.asarray(own[0]) < 0).any()  # in contact

    qp = np.concatenate([s[0] for s in starts])
    qv = np.concatenate([s[1] for s in starts])
    many = many_objects.rollout_many(scenes, qp, qv, np.concatenate(ctrls), [0, 1], [6, 12])
    assert not many.invalid.any() and np.isfinite(many.qpos).all()
    # Against each scene's own MJX rollout (not run here: another compile each) 12 steps
    # differed by up to 6e-5 (block) and 5e-4 (box) in qpos on the 2-core CPU: float32
    # rounding of two programs, grown by stiff contacts (the wrist's and hand's bounding
    # capsules sit 2-3.6 cm into the box's top in these states).
    assert np.abs(many.qvel).max() > 1e-3  # the worlds move
    with pytest.raises(ValueError, match="one structure"):
        many_objects.rollout_many([scenes[0], build_scene(sim_object("box"), SHORT)], qp, qv,
                             np.concatenate(ctrls), [0, 1], [6, 12])  # fmt: skip
