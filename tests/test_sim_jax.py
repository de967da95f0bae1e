"""MJX (impl "jax") and MuJoCo's C engine (impl "c") give the same outcome on the same trial.

MJX on a CPU is slow (~30 ms a step for this scene, ~1 min to compile), so the trial here is
the centred top grasp of the box with every phase shortened (~0.5 s of simulation, 260
steps): the same scene, IK, controls and success rule as a full trial.
"""

import numpy as np
import pytest

from jaxgrasp.sim import trials
from jaxgrasp.sim.config import PhaseConfig, SimConfig, SuccessRule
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
    j = trials.execute_grasps(scene, obj, G[None, None], impl="jax").outcomes
    assert c.success[0] and j.success[0]
    assert list(c.cause) == list(j.cause) == [None]
    np.testing.assert_allclose(j.lift, c.lift, atol=2e-3)
    np.testing.assert_allclose(j.slip, c.slip, atol=2e-3)
    np.testing.assert_array_equal(j.pads_end, c.pads_end)
