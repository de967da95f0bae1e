"""Completion network, MC-dropout inference and checkpoints (tiny preset, CPU).

Shapes are kept to a few (one partial size, T in {1, 6}) so that each jitted function
compiles once for the whole file.
"""

from __future__ import annotations

import hashlib
import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.errors import InputError
from jaxgrasp.models import (
    PRESETS,
    apply,
    complete,
    count_params,
    default_checkpoint_dir,
    get_config,
    init_model,
    load_checkpoint,
    prepare_partial,
    sample_indices,
    save_checkpoint,
)
from jaxgrasp.models.folding import folding_seed
from jaxgrasp.models.inference import MAX_POINTS

T = 6  # dropout passes in these tests
N_PARTIAL = 700  # > tiny num_input (512): the FPS path; bucket 1024
POINTR_PARAMS = 30.9e6  # PoinTr paper (Yu et al. 2021), Table 1: 30.9 M parameters

apply_jit = jax.jit(apply, static_argnames=("graphdef", "deterministic"))


@pytest.fixture(scope="session")
def cfg():
    return get_config("tiny")


@pytest.fixture(scope="session")
def model(cfg):
    return init_model(cfg, seed=0)


@pytest.fixture(scope="session")
def split(model):
    return nnx.split(model)


@pytest.fixture(scope="session")
def partial_cloud():
    """The camera-facing half of a 6 cm-radius sphere, off the origin, in meters."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(N_PARTIAL, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 0] = -np.abs(d[:, 0])
    return (0.06 * d + np.array([0.4, -0.1, 0.06])).astype(np.float32)


@pytest.fixture(scope="session")
def mc(model, partial_cloud):
    return complete(model, partial_cloud, jax.random.key(0), num_samples=T, return_samples=True)


@pytest.fixture(scope="session")
def baseline(model, partial_cloud):
    return complete(model, partial_cloud, 0, num_samples=1, dropout=False)


def _norm(points):
    """Independent normalisation: centroid and largest radius, in float64."""
    p = np.asarray(points, np.float64)
    c = p.mean(axis=0)
    return c, np.linalg.norm(p - c, axis=1).max()


def test_output_shapes(cfg, mc):
    d = cfg.num_input + cfg.num_coarse * cfg.fold_grid**2
    assert cfg.num_dense == d == 512 + 16 * 16
    assert mc.points.shape == (d, 3) and mc.std.shape == (d,) and mc.is_input.shape == (d,)
    assert mc.samples.shape == (T, d, 3) and mc.partial.shape == (cfg.num_input, 3)
    assert mc.norm_center.shape == (3,) and mc.norm_scale.shape == ()
    assert int(mc.is_input.sum()) == cfg.num_input and bool(mc.is_input[-1])
    assert not bool(mc.is_input[cfg.num_folded - 1])


def test_param_counts():
    counts = {name: count_params(c) for name, c in PRESETS.items()}
    # The paper preset is PoinTr's layout: its published size is the reference.
    assert abs(counts["paper"] - POINTR_PARAMS) < 0.02 * POINTR_PARAMS
    assert counts["small"] <= 7.5e6 and 2 * counts["small"] <= 15e6  # one 15 MB bf16 file
    assert counts["tiny"] < counts["small"] < counts["paper"]


def test_bf16_activations_trace_with_float32_params_and_outputs():
    cfg16 = get_config("tiny", dtype="bfloat16")
    abstract = nnx.eval_shape(lambda: init_model(cfg16))
    graphdef, params = nnx.split(abstract)
    assert {x.dtype for x in jax.tree_util.tree_leaves(params)} == {jnp.dtype("float32")}
    x = jax.ShapeDtypeStruct((cfg16.num_input, 3), jnp.float32)
    coarse, dense = jax.eval_shape(
        lambda p, x, k: apply(graphdef, p, x, k, False), params, x, jax.random.key(0)
    )
    assert coarse.shape == (16, 3) and dense.shape == (cfg16.num_dense, 3)
    assert coarse.dtype == dense.dtype == jnp.float32


def test_config_errors():
    with pytest.raises(InputError, match="unknown completion preset"):
        get_config("huge")
    with pytest.raises(InputError, match="divisible"):
        get_config("tiny", width=66)
    with pytest.raises(InputError, match="unknown field"):
        type(get_config("tiny")).from_dict({"preset": "tiny", "colour": 1})
    cfg = get_config("small")
    assert type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_folding_seed_order():
    t = np.linspace(-1.0, 1.0, 4)
    b, a = np.meshgrid(t, t, indexing="ij")  # PoinTr: first coordinate varies fastest
    np.testing.assert_allclose(folding_seed(4), np.stack([a.ravel(), b.ravel()], -1), atol=1e-6)


def test_partial_is_fps_of_input_and_normalisation(mc, partial_cloud):
    rows = {tuple(r) for r in np.round(partial_cloud, 6)}
    assert all(tuple(r) in rows for r in np.round(np.asarray(mc.partial), 6))
    assert len(np.unique(np.asarray(mc.partial), axis=0)) == mc.partial.shape[0]
    c, s = _norm(mc.partial)
    np.testing.assert_allclose(mc.norm_center, c, atol=1e-6)
    np.testing.assert_allclose(mc.norm_scale, s, rtol=1e-5)


def test_std_zero_on_input_positive_elsewhere(mc):
    std = np.asarray(mc.std)
    inp = np.asarray(mc.is_input)
    assert np.all(std[inp] == 0.0)
    assert np.all(std[~inp] > 0.0)
    np.testing.assert_array_equal(np.asarray(mc.points)[inp], np.asarray(mc.partial))


def test_mean_and_std_match_samples(mc):
    s = np.asarray(mc.samples, np.float64)
    inp = np.asarray(mc.is_input)
    mean = s.mean(axis=0)
    std = np.sqrt(((s - mean) ** 2).sum(-1).mean(0))
    np.testing.assert_allclose(np.asarray(mc.points)[~inp], mean[~inp], atol=2e-6)
    np.testing.assert_allclose(np.asarray(mc.std)[~inp], std[~inp], rtol=1e-3, atol=1e-7)
    np.testing.assert_array_equal(s[:, inp], np.broadcast_to(mc.partial, s[:, inp].shape))


def test_surface_std_matches_a_kd_tree_and_bounds_the_point_std(model, partial_cloud, mc):
    """surface std_i = sqrt(mean_t min_j |mean_i - x_t,j|^2), never above the per-index std;
    the same key gives the same mean, and input points keep std 0."""
    from scipy.spatial import cKDTree

    from jaxgrasp.models.inference import surface_std

    s = np.asarray(mc.samples, np.float64)
    mean = np.asarray(mc.points, np.float64)
    ref = np.sqrt(np.mean([cKDTree(x).query(mean)[0] ** 2 for x in s], axis=0))
    got = np.asarray(surface_std(mc.points, mc.samples))
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=5e-5)  # radius 6 cm: about 3e-4 r
    out = complete(model, partial_cloud, jax.random.key(0), num_samples=T, std_kind="surface")
    np.testing.assert_array_equal(np.asarray(out.points), np.asarray(mc.points))
    inp = np.asarray(out.is_input)
    surf = np.asarray(out.std)
    assert np.all(surf[inp] == 0.0)
    assert np.all(surf[~inp] <= np.asarray(mc.std)[~inp] * (1 + 1e-4) + 5e-5)
    assert surf[~inp].mean() > 0.0
    with pytest.raises(InputError, match="std_kind"):
        complete(model, partial_cloud, 0, num_samples=2, std_kind="normal")
    paper = complete(model, partial_cloud, jax.random.key(0), num_samples=T, std_kind="paper",
                     return_samples=True)
    np.testing.assert_array_equal(np.asarray(paper.std), np.asarray(mc.std))  # "paper" = "point"


def test_tta_std_adds_other_yaws_and_keeps_the_plain_completion(model, partial_cloud, mc):
    """std_kind "tta": the points and samples are the plain passes'; the std is the surface
    std over them and over augmented views (other yaws, jitter), so it differs from the plain
    surface std; inputs keep std 0; the same key gives the same result."""
    key = jax.random.key(0)
    tta = complete(model, partial_cloud, key, num_samples=T, std_kind="tta", return_samples=True)
    np.testing.assert_array_equal(np.asarray(tta.points), np.asarray(mc.points))
    np.testing.assert_array_equal(np.asarray(tta.samples), np.asarray(mc.samples))
    surf = complete(model, partial_cloud, key, num_samples=T, std_kind="surface")
    inp, std = np.asarray(tta.is_input), np.asarray(tta.std)
    assert np.all(std[inp] == 0.0) and np.all(np.isfinite(std)) and std[~inp].min() >= 0.0
    assert not np.allclose(std, np.asarray(surf.std))
    again = complete(model, partial_cloud, key, num_samples=T, std_kind="tta")
    np.testing.assert_array_equal(np.asarray(again.std), std)


def test_model_argument_checked(model, partial_cloud):
    split = nnx.split(model)
    a = complete(split, partial_cloud, 0, num_samples=2)
    b = complete(model, partial_cloud, 0, num_samples=2)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    # e.g. the (model, message) pair of sim.perception.load_completion passed as is
    with pytest.raises(
        InputError, match=r"CompletionNet or its nnx.split.*tuple of \(CompletionNet, str\)"
    ):
        complete((model, "completion: small"), partial_cloud, 0, num_samples=2)
    with pytest.raises(InputError, match="got str"):
        complete("checkpoints/completion_small", partial_cloud, 0, num_samples=2)


def test_same_key_same_output_other_key_differs(model, partial_cloud, mc):
    again = complete(model, partial_cloud, jax.random.key(0), num_samples=T, return_samples=True)
    np.testing.assert_array_equal(again.samples, mc.samples)
    other = complete(model, partial_cloud, jax.random.key(1), num_samples=T, return_samples=True)
    fold = ~np.asarray(mc.is_input)
    moved = np.abs(np.asarray(other.samples) - np.asarray(mc.samples))[:, fold].max(axis=(0, 2))
    assert (moved > 1e-6).mean() > 0.99
    # Different passes of one call differ from each other too.
    assert np.abs(np.asarray(mc.samples[0] - mc.samples[1])[fold]).max() > 1e-4


def test_vmapped_passes_equal_single_passes(split, mc):
    """Pass t of the one-call result equals a separate full forward with the t-th key: the
    shared encoder changes nothing and index i means the same point in every pass."""
    graphdef, params = split
    keys = jax.random.split(jax.random.key(0), T)
    x = (mc.partial - mc.norm_center) / mc.norm_scale
    for t in range(T):
        _, dense = apply_jit(graphdef, params, x, keys[t], deterministic=False)
        # 20 um: float rounding of batched vs single matmuls; a shuffled index or another
        # key moves points by about the std (~0.4 mm here).
        np.testing.assert_allclose(
            dense * mc.norm_scale + mc.norm_center, mc.samples[t], rtol=0, atol=2e-5
        )


def test_deterministic_baseline_equals_forward(split, baseline, partial_cloud):
    graphdef, params = split
    c, s = _norm(baseline.partial)
    x = ((np.asarray(baseline.partial) - c) / s).astype(np.float32)
    _, dense = apply_jit(graphdef, params, x, None, deterministic=True)
    expect = np.asarray(dense, np.float64) * s + c
    np.testing.assert_allclose(baseline.points, expect, rtol=0, atol=1e-5)
    assert np.all(np.asarray(baseline.std) == 0.0) and baseline.samples is None


def test_translation_and_scale_move_output_alike(model, baseline, partial_cloud):
    scale, shift = 1.7, np.array([-0.3, 0.25, 0.4], np.float32)
    moved = complete(model, partial_cloud * scale + shift, 0, num_samples=1, dropout=False)
    expect = np.asarray(baseline.points, np.float64) * scale + shift
    np.testing.assert_allclose(moved.points, expect, rtol=0, atol=2e-5)
    np.testing.assert_allclose(moved.norm_scale, baseline.norm_scale * scale, rtol=1e-5)


@pytest.mark.parametrize("up", [(0.0, -1.0, 0.0), (0.3, 0.2, -0.9), (0.0, 0.0, -1.0)])
def test_up_rotates_the_cloud_to_z_up_and_results_back(model, mc, partial_cloud, up):
    """A cloud in a tilted frame with its `up` completes as the z-up cloud, in its own frame."""
    from jaxgrasp.models.inference import up_rotation

    R = up_rotation(up)
    np.testing.assert_allclose(R @ (np.array(up) / np.linalg.norm(up)), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    tilted = partial_cloud @ R  # rows R^T p: the same cloud in a frame where `up` is up
    res = complete(model, tilted, jax.random.key(0), num_samples=T, return_samples=True, up=up)
    np.testing.assert_allclose(res.points, np.asarray(mc.points) @ R, atol=2e-5)
    np.testing.assert_allclose(res.samples, np.asarray(mc.samples) @ R, atol=2e-5)
    # the std of samples that agree to 2e-5 m agrees to about that: 2.3e-6 m was seen
    np.testing.assert_allclose(res.std, mc.std, atol=1e-5)
    np.testing.assert_allclose(res.norm_rotation, R, atol=1e-6)
    net = (np.asarray(res.partial) - np.asarray(res.norm_center)) @ R.T / float(res.norm_scale)
    net_ref = (np.asarray(mc.partial) - np.asarray(mc.norm_center)) / float(mc.norm_scale)
    np.testing.assert_allclose(net, net_ref, atol=1e-5)  # the network saw the same cloud


@pytest.mark.parametrize("up", [(0.0, 0.0, 0.0), (np.nan, 0.0, 1.0), (1.0, 0.0)])
def test_bad_up(model, partial_cloud, up):
    with pytest.raises(InputError, match="up"):
        complete(model, partial_cloud, 0, num_samples=1, up=up)


def test_small_cloud_points_repeated_evenly():
    rng = np.random.default_rng(1)
    padded, mask = prepare_partial(rng.uniform(-0.05, 0.05, (100, 3)), num_input=512)
    assert padded.shape == (512, 3) and int(mask.sum()) == 100
    idx = np.asarray(sample_indices(jnp.asarray(padded), jnp.asarray(mask), 512))
    counts = np.bincount(idx, minlength=512)
    assert np.all(counts[100:] == 0) and counts[:100].min() >= 5 and counts[:100].max() <= 6


def test_huge_cloud_resampled_with_notice(caplog):
    pts = np.random.default_rng(2).uniform(-0.1, 0.1, (MAX_POINTS + 5000, 3))
    with caplog.at_level(logging.WARNING, logger="jaxgrasp.models.inference"):
        padded, mask = prepare_partial(pts, num_input=2048)
    assert int(mask.sum()) == MAX_POINTS and padded.shape[0] == 131072
    assert "resampled" in caplog.text
    assert len(np.unique(padded[mask], axis=0)) == MAX_POINTS


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((63, 3)) + np.arange(63)[:, None] * 1e-3, "at least 64"),
        (np.full((100, 3), np.nan), "NaN"),
        (np.zeros((100, 2)), r"shape \(N, 3\)"),
        (np.random.default_rng(0).uniform(0, 80.0, (100, 3)), "millimetres"),
    ],
)
def test_bad_input(model, bad, match):
    with pytest.raises(InputError, match=match):
        complete(model, bad, 0)


def test_bad_num_samples(model, partial_cloud):
    with pytest.raises(InputError, match="num_samples"):
        complete(model, partial_cloud, 0, num_samples=0)


def test_checkpoint_round_trip_bf16(tmp_path, model, cfg, split, baseline, partial_cloud):
    folder = save_checkpoint(model, cfg, tmp_path / "ck", {"steps": 0}, storage_dtype="bfloat16")
    payload = json.loads((folder / "config.json").read_text())
    assert payload["preset"] == "tiny" and payload["config"]["width"] == cfg.width
    digest = hashlib.sha256((folder / "weights.npz").read_bytes()).hexdigest()
    loaded, cfg2, info = load_checkpoint(folder, expect_preset="tiny")
    assert cfg2 == cfg and info["sha256"] == digest and info["metadata"] == {"steps": 0}
    want = jax.tree_util.tree_leaves(split[1])
    got = jax.tree_util.tree_leaves(nnx.state(loaded))
    assert info["num_params"] == sum(w.size for w in want)
    for w, g in zip(want, got, strict=True):
        rounded = np.asarray(w).astype(jnp.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(g), rounded)
    again = complete(loaded, partial_cloud, 0, num_samples=1, dropout=False)
    err = np.abs(np.asarray(again.points) - np.asarray(baseline.points)) / float(
        baseline.norm_scale
    )
    assert err.mean() < 0.02  # random weights: bf16 rounding moves points by ~1% of the radius


def test_checkpoint_errors(tmp_path, model, cfg):
    with pytest.raises(InputError, match="no such folder"):
        load_checkpoint(tmp_path / "nowhere")
    folder = save_checkpoint(model, cfg, tmp_path / "ck", {})
    with pytest.raises(InputError, match="preset 'tiny'.*'small'"):
        load_checkpoint(folder, expect_preset="small")

    payload = json.loads((folder / "config.json").read_text())
    payload["config"]["width"] = 32  # still a valid config, but not these weights
    (folder / "config.json").write_text(json.dumps(payload))
    with pytest.raises(InputError, match="shape"):
        load_checkpoint(folder)

    raw = bytearray((folder / "weights.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (folder / "weights.npz").write_bytes(bytes(raw))
    with pytest.raises(InputError, match="corrupt"):
        load_checkpoint(folder)

    (folder / "weights.npz").unlink()
    with pytest.raises(InputError, match="missing"):
        load_checkpoint(folder)
    (folder / "config.json").unlink()
    with pytest.raises(InputError, match="config.json is missing"):
        load_checkpoint(folder)


def test_default_checkpoint_dir():
    path = default_checkpoint_dir(must_exist=False)
    assert path.parts[-2:] == ("checkpoints", "completion_small")
    if not (path / "config.json").is_file():
        with pytest.raises(InputError, match="missing"):
            default_checkpoint_dir()
