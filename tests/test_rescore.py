"""Algorithm 1 (jaxgrasp.grasp.rescore) and its contact box on hand-built clouds whose
answers are known.

Boxes are built from a known rotation and half extents; references work in that frame with
numpy, never through the module's own box frame. Shapes are kept to a few (G = 4, N = 512).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxgrasp.errors import InputError
from jaxgrasp.grasp import contact_box as cb
from jaxgrasp.grasp import rescore as rs
from jaxgrasp.grasp import robust as rb
from jaxgrasp.grasp import scorers

N = 512
# A 2F-85-like closing region: 85 mm opening (y), 20 mm finger depth (x), 10 mm pad half-height.
HALF = np.array([0.01, 0.0425, 0.005])
# Grasp-frame corner signs: 4 corners of the -y finger face, then 4 of the +y face.
SIGNS = np.array([[sx, sy, sz] for sy in (-1, 1) for sx in (-1, 1) for sz in (-1, 1)], float)


def make_box(center, rot, half=HALF, perm=None):
    """8 corners (8, 3) of the box centre + rot @ (signs * half), optionally reordered."""
    corners = np.asarray(center) + (SIGNS * half) @ np.asarray(rot).T
    return (corners if perm is None else corners[perm]).astype(np.float32)


def np_inside(points, center, rot, half):
    """Reference crop: coordinates in the box's own (known) frame, float64."""
    local = (np.asarray(points, np.float64) - center) @ np.asarray(rot, np.float64)
    return np.all(np.abs(local) <= half, axis=1)


def local_to_world(local, center, rot):
    return (np.asarray(center) + np.asarray(local) @ np.asarray(rot).T).astype(np.float32)


@pytest.fixture(scope="session")
def scene():
    """Four rotated boxes (shuffled corner orders) and a cloud of N points around them."""
    rng = np.random.default_rng(0)
    rots = Rotation.random(4, random_state=1).as_matrix()
    centers = rng.uniform(-0.03, 0.03, (4, 3)) + [0.5, 0.0, 0.1]
    cps = np.stack(
        [make_box(c, r, perm=rng.permutation(8)) for c, r in zip(centers, rots, strict=True)]
    )
    points = (rng.uniform(-0.06, 0.06, (N, 3)) + [0.5, 0.0, 0.1]).astype(np.float32)
    return dict(rots=rots, centers=centers, cps=cps, points=points, rng=rng)


def test_box_frame_recovers_a_shuffled_rotated_box(scene):
    for cps, rot, c in zip(scene["cps"], scene["rots"], scene["centers"], strict=True):
        center, axes, half = (np.asarray(x) for x in cb.box_frame(jnp.asarray(cps)))
        np.testing.assert_allclose(center, c, atol=1e-6)
        np.testing.assert_allclose(half, np.sort(HALF)[::-1], atol=1e-6)
        # axes are the box's own axes, longest first, up to sign
        np.testing.assert_allclose(np.abs(axes @ rot), np.eye(3)[[1, 0, 2]], atol=1e-5)
        assert np.linalg.det(axes) == pytest.approx(1.0, abs=1e-5)


def test_crop_mask_rotated_box_faces(scene):
    rot, c = scene["rots"][0], scene["centers"][0]
    rng = np.random.default_rng(1)
    local = []
    for axis in range(3):  # just inside / just outside each of the 6 faces
        for sign in (-1.0, 1.0):
            for offset in (-1e-4, 1e-4):
                p = rng.uniform(-0.8, 0.8, 3) * HALF
                p[axis] = sign * (HALF[axis] + offset)
                local.append(p)
    local.append(0.999 * HALF)  # next to a corner, inside
    local = np.array(local)
    expected = np.all(np.abs(local) <= HALF, axis=1)
    assert expected.sum() == 7 and (~expected).sum() == 6
    pts = local_to_world(local, c, rot)
    got = np.asarray(cb.crop_mask(scene["cps"][0], pts))
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(got, np_inside(pts, c, rot, HALF))
    # a random cloud: the same as the numpy test in the box's frame
    got = np.asarray(cb.crop_mask(scene["cps"][0], scene["points"]))
    ref = np_inside(scene["points"], c, rot, HALF)
    assert ref.sum() > 0
    np.testing.assert_array_equal(got, ref)


def test_crop_masks_vmap_equals_single(scene):
    mask = np.zeros(N, bool)
    mask[::3] = True
    many = np.asarray(cb.crop_masks(scene["cps"], scene["points"], mask))
    assert many.shape == (4, N)
    for g in range(4):
        one = np.asarray(cb.crop_mask(scene["cps"][g], scene["points"], mask))
        np.testing.assert_array_equal(many[g], one)
        ref = np_inside(scene["points"], scene["centers"][g], scene["rots"][g], HALF) & mask
        np.testing.assert_array_equal(many[g], ref)


def two_grasp_cloud(rng, n_a=40, n_b=25, std_b=0.004):
    """Grasp A's box holds zero-std points, grasp B's box points of known std; rest outside."""
    rot_a, rot_b = Rotation.random(2, random_state=3).as_matrix()
    c_a, c_b = np.array([0.4, 0.0, 0.1]), np.array([0.4, 0.2, 0.1])
    pts_a = local_to_world(rng.uniform(-0.9, 0.9, (n_a, 3)) * HALF, c_a, rot_a)
    pts_b = local_to_world(rng.uniform(-0.9, 0.9, (n_b, 3)) * HALF, c_b, rot_b)
    far = (rng.uniform(-0.05, 0.05, (N - n_a - n_b, 3)) + [0.4, -0.3, 0.1]).astype(np.float32)
    points = np.concatenate([pts_a, pts_b, far])
    std = np.concatenate(
        [np.zeros(n_a), rng.uniform(0.5, 1.5, n_b) * std_b, rng.uniform(0.0, 0.01, len(far))]
    ).astype(np.float32)
    far_cps = make_box([0.4, -0.3, 0.1], np.eye(3))  # a third grasp on the far cloud
    cps = np.stack([make_box(c_a, rot_a), make_box(c_b, rot_b), far_cps, far_cps])
    return cps, points, std, (n_a, n_b)


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_zero_std_keeps_score_known_std_drops_exactly(reduction):
    cps, points, std, (n_a, n_b) = two_grasp_cloud(np.random.default_rng(2))
    scores = np.array([900.0, 800.0, 700.0, 600.0], np.float32)
    res = rs.rescore(scores, cps, points, std, scorers.W_U_GPD, reduction=reduction)
    s_prime = np.asarray(res.score_uncertainty)
    assert s_prime[0] == scores[0]  # exactly: every cropped point has std 0
    assert int(res.n_cropped[0]) == n_a and int(res.n_cropped[1]) == n_b
    std_b = std[n_a : n_a + n_b].astype(np.float64)
    penalty = std_b.sum() if reduction == "sum" else std_b.mean()
    np.testing.assert_allclose(res.std_sum[1], std_b.sum(), rtol=1e-6)
    np.testing.assert_allclose(s_prime[1], scores[1] - scorers.W_U_GPD * penalty, rtol=1e-6)
    np.testing.assert_array_equal(res.score, scores)


def test_other_reductions_of_the_same_crop():
    """max, predicted (seen points, std 0, left out of the mean) and pads (the std near the
    finger pads weighs most) against numpy on grasp B's box."""
    cps, points, std, (n_a, n_b) = two_grasp_cloud(np.random.default_rng(2))
    std[n_a : n_a + 5] = 0.0  # five of B's points were seen by the camera
    scores = np.array([900.0, 800.0, 700.0, 600.0], np.float32)
    b = slice(n_a, n_a + n_b)
    std_b = std[b].astype(np.float64)
    rot_b = Rotation.random(2, random_state=3).as_matrix()[1]
    y = (points[b] - np.array([0.4, 0.2, 0.1])) @ rot_b[:, 1]  # along B's closing axis
    pads = np.sum(std_b * np.exp(-(HALF[1] - np.abs(y)) / rs.PAD_DECAY_M))
    want = {"max": std_b.max(), "predicted": std_b[5:].mean(), "pads": pads,
            "mean": std_b.mean(), "sum": std_b.sum()}  # fmt: skip
    for reduction, u in want.items():
        res = rs.rescore(scores, cps, points, std, 1.0, reduction=reduction)
        np.testing.assert_allclose(res.uncertainty[1], u, rtol=1e-5, err_msg=reduction)
        np.testing.assert_allclose(res.score_uncertainty[1], scores[1] - u, rtol=1e-6)
        assert float(res.uncertainty[0]) == 0.0  # A's points are all known
    # the pad distance: 0 on a pad face, half the width midway between the pads
    d = np.asarray(rs.pad_distance(jnp.asarray(cps[1:2]), jnp.asarray(cps[1])))
    np.testing.assert_allclose(d, 0.0, atol=1e-6)
    mid = np.asarray(rs.pad_distance(jnp.asarray(cps[1:2]), jnp.asarray(cps[1].mean(0)[None])))
    np.testing.assert_allclose(mid, HALF[1], rtol=1e-5)


def test_uncertainty_reorders_two_grasps():
    cps, points, std, (n_a, n_b) = two_grasp_cloud(np.random.default_rng(4))
    # B scores higher but sits on uncertain points: 25 points x ~4 mm = ~0.1 m of std, so
    # W_U_PROB takes ~0.01 off it, more than the gap of 0.005.
    scores = np.array([0.700, 0.705, 0.10, 0.05], np.float32)
    res = rs.rescore(scores, cps, points, std, scorers.W_U_PROB)
    np.testing.assert_array_equal(res.rank_before, [1, 0, 2, 3])
    np.testing.assert_array_equal(res.rank_after[:2], [0, 1])
    assert int(res.order_after[0]) == 0 and int(res.order_before[0]) == 1
    # with w_u = 0 nothing moves
    res0 = rs.rescore(scores, cps, points, std, 0.0)
    np.testing.assert_array_equal(res0.rank_after, res0.rank_before)


def np_ranks(values, valid):
    keys = [(not v, -x, i) for i, (x, v) in enumerate(zip(values, valid, strict=True))]
    order = sorted(range(len(values)), key=lambda i: keys[i])
    rank = np.empty(len(values), int)
    rank[order] = np.arange(len(values))
    return rank, np.array(order)


def test_ranks_follow_s_prime_with_ties_and_invalid(scene):
    rng = np.random.default_rng(5)
    std = rng.uniform(0.0, 0.005, N).astype(np.float32)
    # ties: grasps 1 and 3 share a box and a score; grasp 2 is invalid with the best score
    cps = scene["cps"].copy()
    cps[3] = cps[1]
    scores = np.array([10.0, 50.0, np.nan, 50.0], np.float32)
    valid = np.array([True, True, False, True])
    res = rs.rescore(scores, cps, scene["points"], std, 100.0, grasp_mask=valid)
    s_prime = np.asarray(res.score_uncertainty)
    rank, order = np_ranks(np.where(valid, s_prime, 0.0), valid)
    np.testing.assert_array_equal(res.rank_after, rank)
    np.testing.assert_array_equal(res.order_after, order)
    assert int(res.rank_after[2]) == 3 and int(res.rank_before[2]) == 3
    assert int(res.rank_after[1]) < int(res.rank_after[3])  # tie: lower index first
    assert int(res.rank_before[1]) == 0 and int(res.rank_before[3]) == 1


def test_point_mask_and_empty_crop(scene):
    cps, points, std, (n_a, n_b) = two_grasp_cloud(np.random.default_rng(6))
    points, std = points.copy(), std.copy()
    mask = np.ones(N, bool)
    mask[n_a : n_a + 5] = False  # padding inside grasp B's box, garbage values
    std[n_a : n_a + 5] = np.nan
    scores = np.ones(4, np.float32)
    res = rs.rescore(scores, cps, points, std, 1.0, reduction="mean", point_mask=mask)
    assert int(res.n_cropped[1]) == n_b - 5
    np.testing.assert_allclose(res.std_sum[1], std[n_a + 5 : n_a + n_b].sum(), rtol=1e-6)
    # a grasp whose box holds no point: mean 0, score kept
    cps[3] = make_box([2.0, 2.0, 2.0], np.eye(3))
    res = rs.rescore(scores, cps, points, std, 1.0, reduction="mean", point_mask=mask)
    assert int(res.n_cropped[3]) == 0 and float(res.std_mean[3]) == 0.0
    assert float(res.score_uncertainty[3]) == 1.0


def test_rescore_composes_inside_jit(scene):
    std = np.full(N, 0.002, np.float32)
    scores = np.arange(4, dtype=np.float32)
    eager = rs.rescore(scores, scene["cps"], scene["points"], std, 10.0)
    jitted = jax.jit(lambda s, c, p, d: rs.rescore(s, c, p, d, 10.0))(
        scores, scene["cps"], scene["points"], std
    )
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_array_equal(a, b)


def np_occupancy(points, center, rot, half, cells):
    local = (np.asarray(points, np.float64) - center) @ rot
    inside = np.all(np.abs(local) <= half, axis=1)
    u = np.clip(np.floor((local[inside] + half) / (2 * half) * cells), 0, cells - 1).astype(int)
    return len({tuple(x) for x in u}) / cells**3


def sum_height(points, contact_points):
    """A non-geometric per-cloud quality: the mean z of each grasp's cropped points."""
    m = cb.crop_masks(contact_points, points)
    return jnp.sum(jnp.where(m, points[None, :, 2], 0.0), axis=1) / jnp.maximum(m.sum(1), 1)


def test_robust_score_matches_numpy_loop(scene):
    rng = np.random.default_rng(7)
    t, kappa = 6, 1.5
    # points near the boxes, jittered per sample by a few mm so crops change between samples
    base = np.concatenate(
        [
            local_to_world(rng.uniform(-1.2, 1.2, (N // 4, 3)) * HALF, c, r)
            for c, r in zip(scene["centers"], scene["rots"], strict=True)
        ]
    )
    samples = (base[None] + rng.normal(0.0, 0.003, (t, N, 3))).astype(np.float32)
    cps = scene["cps"]
    ref_q = np.array(
        [
            [
                np.sum(np_inside(s, c, r, HALF))
                for c, r in zip(scene["centers"], scene["rots"], strict=True)
            ]
            for s in samples
        ],
        float,
    )
    res = rb.robust_score(rb.crop_count, samples, cps, kappa=kappa)
    np.testing.assert_array_equal(res.quality, ref_q)
    np.testing.assert_allclose(res.score, ref_q.mean(0) - kappa * ref_q.std(0), rtol=1e-5)
    np.testing.assert_array_equal(res.rank, np_ranks(np.asarray(res.score), [True] * 4)[0])

    ref_occ = np.array(
        [
            [
                np_occupancy(s, c, r, HALF, rb.SUPPORT_CELLS)
                for c, r in zip(scene["centers"], scene["rots"], strict=True)
            ]
            for s in samples
        ]
    )
    assert ref_occ.std(0).max() > 0  # the samples really disagree
    res = rb.robust_score(rb.support_quality, samples, cps, None, kappa=kappa)
    np.testing.assert_allclose(res.quality, ref_occ, atol=1e-6)
    np.testing.assert_allclose(res.mean, ref_occ.mean(0), atol=1e-6)
    np.testing.assert_allclose(res.std, ref_occ.std(0), atol=1e-6)
    batched = rb.robust_score(rb.support_quality, samples, cps, None, kappa=kappa, sample_batch=4)
    np.testing.assert_allclose(batched.score, res.score, atol=1e-6)

    res = rb.robust_score(sum_height, samples, cps, kappa=0.0)
    ref = np.stack([np.asarray(sum_height(jnp.asarray(s), cps)) for s in samples])
    np.testing.assert_allclose(res.score, ref.mean(0), rtol=1e-6)


def test_default_w_u():
    assert scorers.default_w_u("gpd") == 1e5
    assert scorers.default_w_u("pointnet") == 0.1 and scorers.default_w_u("antipodal") == 0.1
    with pytest.raises(InputError, match="scorer"):
        scorers.default_w_u("graspnet")


def test_w_u_by_name():
    """DetectConfig's w_u takes "paper" (also None) and "rule" (the fitted values), a number
    as it is, and names the scorers with a rule when one has none."""
    from jaxgrasp.grasp.detect import DetectConfig

    for s in ("gpd", "pointnet"):
        assert DetectConfig(scorer=s).weight == DetectConfig(scorer=s, w_u="paper").weight
        assert DetectConfig(scorer=s, w_u="paper").weight == scorers.default_w_u(s)
        assert DetectConfig(scorer=s, w_u="rule").weight == scorers.get_scorer(s).w_u_rule
    assert DetectConfig(scorer="gpd", w_u=3.0).weight == 3.0
    with pytest.raises(InputError, match="no W_u rule is fitted for the scorer 'antipodal'"):
        DetectConfig(scorer="antipodal", w_u="rule")
    with pytest.raises(InputError, match="one of paper, rule"):
        DetectConfig(scorer="gpd", w_u="fitted")


def test_bad_inputs(scene):
    cps, pts = scene["cps"], scene["points"]
    s, std = np.ones(4, np.float32), np.full(N, 0.001, np.float32)
    nan_std, neg_std = std.copy(), std.copy()
    nan_std[3], neg_std[7] = np.nan, -0.001
    skewed = cps.copy()
    skewed[0, 0] += 0.005
    nan_cps = cps.copy()
    nan_cps[2, 5, 1] = np.nan
    cases = [
        (dict(scores=np.ones((4, 1))), "scores: expected shape"),
        (dict(scores=np.ones(3)), "contact_points: expected shape"),
        (dict(contact_points=cps[:, :6]), "contact_points: expected shape"),
        (dict(points=pts[:, :2]), "points: expected shape"),
        (dict(points=pts * 1000.0), "millimetres"),
        (dict(std=std[:-1]), "std: expected shape"),
        (dict(std=nan_std), "std: 1 NaN"),
        (dict(std=neg_std), "std: negative"),
        (dict(w_u=-1.0), "w_u: must be"),
        (dict(w_u=float("nan")), "w_u: must be"),
        (dict(w_u="big"), "w_u: expected a number"),
        (dict(reduction="median"), "reduction"),
        (dict(scores=np.array([1.0, np.nan, 1.0, 1.0])), "scores: 1 valid grasp"),
        (dict(contact_points=skewed), "grasp 0 do not form a box"),
        (dict(contact_points=nan_cps), "NaN or Inf in grasp 2"),
        (dict(point_mask=np.ones(N - 1, bool)), "point_mask: expected shape"),
        (dict(grasp_mask=np.ones(5, bool)), "grasp_mask: expected shape"),
    ]
    for change, message in cases:
        args = dict(scores=s, contact_points=cps, points=pts, std=std, w_u=1.0) | change
        with pytest.raises(InputError, match=message):
            rs.rescore(**args)
    # an invalid (padding) grasp may hold anything
    rs.rescore(
        np.array([1.0, np.nan, 1.0, 1.0]),
        skewed,
        pts,
        std,
        1.0,
        grasp_mask=[False, False, True, True],
    )
    with pytest.raises(InputError, match="kappa"):
        rb.robust_score(rb.crop_count, pts[None], cps, kappa=-1.0)
    with pytest.raises(InputError, match="samples: NaN"):
        rb.robust_score(rb.crop_count, np.stack([pts, pts + np.nan]), cps)
    with pytest.raises(InputError, match="samples: expected shape"):
        rb.robust_score(rb.crop_count, pts, cps)
    with pytest.raises(InputError, match="quality_fn"):
        rb.robust_score(lambda p, c: cb.crop_masks(c, p), pts[None], cps)
