"""jaxgrasp.experiments.sim_sweep: a sweep setup computed once, kept in a file, read back
unchanged."""

import numpy as np

from jaxgrasp.experiments.sim_sweep import sweep_setup
from jaxgrasp.sim.config import PhysicsConfig, SimConfig
from jaxgrasp.sim.scene import scene_for


def test_sweep_setup_is_kept_and_reused(menagerie_root, tmp_path):
    scene = scene_for("box")
    cache = str(tmp_path / "setup.npz")
    obj7, bad, grasps, feasible, seconds = sweep_setup(scene, "box", 2, 3, 0, cache)
    assert seconds > 0 and obj7.shape == (2, 7) and bad.shape == (2,)
    assert grasps.shape == (2, 3, 4, 4) and 0 < feasible <= 1
    again = sweep_setup(scene, "box", 2, 3, 0, cache)
    assert again.seconds == 0.0  # read from the file
    for a, b in zip((obj7, bad, grasps, feasible), again[:4], strict=True):
        np.testing.assert_array_equal(a, b)
    # another seed is a new entry beside the first, which stays
    other = sweep_setup(scene, "box", 2, 3, 1, cache)
    assert other.seconds > 0
    with np.load(cache) as z:
        assert {"box/2x3/seed0/grasps", "box/2x3/seed1/grasps"} <= set(z.files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["setup.npz"]  # no temporary left
    # a changed scene (here a heavier box) is not served the stored setup
    heavier = scene_for("box", SimConfig(physics=PhysicsConfig(density=2000.0)))
    assert sweep_setup(heavier, "box", 2, 3, 0, cache).seconds > 0
