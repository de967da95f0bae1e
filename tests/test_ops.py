"""jaxgrasp.ops against brute-force numpy/scipy references.

Shapes are kept to a few (clouds of 512 and 2048 points) so compilation stays cheap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxgrasp import ops
from jaxgrasp.errors import InputError

SMALL, LARGE = 512, 2048
# Clouds sit away from the origin, as object clouds in a world frame do.
OFFSET = np.array([0.4, -0.3, 0.7], dtype=np.float32)


@pytest.fixture(scope="session")
def clouds():
    rng = np.random.default_rng(0)
    a = (rng.uniform(-0.1, 0.1, (SMALL, 3)) + OFFSET).astype(np.float32)
    b = (rng.uniform(-0.1, 0.1, (LARGE, 3)) + OFFSET).astype(np.float32)
    return a, b


def np_sq_dists(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def np_fps(points, n, mask, start):
    pts = np.asarray(points, np.float64)
    dmin = np.where(mask, np.inf, -np.inf)
    idx = [start]
    for _ in range(n - 1):
        dmin = np.minimum(dmin, ((pts - pts[idx[-1]]) ** 2).sum(-1))
        idx.append(int(np.argmax(dmin)))
    return np.array(idx)


def np_voxel(points, voxel_size, mask):
    pts = points[mask]
    origin = pts.min(0)
    keys = np.floor((pts - origin) / np.float32(voxel_size)).astype(np.int64)
    groups: dict[tuple, list] = {}
    for key, p in zip(map(tuple, keys), pts.astype(np.float64), strict=True):
        groups.setdefault(key, []).append(p)
    return np.array([np.mean(groups[key], axis=0) for key in sorted(groups)])


def np_pca(points, k):
    _, idx = cKDTree(points).query(points, k)
    nbrs = points[idx].astype(np.float64)
    centered = nbrs - nbrs.mean(1, keepdims=True)
    evals, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centered, centered) / k)
    return evecs[:, :, 0], evals[:, 0] / evals.sum(1)


# --- knn -------------------------------------------------------------------------------------


def test_knn_matches_kdtree_with_padded_chunks(clouds):
    a, b = clouds
    d2, idx = ops.knn(a, b, 8, chunk=200)  # 512 rows -> 3 chunks of 200, 88 padded
    ref_d, ref_i = cKDTree(b).query(a, 8)
    assert d2.shape == (SMALL, 8) and idx.dtype == jnp.int32
    np.testing.assert_allclose(np.sqrt(d2), ref_d, rtol=1e-5, atol=1e-7)
    assert np.mean(np.asarray(idx) == ref_i) > 0.999
    assert np.all(np.diff(np.asarray(d2), axis=1) >= 0)


def test_knn_ref_mask(clouds):
    a, b = clouds
    mask = np.random.default_rng(1).uniform(size=LARGE) < 0.3
    d2, idx = ops.knn(a, b, 8, ref_mask=mask, chunk=200)
    assert mask[np.asarray(idx)].all()
    valid = np.flatnonzero(mask)
    ref_d, ref_i = cKDTree(b[valid]).query(a, 8)
    np.testing.assert_allclose(np.sqrt(d2), ref_d, rtol=1e-5, atol=1e-7)
    assert np.mean(np.asarray(idx) == valid[ref_i]) > 0.999

    few = np.zeros(LARGE, bool)
    few[[3, 50, 700, 1500, 2000]] = True
    d2, idx = ops.knn(a, b, 8, ref_mask=few, chunk=200)
    assert np.isfinite(d2[:, :5]).all() and np.isinf(d2[:, 5:]).all()
    assert set(np.unique(np.asarray(idx)[:, :5])) == {3, 50, 700, 1500, 2000}


def test_knn_vmap_matches_single(clouds):
    a, b = clouds
    rng = np.random.default_rng(2)
    qs = np.stack([a, a[::-1], a + 0.01]).astype(np.float32)
    rs = np.stack([b, b + 0.02, rng.permutation(b)]).astype(np.float32)
    d2, idx = jax.vmap(lambda q, r: ops.knn(q, r, 8, chunk=200))(qs, rs)
    for i in range(3):
        ref_d, ref_i = cKDTree(rs[i]).query(qs[i], 8)
        np.testing.assert_allclose(np.sqrt(d2[i]), ref_d, rtol=1e-5, atol=1e-7)
        assert np.mean(np.asarray(idx[i]) == ref_i) > 0.999


def test_knn_rejects_bad_input(clouds):
    a, b = clouds
    with pytest.raises(InputError, match="k must be"):
        ops.knn(a, b[:4], 8)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        ops.knn(a[:, :2], b, 8)
    with pytest.raises(InputError, match="ref_mask"):
        ops.knn(a, b, 8, ref_mask=np.ones(7, bool))


# --- chamfer / fscore ------------------------------------------------------------------------


def test_chamfer_and_fscore_match_pairwise(clouds):
    a, b = clouds
    full = np_sq_dists(a, b)
    d1, d2 = full.min(1), full.min(0)
    ours1, ours2 = ops.nearest_sq_dists(a, b)
    np.testing.assert_allclose(ours1, d1, rtol=1e-5, atol=1e-10)
    np.testing.assert_allclose(ours2, d2, rtol=1e-5, atol=1e-10)
    l1 = (np.sqrt(d1).mean() + np.sqrt(d2).mean()) / 2
    np.testing.assert_allclose(ops.chamfer_l1(a, b), l1, rtol=1e-5)
    np.testing.assert_allclose(ops.chamfer_l2(a, b), d1.mean() + d2.mean(), rtol=1e-5)
    th = 0.01
    p, r = (np.sqrt(d1) < th).mean(), (np.sqrt(d2) < th).mean()
    np.testing.assert_allclose(ops.fscore(a, b, th), 2 * p * r / (p + r), rtol=1e-5)
    assert float(ops.fscore(a, b + 1.0, th)) == 0.0


def test_chamfer_masks(clouds):
    a, b = clouds
    rng = np.random.default_rng(3)
    ma, mb = rng.uniform(size=SMALL) < 0.6, rng.uniform(size=LARGE) < 0.4
    bad_b = b.copy()
    bad_b[~mb] = 1e3  # padding far away must not matter
    full = np_sq_dists(a[ma], b[mb])
    d1, d2 = full.min(1), full.min(0)
    np.testing.assert_allclose(
        ops.chamfer_l1(a, bad_b, ma, mb), (np.sqrt(d1).mean() + np.sqrt(d2).mean()) / 2, rtol=1e-5
    )
    np.testing.assert_allclose(ops.chamfer_l2(a, bad_b, ma, mb), d1.mean() + d2.mean(), rtol=1e-5)
    p, r = (np.sqrt(d1) < 0.01).mean(), (np.sqrt(d2) < 0.01).mean()
    np.testing.assert_allclose(ops.fscore(a, bad_b, 0.01, ma, mb), 2 * p * r / (p + r), rtol=1e-5)


def np_chamfer_l2_grad(a, b):
    """d CD-l2 / d a with the nearest assignments held fixed (a.e. exact)."""
    _, i1 = cKDTree(b).query(a)
    _, i2 = cKDTree(a).query(b)
    grad = 2 * (a - b[i1]) / len(a)
    np.add.at(grad, i2, 2 * (a[i2] - b) / len(b))
    return grad


def test_chamfer_gradients(clouds):
    a, b = clouds
    grad = jax.jit(jax.grad(ops.chamfer_l2))(a, b)
    assert np.isfinite(grad).all()
    np.testing.assert_allclose(grad, np_chamfer_l2_grad(a, b), rtol=1e-3, atol=1e-9)

    grad_fn = jax.jit(jax.value_and_grad(ops.chamfer_l1))
    _, g1 = grad_fn(a, b)
    direction = np.random.default_rng(4).normal(size=a.shape).astype(np.float32)
    direction /= np.linalg.norm(direction)
    h = 2e-4
    fd = (ops.chamfer_l1(a + h * direction, b) - ops.chamfer_l1(a - h * direction, b)) / (2 * h)
    np.testing.assert_allclose(np.sum(g1 * direction), fd, rtol=0.05)


def test_chamfer_l1_gradient_at_zero_distance(clouds):
    a, b = clouds
    b = b.copy()
    b[:SMALL] = a  # every point of a has an exact copy in b: d1 == 0
    value, grad = jax.jit(jax.value_and_grad(ops.chamfer_l1, argnums=(0, 1)))(a, b)
    assert np.isfinite(grad[0]).all() and np.isfinite(grad[1]).all()
    assert np.abs(grad[1]).sum() > 0  # the far points of b still pull
    np.testing.assert_allclose(value, np.sqrt(np_sq_dists(b, a).min(1)).mean() / 2, rtol=1e-5)


# --- farthest point sampling -----------------------------------------------------------------


def test_fps_matches_greedy_numpy(clouds):
    _, b = clouds
    idx = ops.farthest_point_sample(b, 128, start=5)
    np.testing.assert_array_equal(idx, np_fps(b, 128, np.ones(LARGE, bool), 5))
    np.testing.assert_array_equal(
        ops.fps_points(b, 128), b[np_fps(b, 128, np.ones(LARGE, bool), 0)]
    )


def test_fps_mask(clouds):
    _, b = clouds
    mask = np.random.default_rng(5).uniform(size=LARGE) < 0.5
    mask[0] = False  # start is masked: the first valid index replaces it
    idx = np.asarray(ops.farthest_point_sample(b, 128, mask=mask))
    assert mask[idx].all()
    np.testing.assert_array_equal(idx, np_fps(b, 128, mask, int(np.argmax(mask))))

    few = np.zeros(LARGE, bool)
    few[np.random.default_rng(6).choice(LARGE, 100, replace=False)] = True
    idx = np.asarray(ops.farthest_point_sample(b, 128, mask=few))
    assert few[idx].all()
    assert len(set(idx[:100])) == 100  # every valid point first, then repeats


def test_fps_vmap(clouds):
    a, _ = clouds
    batch = np.stack([a, a[::-1], a * 0.5]).astype(np.float32)
    idx = jax.vmap(lambda p: ops.farthest_point_sample(p, 64))(batch)
    for i in range(3):
        np.testing.assert_array_equal(idx[i], np_fps(batch[i], 64, np.ones(SMALL, bool), 0))


def test_fps_kernel_gives_the_scan_picks(clouds):
    """The GPU's Pallas FPS (run here in Pallas' interpreter) picks what the scan picks:
    masked starts, more samples than valid points, a cloud padded to a power of two, a
    sample count that is not one, and under vmap (a batch of clouds, as in training)."""
    from jaxgrasp.ops.fps import _fps, _fps_kernel

    a, b = clouds
    rng = np.random.default_rng(11)
    mask = rng.uniform(size=LARGE) < 0.7
    mask[3] = False
    few = np.zeros(SMALL, bool)
    few[rng.choice(SMALL, 40, replace=False)] = True
    odd = a[:300]
    for pts, m, start, n in ((b, mask, 3, 512), (a, few, 0, 64), (odd, np.ones(300, bool), 7, 96)):
        want = np.asarray(_fps(jnp.asarray(pts), jnp.asarray(m), start, n))
        got = np.asarray(_fps_kernel(jnp.asarray(pts), jnp.asarray(m), start, n, interpret=True))
        np.testing.assert_array_equal(got, want)
    batch = jnp.asarray(np.stack([a, a[::-1]]))
    ones = jnp.ones(SMALL, bool)
    got = jax.vmap(lambda p: _fps_kernel(p, ones, 0, 32, interpret=True))(batch)
    for i in range(2):
        want = np_fps(np.asarray(batch[i]), 32, np.ones(SMALL, bool), 0)
        np.testing.assert_array_equal(got[i], want)


# --- normals ---------------------------------------------------------------------------------


def test_normals_on_tilted_plane():
    rng = np.random.default_rng(7)
    R = np.asarray(ops.random_rotation(jax.random.key(3)))
    flat = np.c_[rng.uniform(-0.1, 0.1, (SMALL, 2)), np.zeros(SMALL)]
    pts = (flat @ R.T + OFFSET).astype(np.float32)
    true_n = R[:, 2]
    viewpoint = OFFSET - 0.5 * true_n  # on the -n side: normals must flip toward it
    normals, axis, curv = ops.estimate_normals(pts, 16, viewpoint=viewpoint)
    assert np.all(np.asarray(normals) @ true_n < -0.999)
    assert np.all(np.abs(np.sum(np.asarray(axis) * np.asarray(normals), 1)) < 1e-3)
    ref_n, ref_c = np_pca(pts, 16)
    assert np.all(np.abs(np.sum(ref_n * np.asarray(normals), 1)) > 0.999)
    assert np.all(np.asarray(curv) < 1e-5) and np.all(ref_c < 1e-5)

    # Half the slots as padding holding off-plane junk: must not change valid normals.
    mask = np.arange(SMALL) % 2 == 0
    junk = pts.copy()
    junk[~mask] += rng.normal(0, 0.05, (SMALL // 2, 3)).astype(np.float32)
    normals, _, curv = ops.estimate_normals(junk, 16, mask=mask, viewpoint=viewpoint)
    assert np.all(np.asarray(normals)[mask] @ true_n < -0.999)
    assert np.all(np.asarray(normals)[~mask] == 0) and np.all(np.asarray(curv)[mask] < 1e-5)


def test_radius_normals_match_a_kdtree_pca():
    """PCA over every point within r (GPD's normals): a KD-tree reference in float64, on a
    sphere far from the origin (the moments must stay well conditioned there)."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3000, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.05 + np.array([0.8, -0.4, 0.3])
    cam = np.array([2.0, 0.0, 1.5])
    normals, curv, count = ops.estimate_normals_radius(pts, 0.02, viewpoint=cam, chunk=512)
    nbrs = cKDTree(pts).query_ball_point(pts, 0.02)
    ref = np.zeros_like(pts)
    for i, nb in enumerate(nbrs):
        ref[i] = np.linalg.eigh(np.cov(pts[nb].T, bias=True))[1][:, 0]
    ref *= np.where(np.sum(ref * (cam - pts), 1) < 0, -1.0, 1.0)[:, None]
    cos = np.sum(np.asarray(normals) * ref, axis=1)
    assert cos.min() > np.cos(np.radians(0.5))  # same direction and sign
    np.testing.assert_array_equal(np.asarray(count), [len(nb) for nb in nbrs])
    radial = (pts - pts.mean(0)) / np.linalg.norm(pts - pts.mean(0), axis=1, keepdims=True)
    assert (np.abs(np.sum(np.asarray(normals) * radial, 1)) > 0.99).all()  # a sphere's normal
    assert (np.asarray(curv) >= 0).all() and (np.asarray(curv) <= 1 / 3 + 1e-6).all()
    with pytest.raises(InputError, match="radius"):
        ops.estimate_normals_radius(pts, -0.01)
    with pytest.raises(InputError, match="viewpoint"):
        ops.estimate_normals_radius(pts, 0.02, viewpoint=[1.0, 2.0])


def test_normals_and_axis_on_cylinder():
    rng = np.random.default_rng(8)
    radius = 0.03
    theta = rng.uniform(0, 2 * np.pi, LARGE)
    pts = np.c_[radius * np.cos(theta), radius * np.sin(theta), rng.uniform(-0.05, 0.05, LARGE)]
    pts = pts.astype(np.float32)
    normals, axis, curv = ops.estimate_normals(pts, 16)  # oriented away from the centroid
    radial = np.c_[np.cos(theta), np.sin(theta), np.zeros(LARGE)]
    assert np.all(np.sum(np.asarray(normals) * radial, 1) > 0.99)
    assert np.all(np.abs(np.asarray(axis)[:, 2]) > 0.95)
    ref_n, ref_c = np_pca(pts, 16)
    assert np.all(np.abs(np.sum(ref_n * np.asarray(normals), 1)) > 0.999)
    np.testing.assert_allclose(curv, ref_c, atol=1e-5)
    assert 1e-4 < float(np.median(curv)) < 0.05  # curved, unlike the plane


# --- voxel downsampling ----------------------------------------------------------------------


def test_voxel_matches_dict_reference(clouds):
    _, b = clouds
    out, out_mask = ops.voxel_downsample(b, 0.03)
    ref = np_voxel(b, 0.03, np.ones(LARGE, bool))
    assert out.shape == (LARGE, 3) and int(out_mask.sum()) == len(ref)
    np.testing.assert_allclose(np.asarray(out)[: len(ref)], ref, atol=1e-6)
    assert not np.asarray(out_mask)[len(ref) :].any()


def test_voxel_mask_and_truncation(clouds):
    _, b = clouds
    mask = np.random.default_rng(9).uniform(size=LARGE) < 0.5
    junk = b.copy()
    junk[~mask] = -5.0  # padding must not move the grid origin or add voxels
    ref = np_voxel(b, 0.03, mask)
    out, out_mask = ops.voxel_downsample(junk, 0.03, mask=mask)
    assert int(out_mask.sum()) == len(ref)
    np.testing.assert_allclose(np.asarray(out)[: len(ref)], ref, atol=1e-6)

    ref = np_voxel(b, 0.01, np.ones(LARGE, bool))
    assert len(ref) > 64
    out, out_mask = ops.voxel_downsample(b, 0.01, max_points=64)
    assert out.shape == (64, 3) and bool(out_mask.all())
    np.testing.assert_allclose(out, ref[:64], atol=1e-6)
    with pytest.raises(InputError, match="voxel_size"):
        ops.voxel_downsample(b, 0.0)


def test_voxel_vmap(clouds):
    a, _ = clouds
    batch = np.stack([a, a * 0.5, a[::-1]]).astype(np.float32)
    out, out_mask = jax.vmap(lambda p: ops.voxel_downsample(p, 0.04))(batch)
    for i in range(3):
        ref = np_voxel(batch[i], 0.04, np.ones(SMALL, bool))
        assert int(out_mask[i].sum()) == len(ref)
        np.testing.assert_allclose(np.asarray(out[i])[: len(ref)], ref, atol=1e-6)


# --- transforms ------------------------------------------------------------------------------


def test_random_rotation_is_uniform_rotation():
    Rs = np.asarray(
        jax.jit(jax.vmap(ops.random_rotation))(jax.random.split(jax.random.key(0), 4000))
    )
    eye = np.broadcast_to(np.eye(3), Rs.shape)
    np.testing.assert_allclose(Rs @ np.swapaxes(Rs, 1, 2), eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-5)
    # Haar measure: E[R] = 0 and E[R_ij^2] = 1/3 (each entry's mean has std ~0.009 here).
    assert np.abs(Rs.mean(0)).max() < 0.05
    assert np.abs((Rs**2).mean(0) - 1 / 3).max() < 0.03


def test_rigid_transform_roundtrip():
    key = jax.random.key(1)
    T = ops.random_rigid_transform(key, 0.2)
    assert np.all(np.abs(np.asarray(T)[:3, 3]) <= 0.2)
    np.testing.assert_allclose(ops.invert_transform(T) @ T, np.eye(4), atol=1e-6)
    pts = np.random.default_rng(10).normal(size=(50, 3)).astype(np.float32)
    T_np = np.asarray(T)
    expected = (np.c_[pts, np.ones(50)] @ T_np.T)[:, :3]
    np.testing.assert_allclose(ops.apply_transform(T, pts), expected, atol=1e-5)
    back = ops.apply_transform(ops.invert_transform(T_np), ops.apply_transform(T_np, pts))
    assert isinstance(back, np.ndarray)  # numpy in, numpy out
    np.testing.assert_allclose(back, pts, atol=1e-5)

    Y = np.asarray(ops.random_yaw(jax.random.key(2)))
    np.testing.assert_allclose(Y[:, 2], [0, 0, 1, 0], atol=1e-7)
    np.testing.assert_allclose(Y[2, :], [0, 0, 1, 0], atol=1e-7)
    np.testing.assert_allclose(np.linalg.det(Y[:3, :3]), 1.0, atol=1e-6)
    R = np.asarray(ops.yaw_transform(np.pi / 2))[:3, :3]
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-6)


@pytest.mark.parametrize("use_jax", [False, True])
def test_look_at_opencv_convention(use_jax):
    conv = jnp.asarray if use_jax else np.asarray
    eye, target = np.array([0.5, -0.4, 0.6]), np.array([0.0, 0.1, 0.05])
    T = ops.look_at(conv(eye), conv(target), conv(np.array([0.0, 0.0, 1.0])))
    T = np.asarray(T)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    cam = ops.apply_transform(ops.invert_transform(T), target[None].astype(np.float32))[0]
    np.testing.assert_allclose(cam, [0, 0, np.linalg.norm(target - eye)], atol=1e-6)
    assert R[:, 1] @ [0, 0, 1] < 0  # image y points down
    # A point to the camera's right (view direction x world up) has positive x.
    right = np.cross(target - eye, [0, 0, 1])
    assert ops.apply_transform(ops.invert_transform(T), (target + 0.1 * right)[None])[0, 0] > 0

    down = np.asarray(ops.look_at(conv(eye), conv(eye - [0, 0, 1.0]), conv([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(down[:3, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(down[:3, :3]), 1.0, atol=1e-6)


def test_chamfer_and_normals_vmap(clouds):
    a, b = clouds
    rng = np.random.default_rng(11)
    bs = np.stack([b, b + 0.01]).astype(np.float32)
    masks = rng.uniform(size=(2, LARGE)) < 0.5
    batched = jax.vmap(lambda x, m: ops.chamfer_l2(a, x, None, m))(bs, masks)
    for i in range(2):
        full = np_sq_dists(a, bs[i][masks[i]])
        np.testing.assert_allclose(batched[i], full.min(1).mean() + full.min(0).mean(), rtol=1e-5)

    planes = np.stack([a * [1, 1, 0], a * [0, 1, 1]]).astype(np.float32)  # z = 0 and x = 0
    normals, _, _ = jax.vmap(lambda p: ops.estimate_normals(p, 16, viewpoint=jnp.ones(3)))(planes)
    np.testing.assert_allclose(normals[0], np.broadcast_to([0, 0, 1], (SMALL, 3)), atol=1e-4)
    np.testing.assert_allclose(normals[1], np.broadcast_to([1, 0, 0], (SMALL, 3)), atol=1e-4)


def test_accelerator_paths_agree_on_cpu(clouds):
    """The forms picked on a GPU (direct distances, unrolled FPS) give the CPU's results."""
    from jaxgrasp.ops.fps import GPU_UNROLL, _fps
    from jaxgrasp.ops.knn import pairwise_sq_dists

    a, b = clouds
    direct = pairwise_sq_dists(jnp.asarray(a), jnp.asarray(b), method="direct")
    np.testing.assert_allclose(direct, np_sq_dists(a, b), rtol=1e-5, atol=1e-7)
    matmul = pairwise_sq_dists(jnp.asarray(a - OFFSET), jnp.asarray(b - OFFSET), "matmul")
    np.testing.assert_allclose(matmul, np_sq_dists(a, b), rtol=1e-4, atol=1e-7)
    with pytest.raises(InputError, match="method"):
        pairwise_sq_dists(jnp.asarray(a), jnp.asarray(b), method="kd")
    pts, mask = jnp.asarray(b), jnp.ones(LARGE, bool)
    unrolled = _fps(pts, mask, 0, 128, unroll=GPU_UNROLL)
    np.testing.assert_array_equal(unrolled, _fps(pts, mask, 0, 128, unroll=1))
