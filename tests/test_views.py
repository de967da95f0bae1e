"""Geometric tests of the wrist camera, scene, segmentation and partial views.

References are independent of the code under test: trimesh's closest-point queries and
ray casts on the posed mesh, analytic ray-plane intersections built from K^-1, and
synthetic clouds with known planes and clusters.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull, Delaunay, cKDTree

from jaxgrasp.data.camera import (
    HIT_OBJECT,
    HIT_TABLE,
    CameraIntrinsics,
    SensorConfig,
    apply_sensor,
    backproject,
    look_at,
    render_depth,
)
from jaxgrasp.data.observe import ViewRejected
from jaxgrasp.data.scene import (
    PlacementConfig,
    ViewConfig,
    place_on_table,
    sample_camera,
    stable_resting_poses,
)
from jaxgrasp.data.segment import fit_plane_ransac, largest_cluster, remove_table
from jaxgrasp.data.views import make_partial_view
from jaxgrasp.errors import InputError

INTR = CameraIntrinsics()
NOISY = SensorConfig()


def _on_table(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


def _box():
    return _on_table(trimesh.creation.box((0.08, 0.06, 0.10)))


def _cylinder():
    return _on_table(trimesh.creation.cylinder(radius=0.04, height=0.12, sections=64))


def _posed(mesh, T):
    out = mesh.copy()
    out.apply_transform(T)
    return out


def _to_world(points_cam, T_world_cam):
    return points_cam.astype(np.float64) @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


@pytest.fixture(scope="session")
def ycb_views(ycb_root):
    """Two views each of the mug and the mustard bottle (default noisy sensor)."""
    out = []
    for name in ("025_mug", "006_mustard_bottle"):
        mesh = trimesh.load(ycb_root / name / "mesh.obj", process=False, force="mesh")
        for seed in (1, 2):
            view = make_partial_view(mesh, np.random.default_rng(seed), name=name)
            out.append((view, _posed(mesh, view.T_world_obj)))
    return out


# ---------------------------------------------------------------- camera


def test_look_at_is_opencv():
    eye, target = np.array([0.5, 0.2, 0.4]), np.array([0.0, 0.0, 0.05])
    T = look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], (target - eye) / np.linalg.norm(target - eye))
    assert R[2, 1] < 0  # image y (down) points downward in the world
    assert abs(R[2, 0]) < 1e-12  # image x is horizontal without roll
    np.testing.assert_allclose(T[:3, 3], eye)


@pytest.mark.parametrize("make_mesh", [_box, _cylinder])
def test_noise_free_points_lie_on_surface(make_mesh):
    mesh = make_mesh()
    T_obj = trimesh.transformations.rotation_matrix(0.5, [0, 0, 1])
    T_obj[:2, 3] = [0.02, -0.01]
    world = _posed(mesh, T_obj)
    T_cam = look_at([0.35, 0.25, 0.3], world.bounds.mean(axis=0))
    depth, ndot, hit = render_depth(world, T_cam, INTR)
    # Rendering the mesh in its own frame with T_world_mesh gives the same image.
    depth2, _, hit2 = render_depth(mesh, T_cam, INTR, T_world_mesh=T_obj)
    np.testing.assert_array_equal(hit, hit2)
    np.testing.assert_allclose(depth, depth2, atol=1e-6)
    clean = apply_sensor(depth, ndot, SensorConfig.noise_free(), np.random.default_rng(0))
    np.testing.assert_array_equal(clean, depth)
    pts_cam, pix = backproject(clean, INTR)
    pts = _to_world(pts_cam, T_cam)
    obj = hit.ravel()[pix] == HIT_OBJECT
    assert obj.sum() > 2000
    _, dist, _ = trimesh.proximity.closest_point(world, pts[obj])
    assert dist.max() < 1e-4
    table = hit.ravel()[pix] == HIT_TABLE
    assert table.sum() > 10000
    np.testing.assert_allclose(pts[table, 2], 0.0, atol=1e-5)
    # Depth is the camera-frame z, not the ray length.
    np.testing.assert_allclose(pts_cam[:, 2], clean.ravel()[pix])


def test_table_depth_is_analytic_plane_intersection():
    T_cam = look_at([0.6, -0.3, 0.5], [0.0, 0.0, 0.0])
    extent = (-0.5, 0.4, -0.3, 0.6)
    depth, ndot, hit = render_depth(None, T_cam, INTR, table_height=0.02, table_extent=extent)
    rng = np.random.default_rng(0)
    u, v = rng.integers(0, INTR.width, 500), rng.integers(0, INTR.height, 500)
    ray_cam = np.linalg.inv(INTR.K) @ np.stack([u, v, np.ones_like(u)]).astype(float)
    ray_w = T_cam[:3, :3] @ ray_cam
    s = (0.02 - T_cam[2, 3]) / ray_w[2]
    p = T_cam[:3, 3, None] + s * ray_w
    on = (s > 0) & (p[0] >= -0.5) & (p[0] <= 0.4) & (p[1] >= -0.3) & (p[1] <= 0.6)
    assert 50 < on.sum() < 500  # some rays leave the table
    np.testing.assert_array_equal(hit[v, u] == HIT_TABLE, on)
    np.testing.assert_allclose(depth[v, u][on], (s * ray_cam[2])[on], rtol=1e-6)
    assert np.all(depth[v, u][~on] == 0)
    cos = -ray_w[2] / np.linalg.norm(ray_w, axis=0)
    np.testing.assert_allclose(ndot[v, u][on], cos[on], atol=1e-6)


def test_principal_point_sees_the_optical_axis():
    mesh = _box()  # front face at x = 0.04
    intr = CameraIntrinsics(cx=320.0, cy=240.0)
    eye, target = np.array([0.5, 0.0, 0.05]), np.array([0.0, 0.0, 0.05])
    depth, _, hit = render_depth(mesh, look_at(eye, target), intr)
    assert hit[240, 320] == HIT_OBJECT
    assert depth[240, 320] == pytest.approx(0.46, abs=1e-6)
    # An independent trimesh ray cast along the optical axis agrees.
    loc, _, _ = mesh.ray.intersects_location([eye], [target - eye], multiple_hits=False)
    assert depth[240, 320] == pytest.approx(np.linalg.norm(loc[0] - eye), abs=1e-6)


def test_grazing_dropout_follows_the_cosine_threshold():
    T_cam = look_at([0.8, 0.0, 0.25], [0.0, 0.0, 0.0])  # shallow view: a wide angle range
    depth, ndot, hit = render_depth(None, T_cam, INTR)
    cfg = SensorConfig.noise_free(max_incidence_deg=70.0)
    out = apply_sensor(depth, ndot, cfg, np.random.default_rng(0))
    thr = np.cos(np.deg2rad(70.0))
    seen = depth > 0
    assert (seen & (ndot < thr)).sum() > 1000 and (seen & (ndot >= thr)).sum() > 1000
    np.testing.assert_array_equal(out > 0, seen & (ndot >= thr))
    np.testing.assert_array_equal(out[out > 0], depth[out > 0])


def test_sensor_noise_and_quantisation():
    depth = np.full((200, 300), 0.6, np.float32)
    ndot = np.ones_like(depth)
    cfg = SensorConfig(random_dropout=0.0, edge_jump=None)
    out = apply_sensor(depth, ndot, cfg, np.random.default_rng(0))
    assert np.all(out > 0)
    steps = out / cfg.depth_unit
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)
    # Quantisation adds unit^2 / 12 of variance to the Gaussian's.
    expected = np.sqrt(cfg.sigma(0.6) ** 2 + cfg.depth_unit**2 / 12)
    assert np.std(out) == pytest.approx(expected, rel=0.05)
    assert np.mean(out) == pytest.approx(0.6, abs=1e-4)


# ---------------------------------------------------------------- scene


def test_stable_poses_of_a_box():
    box = _on_table(trimesh.creation.box((0.05, 0.1, 0.2)))
    T, prob = stable_resting_poses(box, n_max=8)
    assert len(prob) == 6 and prob.sum() == pytest.approx(1.0)
    heights = np.array([_posed(box, t).bounds[1, 2] for t in T])
    # Lying on a 0.1 x 0.2 face (height 0.05) is the most likely pose, standing the least.
    np.testing.assert_allclose(heights[:2], 0.05, atol=1e-9)
    np.testing.assert_allclose(heights[-2:], 0.2, atol=1e-9)
    assert prob[0] > prob[2] > prob[4]


def test_stable_poses_hold_the_centre_of_mass(ycb_root):
    mug = trimesh.load(ycb_root / "025_mug" / "mesh.obj", process=False, force="mesh")
    T, prob = stable_resting_poses(mug)
    assert len(prob) >= 2 and np.all(np.diff(prob) <= 0)
    for t in T:
        posed = _posed(mug, t)
        assert posed.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
        base = posed.vertices[posed.vertices[:, 2] < 1e-4, :2]
        support = base[ConvexHull(base).vertices]
        assert Delaunay(support).find_simplex(posed.center_mass[:2]) >= 0


def test_place_on_table_rests_on_the_top():
    mesh = _cylinder()
    cfg = PlacementConfig(xy_center=(0.1, -0.2), xy_range=0.05)
    for seed in range(5):
        T = place_on_table(mesh, np.random.default_rng(seed), cfg)
        posed = _posed(mesh, T)
        assert abs(posed.bounds[0, 2]) < 1e-12
        centre = posed.bounds.mean(axis=0)[:2]
        assert np.all(np.abs(centre - [0.1, -0.2]) <= 0.05 + 0.01)


def test_sample_camera_matches_its_parameters():
    target = np.array([0.05, -0.02, 0.06])
    T, p = sample_camera(np.random.default_rng(3), target, ViewConfig())
    dist, elev, azim, roll, aim = p[0], p[1], p[2], p[3], p[4:7].astype(float)
    assert 0.35 <= dist <= 0.7 and 15 <= elev <= 45 and 0 <= azim <= 360 and roll == 0
    assert np.all(np.abs(aim - target) <= 0.02 + 1e-6)
    ray = aim - T[:3, 3]
    assert np.linalg.norm(ray) == pytest.approx(dist, rel=1e-5)
    np.testing.assert_allclose(T[:3, 2], ray / np.linalg.norm(ray), atol=1e-6)
    assert np.degrees(np.arcsin(-ray[2] / np.linalg.norm(ray))) == pytest.approx(elev, abs=1e-3)


# ---------------------------------------------------------------- segmentation


def test_ransac_recovers_a_plane_with_outliers():
    rng = np.random.default_rng(0)
    n_true = np.array([0.1, -0.15, 1.0]) / np.linalg.norm([0.1, -0.15, 1.0])
    d_true = -0.03
    a, b = np.linalg.svd(n_true[None])[2][1:]  # two in-plane directions
    uv = rng.uniform(-0.3, 0.3, (600, 2))
    on = uv @ np.stack([a, b]) - d_true * n_true + rng.normal(0, 0.001, (600, 1)) * n_true
    off = rng.uniform(-0.3, 0.3, (400, 3))
    pts = np.concatenate([on, off])
    plane, inliers = fit_plane_ransac(pts, rng, threshold=0.004, iters=200)
    assert np.degrees(np.arccos(min(1.0, plane[:3] @ n_true))) < 0.5
    assert plane[3] == pytest.approx(d_true, abs=5e-4)
    assert inliers[:600].mean() > 0.95
    assert inliers[600:].mean() < 0.05  # only outliers that happen to lie near the plane


def test_remove_table_keeps_what_stands_on_it():
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-0.4, 0.4, (5000, 2)), rng.normal(0, 0.001, 5000)]
    below = np.c_[rng.uniform(-0.4, 0.4, (50, 2)), np.full(50, -0.02)]
    obj = rng.normal([0.0, 0.0, 0.05], 0.015, (800, 3))
    obj[:, 2] = np.abs(obj[:, 2] - 0.05) + 0.01
    keep = remove_table(np.concatenate([table, below, obj]), rng, threshold=0.005)
    assert keep[:5050].sum() == 0
    assert keep[5050:].all()


def test_largest_cluster_separates_far_blobs():
    rng = np.random.default_rng(2)
    big = rng.uniform(-0.02, 0.02, (500, 3)) + [0.0, 0.0, 0.1]  # ~5 mm spacing
    small = rng.uniform(-0.02, 0.02, (300, 3)) + [0.5, 0.0, 0.1]
    specks = rng.uniform(1.0, 2.0, (5, 3))
    pts = np.concatenate([small, big, specks])
    mask = largest_cluster(pts, radius=0.01, min_points=20)
    np.testing.assert_array_equal(mask, np.r_[np.zeros(300), np.ones(500), np.zeros(5)] > 0)
    both = largest_cluster(pts, radius=0.01, min_points=20, merge_gap=1.0)
    np.testing.assert_array_equal(both, np.r_[np.ones(800), np.zeros(5)] > 0)


# ---------------------------------------------------------------- partial views


def test_ycb_partial_points_lie_on_the_surface_within_noise(ycb_views):
    for view, world in ycb_views:
        _, dist, _ = trimesh.proximity.closest_point(world, view.partial_world)
        z = view.partial_cam[:, 2].astype(float)
        ray_len = np.linalg.norm(view.partial_cam / view.partial_cam[:, 2:], axis=1)
        bound = (NOISY.sigma(z) + NOISY.depth_unit / 4) * ray_len
        assert np.all(dist <= 5 * bound), view.name
        assert np.mean(dist <= 3 * bound) > 0.995, view.name
        np.testing.assert_allclose(
            _to_world(view.partial_cam, view.T_world_cam), view.partial_world, atol=1e-5
        )


def test_ycb_partial_points_are_visible_and_face_the_camera(ycb_views):
    for view, world in ycb_views:
        cam = view.T_world_cam[:3, 3]
        pts = view.partial_world.astype(float)
        rays = pts - cam
        reach = np.linalg.norm(rays, axis=1)
        locs, idx, _ = world.ray.intersects_location(
            np.broadcast_to(cam, rays.shape), rays, multiple_hits=False
        )
        first = np.full(len(pts), np.inf)
        first[idx] = np.linalg.norm(locs - cam, axis=1)
        slack = 5 * NOISY.sigma(reach) * 1.3 + NOISY.depth_unit
        assert np.all(first >= reach - slack), view.name
        # Only the visible side: every point is within noise of a camera-facing triangle.
        # (The closest triangle overall can face away where a wall is thinner than the
        # noise, e.g. the mug's.)
        faces = world.face_normals
        toward = np.einsum("ij,ij->i", faces, cam - world.triangles_center) > 0
        front = world.submesh([np.flatnonzero(toward)], append=True)
        _, dist, _ = trimesh.proximity.closest_point(front, pts)
        z = view.partial_cam[:, 2].astype(float)
        assert np.all(dist <= 5 * 1.3 * (NOISY.sigma(z) + NOISY.depth_unit / 4)), view.name


def test_ycb_partial_has_no_table_and_a_uniform_complete_cloud(ycb_views):
    for view, world in ycb_views:
        assert view.partial_world.dtype == np.float32 and len(view.partial_world) >= 256
        assert np.all(view.partial_world[:, 2] > 0.002), view.name
        assert view.n_raw > len(view.partial_world)
        comp = view.complete_world
        assert comp.shape == (8192, 3) and comp.dtype == np.float32
        _, dist, _ = trimesh.proximity.closest_point(world, comp[::4])
        assert dist.max() < 1e-5
        nn = cKDTree(comp).query(comp, k=2)[0][:, 1]
        assert nn.std() / nn.mean() < 0.25  # area-uniform random samples give ~0.5
        # The whole surface is covered: the cloud spans the mesh's bounds.
        np.testing.assert_allclose(comp.min(0), world.bounds[0], atol=0.01)
        np.testing.assert_allclose(comp.max(0), world.bounds[1], atol=0.01)


def test_make_partial_view_is_deterministic():
    mesh = _cylinder()
    a = make_partial_view(mesh, np.random.default_rng(7), n_complete=1024)
    b = make_partial_view(mesh, np.random.default_rng(7), n_complete=1024)
    c = make_partial_view(mesh, np.random.default_rng(8), n_complete=1024)
    np.testing.assert_array_equal(a.partial_world, b.partial_world)
    np.testing.assert_array_equal(a.complete_world, b.complete_world)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    np.testing.assert_array_equal(a.view_params, b.view_params)
    assert not np.array_equal(a.view_params, c.view_params)


def test_unusable_views_are_rejected():
    mesh = _box()
    rng = np.random.default_rng(0)
    with pytest.raises(ViewRejected) as e:
        make_partial_view(mesh, rng, view_cfg=ViewConfig(target_jitter=2.0))
    assert e.value.reason == "object_out_of_view"
    big = _on_table(trimesh.creation.box((0.4, 0.4, 0.3)))  # wider than the view at 0.35 m
    with pytest.raises(ViewRejected) as e:
        make_partial_view(big, rng, view_cfg=ViewConfig(distance=(0.35, 0.35)))
    assert e.value.reason == "object_clipped"
    cube = _on_table(trimesh.creation.box((0.02, 0.02, 0.02)))
    near = ViewConfig(distance=(0.1, 0.1), target_jitter=0.0)
    with pytest.raises(ViewRejected) as e:
        make_partial_view(cube, rng, view_cfg=near)
    assert e.value.reason == "object_out_of_range"  # nearer than the sensor's min-Z
    with pytest.raises(ViewRejected) as e:
        make_partial_view(mesh, rng, min_points=10**6)
    assert e.value.reason == "too_few_points"


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError):
        make_partial_view(_box().apply_scale(1000.0), np.random.default_rng(0))
    with pytest.raises(InputError):
        CameraIntrinsics(width=0)
    with pytest.raises(InputError):
        ViewConfig(distance=(0.7, 0.3))
    with pytest.raises(InputError):
        look_at([0, 0, 1], [0, 0, 1])
