"""The grasp stage's synthetic inputs (jaxgrasp.experiments.synthetic)."""

from __future__ import annotations

import numpy as np

from jaxgrasp.experiments.synthetic import FAR_STD_M, cloud_with_std, random_grasps
from jaxgrasp.grasp.rescore import rescore


def test_cloud_std_is_zero_on_the_seen_side_and_far_std_behind():
    pts, std = cloud_with_std("mug", 1000, 3)
    assert pts.shape == (1000, 3) and std.shape == (1000,)
    assert pts.dtype == np.float32 and std.dtype == np.float32
    far = pts[:, 0] < np.median(pts[:, 0])
    assert np.all(std[~far] == 0)
    assert np.all((std[far] >= FAR_STD_M[0]) & (std[far] <= FAR_STD_M[1]))
    again = cloud_with_std("mug", 1000, 3)
    np.testing.assert_array_equal(again[1], std)


def test_random_grasps_sit_on_the_cloud_and_rescore():
    pts, std = cloud_with_std("mug", 500, 0)
    scores, cps = random_grasps(pts, 12, 1)
    assert scores.shape == (12,) and cps.shape == (12, 8, 3)
    centres = np.asarray(cps).mean(axis=1)
    nearest = np.linalg.norm(centres[:, None] - pts[None], axis=-1).min(axis=1)
    assert np.all(nearest < 0.1)  # each grasp's contacts surround a cloud point
    np.testing.assert_array_equal(np.asarray(random_grasps(pts, 12, 1)[1]), np.asarray(cps))
    res = rescore(scores, cps, pts, std, 1.0)
    assert np.asarray(res.score_uncertainty).shape == (12,)
    assert np.all(np.asarray(res.score_uncertainty) <= np.asarray(scores) + 1e-6)  # S' = S - W_u U
