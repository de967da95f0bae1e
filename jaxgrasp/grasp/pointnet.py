"""PointNetGPD grasp scorer (Liang et al., ICRA 2019) in Flax NNX.

The network is PointNetGPD's `PointNetCls` (model/pointnet.py of github.com/lianghongzhuo/
PointNetGPD): an input transform (STN3d) predicts a 3x3 matrix T applied to the points as row
vectors (x' = x @ T), then shared per-point layers 3 -> 64 -> 128 -> 1024 (no ReLU after the
last BatchNorm), a global max over the points, and a head 1024 -> 512 -> 256 -> k. Every
BatchNorm follows torch's BatchNorm1d (eps 1e-5, momentum 0.1 = Flax momentum 0.9); there is
no dropout. The input is the points inside the gripper's closing region in PointNetGPD's gripper
frame, raw metres (no centring, no scaling), resampled to a fixed count (`crop_to_gripper`).

Score: softmax(logits)[best] with best = k - 1, the last class, which is "good" in both of
PointNetGPD's labellings (class 2 of the 3-class model, mu <= 0.5; class 1 of the 2-class one).

Weights files (`load_weights`, `save_weights`, `load_reference_weights`) use torch's
`state_dict` names and layouts, so a file written here loads into PyTorch PointNetGPD too.
Points are channels-last here: (..., N, 3) instead of torch's (B, 3, N).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from jaxgrasp.atomic import write_npz
from jaxgrasp.errors import InputError
from jaxgrasp.ops.split_precision import resolve as resolve_split
from jaxgrasp.ops.split_precision import split_dot

# PointNetGPD's values (README of ../shared/pointnetgpd, from dataset.py / main_test.py).
NUM_CLASSES = 3  # pointnetgpd_3class.model, the default inference model
N_POINTS = 500  # main_test.py / kinect2grasp.py input_points_num (main_1v_mc.py trains on 750)
MIN_REGION_POINTS = 50  # dataset.py drops a grasp with fewer points in its closing region
ROBOTIQ_85_WIDTH = 0.085  # m, the grasp max width PointNetGPD's crop box is built from
BN_EPS = 1e-5  # torch BatchNorm1d default
BN_MOMENTUM = 0.9  # Flax weight on the old running value = 1 - torch's momentum 0.1
PRECISION = jax.lax.Precision.HIGHEST  # float32 matmuls: TF32/bf16 miss the 1e-4 reference
REFERENCE_ENV = "JAXGRASP_POINTNETGPD_ROOT"
REFERENCE_WEIGHTS = "reference_weights.npz"

# PointNetGPD's gripper frame is (approach, binormal, binormal x approach): our grasp frame
# (docs/contracts.md: x approach, y closing, z = x cross y) with z negated, a left-handed frame.
GRASP_TO_POINTNETGPD = np.diag([1.0, 1.0, -1.0]).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Network


def _torch_uniform(fan_in: int):
    """torch's default Conv1d/Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / np.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class _Dense(nnx.Linear):
    """A Linear layer, or a kernel-size-1 Conv1d on channels-last points, in float32 by
    `matmul` (`ops.split_precision`: "float32" at HIGHEST, "bf16x6" / "bf16x3" on bfloat16
    matrix units with split operands, "auto" float32 on a CPU and bf16x3 elsewhere: scores
    within 1e-6 of float32's on an H100, `bench/scorer_nets.py`)."""

    def __init__(self, d_in: int, d_out: int, matmul: str, rngs: nnx.Rngs):
        resolve_split(matmul)  # a bad mode fails here, not at the first call
        init = _torch_uniform(d_in)
        super().__init__(d_in, d_out, precision=PRECISION, kernel_init=init, bias_init=init,
                         rngs=rngs)  # fmt: skip
        self.matmul = matmul

    def __call__(self, x):
        mode = resolve_split(self.matmul, "bf16x3")
        if mode == "float32":
            return super().__call__(x)
        return split_dot(x, self.kernel[...], mode) + self.bias[...]


def _dense(d_in: int, d_out: int, rngs: nnx.Rngs, matmul: str = "auto") -> nnx.Linear:
    return _Dense(d_in, d_out, matmul, rngs)


def set_matmul(model: nnx.Module, mode: str) -> None:
    """Set how every layer of a PointNetGPD (or any module holding its layers) multiplies:
    "auto", "float32", "bf16x3" or "bf16x6" (`_Dense`), in place."""
    resolve_split(mode)
    for _, node in nnx.iter_graph(model):
        if isinstance(node, _Dense):
            node.matmul = mode


def _bn(dim: int, rngs: nnx.Rngs) -> nnx.BatchNorm:
    return nnx.BatchNorm(dim, epsilon=BN_EPS, momentum=BN_MOMENTUM, rngs=rngs)


def _block(dense: nnx.Linear, bn: nnx.BatchNorm, x, ura, relu: bool = True):
    y = bn(dense(x), use_running_average=ura)
    return jax.nn.relu(y) if relu else y


class STN3d(nnx.Module):
    """PointNet's input transform: (..., N, 3) points -> (..., 3, 3) T, identity included."""

    def __init__(self, *, rngs: nnx.Rngs, matmul: str = "auto"):
        self.conv1, self.conv2, self.conv3 = (
            _dense(3, 64, rngs, matmul),
            _dense(64, 128, rngs, matmul),
            _dense(128, 1024, rngs, matmul),
        )
        self.fc1, self.fc2, self.fc3 = (
            _dense(1024, 512, rngs, matmul),
            _dense(512, 256, rngs, matmul),
            _dense(256, 9, rngs, matmul),
        )
        self.bn1, self.bn2, self.bn3 = _bn(64, rngs), _bn(128, rngs), _bn(1024, rngs)
        self.bn4, self.bn5 = _bn(512, rngs), _bn(256, rngs)

    def __call__(self, x: Float[Array, "*batch n 3"], use_running_average: bool | None = None):
        ura = use_running_average
        h = _block(self.conv1, self.bn1, x, ura)
        h = _block(self.conv2, self.bn2, h, ura)
        h = _block(self.conv3, self.bn3, h, ura).max(axis=-2)
        h = _block(self.fc1, self.bn4, h, ura)
        h = _block(self.fc2, self.bn5, h, ura)
        out = self.fc3(h) + jnp.eye(3, dtype=h.dtype).reshape(9)
        return out.reshape(*out.shape[:-1], 3, 3)  # row-major: T[i, j] = out[3 i + j]


class PointNetFeat(nnx.Module):
    """STN, then per-point 3 -> 64 -> 128 -> 1024 (no ReLU after bn3), max over points.

    Returns (global feature (..., 1024), T (..., 3, 3)).
    """

    def __init__(self, *, rngs: nnx.Rngs, matmul: str = "auto"):
        self.stn = STN3d(rngs=rngs, matmul=matmul)
        self.conv1, self.conv2, self.conv3 = (
            _dense(3, 64, rngs, matmul),
            _dense(64, 128, rngs, matmul),
            _dense(128, 1024, rngs, matmul),
        )
        self.bn1, self.bn2, self.bn3 = _bn(64, rngs), _bn(128, rngs), _bn(1024, rngs)

    def __call__(self, x: Float[Array, "*batch n 3"], use_running_average: bool | None = None):
        ura = use_running_average
        trans = self.stn(x, ura)
        x = jnp.einsum("...ni,...ij->...nj", x, trans, precision=PRECISION)
        h = _block(self.conv1, self.bn1, x, ura)
        h = _block(self.conv2, self.bn2, h, ura)
        h = _block(self.conv3, self.bn3, h, ura, relu=False)
        return h.max(axis=-2), trans


class PointNetGPD(nnx.Module):
    """PointNetGPD's PointNetCls: (..., N, 3) gripper-frame points (m) -> (..., k) logits.

    The attribute names mirror torch's (`feat.stn.conv1`, `fc1`, `bn1`, ...), so weights map
    one to one. BatchNorm uses batch statistics when `use_running_average` is False (the
    constructor's default, for training; needs a leading batch axis) and running statistics
    when True (`model.eval()`, or per call). `matmul`: how its layers multiply in float32
    (`_Dense`; off a CPU, bfloat16 units with split operands: on an H100 the float32
    products of scoring 1586 grasps took 15.7 ms on FMA units). Score: softmax(logits)[...,
    k - 1], the probability of the best class (class 2 "good" of the 3-class model).
    """

    def __init__(self, num_classes: int = NUM_CLASSES, *, rngs: nnx.Rngs, matmul: str = "auto"):
        if not isinstance(num_classes, int) or num_classes < 2:
            raise InputError(f"num_classes must be an int >= 2, got {num_classes!r}")
        self.num_classes = num_classes
        self.feat = PointNetFeat(rngs=rngs, matmul=matmul)
        self.fc1, self.fc2, self.fc3 = (
            _dense(1024, 512, rngs, matmul),
            _dense(512, 256, rngs, matmul),
            _dense(256, num_classes, rngs, matmul),
        )
        self.bn1, self.bn2 = _bn(512, rngs), _bn(256, rngs)

    def __call__(self, x: Float[Array, "*batch n 3"], use_running_average: bool | None = None):
        ura = use_running_average
        g, _ = self.feat(x, ura)
        h = _block(self.fc1, self.bn1, g, ura)
        h = _block(self.fc2, self.bn2, h, ura)
        return self.fc3(h)


@functools.partial(jax.jit, static_argnums=0)
def _score(graphdef, state, points: Float[Array, "*batch n 3"]) -> Float[Array, "*batch"]:
    # A pure function of (graphdef, state): unlike nnx.jit it may run under jax.vmap/jit.
    logits = nnx.merge(graphdef, state)(points, use_running_average=True)
    return jax.nn.softmax(logits, axis=-1)[..., -1]


def pointnet_score(
    model: PointNetGPD,
    points_in_gripper: Float[ArrayLike, "*batch n 3"],
    valid: Bool[ArrayLike, "*batch"] | None = None,
) -> Float[Array, "*batch"]:
    """PointNetGPD scores in [0, 1] of (..., n, 3) cropped grasps (e.g. (G, n, 3) -> (G,)).

    Always uses the BatchNorm running statistics (eval mode), so each grasp is scored on its
    own and the function can be vmapped. Points: PointNetGPD's gripper frame, metres, as
    `crop_to_gripper` returns them. Where `valid` is False (e.g. fewer than MIN_REGION_POINTS
    points in the closing region) the score is 0, as upstream's inference rejects such grasps.
    """
    pts = jnp.asarray(points_in_gripper, dtype=jnp.float32)
    if pts.ndim < 2 or pts.shape[-1] != 3:
        raise InputError(f"points_in_gripper: expected shape (..., n, 3), got {pts.shape}")
    score = _score(*nnx.split(model), pts)
    if valid is not None:
        score = jnp.where(jnp.asarray(valid, dtype=bool), score, 0.0)
    return score


# ---------------------------------------------------------------------------------------------
# Weights: torch state_dict names and layouts
# (Conv1d weight (out, in, 1), Linear weight (out, in); Flax kernels are (in, out)).

_BN_FIELDS = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}


def _layers(model: PointNetGPD):
    """(torch name, module) of every Linear and BatchNorm layer."""
    for path, module in nnx.iter_modules(model):
        if isinstance(module, nnx.Linear | nnx.BatchNorm):
            yield ".".join(str(p) for p in path), module


def _expected_shapes(model: PointNetGPD) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for name, m in _layers(model):
        if isinstance(m, nnx.Linear):
            d_in, d_out = m.kernel.shape
            conv = name.rsplit(".", 1)[-1].startswith("conv")
            shapes[f"{name}.weight"] = (d_out, d_in, 1) if conv else (d_out, d_in)
            shapes[f"{name}.bias"] = (d_out,)
        else:
            for field in _BN_FIELDS:
                shapes[f"{name}.{field}"] = (m.num_features,)
    return shapes


def state_dict(model: PointNetGPD) -> dict[str, np.ndarray]:
    """The model's weights as torch-named float32 arrays in torch layouts."""
    out = {}
    for name, m in _layers(model):
        if isinstance(m, nnx.Linear):
            w = np.asarray(m.kernel[...]).T
            out[f"{name}.weight"] = w[:, :, None] if "conv" in name.rsplit(".", 1)[-1] else w
            out[f"{name}.bias"] = np.asarray(m.bias[...])
        else:
            for field, attr in _BN_FIELDS.items():
                out[f"{name}.{field}"] = np.asarray(getattr(m, attr)[...])
    return {k: v.astype(np.float32) for k, v in out.items()}


def _set_state_dict(model: PointNetGPD, arrays: dict[str, np.ndarray]) -> None:
    """Replace every variable (also those of an nnx.eval_shape model) by the torch arrays."""
    for name, m in _layers(model):
        if isinstance(m, nnx.Linear):
            w = arrays[f"{name}.weight"]
            m.kernel.set_value(jnp.asarray((w[:, :, 0] if w.ndim == 3 else w).T))
            m.bias.set_value(jnp.asarray(arrays[f"{name}.bias"]))
        else:
            for field, attr in _BN_FIELDS.items():
                getattr(m, attr).set_value(jnp.asarray(arrays[f"{name}.{field}"]))


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(f"{path}: no such weights file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(f"{path}: not a readable .npz weights file ({e})") from None


def load_weights(path: str | os.PathLike) -> PointNetGPD:
    """A PointNetGPD (eval mode) from a torch-named .npz (`save_weights`' or upstream's).

    The class count comes from `fc3.weight`. `*.num_batches_tracked` entries are ignored.
    Raises InputError for a missing or unreadable file, missing or unknown entries, wrong
    shapes, or non-finite values.
    """
    path = Path(path)
    arrays = _read_npz(path)
    arrays = {k: v for k, v in arrays.items() if not k.endswith(".num_batches_tracked")}
    fc3 = arrays.get("fc3.weight")
    if fc3 is None or fc3.ndim != 2 or fc3.shape[0] < 2:
        raise InputError(f"{path}: no valid 'fc3.weight'; not a PointNetGPD weights file")
    k = int(fc3.shape[0])
    model = nnx.eval_shape(lambda: PointNetGPD(k, rngs=nnx.Rngs(0)))  # no random init
    expected = _expected_shapes(model)
    missing = sorted(set(expected) - set(arrays))
    unknown = sorted(set(arrays) - set(expected))
    if missing:
        raise InputError(f"{path}: {len(missing)} missing entries, e.g. {missing[:3]}")
    if unknown:
        raise InputError(f"{path}: {len(unknown)} unknown entries, e.g. {unknown[:3]}")
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise InputError(f"{path}: '{key}' has shape {arrays[key].shape}, expected {shape}")
        if not np.issubdtype(arrays[key].dtype, np.floating) or not np.isfinite(arrays[key]).all():
            raise InputError(f"{path}: '{key}' is not a finite float array")
    _set_state_dict(model, {k: v.astype(np.float32) for k, v in arrays.items()})
    model.eval()
    return model


def save_weights(model: PointNetGPD, path: str | os.PathLike) -> Path:
    """Write the weights (torch names and layouts, float32, no num_batches_tracked) to `path`,
    atomically. `load_weights` reads it back; torch's load_state_dict accepts it as well."""
    return write_npz(path, **state_dict(model))


def load_reference_weights(path: str | os.PathLike | None = None) -> PointNetGPD:
    """The random PointNetGPD reference copy (eval mode), for checking the port.

    `path`: the reference_weights.npz file or a folder holding it; None reads the folder
    from the JAXGRASP_POINTNETGPD_ROOT environment variable.
    """
    if path is None:
        root = os.environ.get(REFERENCE_ENV)
        if not root:
            raise InputError(f"{REFERENCE_ENV} is not set; pass the reference folder or file")
        path = root
    path = Path(path)
    return load_weights(path / REFERENCE_WEIGHTS if path.is_dir() else path)


# ---------------------------------------------------------------------------------------------
# Input: the points of the closing region in the gripper frame, resampled to a fixed count


@dataclasses.dataclass(frozen=True)
class ClosingRegion:
    """The box of the grasp frame whose points PointNetGPD sees (metres, strict inequalities).

    |x - x_center| < depth/2 along the approach, |y| < width/2 along the closing direction,
    |z| < height/2. PointNetGPD's training crop (dataset.py) is |x| < w/4, |y| < w/2,
    |z| < w/4 about the grasp centre for the gripper's max width w: `POINTNETGPD_REGION`.
    """

    depth: float
    width: float
    height: float
    x_center: float = 0.0

    def __post_init__(self):
        for name in ("depth", "width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise InputError(
                    f"ClosingRegion.{name} must be a positive number of m, got {value}"
                )

    @property
    def half_extents(self) -> np.ndarray:
        return np.array([self.depth, self.width, self.height], dtype=np.float32) / 2


POINTNETGPD_REGION = ClosingRegion(
    depth=ROBOTIQ_85_WIDTH / 2, width=ROBOTIQ_85_WIDTH, height=ROBOTIQ_85_WIDTH / 2
)


def _resample_slots(mask, n_points: int, key):
    """Indices (n_points,) into the cloud: n of the masked points, without replacement when
    there are more than n, else with replacement (PointNetGPD's np.random.choice). Without a
    key: evenly strided over the masked points in cloud order (repeats when there are few).

    Neither way sorts the whole cloud (a per-crop argsort costs 7x more for 2048 crops of a
    20k-point cloud on a CPU), and both give the indices a stable argsort would: with a key
    only the n_points lowest draws can be picked, which `lax.top_k` finds (it puts the lower
    index first among equal keys, as a stable sort does); without one, the j-th masked
    point is found by a binary search of the running count."""
    count = mask.sum()
    slots = jnp.arange(n_points)
    if key is None:
        pick = (slots * count) // n_points
        idx = jnp.searchsorted(jnp.cumsum(mask), pick + 1)  # the pick-th masked point
        return jnp.where(count > 0, idx, 0)
    k_order, k_pick = jax.random.split(key)
    u = jax.random.uniform(k_order, mask.shape)
    k = min(n_points, mask.shape[0])
    order = jax.lax.top_k(-jnp.where(mask, u, 2.0), k)[1]  # masked first, in random order
    repeat = jax.random.randint(k_pick, (n_points,), 0, jnp.maximum(count, 1))
    return order[jnp.where(count > n_points, slots, repeat)]


@functools.partial(jax.jit, static_argnames=("region", "n_points"))
def _crop(points, T_frame_grasp, region: ClosingRegion, n_points: int, key, point_mask=None):
    R, t = T_frame_grasp[:3, :3], T_frame_grasp[:3, 3]
    local = (points - t) @ R  # rows: R^T (p - t), the grasp frame
    centre = jnp.array([region.x_center, 0.0, 0.0], dtype=jnp.float32)
    mask = jnp.all(jnp.abs(local - centre) < region.half_extents, axis=-1)
    if point_mask is not None:
        mask = mask & point_mask
    idx = _resample_slots(mask, n_points, key)
    pts = local[idx] @ GRASP_TO_POINTNETGPD
    return jnp.where(mask.any(), pts, 0.0), mask


def _check_crop_inputs(points, T, region, n_points):
    if not isinstance(region, ClosingRegion):
        raise InputError(f"region must be a ClosingRegion, got {type(region).__name__}")
    if not isinstance(n_points, int) or n_points < 1:
        raise InputError(f"n_points must be a positive int, got {n_points!r}")
    points = jnp.asarray(points, dtype=jnp.float32)
    T = jnp.asarray(T, dtype=jnp.float32)
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise InputError(f"points: expected shape (N, 3) with N > 0, got {points.shape}")
    return points, T


def crop_to_gripper(
    points: Float[ArrayLike, "N 3"],
    T_frame_grasp: Float[ArrayLike, "4 4"],
    region: ClosingRegion = POINTNETGPD_REGION,
    n_points: int = N_POINTS,
    key: PRNGKeyArray | None = None,
) -> tuple[Float[Array, "n 3"], Bool[Array, " N"]]:
    """PointNetGPD's input for one grasp: the cloud's points inside the closing region.

    Args:
      points: (N, 3) cloud in `frame`, metres.
      T_frame_grasp: (4, 4) grasp pose in `frame` (docs/contracts.md's grasp frame: x approach,
        y closing, z = x cross y, origin at the tool centre point).
      region: the box in the grasp frame (`ClosingRegion`).
      n_points: the fixed count the network takes (PointNetGPD: 500).
      key: PRNG key for PointNetGPD's random resampling; None for a deterministic one.
    Returns:
      pts (n_points, 3): the region's points resampled to n_points, in PointNetGPD's gripper
        frame, which is our grasp frame with z negated (its z = y cross x, left-handed); raw
        metres. All zeros when the region holds no point.
      mask (N,): which cloud points lie in the region; mask.sum() < MIN_REGION_POINTS marks a
        grasp PointNetGPD would drop.
    """
    points, T = _check_crop_inputs(points, T_frame_grasp, region, n_points)
    if T.shape != (4, 4):
        raise InputError(f"T_frame_grasp: expected shape (4, 4), got {T.shape}")
    return _crop(points, T, region, n_points, key)


@functools.partial(jax.jit, static_argnames=("region", "n_points"))
def _crop_many(points, T, region, n_points, keys, point_mask=None):
    if keys is None:
        return jax.vmap(lambda Ti: _crop(points, Ti, region, n_points, None, point_mask))(T)
    return jax.vmap(lambda Ti, ki: _crop(points, Ti, region, n_points, ki, point_mask))(T, keys)


def crop_to_grippers(
    points: Float[ArrayLike, "N 3"],
    T_frame_grasp: Float[ArrayLike, "G 4 4"],
    region: ClosingRegion = POINTNETGPD_REGION,
    n_points: int = N_POINTS,
    key: PRNGKeyArray | None = None,
    point_mask: Bool[ArrayLike, " N"] | None = None,
) -> tuple[Float[Array, "G n 3"], Bool[Array, "G N"]]:
    """`crop_to_gripper` for G grasps of one cloud: (G, n_points, 3) points and (G, N) masks.
    With a key, grasp g uses jax.random.split(key, G)[g]. point_mask (N,): False for padding
    points, which no crop takes."""
    points, T = _check_crop_inputs(points, T_frame_grasp, region, n_points)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T_frame_grasp: expected shape (G, 4, 4), got {T.shape}")
    if point_mask is not None:
        point_mask = jnp.asarray(point_mask, bool)
        if point_mask.shape != points.shape[:1]:
            raise InputError(f"point_mask: expected shape ({len(points)},), got "
                             f"{point_mask.shape}")  # fmt: skip
    keys = None if key is None else jax.random.split(key, T.shape[0])
    return _crop_many(points, T, region, n_points, keys, point_mask)
