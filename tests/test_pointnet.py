"""PointNetGPD port against the torch reference pair, the crop on hand-built clouds, weight I/O.

The reference (a random PointNetGPD with its torch outputs) comes from JAXGRASP_POINTNETGPD_ROOT;
those tests skip locally / fail under CI=true when it is missing. Shapes are kept to a few:
the reference batch (4, 500, 3) and small crop clouds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.errors import InputError
from jaxgrasp.grasp import pointnet as pn

# Tolerances from the reference README: float32 torch vs an independent numpy pass.
ATOL_LOGITS, ATOL_PROBS, ATOL_FEAT = 1e-4, 5e-5, 5e-4


@pytest.fixture(scope="session")
def ref_model(pointnetgpd_root):
    return pn.load_reference_weights(pointnetgpd_root)


@pytest.fixture(scope="session")
def ref_io(pointnetgpd_root):
    with np.load(pointnetgpd_root / "reference_io.npz") as data:
        io = {k: data[k] for k in data.files}
    io["x"] = jnp.asarray(io["points"].transpose(0, 2, 1))  # torch (B, 3, N) -> (B, N, 3)
    return io


# ---------------------------------------------------------------------------------------------
# Network against torch


def test_reproduces_torch_reference(ref_model, ref_io):
    x = ref_io["x"]
    logits = np.asarray(ref_model(x))
    g, trans = ref_model.feat(x)
    probs = np.asarray(jax.nn.softmax(logits, axis=-1))
    errors = {
        "logits": np.abs(logits - ref_io["logits"]).max(),
        "log_probs": np.abs(jax.nn.log_softmax(logits) - ref_io["log_probs"]).max(),
        "probs": np.abs(probs - ref_io["probs"]).max(),
        "stn_trans": np.abs(np.asarray(trans) - ref_io["stn_trans"]).max(),
        "global_feat": np.abs(np.asarray(g) - ref_io["global_feat"]).max(),
    }
    print("max abs errors vs torch:", {k: f"{v:.2e}" for k, v in errors.items()})
    assert errors["logits"] < ATOL_LOGITS and errors["log_probs"] < ATOL_LOGITS
    assert errors["probs"] < ATOL_PROBS and errors["stn_trans"] < ATOL_LOGITS
    assert errors["global_feat"] < ATOL_FEAT
    np.testing.assert_array_equal(probs.argmax(-1), ref_io["pred"])
    assert ref_model.num_classes == 3


def test_score_matches_reference_and_vmap(ref_model, ref_io):
    x = ref_io["x"]
    score = np.asarray(pn.pointnet_score(ref_model, x))
    assert score.shape == (4,)
    np.testing.assert_allclose(score, ref_io["score"], atol=ATOL_PROBS)
    assert np.all((score >= 0) & (score <= 1))
    per_grasp = np.stack([np.asarray(pn.pointnet_score(ref_model, xi)) for xi in x])
    vmapped = jax.jit(jax.vmap(lambda p: pn.pointnet_score(ref_model, p)))(x)
    # float32 summation order differs between batch sizes; cross-grasp leakage (batch
    # statistics) would move scores by more than 1e-2.
    np.testing.assert_allclose(per_grasp, score, atol=1e-5)
    np.testing.assert_allclose(np.asarray(vmapped), score, atol=1e-5)
    masked = pn.pointnet_score(ref_model, x, valid=np.array([True, False, True, False]))
    np.testing.assert_allclose(np.asarray(masked), score * [1, 0, 1, 0], atol=1e-6)
    with pytest.raises(InputError, match="expected shape"):
        pn.pointnet_score(ref_model, np.zeros((4, 500, 2)))


def test_train_mode_uses_batch_statistics(ref_model, ref_io):
    x = ref_io["x"]
    model = nnx.clone(ref_model)
    bn = model.feat.stn.bn1
    old_mean = np.asarray(bn.mean[...])
    eval_logits = np.asarray(model(x))
    model.train()
    train_logits = np.asarray(model(x))
    # Torch's BatchNorm1d over (B, C, N) in train mode: per channel over batch and points.
    h = np.einsum("bni,io->bno", np.asarray(x, np.float64), np.asarray(model.feat.stn.conv1.kernel))
    h += np.asarray(model.feat.stn.conv1.bias)
    batch_mean = h.mean(axis=(0, 1))
    np.testing.assert_allclose(bn.mean[...], 0.9 * old_mean + 0.1 * batch_mean, atol=1e-5)
    assert np.abs(train_logits - eval_logits).max() > 1e-2
    # Scoring always uses the running statistics, whatever the model's mode (a jitted call
    # against an eager one: float32 rounding, 1.4e-6 seen with jaxlib 0.10.2).
    np.testing.assert_allclose(
        pn.pointnet_score(model, x), jax.nn.softmax(model(x, True))[:, -1], atol=1e-5
    )


def test_fresh_model_shapes_and_init():
    sizes = {}
    for k in (2, 3):
        model = nnx.eval_shape(lambda k=k: pn.PointNetGPD(k, rngs=nnx.Rngs(0)))
        sizes[k] = sum(v.size for v in jax.tree_util.tree_leaves(nnx.state(model, nnx.Param)))
    # README: 1,604,620 for k = 3; the 2-class head has 257 fewer (one row of fc3).
    assert sizes == {3: 1_604_620, 2: 1_604_620 - 257}
    bound = 1 / np.sqrt(1024)  # torch default U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    w = np.asarray(pn._torch_uniform(1024)(jax.random.key(0), (1024, 512)))
    assert np.abs(w).max() <= bound and np.abs(w).max() > 0.99 * bound
    assert abs(w.std() - bound / np.sqrt(3)) < 1e-3 * bound * 10
    with pytest.raises(InputError, match="num_classes"):
        pn.PointNetGPD(1, rngs=nnx.Rngs(0))


# ---------------------------------------------------------------------------------------------
# Weight files


def test_save_load_round_trip(ref_model, ref_io, pointnetgpd_root, tmp_path):
    path = pn.save_weights(ref_model, tmp_path / "pointnet.npz")
    with np.load(path) as saved, np.load(pointnetgpd_root / pn.REFERENCE_WEIGHTS) as ref:
        # Torch names and layouts: exactly the torch file, bar the unused counters.
        expected = {k for k in ref.files if not k.endswith("num_batches_tracked")}
        assert set(saved.files) == expected
        for k in expected:
            np.testing.assert_array_equal(saved[k], ref[k], err_msg=k)
    loaded = pn.load_weights(path)
    np.testing.assert_array_equal(loaded(ref_io["x"]), ref_model(ref_io["x"]))
    monkey_env = pytest.MonkeyPatch()
    monkey_env.setenv(pn.REFERENCE_ENV, str(pointnetgpd_root))
    try:
        assert pn.load_reference_weights().num_classes == 3
        monkey_env.delenv(pn.REFERENCE_ENV)
        with pytest.raises(InputError, match=pn.REFERENCE_ENV):
            pn.load_reference_weights()
    finally:
        monkey_env.undo()


def test_weight_file_errors(ref_model, tmp_path):
    with pytest.raises(InputError, match="no such"):
        pn.load_weights(tmp_path / "missing.npz")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 definitely not a zip archive")
    with pytest.raises(InputError, match="not a readable"):
        pn.load_weights(corrupt)
    good = pn.state_dict(ref_model)
    cases = {
        "shape": {**good, "feat.conv2.weight": good["feat.conv2.weight"][:, :32]},
        "missing": {k: v for k, v in good.items() if k != "bn2.running_var"},
        "unknown": {**good, "fc4.weight": np.zeros((3, 3), np.float32)},
        "finite": {**good, "fc1.bias": np.full(512, np.nan, np.float32)},
        "fc3": {k: v for k, v in good.items() if k != "fc3.weight"},
    }
    for name, arrays in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)
        with pytest.raises(InputError, match=name):
            pn.load_weights(path)


# ---------------------------------------------------------------------------------------------
# Crop


def _pose(angle: float, t) -> np.ndarray:
    """A grasp pose: rotation about (1, 1, 1)/sqrt(3) by `angle`, translation t."""
    axis = np.ones(3) / np.sqrt(3)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T.astype(np.float32)


REGION = pn.ClosingRegion(depth=0.04, width=0.08, height=0.02)


@pytest.fixture(scope="session")
def hand_cloud():
    """Points at known grasp-frame positions (12 inside REGION, 8 just outside), in a world
    frame reached by a rotation and translation."""
    inside = np.array(
        [[0, 0, 0], [0.019, 0, 0], [-0.019, 0.039, 0.009], [0.01, -0.039, -0.009]]
        + [[0.004 * i, 0.005 * i, 0.002 * i + 0.001] for i in range(-4, 4)],
        dtype=np.float32,
    )
    outside = np.array(
        [[0.021, 0, 0], [-0.021, 0, 0], [0, 0.041, 0], [0, -0.041, 0]]
        + [[0, 0, 0.011], [0, 0, -0.011], [0.03, 0.05, 0.02], [0.5, 0, 0]],
        dtype=np.float32,
    )
    local = np.concatenate([outside[:4], inside, outside[4:]])
    is_inside = np.r_[np.zeros(4, bool), np.ones(len(inside), bool), np.zeros(4, bool)]
    T = _pose(0.7, [0.3, -0.2, 0.5])
    world = local @ T[:3, :3].T + T[:3, 3]
    return world.astype(np.float32), T, local, is_inside


def _as_set(pts) -> set:
    return {tuple(np.round(np.asarray(p, np.float64), 5)) for p in pts}


def test_crop_keeps_inside_and_transforms(hand_cloud):
    world, T, local, is_inside = hand_cloud
    n = 24  # more slots than the 12 inside points: all of them appear, repeated
    pts, mask = pn.crop_to_gripper(world, T, REGION, n_points=n)
    np.testing.assert_array_equal(mask, is_inside)
    expected = local[is_inside] * np.array([1, 1, -1], np.float32)  # PointNetGPD's z = -z
    assert pts.shape == (n, 3)
    assert _as_set(pts) == _as_set(expected)
    pts_few, _ = pn.crop_to_gripper(world, T, REGION, n_points=6)  # strided, no repeats
    assert len(_as_set(pts_few)) == 6 and _as_set(pts_few) <= _as_set(expected)


def test_crop_random_resampling(hand_cloud):
    world, T, local, is_inside = hand_cloud
    expected = _as_set(local[is_inside] * np.array([1, 1, -1], np.float32))
    key = jax.random.key(3)
    few, _ = pn.crop_to_gripper(world, T, REGION, n_points=6, key=key)
    assert len(_as_set(few)) == 6 and _as_set(few) <= expected  # without replacement
    many, _ = pn.crop_to_gripper(world, T, REGION, n_points=24, key=key)
    assert _as_set(many) <= expected  # with replacement: every slot is an inside point
    other, _ = pn.crop_to_gripper(world, T, REGION, n_points=24, key=jax.random.key(4))
    assert not np.array_equal(many, other)
    far = np.eye(4, dtype=np.float32)
    far[:3, 3] = [5.0, 5.0, 5.0]
    empty, mask = pn.crop_to_gripper(world, far, REGION, n_points=6, key=key)
    assert not np.asarray(mask).any()
    np.testing.assert_array_equal(empty, np.zeros((6, 3)))


def _argsort_slots(mask, n_points, key):
    """The resampling by its definition: the masked points ordered by a stable argsort (cloud
    order, or random draws with a key), then strided / first n / drawn with replacement."""
    count = int(mask.sum())
    slots = np.arange(n_points)
    if key is None:
        return np.argsort(~mask, kind="stable")[(slots * count) // n_points]
    k_order, k_pick = jax.random.split(key)
    u = np.asarray(jax.random.uniform(k_order, mask.shape))
    order = np.argsort(np.where(mask, u, 2.0), kind="stable")
    repeat = np.asarray(jax.random.randint(k_pick, (n_points,), 0, max(count, 1)))
    return order[slots if count > n_points else repeat]


@pytest.mark.parametrize("n_cloud", [40, 3000])
def test_resample_slots_equal_a_full_argsort(n_cloud):
    rng = np.random.default_rng(n_cloud)
    for count in sorted({0, 1, 7, 24, 25, 26, 39, 40, min(500, n_cloud)}):
        mask = rng.permutation(n_cloud) < count
        for key in (None, jax.random.key(count)):
            got = np.asarray(pn._resample_slots(jnp.asarray(mask), 25, key))
            np.testing.assert_array_equal(got, _argsort_slots(mask, 25, key))
            if count:
                assert mask[got].all()


def test_crop_many_equals_per_grasp(hand_cloud):
    world, T, _, _ = hand_cloud
    T2 = _pose(-1.2, [0.31, -0.19, 0.5])
    Ts = np.stack([T, T2])
    pts, masks = pn.crop_to_grippers(world, Ts, REGION, n_points=6)
    for g in range(2):
        p1, m1 = pn.crop_to_gripper(world, Ts[g], REGION, n_points=6)
        np.testing.assert_array_equal(pts[g], p1)
        np.testing.assert_array_equal(masks[g], m1)
    key = jax.random.key(0)
    pts_r, _ = pn.crop_to_grippers(world, Ts, REGION, n_points=6, key=key)
    p1, _ = pn.crop_to_gripper(world, Ts[1], REGION, n_points=6, key=jax.random.split(key, 2)[1])
    np.testing.assert_array_equal(pts_r[1], p1)


def test_crop_errors_and_region(hand_cloud):
    world, T, _, _ = hand_cloud
    assert pn.POINTNETGPD_REGION.half_extents.tolist() == pytest.approx([0.02125, 0.0425, 0.02125])
    with pytest.raises(InputError, match="depth"):
        pn.ClosingRegion(depth=-0.01, width=0.08, height=0.02)
    with pytest.raises(InputError, match="points"):
        pn.crop_to_gripper(world[:, :2], T, REGION)
    with pytest.raises(InputError, match="T_frame_grasp"):
        pn.crop_to_gripper(world, T[:3], REGION)
    with pytest.raises(InputError, match="n_points"):
        pn.crop_to_gripper(world, T, REGION, n_points=0)
    with pytest.raises(InputError, match="ClosingRegion"):
        pn.crop_to_gripper(world, T, (0.04, 0.08, 0.02))
    with pytest.raises(InputError, match="G, 4, 4"):
        pn.crop_to_grippers(world, T, REGION)
