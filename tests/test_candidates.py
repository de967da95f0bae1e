"""GPD's candidate search: against GPD's own program, a literal re-reading of its loops, and
box clouds with exact normals; plus the antipodal quality."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxgrasp.data.cloud_io import read_cloud
from jaxgrasp.errors import InputError
from jaxgrasp.experiments.gpd_reference import snap_to_voxels
from jaxgrasp.grasp import candidates as C
from jaxgrasp.grasp.antipodal import antipodal_quality, antipodal_quality_poses
from jaxgrasp.grasp.candidates_filters import (
    OK,
    local_frame,
    normal_moments,
    search_consts,
    search_hands,
)
from jaxgrasp.grasp.gripper import GPD_2F85_REFERENCE, ROBOTIQ_2F85, HandGeometry

N_BOX = 2048  # every box cloud has this many points: one compiled shape
CFG = C.CandidateConfig(num_samples=48, sample_batch=16)
ROT_BINORMAL = np.diag([-1.0, 1.0, -1.0])

_generate = jax.jit(C.generate_candidates, static_argnames=("config", "geom"))
_generate_many = jax.jit(
    jax.vmap(lambda p, n, m, k: C.generate_candidates(p, n, m, k, config=CFG)),
)


def _search_fn(consts):
    return jax.jit(jax.vmap(lambda u, nl, nbr, ct, st: search_hands(u, nl, nbr, ct, st, consts)))


def box_cloud(extents, n=N_BOX, seed=0):
    """Points sampled on a box surface (m) with the exact face normals."""
    mesh = trimesh.creation.box(extents=extents)
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts.astype(np.float32), mesh.face_normals[face].astype(np.float32)


# ---------------------------------------------------------------------------------------------
# A literal, loop-by-loop reading of GPD's FingerHand / HandSet / Antipodal (float64 numpy).


def gpd_reference_hand(pts, nrm, geom: HandGeometry, cfg: C.CandidateConfig):
    """One hand orientation: points and normals (K, 3) in GPD's hand frame. Returns None when
    no finger placement is collision-free, "empty" for an empty closing region, else a dict."""
    keep = np.abs(pts[:, 2]) < geom.hand_height
    pts, nrm = pts[keep], nrm[keep]
    P, fw, depth = cfg.num_finger_placements, geom.finger_width, geom.hand_depth
    half = np.linspace(0.0, geom.hand_outer_diameter - fw, P)
    spacing = np.concatenate([half - geom.hand_outer_diameter + fw, half])

    def fingers_at(bite, idx=None):
        free = np.zeros(2 * P, bool)
        crop = pts[:, 0] < bite
        if not crop.any() or np.any(pts[crop, 0] < bite - depth):
            return free
        ys = pts[crop, 1]
        for j in range(2 * P) if idx is None else (idx, P + idx):
            free[j] = not np.any((ys > spacing[j]) & (ys < spacing[j] + fw))
        return free

    free = fingers_at(geom.init_bite)
    hands = np.nonzero(free[:P] & free[P:])[0]
    if len(hands) == 0:
        return None
    idx = hands[math.ceil(len(hands) / 2) - 1]
    top, bite = geom.init_bite, geom.init_bite + cfg.deepen_step
    while bite <= depth:
        f = fingers_at(bite, idx)
        if not (f[idx] and f[P + idx]):
            break
        top, bite = bite, bite + cfg.deepen_step
    left, right = spacing[idx] + fw, spacing[P + idx]
    x, y = pts[:, 0], pts[:, 1]
    inside = (x > top - depth) & (x < top) & (y > left) & (y < right)
    if not inside.any():
        return "empty"
    p, n = pts[inside], nrm[inside]
    cos_f = math.cos(math.radians(cfg.friction_coeff_deg))
    lo, hi = p[:, 1].min() + cfg.extremal_thresh, p[:, 1].max() - cfg.extremal_thresh
    lv, rv = p[(-n[:, 1] > cos_f) & (p[:, 1] < lo)], p[(n[:, 1] > cos_f) & (p[:, 1] > hi)]
    antipodal = False
    if len(lv) and len(rv):
        bx = max(lv[:, 0].min(), rv[:, 0].min()), min(lv[:, 0].max(), rv[:, 0].max())
        bz = max(lv[:, 2].min(), rv[:, 2].min()), min(lv[:, 2].max(), rv[:, 2].max())

        def inbox(q):
            return np.sum(
                (q[:, 0] >= bx[0]) & (q[:, 0] <= bx[1]) & (q[:, 2] >= bz[0]) & (q[:, 2] <= bz[1])
            )

        antipodal = inbox(lv) >= cfg.min_viable and inbox(rv) >= cfg.min_viable
    center = 0.5 * (left + right)
    return {"top": top, "center": center, "width": np.ptp(p[:, 1]), "antipodal": antipodal}


def _scene(rng, geom, sparse: bool):
    """A sample at the origin of its local frame [normal, binormal, axis]: on the front face of
    a randomly sized and tilted slab (its sides along the binormal), with a little clutter;
    or (sparse) a few random points. Noisy normals; points within the search radius."""
    if sparse:
        pts = np.concatenate([np.zeros((1, 3)), rng.uniform(-0.09, 0.09, (rng.integers(1, 12), 3))])
        nrm = rng.normal(size=pts.shape)
    else:
        w = rng.uniform(0.02, 0.11)
        face = np.c_[np.zeros(200), rng.uniform(-w / 2, w / 2, 200), rng.uniform(-0.08, 0.08, 200)]
        sides = np.c_[
            -rng.uniform(0, 0.09, 400),
            np.repeat([-w / 2, w / 2], 200),
            rng.uniform(-0.08, 0.08, 400),
        ]
        clutter = rng.uniform(-0.09, 0.09, (rng.integers(0, 6), 3))
        pts = np.concatenate([np.zeros((1, 3)), face, sides, clutter])
        nrm = np.concatenate(
            [
                np.tile([1.0, 0.0, 0.0], (201, 1)),
                np.repeat([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]], 200, axis=0),
                rng.normal(size=(len(clutter), 3)),
            ]
        )
        R = trimesh.transformations.rotation_matrix(rng.uniform(-0.4, 0.4), rng.normal(size=3))[
            :3, :3
        ]
        pts, nrm = pts @ R.T, nrm @ R.T  # tilt the object about the sample
    nrm = nrm + rng.normal(scale=0.15, size=nrm.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    keep = np.linalg.norm(pts, axis=1) <= geom.search_radius
    return pts[keep], nrm[keep]


def _empty_closing_scene(geom, cfg):
    """For the first orientation: points under the fingertips block every hand but the
    leftmost, whose closing region then holds nothing (the sample sits on its finger face)."""
    P = cfg.num_finger_placements
    d, fw = (geom.hand_outer_diameter - geom.finger_width) / (P - 1), geom.finger_width
    delta = (max(fw - d, 0.0) + min(fw, d)) / 2  # inside slot k only
    hand = np.zeros((P, 3))
    hand[1:, 0], hand[1:, 1] = 0.005, np.arange(1, P) * d + delta
    t = cfg.angles[0]
    A = ROT_BINORMAL @ np.array(
        [[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]]
    )
    return hand @ A.T, np.tile([1.0, 0.0, 0.0], (P, 1))


@pytest.mark.parametrize("geom", [GPD_2F85_REFERENCE, ROBOTIQ_2F85], ids=["gpd_2f85", "robotiq"])
def test_hand_search_equals_gpd_loops(geom):
    rng = np.random.default_rng(0)
    cfg = C.CandidateConfig()
    consts = search_consts(geom, cfg)
    angles = cfg.angles
    K, scenes = 1024, [_scene(rng, geom, sparse=i % 3 == 2) for i in range(35)]
    scenes.append(_empty_closing_scene(geom, cfg))
    U = np.zeros((len(scenes), K, 3), np.float32)
    NL = np.zeros_like(U)
    M = np.zeros((len(scenes), K), bool)
    for i, (p, n) in enumerate(scenes):
        U[i, : len(p)], NL[i, : len(p)], M[i, : len(p)] = p, n, np.abs(p[:, 2]) < geom.hand_height
    ct = np.broadcast_to(np.cos(angles), (len(scenes), len(angles))).astype(np.float32)
    st = np.broadcast_to(np.sin(angles), (len(scenes), len(angles))).astype(np.float32)
    res = jax.tree.map(np.asarray, _search_fn(consts)(U, NL, M, ct, st))
    seen = {"none": 0, "empty": 0, "ok": 0, "antipodal": 0}
    for i, (p, n) in enumerate(scenes):
        for o, t in enumerate(angles):
            c, s = math.cos(t), math.sin(t)
            A = ROT_BINORMAL @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            ref = gpd_reference_hand(p @ A, n @ A, geom, cfg)  # rows: A^T p
            status = res.status[i, o]
            if ref is None:
                seen["none"] += 1
                assert status not in (OK, 3), (i, o)
            elif ref == "empty":
                seen["empty"] += 1
                assert status == 3
            else:
                seen["ok"] += 1
                seen["antipodal"] += int(ref["antipodal"])
                assert status == OK, (i, o)
                assert res.top[i, o] == pytest.approx(ref["top"], abs=1e-6)
                assert res.center[i, o] == pytest.approx(ref["center"], abs=1e-6)
                assert res.width[i, o] == pytest.approx(ref["width"], abs=1e-5)
                assert res.antipodal[i, o] == ref["antipodal"]
    assert min(seen.values()) > 0, seen  # every branch was exercised


# ---------------------------------------------------------------------------------------------
# Against GPD's own program: given GPD's hand frames, the search finds GPD's hands.


@pytest.mark.parametrize("run", ["003_cracker_box_full", "025_mug_partial"])
def test_hand_search_reproduces_gpd_reference_runs(gpd_root, run):
    obj, kind = run.rsplit("_", 1)
    ref = gpd_root / "reference_runs"
    pts = read_cloud(ref / "clouds" / f"{obj}{'_full' if kind == 'full' else ''}.pcd")
    # GPD's voxelizeCloud snaps points to voxel corners; its set comparator is not a strict
    # weak order, so it keeps nearly all points: all are kept here.
    cloud = snap_to_voxels(pts)
    g = np.load(ref / "grasps" / f"{obj}_{kind}_ns30_t1.npz")["grasps"]
    rot = np.stack([g[:, 4:7], g[:, 7:10], g[:, 10:13]], axis=-1).astype(np.float32)
    frames = rot @ ROT_BINORMAL.astype(np.float32)  # GPD's hand = frame @ ROT_BINORMAL @ Rz(0)
    consts = search_consts(GPD_2F85_REFERENCE, C.CandidateConfig())

    @jax.jit
    def hands(cloud, samples, frames):
        def one(s, F):
            d = cloud - s
            u = d @ F
            nbr = (jnp.sum(d * d, -1) <= consts.radius**2) & (jnp.abs(u[:, 2]) < consts.height)
            return search_hands(u, jnp.zeros_like(u), nbr, jnp.ones(1), jnp.zeros(1), consts)

        return jax.vmap(one)(samples, frames)

    res = jax.tree.map(
        lambda a: np.asarray(a)[:, 0], hands(cloud, g[:, 14:17].astype(np.float32), frames)
    )
    assert np.all(res.status == OK)
    assert np.mean(np.abs(res.top - g[:, 18]) < 1e-6) >= 0.99  # GPD's deepened bite
    assert np.mean(np.abs(res.center - g[:, 19]) < 1e-6) >= 0.99  # its finger placement
    assert np.mean(np.abs(res.width - g[:, 13]) < 1e-5) >= 0.98  # its grasp width
    # GPD's hand position = sample + R [bottom, center, 0], what gpd_hand_frames returns.
    local = np.stack([res.bottom, res.center, np.zeros_like(res.bottom)], axis=-1)
    pos = g[:, 14:17] + np.einsum("cij,cj->ci", rot, local)
    assert np.mean(np.linalg.norm(pos - g[:, 1:4], axis=1) < 1e-5) >= 0.99


# ---------------------------------------------------------------------------------------------
# Whole search on box clouds with exact normals


@pytest.fixture(scope="module")
def narrow_box():
    extents = np.array([0.05, 0.07, 0.12])
    pts, nrm = box_cloud(extents)
    cands = _generate(pts, nrm, np.ones(N_BOX, bool), config=CFG, geom=ROBOTIQ_2F85)
    return extents, pts, nrm, jax.tree.map(np.asarray, cands)


def test_box_grasps_close_across_opposite_faces(narrow_box):
    extents, _, _, c = narrow_box
    v = c.valid
    assert v.sum() >= 10
    closing = c.poses[v][:, :3, 1]  # box axes are the world axes
    axis = np.argmax(np.abs(closing), axis=1)
    assert np.all(np.abs(closing).max(axis=1) > math.cos(math.radians(20)))
    assert set(axis) <= {0, 1}  # only the 5 and 7 cm dimensions fit the 85 mm hand
    np.testing.assert_allclose(c.widths[v], extents[axis], atol=0.003)
    np.testing.assert_allclose(np.linalg.det(c.poses[v][:, :3, :3]), 1.0, atol=1e-5)
    assert sum(int(x) for x in c.removed.values()) + v.sum() == len(v)
    assert int(c.num_truncated) == 0


def test_valid_candidates_are_collision_free(narrow_box):
    """On the returned poses (re-centred TCP), in the grasp frame: no cloud point inside either
    open finger box, nor behind the palm face within the sample's search ball (GPD's palm)."""
    _, pts, _, c = narrow_box
    g = ROBOTIQ_2F85
    base = -g.tcp_depth  # the palm face along x
    for T, s, v in zip(c.poses, c.samples, c.valid, strict=True):
        if not v:
            continue
        x, y, z = ((pts - T[:3, 3]) @ T[:3, :3]).T
        slab = np.abs(z) < g.hand_height
        inner = np.abs(y) - g.gap / 2
        finger = (
            (x > base)
            & (x < base + g.hand_depth)
            & (inner > 1e-6)
            & (inner < g.finger_width - 1e-6)
        )
        assert not np.any(slab & finger)
        ball = np.linalg.norm(pts - s, axis=1) <= g.search_radius
        assert not np.any(slab & ball & (x < base - 1e-6))


def test_gpd_hand_frames_relate_to_poses(narrow_box):
    _, _, _, c = narrow_box
    pos, rot = (np.asarray(a) for a in C.gpd_hand_frames(c))
    R = c.poses[:, :3, :3]
    np.testing.assert_allclose(rot, R)
    tcp = pos + ROBOTIQ_2F85.tcp_depth * R[:, :, 0] + c.offsets[:, None] * R[:, :, 1]
    np.testing.assert_allclose(c.poses[:, :3, 3][c.valid], tcp[c.valid], atol=1e-5)


def test_box_wider_than_the_hand_names_the_aperture():
    pts, nrm = box_cloud([0.095, 0.1, 0.11])
    c = _generate(pts, nrm, np.ones(N_BOX, bool), config=CFG, geom=ROBOTIQ_2F85)
    removed = {k: int(v) for k, v in c.removed.items()}
    assert int(np.sum(c.valid)) == 0
    assert max(removed, key=removed.get) == "aperture"
    assert C.explain(c).startswith(
        f"0 of {CFG.num_samples * 8} candidates valid; removed by aperture"
    )


def test_vmap_over_clouds_equals_separate_calls():
    clouds = [box_cloud([0.05, 0.07, 0.12], seed=s) for s in (1, 2)]
    P = np.stack([p for p, _ in clouds])
    N = np.stack([n for _, n in clouds])
    M = np.ones((2, N_BOX), bool)
    M[1, -300:] = False  # padding in the second cloud
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    batch = _generate_many(P, N, M, keys)
    for i in range(2):
        one = _generate(P[i], N[i], M[i], keys[i], config=CFG)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batch), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], atol=1e-6)
    assert not np.any(np.isin(np.asarray(batch.sample_indices[1]), np.arange(N_BOX - 300, N_BOX)))


def test_bad_clouds_raise_input_error():
    with pytest.raises(InputError, match="empty"):
        C.grasp_candidates(np.zeros((0, 3)))
    with pytest.raises(InputError, match="at least"):
        C.grasp_candidates(np.random.default_rng(0).normal(size=(5, 3)) * 0.01)
    pts, nrm = box_cloud([0.05, 0.07, 0.12])
    mask = np.zeros(N_BOX, bool)
    mask[:4] = True
    with pytest.raises(InputError, match="valid point"):
        C.grasp_candidates(pts, nrm, mask)
    with pytest.raises(InputError, match="normals"):
        C.grasp_candidates(pts, nrm[:10])
    with pytest.raises(InputError, match="millimetres"):
        C.grasp_candidates(pts * 1000)
    with pytest.raises(InputError, match="sampling"):
        C.CandidateConfig(sampling="grid")
    for bad in (0, "all", 2.5, True):
        with pytest.raises(InputError, match="image_batch"):
            C.CandidateConfig(image_batch=bad)


def test_sampling_and_local_frames():
    pts, nrm = box_cloud([0.05, 0.07, 0.12])
    mask = np.zeros(N_BOX, bool)
    mask[:30] = True
    idx, ok = C.sample_indices(
        jnp.asarray(pts), jnp.asarray(mask), 48, "random", jax.random.PRNGKey(0)
    )
    idx, ok = np.asarray(idx), np.asarray(ok)
    assert ok.sum() == 30 and len(set(idx[ok])) == 30 and np.all(idx[ok] < 30)
    idx, ok = C.sample_indices(jnp.asarray(pts), jnp.asarray(mask), 48, "fps")
    assert np.asarray(ok).sum() == 30 and np.all(np.asarray(idx) < 30)
    # On a cylinder GPD's frame has the normal radial and the curvature axis along the axis.
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.2, sections=64)
    p, f = trimesh.sample.sample_surface(cyl, 4000, seed=0)
    side = np.abs(cyl.face_normals[f][:, 2]) < 0.5
    p, n = p[side].astype(np.float32), cyl.face_normals[f][side].astype(np.float32)
    near = (np.sum((p - p[0]) ** 2, axis=1) <= 0.01**2).astype(np.float32)
    F = np.asarray(local_frame(jnp.asarray(near), normal_moments(jnp.asarray(n))))
    radial = np.r_[p[0, :2], 0.0] / np.linalg.norm(p[0, :2])
    assert F[:, 0] @ radial > 0.99  # outward normal
    assert abs(F[2, 2]) > 0.99  # curvature axis = cylinder axis (z)
    np.testing.assert_allclose(F.T @ F, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(np.cross(F[:, 2], F[:, 0]), F[:, 1], atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Antipodal quality


def test_antipodal_quality_on_box_and_tilted_normals(narrow_box):
    _, pts, nrm, c = narrow_box
    q = np.asarray(antipodal_quality(pts, nrm, np.ones(N_BOX, bool), c))
    assert np.all((q >= 0) & (q <= 1))
    assert np.all(q[~c.valid] == 0)
    assert np.all(q[c.valid & c.antipodal] > 0.95)
    # Two parallel pads' worth of points 4 cm apart whose normals are tilted 45 degrees from
    # the contact line: each side aligns cos 45, the quality is cos^2 45 = 0.5.
    rng = np.random.default_rng(0)
    face = rng.uniform(-0.01, 0.01, (200, 3))
    face[:, 1] = 0.0
    left, right = face + [0, -0.02, 0], face + [0, 0.02, 0]
    tilt = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0])
    p = np.concatenate([left, right]).astype(np.float32)
    n = np.concatenate([np.tile(tilt * [1, -1, 0], (200, 1)), np.tile(tilt, (200, 1))])
    n = n.astype(np.float32)
    T = np.eye(4, dtype=np.float32)[None]
    got = antipodal_quality_poses(p, n, np.ones(len(p), bool), T, np.ones(1, bool), ROBOTIQ_2F85)
    assert float(got[0]) == pytest.approx(0.5, abs=1e-4)
