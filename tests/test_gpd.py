"""GPD's grasp image and LeNet against the outputs of GPD's own C++ code (test_vectors.npz).

The reference folder comes from JAXGRASP_GPD_ROOT (laid out like GPD's shared reference
copy: lenet_15ch.npz, params/, test_vectors.npz); tests skip without it, fail under CI=true.

Image reproduction, measured: with float64 geometry (jax.enable_x64) both scenes are bit for
bit GPD's. With the default float32 geometry scene 0 (a sphere) is exact and scene 1 differs
in 599 of 54000 uint8 values: scene 1 is a box corner whose faces lie exactly on pixel
boundaries (e.g. the face normal to the approach axis sits at hand-frame x = 0 +- 2e-8 m, i.e.
at u0 = 2/3, the edge between rows 19 and 20), and float32 cannot resolve on which side of
the edge a point 2e-8 m away falls (the float32 spacing of coordinates near 0.6 m is 6e-8 m),
so whole lines of points change pixel. The differing values lie along those lines.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gpd_image import ImageGeometry, grasp_image
from jaxgrasp.grasp.gpd_images import gpd_shadow, grasp_images, volume_counts
from jaxgrasp.grasp.gpd_net import (
    GPDLeNet,
    conv_filter,
    dense_filter,
    gpd_score,
    load_dense_weights,
    load_gpd_conv_weights,
    placeholder_ip1_weights,
    read_gpd_params,
    save_dense_weights,
)
from jaxgrasp.grasp.gpd_pixels import ORDERS

# Common padded sizes (scene 0 has 5280 points / 12122 shadow voxels, scene 1 4545 / 25112),
# so every scene shares one compiled shape; the padding rows are masked out.
PAD_POINTS, PAD_SHADOW = 5376, 25600
# Measured float32 differences of scene 1 (see the module docstring), with a little slack.
MAX_F32_DIFF_SCENE1 = 620

_image = jax.jit(grasp_image, static_argnames=("geom", "order", "shadow_mean"))
_features = nnx.jit(lambda model, x: model.features(x))
_logits = nnx.jit(lambda model, x: model(x))


@pytest.fixture(scope="session")
def vectors(gpd_root):
    with np.load(gpd_root / "test_vectors.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="session")
def blank_model():
    """A GPDLeNet at its random initialisation (no GPD weights needed)."""
    return GPDLeNet(nnx.Rngs(0))


@pytest.fixture(scope="session")
def gpd_model(gpd_root):
    model = GPDLeNet(nnx.Rngs(0))
    load_gpd_conv_weights(model, gpd_root)
    return model


def _pad(a, n, fill):
    """Rows of `a` then copies of `fill` up to n rows, and the validity mask."""
    a = np.asarray(a)
    out = np.concatenate([a, np.broadcast_to(np.asarray(fill, a.dtype), (n - len(a), 3))])
    return out, np.arange(n) < len(a)


def _scene_args(vectors, k, dtype, shadow=None):
    """Padded grasp_image arguments of scene k; padding rows sit at the sample (in the crop)."""
    g = {name[7:]: v for name, v in vectors.items() if name.startswith(f"scene{k}_")}
    if shadow is None:
        shadow = g["shadow_voxels"] * 0.003
    pts, mask = _pad(g["points_world"].astype(dtype), PAD_POINTS, g["sample"])
    nrm, _ = _pad(g["normals_world"].astype(dtype), PAD_POINTS, [0.0, 0.0, 1.0])
    sh, sh_mask = _pad(np.asarray(shadow, dtype), PAD_SHADOW, g["sample"])
    bottom, _, center = g["closing_box"].astype(dtype)
    rot, sample = g["hand_frame"].astype(dtype), g["sample"].astype(dtype)
    return pts, nrm, mask, sh, sh_mask, rot, sample, bottom, center


def _render(vectors, k, dtype, shadow=None, shadow_mean="running"):
    args = _scene_args(vectors, k, dtype, shadow)
    return np.asarray(_image(*args, shadow_mean=shadow_mean))


def test_shadow_helper_reproduces_gpd_voxels(vectors):
    for k in range(2):
        pts, cam = vectors[f"scene{k}_points_world"], vectors[f"scene{k}_camera_world"]
        shadow = gpd_shadow(pts, cam[None], deterministic=True)
        np.testing.assert_array_equal(np.rint(shadow / 0.003), vectors[f"scene{k}_shadow_voxels"])


def test_shadow_helper_random_and_two_cameras(vectors):
    pts, cam = vectors["scene0_points_world"], vectors["scene0_camera_world"]
    a = gpd_shadow(pts, cam[None], seed=3)
    np.testing.assert_array_equal(a, gpd_shadow(pts, cam[None], seed=3))
    # one N(0,1) * 0.9 mm offset per voxel, the same on x, y and z
    steps = (a[:, 0] - a[:, 1]) / 0.003
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-9)
    assert not np.array_equal(a, gpd_shadow(pts, cam[None], seed=4))
    other = cam + np.array([0.3, -0.2, 0.1])
    one = {tuple(v) for v in np.rint(gpd_shadow(pts, cam[None], deterministic=True) / 0.003)}
    two = np.rint(gpd_shadow(pts, np.stack([cam, other]), deterministic=True) / 0.003)
    assert 0 < len(two) < len(one) and all(tuple(v) in one for v in two)


def test_images_bit_exact_with_float64_geometry(vectors):
    with jax.enable_x64(True):
        for k in range(2):
            pts, cam = vectors[f"scene{k}_points_world"], vectors[f"scene{k}_camera_world"]
            shadow = gpd_shadow(pts, cam[None], deterministic=True)  # from the scene inputs
            image = _render(vectors, k, np.float64, shadow)
            assert image.dtype == np.uint8 and image.shape == (60, 60, 15)
            np.testing.assert_array_equal(image, vectors["images"][2 + k])


def test_images_float32_geometry(vectors):
    np.testing.assert_array_equal(_render(vectors, 0, np.float32), vectors["images"][2])
    image, ref = _render(vectors, 1, np.float32), vectors["images"][3]
    diff = np.argwhere(image != ref)
    assert len(diff) <= MAX_F32_DIFF_SCENE1, len(diff)
    # The approach-axis face maps to the row 19/20 edge in projection 0 and to the column
    # 39/40 edge of projection 2 (cols = approach); its depth channels differ only there.
    d13 = diff[diff[:, 2] == 13]
    assert len(d13) > 0 and set(d13[:, 1]) <= {38, 39, 40, 41, 59}
    assert (image == ref).mean() > 0.98


def test_shadow_sum_mean_differs_only_by_rounding(vectors):
    """The default shadow mean (sum / count) changes only shadow values, each by at most 1."""
    for k in range(2):
        running, summed = _render(vectors, k, np.float32), _render(vectors, k, np.float32,
                                                                   shadow_mean="sum")  # fmt: skip
        shadow_channels = [4, 9, 14]
        other = np.setdiff1d(np.arange(15), shadow_channels)
        np.testing.assert_array_equal(summed[..., other], running[..., other])
        d = np.abs(summed.astype(int) - running.astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 1e-3, (d.max(), (d > 0).sum())
    with pytest.raises(InputError, match="shadow_mean"):
        _image(*_scene_args(vectors, 0, np.float32), shadow_mean="median")


def test_vmap_equals_single_and_empty_crop(vectors):
    pts, nrm, mask, sh, sh_mask, rot, sample, bottom, center = _scene_args(vectors, 0, np.float32)
    c, s = np.cos(0.4), np.sin(0.4)
    about_approach = np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)
    rots = np.stack([rot, rot, rot @ about_approach])
    bottoms = np.array([bottom, bottom - 0.01, bottom], np.float32)
    centers = np.array([center, center + 0.005, center], np.float32)
    samples = np.stack([sample] * 3)
    batch = np.asarray(grasp_images(pts, nrm, mask, sh, sh_mask, rots, samples, bottoms, centers))
    assert batch.shape == (3, 60, 60, 15) and batch.dtype == np.uint8
    hands = (rots, samples, bottoms, centers)
    in_twos = grasp_images(pts, nrm, mask, sh, sh_mask, *hands, batch_size=2)
    np.testing.assert_array_equal(np.asarray(in_twos), batch)
    # Compacting each grasp's rows to those inside its volume (in order) changes nothing.
    n_pts, n_sh = (int(np.max(c)) for c in volume_counts(pts, mask, sh, sh_mask, *hands))
    assert 0 < n_pts < len(pts)
    compact = grasp_images(pts, nrm, mask, sh, sh_mask, *hands, max_points=n_pts,
                           max_shadow=max(n_sh, 1))  # fmt: skip
    np.testing.assert_array_equal(np.asarray(compact), batch)
    # Hands imaged in chunks of similar volume counts (the last one padded), point and
    # shadow channels apart, come back in their order with the same bits.
    from jaxgrasp.grasp.gpd_images import hand_images

    # On one thread or several (the chunks' calls side by side, a CPU's default).
    for chunk, workers in ((1, 1), (1, 3), (2, 2), (None, None)):
        chunked = hand_images(pts, nrm, mask, sh, sh_mask, *hands, chunk=chunk, workers=workers)
        np.testing.assert_array_equal(np.asarray(chunked), batch)
    # A whole chunk in one vmap, as accelerators run it (scorers.GPD_IMAGE_BATCH), in the
    # per-pixel order they use: the same bits.
    for chunk in (2, None):
        wide = hand_images(pts, nrm, mask, sh, sh_mask, *hands, chunk=chunk, batch_size=None,
                           order="pixels")  # fmt: skip
        np.testing.assert_array_equal(np.asarray(wide), batch)
    assert hand_images(pts, nrm, mask, sh, sh_mask, *(h[:0] for h in hands)).shape == (
        0, 60, 60, 15)  # fmt: skip
    # Both evaluation orders of the per-pixel running updates give the same bits.
    for order in ORDERS:
        again = grasp_images(pts, nrm, mask, sh, sh_mask, *hands, order=order)
        np.testing.assert_array_equal(np.asarray(again), batch)
    for i in range(3):
        one = _image(pts, nrm, mask, sh, sh_mask, rots[i], samples[i], bottoms[i], centers[i])
        np.testing.assert_array_equal(batch[i], np.asarray(one))
    assert not np.array_equal(batch[0], batch[1]) and not np.array_equal(batch[0], batch[2])
    empty = _image(pts, nrm, mask & False, sh, sh_mask & False, rot, sample, bottom, center)
    assert not np.asarray(empty).any()
    far = _image(pts, nrm, mask, sh, sh_mask, rot, sample, bottom + 1.0, center)
    assert not np.asarray(far).any()


def test_shadow_blocks_cover_every_volume(vectors):
    """Each shadow block's points lie within its radius; every block holding a point inside
    a hand's volume is among the blocks `hand_images` reads for it; and the "sum" shadow is
    the same bits whatever order the shadow points come in."""
    from jaxgrasp.grasp.gpd_image import DEFAULT_GEOMETRY, cropped_unit
    from jaxgrasp.grasp.gpd_images import _block_hits, hand_images, shadow_blocks

    pts, nrm, mask, sh, sh_mask, rot, sample, bottom, center = _scene_args(vectors, 1, np.float32)
    blocks, bmask, centres, radii = shadow_blocks(sh, sh_mask, block=16)
    assert bmask.sum() == sh_mask.sum() and not bmask[-1].any() and radii[-1] < 0
    dist = np.linalg.norm(blocks - centres[:, None], axis=-1)
    assert np.all(dist[bmask] <= np.repeat(radii, 16).reshape(dist.shape)[bmask])
    rng = np.random.default_rng(3)
    angles = rng.uniform(-0.6, 0.6, 6)
    rots = np.stack([rot @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)],
                                     [0, np.sin(a), np.cos(a)]], np.float32) for a in angles])
    hands = (rots.astype(np.float32), np.stack([sample] * 6),
             np.float32(bottom) + rng.uniform(-0.02, 0.02, 6).astype(np.float32),
             np.float32(center) + rng.uniform(-0.01, 0.01, 6).astype(np.float32))  # fmt: skip
    flat, fmask = blocks.reshape(-1, 3), bmask.reshape(-1)
    hits_any = 0
    for h in zip(*hands, strict=True):
        hand = tuple(jnp.asarray(x) for x in h)
        hit = np.asarray(_block_hits(jnp.asarray(centres), jnp.asarray(radii), hand,
                                     DEFAULT_GEOMETRY, jnp.float32))  # fmt: skip
        inside = np.asarray(cropped_unit(flat, fmask, *hand, DEFAULT_GEOMETRY, jnp.float32)[1])
        needed = inside.reshape(bmask.shape).any(axis=1)
        assert np.all(hit[needed]) and hit.sum() < len(hit) - 1  # a cull, and a safe one
        hits_any += int(needed.sum())
    assert hits_any > 0
    images = np.asarray(hand_images(pts, nrm, mask, sh, sh_mask, *hands))
    perm = rng.permutation(len(sh))
    shuffled = np.asarray(hand_images(pts, nrm, mask, sh[perm], sh_mask[perm], *hands))
    np.testing.assert_array_equal(shuffled, images)
    np.testing.assert_array_equal(images, np.asarray(grasp_images(pts, nrm, mask, sh, sh_mask,
                                                                  *hands)))  # fmt: skip


def test_bad_shapes_raise():
    z = np.zeros((4, 3), np.float32)
    with pytest.raises(InputError, match="normals"):
        grasp_image(z, z[:3], np.ones(4, bool), z, np.ones(4, bool), np.eye(3), np.zeros(3), 0, 0)
    with pytest.raises(ValueError):
        ImageGeometry(num_channels=3)


def test_ip1_inputs(vectors, gpd_model):
    with jax.default_matmul_precision("highest"):
        feats = np.asarray(_features(gpd_model, vectors["images"]))
    ref = vectors["ip1_inputs"]
    assert feats.shape == (4, 7200)
    # float32 convolutions in another summation order: GPD's own values are 6.6e-7 (of the
    # max) from a float64 evaluation, ours 6.2e-7; elementwise rtol is meaningless at ~0.
    np.testing.assert_allclose(feats, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_logits_and_scores_with_placeholder_ip1(vectors, gpd_root):
    w = placeholder_ip1_weights()
    assert w.shape == (7200, 500)
    assert abs(w.sum(dtype=np.float64) + 0.0015001) < 1e-6
    assert abs(np.abs(w).sum(dtype=np.float64) - 1800.0003) < 1e-3
    model = GPDLeNet(nnx.Rngs(1))
    loaded = load_gpd_conv_weights(model, gpd_root)
    assert "ip1_w" not in loaded and "conv1_w" in loaded
    model.ip1.kernel.set_value(jnp.asarray(w))
    logits = np.asarray(_logits(model, vectors["images"]))
    np.testing.assert_allclose(logits, vectors["logits"], rtol=2e-5, atol=2e-5)
    scores = np.asarray(gpd_score(model, vectors["images"]))
    assert scores.shape == (4,)
    with pytest.raises(InputError, match="60, 60, 15"):
        gpd_score(model, vectors["images"][:, :, :, :3])
    np.testing.assert_allclose(scores, vectors["scores"], rtol=2e-5, atol=2e-5)


def test_bin_files_match_npz(gpd_root, tmp_path):
    params = read_gpd_params(gpd_root)
    (tmp_path / "params").mkdir()
    for name in ("conv1_weights", "conv1_biases", "conv2_weights", "conv2_biases"):
        (tmp_path / "params" / f"{name}.bin").write_bytes(
            (gpd_root / "params" / f"{name}.bin").read_bytes()
        )
    with pytest.raises(InputError, match="ip1_biases"):
        read_gpd_params(tmp_path)
    for name in ("ip1_biases", "ip2_weights", "ip2_biases"):
        (tmp_path / "params" / f"{name}.bin").write_bytes(
            (gpd_root / "params" / f"{name}.bin").read_bytes()
        )
    from_bin = read_gpd_params(tmp_path)
    assert set(from_bin) == set(params)
    for k in params:
        np.testing.assert_array_equal(from_bin[k], params[k])


def test_filters_and_dense_roundtrip(blank_model, tmp_path):
    gpd_model = blank_model
    dense = jax.tree.leaves(nnx.state(gpd_model, dense_filter))
    conv = jax.tree.leaves(nnx.state(gpd_model, conv_filter))
    assert sum(x.size for x in dense) == 7200 * 500 + 500 + 500 * 2 + 2
    assert sum(x.size for x in conv) == 20 * 15 * 25 + 20 + 50 * 20 * 25 + 50
    path = save_dense_weights(gpd_model, tmp_path / "dense.npz")
    other = GPDLeNet(nnx.Rngs(7))
    load_dense_weights(other, path)
    np.testing.assert_array_equal(other.ip1.kernel.get_value(), gpd_model.ip1.kernel.get_value())
    np.testing.assert_array_equal(other.ip2.bias.get_value(), gpd_model.ip2.bias.get_value())


def test_weight_loading_errors(tmp_path, monkeypatch, blank_model):
    gpd_model = blank_model
    monkeypatch.delenv("JAXGRASP_GPD_ROOT", raising=False)
    with pytest.raises(InputError, match="JAXGRASP_GPD_ROOT"):
        load_gpd_conv_weights(gpd_model)
    with pytest.raises(InputError, match="not a folder"):
        load_gpd_conv_weights(gpd_model, tmp_path / "nope")
    with pytest.raises(InputError, match="neither"):
        load_gpd_conv_weights(gpd_model, tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        load_dense_weights(gpd_model, tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(InputError, match="not a readable npz"):
        load_dense_weights(gpd_model, tmp_path / "junk.npz")
    good = {"ip1_w": np.zeros((7200, 500)), "ip1_b": np.zeros(500), "ip2_w": np.zeros((500, 2))}
    np.savez(tmp_path / "short.npz", **good)
    with pytest.raises(InputError, match="missing array"):
        load_dense_weights(gpd_model, tmp_path / "short.npz")
    np.savez(tmp_path / "shape.npz", **good, ip2_b=np.zeros(3))
    with pytest.raises(InputError, match="ip2_b has shape"):
        load_dense_weights(gpd_model, tmp_path / "shape.npz")
    np.savez(tmp_path / "nan.npz", **good, ip2_b=np.array([np.nan, 0.0]))
    with pytest.raises(InputError, match="not finite"):
        load_dense_weights(gpd_model, tmp_path / "nan.npz")
    (tmp_path / "lenet_15ch.npz").write_bytes(b"\x00" * 10)
    with pytest.raises(InputError, match="not a readable npz"):
        load_gpd_conv_weights(gpd_model, tmp_path)


def test_run_calls_keeps_order_and_raises():
    """Calls on several threads run side by side and come back in their order, the same as
    one after the other, and a call's error reaches the caller."""
    import threading

    from jaxgrasp.grasp.gpd_images import MAX_CHUNK_WORKERS, chunk_workers, run_calls

    def call(i):
        return jnp.arange(4) * i

    calls = [lambda i=i: call(i) for i in range(6)]
    serial = [np.asarray(x) for x in run_calls(calls, 1)]
    for workers in (2, 3, 10):
        out = run_calls(calls, workers)
        assert len(out) == 6
        for a, b in zip(out, serial, strict=True):
            np.testing.assert_array_equal(np.asarray(a), b)
    # Two calls that each wait for the other finish only if they run side by side.
    meet = threading.Barrier(2, timeout=60)
    both = run_calls([lambda: (meet.wait(), call(1))[1], lambda: (meet.wait(), call(2))[1]], 2)
    np.testing.assert_array_equal(np.asarray(both[1]), serial[2])

    def bad():
        raise ValueError("chunk failed")

    with pytest.raises(ValueError, match="chunk failed"):
        run_calls([calls[0], bad, calls[1]], 2)
    assert chunk_workers(3, jnp.zeros(2)) == 3 and chunk_workers(0, jnp.zeros(2)) == 1
    if hasattr(os, "sched_getaffinity"):  # a CPU array: one thread per usable core
        cores = len(os.sched_getaffinity(0))
        assert chunk_workers(None, jnp.zeros(2)) == min(cores, MAX_CHUNK_WORKERS)
