"""MJX (impl "jax") and MuJoCo's C engine (impl "c") give the same outcome on the same trial.

MJX on a CPU is slow (~30 ms a step for this scene, ~1 min to compile), so the trial here is
the centred top grasp of the box with every phase shortened (~0.5 s of simulation, 260
steps): the same scene, IK, controls and success rule as a full trial.
"""

import numpy as np
import pytest

from jaxgrasp.sim import engines, trials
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
    run = engines._mjx_runner(scene, "jax", tuple(schedule(scene).ends.values()), "early")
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

    mx = engines._mjx_model(scene, "jax")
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
