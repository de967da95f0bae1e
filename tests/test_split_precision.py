"""Float32 products on bfloat16 units (ops.split_precision) and the scorers that use them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.experiments.synthetic import cloud_with_std
from jaxgrasp.grasp import pointnet as pn
from jaxgrasp.grasp import scorers
from jaxgrasp.grasp.candidates import estimate_cloud_normals, grasp_candidates
from jaxgrasp.grasp.detect import DETECTION_CANDIDATES
from jaxgrasp.grasp.gpd_net import GPDLeNet, gpd_score
from jaxgrasp.ops.split_precision import resolve, split_bf16, split_conv, split_dot

# Largest error relative to the largest reference value, by mode.
TOLERANCE = {"float32": 1e-6, "bf16x6": 3e-6, "bf16x3": 1e-4}


def _rel(a, ref) -> float:
    return float(np.abs(np.asarray(a, np.float64) - ref).max() / np.abs(ref).max())


def test_split_parts_are_bfloat16_and_sum_back():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=1000) * np.exp(rng.uniform(-20, 20, 1000))).astype(np.float32)
    parts = split_bf16(jnp.asarray(x), 3)
    assert all(p.dtype == jnp.bfloat16 for p in parts)
    total = sum(np.asarray(p, np.float64) for p in parts)
    assert np.all(np.abs(total - x) <= np.abs(x) * 2.0**-23)
    assert np.all(np.abs(np.asarray(parts[0], np.float64) - x) <= np.abs(x) * 2.0**-7)


@pytest.mark.parametrize("mode", ["float32", "bf16x3", "bf16x6"])
def test_split_dot_matches_float64(mode):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 40, 200)).astype(np.float32)
    w = rng.normal(size=(200, 24)).astype(np.float32)
    ref = x.astype(np.float64) @ w.astype(np.float64)
    out = split_dot(jnp.asarray(x), jnp.asarray(w), mode)
    assert out.dtype == jnp.float32 and out.shape == ref.shape
    assert _rel(out, ref) < TOLERANCE[mode]
    ints = rng.integers(0, 256, size=(40, 200)).astype(np.float32)  # exact in bfloat16
    ref = ints.astype(np.float64) @ w.astype(np.float64)
    assert _rel(split_dot(jnp.asarray(ints), jnp.asarray(w), mode, exact_input=True), ref) < 3e-6


def _conv64(x, w):
    kh, kw = w.shape[:2]
    oh, ow = x.shape[1] - kh + 1, x.shape[2] - kw + 1
    out = np.zeros((x.shape[0], oh, ow, w.shape[3]))
    for dy in range(kh):
        for dx in range(kw):
            out += np.einsum("nhwc,co->nhwo", x[:, dy : dy + oh, dx : dx + ow], w[dy, dx])
    return out


@pytest.mark.parametrize("mode", ["float32", "bf16x3", "bf16x6"])
def test_split_conv_matches_float64_in_batches(mode):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(7, 12, 11, 5)).astype(np.float32)
    w = rng.normal(size=(5, 3, 5, 4)).astype(np.float32)
    ref = _conv64(x.astype(np.float64), w.astype(np.float64))
    for batch in (3, 16):  # 7 images in batches of 3 (lax.map), or all at once
        out = split_conv(jnp.asarray(x), jnp.asarray(w), mode, batch=batch)
        assert out.shape == ref.shape
        assert _rel(out, ref) < TOLERANCE[mode]
    ints = rng.integers(0, 256, size=x.shape).astype(np.float32)
    ref = _conv64(ints.astype(np.float64), w.astype(np.float64))
    out = split_conv(jnp.asarray(ints), jnp.asarray(w), mode, exact_input=True, batch=4)
    assert _rel(out, ref) < 3e-6


def test_gradients_pass_through_the_split():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(16, 32)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(32, 8)), jnp.float32)

    def loss(mode):
        return lambda x, w: jnp.sum(jnp.tanh(split_dot(x, w, mode)))

    want = jax.grad(loss("float32"), argnums=(0, 1))(x, w)
    for mode in ("bf16x3", "bf16x6"):
        got = jax.grad(loss(mode), argnums=(0, 1))(x, w)
        for g, r in zip(got, want, strict=True):
            assert _rel(g, np.asarray(r, np.float64)) < 2e-2  # bfloat16 cotangents


def test_modes_resolve_and_bad_ones_fail():
    assert resolve("auto") == ("float32" if jax.default_backend() == "cpu" else "bf16x6")
    assert resolve("bf16x3") == "bf16x3"
    with pytest.raises(ValueError, match="mode must be"):
        resolve("tf32")
    with pytest.raises(ValueError, match="mode must be"):
        GPDLeNet(nnx.Rngs(0), conv="fast")
    with pytest.raises(ValueError, match="mode must be"):
        pn.PointNetGPD(rngs=nnx.Rngs(0), matmul="half")


def test_lenet_and_pointnet_modes_agree_with_float32():
    rng = np.random.default_rng(4)
    images = jnp.asarray(rng.integers(0, 256, (6, 60, 60, 15)), jnp.uint8)
    net = GPDLeNet(nnx.Rngs(0))
    ref = np.asarray(gpd_score(net, images), np.float64)
    for mode in ("bf16x3", "bf16x6"):
        net.conv_mode = mode
        assert _rel(gpd_score(net, images), ref) < TOLERANCE[mode]
    crops = jnp.asarray(rng.normal(size=(5, 64, 3)) * 0.02, jnp.float32)
    shared = pn.PointNetGPD(rngs=nnx.Rngs(0))
    for mode in ("float32", "bf16x3", "bf16x6"):
        model = pn.PointNetGPD(rngs=nnx.Rngs(0), matmul=mode)
        pn.set_matmul(shared, mode)
        np.testing.assert_array_equal(
            pn.pointnet_score(shared, crops), pn.pointnet_score(model, crops)
        )
        score = np.asarray(pn.pointnet_score(model, crops))
        if mode == "float32":
            want = score
        assert np.abs(score - want).max() < 1e-5


def test_gpd_one_call_scores_match_the_chunked_path():
    """A complete cloud's GPD scores in one call (an accelerator's default) are the chunked
    path's (the CPU's default), bit for bit."""
    pts = jnp.asarray(cloud_with_std("mug", 2048, 0)[0])
    cfg = dataclasses.replace(DETECTION_CANDIDATES, num_samples=40)
    k_cand, k_score = jax.random.split(jax.random.key(0))
    normals = estimate_cloud_normals(pts, k=cfg.normals_k)
    cands = grasp_candidates(pts, normals, key=k_cand, config=cfg)
    idx = np.flatnonzero(np.asarray(cands.valid))
    assert len(idx) > 20
    gpd = scorers.get_scorer("gpd")
    model = GPDLeNet(nnx.Rngs(5))
    x = scorers.ScoreInputs(pts, normals, np.ones(len(pts), bool), cands, idx,
                            np.ones(len(idx), bool), None, k_score, 16)  # fmt: skip
    chunked, _ = gpd.score(model, x)
    one_call, _ = gpd.score(model, dataclasses.replace(x, image_batch=None))
    np.testing.assert_array_equal(np.asarray(one_call), np.asarray(chunked))
