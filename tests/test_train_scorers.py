"""Scorer training: balanced batches, loss falls and is seeded, weights load back, GPD images."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.grasp import gpd_net, pointnet
from jaxgrasp.scorer_training import grasp_set as gs
from jaxgrasp.scorer_training import train as ts

REPO = Path(__file__).resolve().parents[1]
N_PTS = 32  # points per crop in the tiny runs (the network takes any count)
PN_CFG = ts.PointNetTrainConfig(steps=12, batch_size=6, lr=1e-3, seed=3)
GPD_CFG = ts.GPDTrainConfig(steps=40, batch_size=8, seed=1)


def synthetic_crops(n=60, seed=0):
    """Gripper-frame crops whose class is readable from the shape: class c is a slab of
    points at y = +-(c + 1) cm (a narrow, medium or wide object between the fingers)."""
    rng = np.random.default_rng(seed)
    classes = np.arange(n) % 3
    pts = rng.uniform(-0.02, 0.02, size=(n, N_PTS, 3))
    side = np.where(rng.random((n, N_PTS)) < 0.5, -1.0, 1.0)
    pts[..., 1] = side * (classes[:, None] + 1) * 0.01 + rng.normal(0, 1e-3, (n, N_PTS))
    return pts.astype(np.float32), classes


def test_balanced_batches():
    labels = np.array([0] * 50 + [1] * 5 + [2] * 10)
    b = ts.balanced_batches(labels, 3, 9, 20, seed=4)
    assert b.shape == (20, 9)
    for row in b:
        np.testing.assert_array_equal(np.bincount(labels[row], minlength=3), [3, 3, 3])
    np.testing.assert_array_equal(b, ts.balanced_batches(labels, 3, 9, 20, seed=4))
    assert not np.array_equal(b, ts.balanced_batches(labels, 3, 9, 20, seed=5))
    # The minority class is walked through in full before any member repeats.
    first = b[:2][labels[b[:2]] == 1]
    assert len(set(first.tolist())) == 5
    two = ts.balanced_batches(np.array([1, 1, 1, 0]), 3, 4, 3, seed=0)  # class 2 absent
    np.testing.assert_array_equal(
        np.bincount(np.array([1, 1, 1, 0])[two[0]], minlength=3), [2, 2, 0]
    )


@pytest.fixture(scope="module")
def pointnet_run():
    crops, classes = synthetic_crops()
    model, losses = ts.train_pointnet(crops, classes, PN_CFG)
    return crops, classes, model, losses


def test_pointnet_loss_falls_and_is_seeded(pointnet_run):
    crops, classes, model, losses = pointnet_run
    assert losses[-4:].mean() < 0.8 * losses[:4].mean()
    _, again = ts.train_pointnet(crops, classes, PN_CFG)
    np.testing.assert_array_equal(losses, again)
    _, other = ts.train_pointnet(
        crops, classes, ts.PointNetTrainConfig(**{**vars(PN_CFG), "seed": 4})
    )
    assert not np.array_equal(losses, other)


def test_pointnet_weights_load_back(pointnet_run, tmp_path):
    crops, _, model, _ = pointnet_run
    path = pointnet.save_weights(model, tmp_path / "w.npz")
    loaded = pointnet.load_weights(path)
    np.testing.assert_allclose(
        ts.pointnet_probs(loaded, crops[:8]), ts.pointnet_probs(model, crops[:8]), atol=1e-6
    )
    score = pointnet.pointnet_score(loaded, crops[:8])
    np.testing.assert_allclose(score, ts.pointnet_probs(model, crops[:8])[:, 2], atol=1e-6)


def synthetic_features(n=64, seed=0):
    rng = np.random.default_rng(seed)
    labels = rng.random(n) < 0.3
    f = rng.normal(300.0, 40.0, size=(n, gpd_net.FLAT_FEATURES)).astype(np.float32)
    f[:, :50] += np.where(labels[:, None], 60.0, -60.0)  # large raw values, as GPD's features
    return f, labels


@pytest.fixture(scope="module")
def gpd_run(gpd_root):
    f, labels = synthetic_features()
    model, losses = ts.train_gpd_dense(f, labels, gpd_root, GPD_CFG)
    return f, labels, model, losses


def test_gpd_dense_loss_falls_is_seeded_and_keeps_gpd_convs(gpd_run, gpd_root):
    f, labels, model, losses = gpd_run
    assert losses[-10:].mean() < 0.5 * losses[:10].mean()
    _, again = ts.train_gpd_dense(f, labels, gpd_root, GPD_CFG)
    np.testing.assert_array_equal(losses, again)
    params = gpd_net.read_gpd_params(gpd_root)
    np.testing.assert_array_equal(
        model.conv1.kernel.get_value(), params["conv1_w"].transpose(2, 3, 1, 0)
    )
    scores = ts.gpd_dense_scores(model, f)
    assert np.mean((scores > 0) == labels) > 0.9  # the folded layers score raw features


def test_folding_the_standardisation_is_exact():
    model = gpd_net.GPDLeNet(nnx.Rngs(0))
    f, _ = synthetic_features(8)
    mean, scale = f.astype(np.float64).mean(0), 37.0
    z = ((f - mean) / scale).astype(np.float32)
    before = ts.gpd_dense_scores(model, z)
    ts.fold_standardisation(model, mean, scale)
    np.testing.assert_allclose(ts.gpd_dense_scores(model, f), before, rtol=1e-4, atol=1e-4)


def test_gpd_dense_weights_load_back(gpd_run, gpd_root, tmp_path):
    f, _, model, _ = gpd_run
    path = gpd_net.save_dense_weights(model, tmp_path / "dense.npz")
    fresh = gpd_net.GPDLeNet(nnx.Rngs(9))
    gpd_net.load_gpd_conv_weights(fresh, gpd_root)
    gpd_net.load_dense_weights(fresh, path)
    np.testing.assert_array_equal(
        ts.gpd_dense_scores(fresh, f[:8]), ts.gpd_dense_scores(model, f[:8])
    )
    images = np.random.default_rng(0).integers(0, 256, (4, 60, 60, 15), dtype=np.uint8)
    np.testing.assert_allclose(
        gpd_net.gpd_score(fresh, images),
        ts.gpd_dense_scores(model, gs.gpd_features(model, images)),
        rtol=1e-5,
        atol=1e-4,
    )


def test_gpd_images_equal_the_whole_cloud_images():
    """Cutting each grasp's points to its image volume changes no pixel (a cloud smaller
    than the padded size, so the padding is exercised too)."""
    import trimesh

    from jaxgrasp.grasp.candidates import CandidateConfig, estimate_cloud_normals, grasp_candidates
    from jaxgrasp.grasp.gpd_images import gpd_shadow, grasp_images

    mesh = trimesh.creation.cylinder(radius=0.03, height=0.12)
    pts = np.asarray(trimesh.sample.sample_surface(mesh, 240, seed=0)[0], np.float32)
    cam = np.array([0.4, 0.0, 0.3])
    nrm = np.asarray(estimate_cloud_normals(pts, None, cam))
    cfg = CandidateConfig(num_samples=6, filter_antipodal=False, max_neighbors=240)
    cands = grasp_candidates(pts, nrm, key=jax.random.PRNGKey(0), config=cfg)
    idx = np.flatnonzero(np.asarray(cands.valid))[:5]
    assert len(idx) >= 2
    shadow = gpd_shadow(pts, cam[None], seed=0)
    ours = gs.gpd_images(pts, nrm, shadow, cands, idx, chunk=8)
    everything = np.ones(len(shadow), bool)
    for j, g in enumerate(idx):
        near = np.sum((pts - np.asarray(cands.samples)[g]) ** 2, axis=1) <= 0.1**2
        hand = [
            np.asarray(a)[g : g + 1]
            for a in (cands.rotations, cands.samples, cands.bottoms, cands.centers)
        ]
        ref = grasp_images(pts, nrm, near, shadow.astype(np.float32), everything, *hand)
        np.testing.assert_array_equal(ours[j], np.asarray(ref)[0])
    assert ours.any()


@pytest.mark.parametrize("name", ["grasp_pointnet/weights.npz", "grasp_gpd/dense.npz"])
def test_shipped_checkpoints_load(name, gpd_root):
    path = REPO / "checkpoints" / name
    if not path.is_file():
        pytest.skip(f"checkpoints/{name} not trained yet")
    assert path.stat().st_size <= 15 * 2**20
    assert (path.parent / "model_card.md").is_file()
    if name.startswith("grasp_pointnet"):
        model = pointnet.load_weights(path)
        crops, _ = synthetic_crops(6)
        score = np.asarray(pointnet.pointnet_score(model, crops))
        assert np.all((score >= 0) & (score <= 1))
    else:
        model = gpd_net.GPDLeNet(nnx.Rngs(0))
        gpd_net.load_gpd_conv_weights(model, gpd_root)
        gpd_net.load_dense_weights(model, path)
        images = np.zeros((2, 60, 60, 15), np.uint8)
        assert np.all(np.isfinite(np.asarray(gpd_net.gpd_score(model, images))))
