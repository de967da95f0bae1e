"""Shape completion with Monte Carlo dropout uncertainty: one jitted call for all passes.

The method's step 3: dropout stays on at inference, T = 60 passes; the
spread of each output point over the passes is its uncertainty. Here the partial is sampled
and normalised once, `CompletionNet.encode` (FPS, DGCNN grouping, embeddings: everything
before the first dropout) runs once, and `decode` runs as one `vmap` over T dropout keys.

Normalisation: the network sees the sampled partial centred on its centroid and scaled so
its farthest point lies on the unit sphere; results are mapped back to the caller's frame.
The network was trained on gravity-aligned clouds (z up, any yaw): it is not rotation
invariant. A cloud in another frame (a camera's, say) needs `up`, the up direction in that
frame: the cloud is rotated to z up for the network and the results rotated back.
"""

from __future__ import annotations

import dataclasses
import logging
from functools import partial as _partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.models.pointr import CompletionNet, mc_decode
from jaxgrasp.ops import farthest_point_sample
from jaxgrasp.validate import check_cloud

logger = logging.getLogger(__name__)

MIN_POINTS = 64  # issue 3, "Bad input": fewer points are refused
MAX_POINTS = 100_000  # issue 3, "Bad input": larger clouds are resampled uniformly first
DEFAULT_NUM_SAMPLES = 60  # the paper's T = 60 dropout passes
MIN_SCALE = 1e-6  # meters; keeps a degenerate (one-point) cloud from dividing by zero


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CompletionResult:
    """A completed cloud in the caller's frame, meters (D = cfg.num_dense, P = cfg.num_input).

    points: (D, 3) per-point mean over the passes.
    std: (D,) per-point standard deviation in meters: sqrt(mean_t ||x_t - mean||^2), i.e.
      the norm over x, y, z of the per-coordinate (population) standard deviations.
    is_input: (D,) bool, True for the last P points (the network input, std exactly 0).
    samples: (T, D, 3) every pass, when asked for; else None.
    partial: (P, 3) the sampled input cloud the network saw.
    norm_center: (3,), norm_scale () and norm_rotation (3, 3): network frame =
      norm_rotation (caller frame - center) / scale (norm_rotation is the identity unless
      `complete` was given `up`).
    Point i of every sample comes from the same coarse point and folding seed.
    """

    points: Float[Array, "d 3"]
    std: Float[Array, " d"]
    is_input: Bool[Array, " d"]
    samples: Float[Array, "t d 3"] | None
    partial: Float[Array, "p 3"]
    norm_center: Float[Array, " 3"]
    norm_scale: Float[Array, ""]
    norm_rotation: Float[Array, "3 3"]


def fit_normalization(points: Float[Array, "p 3"]) -> tuple[Float[Array, " 3"], Float[Array, ""]]:
    """Centroid (3,) and radius () that put `points` into the unit sphere."""
    center = jnp.mean(points, axis=0)
    scale = jnp.max(jnp.linalg.norm(points - center, axis=-1))
    return center, jnp.maximum(scale, MIN_SCALE)


def normalize(points, center, scale):
    """Caller frame -> network frame."""
    return (points - center) / scale


def denormalize(points, center, scale):
    """Network frame -> caller frame."""
    return points * scale + center


def sample_indices(
    points: Float[Array, "b 3"], mask: Bool[Array, " b"], n: int
) -> Int[Array, " n"]:
    """n indices of valid points: FPS when at least n are valid, else every valid point
    repeated evenly (FPS picks all valid points first; slot j >= n_valid reuses slot
    j mod n_valid)."""
    idx = farthest_point_sample(points, n, mask)
    n_valid = jnp.maximum(jnp.sum(mask), 1)
    slot = jnp.arange(n)
    return idx[jnp.where(slot < n_valid, slot, slot % n_valid)]


def prepare_partial(points, num_input: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Validate a user's partial cloud (N, 3) in meters and pad it to a fixed bucket size.

    Returns padded (B, 3) float32 and mask (B,) bool with B = max(num_input, 2**ceil(log2 N)),
    so only a few shapes are ever compiled. Clouds over MAX_POINTS are first subsampled
    uniformly at random (with `seed`), with a logged warning.
    """
    pts = check_cloud(points, "partial", min_points=MIN_POINTS)
    n = pts.shape[0]
    if n > MAX_POINTS:
        logger.warning("partial: %d points, resampled uniformly to %d", n, MAX_POINTS)
        keep = np.random.default_rng(seed).choice(n, MAX_POINTS, replace=False)
        pts, n = pts[np.sort(keep)], MAX_POINTS
    size = max(num_input, 1 << (n - 1).bit_length())
    padded = np.zeros((size, 3), np.float32)
    padded[:n] = pts
    mask = np.zeros((size,), bool)
    mask[:n] = True
    return padded, mask


# The per-point uncertainty estimators of `complete`:
#   point    the paper's: each output point's spread over the T dropout passes
#   surface  the RMS over the passes of the distance from each mean point to that pass's
#            cloud: disagreement about where the surface is, not about point order
#   tta      the surface std over the T passes and, besides them, over passes of the input
#            seen at other yaws with a small jitter (test-time augmentation): TTA_VIEWS - 1
#            more encodings of the rotated input, each decoded with its own dropout keys
STD_KINDS = ("paper", "point", "surface", "tta")
# "paper" names the paper's point std (the default): the same as "point".
STD_ALIASES = {"paper": "point"}
SURFACE_CHUNK = 64  # mean points per step of the surface-std search: (64, T, D) distances
# Test-time augmentation: yaws 360 deg * k / TTA_VIEWS about z in the network frame (k > 0;
# k = 0 is the plain passes); the network saw every yaw in training, so disagreement between
# views is what it does not know. Jitter: Gaussian, in units of the normalised cloud's
# radius (0.005 is 0.5 mm on a 10 cm object, below the sensor's noise).
TTA_VIEWS = 4
TTA_JITTER = 0.005


def point_std(mean: Float[Array, "d 3"], dense: Float[Array, "t d 3"]) -> Float[Array, " d"]:
    """The paper's per-point std: sqrt(mean_t ||dense_t,i - mean_i||^2), point i's spread
    over the passes (in the units of the points)."""
    return jnp.sqrt(jnp.mean(jnp.sum(jnp.square(dense - mean), axis=-1), axis=0))


@jax.jit
def surface_std(mean: Float[Array, "d 3"], dense: Float[Array, "t d 3"]) -> Float[Array, " d"]:
    """RMS over the passes of the distance from each mean point to that pass's cloud.

    Unlike the per-index std, this ignores a point sliding along the surface between passes
    (which moves no surface) and measures only disagreement about where the surface is.
    Exact nearest neighbours over every point of every pass, in chunks of mean points.
    Never above the per-index std (point i of pass t is one of the candidates). float32
    rounding adds up to about 3e-4 of the cloud's radius where the passes agree exactly.
    """
    t, d, _ = dense.shape
    origin = jnp.mean(mean, axis=0)  # centred: the |a|^2 + |b|^2 - 2ab expansion cancels less
    mean, dense = mean - origin, dense - origin
    n_chunks = -(-d // SURFACE_CHUNK)
    padded = jnp.zeros((n_chunks * SURFACE_CHUNK, 3), mean.dtype).at[:d].set(mean)
    b2 = jnp.sum(jnp.square(dense), axis=-1)  # (T, D)

    def one(q):  # (c, 3) -> (c,) mean over passes of the squared nearest distance
        d2 = jnp.sum(q * q, -1)[:, None, None] + b2[None] - 2.0 * jnp.einsum(
            "cx,tdx->ctd", q, dense, precision=jax.lax.Precision.HIGHEST)  # fmt: skip
        return jnp.mean(jnp.maximum(jnp.min(d2, axis=-1), 0.0), axis=-1)

    ms = jax.lax.map(one, padded.reshape(n_chunks, SURFACE_CHUNK, 3))
    return jnp.sqrt(ms.reshape(-1)[:d])


@_partial(
    jax.jit, static_argnames=("graphdef", "num_samples", "dropout", "return_samples", "std_kind")
)
def _complete(graphdef, params, padded, mask, key, num_samples, dropout, return_samples,
              std_kind="point"):  # fmt: skip
    model = nnx.merge(graphdef, params)
    cfg = model.cfg
    partial = padded[sample_indices(padded, mask, cfg.num_input)]
    center, scale = fit_normalization(partial)
    state = model.encode(normalize(partial, center, scale))
    if dropout:
        keys = jax.random.split(key, num_samples)
        _, dense = mc_decode(graphdef, params, state, keys, deterministic=False)
    else:
        _, one = model.decode(state, None, deterministic=True)
        dense = jnp.broadcast_to(one, (num_samples, *one.shape))
    # Input points are not taken from the passes: they are the encoder input, exactly.
    is_input = jnp.arange(cfg.num_dense) >= cfg.num_folded
    x_in = normalize(partial, center, scale)
    dense = dense.at[:, cfg.num_folded :].set(x_in)
    mean = jnp.mean(dense, axis=0)
    if std_kind == "surface":
        std = surface_std(mean, dense)
    elif std_kind == "tta":
        views = _augmented_views(model, graphdef, params, x_in, key, num_samples, dropout)
        std = surface_std(mean, jnp.concatenate([dense, views]))
    else:
        std = point_std(mean, dense)
    std = jnp.where(is_input, 0.0, std)
    samples = denormalize(dense, center, scale) if return_samples else None
    points = denormalize(mean, center, scale).at[cfg.num_folded :].set(partial)
    if samples is not None:
        samples = samples.at[:, cfg.num_folded :].set(partial)
    return CompletionResult(points, std * scale, is_input, samples, partial, center, scale,
                            jnp.eye(3, dtype=jnp.float32))  # fmt: skip


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])  # fmt: skip


def _augmented_views(model, graphdef, params, x_in, key, num_samples: int, dropout: bool):
    """Dense clouds ((TTA_VIEWS - 1) * m, D, 3) in the network frame of the plain passes:
    the normalised input x_in (P, 3) rotated by each other TTA yaw and jittered, encoded,
    decoded with m = max(1, num_samples // TTA_VIEWS) dropout keys, and rotated back."""
    cfg = model.cfg
    m = max(1, num_samples // TTA_VIEWS)
    angles = 2.0 * jnp.pi * jnp.arange(1, TTA_VIEWS, dtype=jnp.float32) / TTA_VIEWS

    def view(angle, k):
        R = _rot_z(angle)
        k_jit, k_drop = jax.random.split(k)
        x = x_in @ R.T + TTA_JITTER * jax.random.normal(k_jit, x_in.shape, x_in.dtype)
        state = model.encode(x)
        keys = jax.random.split(k_drop, m)
        _, dense = mc_decode(graphdef, params, state, keys, deterministic=not dropout)
        return dense.at[:, cfg.num_folded :].set(x) @ R

    keys = jax.random.split(jax.random.fold_in(key, 1), TTA_VIEWS - 1)
    views = jax.vmap(view)(angles, keys)
    return views.reshape(-1, *views.shape[2:])


def up_rotation(up) -> np.ndarray:
    """The rotation R (3, 3) float32 taking the unit vector along `up` (3,) to +z, the least
    rotation that does (about up x z); InputError for a zero or non-finite vector."""
    u = np.asarray(up, np.float64)
    if u.shape != (3,) or not np.isfinite(u).all() or np.linalg.norm(u) < 1e-9:
        raise InputError(f"up: expected a non-zero direction of 3 finite numbers, got {up!r}")
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1 + 1e-12:  # up = -z: half a turn about x
        return np.diag([1.0, -1.0, -1.0]).astype(np.float32)
    v = np.cross(u, z)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return (np.eye(3) + K + K @ K / (1 + c)).astype(np.float32)


@jax.jit
def _rotated_back(result: CompletionResult, R) -> CompletionResult:
    """A result computed on the cloud rotated by R (rows x R^T), in the caller's frame."""
    back = lambda a: None if a is None else a @ R
    return dataclasses.replace(
        result, points=back(result.points), samples=back(result.samples),
        partial=back(result.partial), norm_center=result.norm_center @ R, norm_rotation=R,
    )  # fmt: skip


def _as_key(key):
    if isinstance(key, int | np.integer):
        return jax.random.key(int(key))
    return key


def _key_seed(key) -> int:
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return int(np.asarray(data, dtype=np.uint64).sum())


def _resolve(model_or_params, num_samples, std_kind: str):
    """(graphdef, params, cfg) of a CompletionNet or its split, after checking the call's
    num_samples and std_kind."""
    if isinstance(model_or_params, CompletionNet):
        graphdef, params = nnx.split(model_or_params)
        cfg = model_or_params.cfg
    else:
        pair = model_or_params
        is_seq = isinstance(pair, tuple | list)
        if not (is_seq and len(pair) == 2 and isinstance(pair[0], nnx.GraphDef)
                and isinstance(pair[1], nnx.State)):  # fmt: skip
            got = type(pair).__name__
            if is_seq:
                got += f" of ({', '.join(type(x).__name__ for x in pair)})"
            raise InputError(
                f"the model must be a CompletionNet or its nnx.split (GraphDef, State); got {got}"
            )
        graphdef, params = pair
        cfg = nnx.merge(graphdef, params).cfg
    if std_kind not in STD_KINDS:
        raise InputError(f"std_kind must be one of {STD_KINDS}, got {std_kind!r}")
    if not isinstance(num_samples, int | np.integer) or num_samples < 1:
        raise InputError(f"num_samples must be a positive integer, got {num_samples!r}")
    return graphdef, params, cfg


def complete(
    model_or_params: CompletionNet | tuple[nnx.GraphDef, nnx.State],
    partial,
    key,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    dropout: bool = True,
    return_samples: bool = False,
    std_kind: str = "paper",
    up=None,
) -> CompletionResult:
    """Complete a partial cloud and measure per-point uncertainty by MC dropout.

    Args:
      model_or_params: a `CompletionNet` or its `nnx.split` (graphdef, params).
      partial: (N, 3) partial cloud, meters, N >= 64, in a gravity-aligned frame (z up) or
        with `up`. Larger than cfg.num_input: farthest-point sampled to it; smaller: every
        point used and repeated evenly; more than 100 000 points: uniformly subsampled first
        (logged).
      key: a JAX PRNG key (or an int seed) for the dropout masks. Same key, same result.
      num_samples: T, the number of dropout passes (static: one compile per value).
      dropout: False gives the deterministic network; with num_samples=1 that is the
        3DSGrasp baseline (std all 0).
      return_samples: also return every pass (T, D, 3).
      std_kind: "paper" or "point" (the paper's, the default): point i's spread over the
        passes, sqrt(mean_t ||x_t,i - mean_i||^2). "surface": sqrt(mean_t d(mean_i,
        pass t)^2), the distance from the mean point to the nearest point of each pass; it
        ignores points sliding along the surface and tracks the error better
        (eval/completion.py reports them all). "tta":
        the surface std over the passes and over TTA_VIEWS - 1 augmented views of the input
        (other yaws, a small jitter), each decoded with num_samples // TTA_VIEWS dropout keys
        in the same call; the points and samples are the plain passes'. Input points have
        std 0 in all.
      up: (3,) the up direction (against gravity) in the cloud's frame, e.g. for a cloud in
        the camera frame T_world_cam[:3, :3].T @ (0, 0, 1) = T_world_cam[2, :3]. None: the
        frame is z up. The network sees the cloud rotated to z up (`up_rotation`); every
        output is rotated back, so results stay in the cloud's frame. The network is not
        rotation invariant: a camera-frame cloud without `up` completes badly.

    One jitted call: sampling, normalisation and the encoder run once; the T decoder passes
    run as one vmap. Output point i of every pass comes from the same coarse point and folding
    seed (i = coarse_index * fold_grid**2 + seed_index for the first num_folded points; then
    the input points), so the per-index mean and std are statistics of one point. Input
    points are copied from the encoder input: their std is exactly 0.

    Raises InputError for a bad cloud (see jaxgrasp.validate.check_cloud) or num_samples < 1.
    """
    graphdef, params, cfg = _resolve(model_or_params, num_samples, std_kind)
    std_kind = STD_ALIASES.get(std_kind, std_kind)
    key = _as_key(key)
    R = None if up is None else up_rotation(up)
    padded, mask = prepare_partial(partial, cfg.num_input, seed=_key_seed(key))
    if R is not None:  # the network's z-up frame (padding rows stay 0)
        padded = padded @ R.T
    result = _complete(graphdef, params, padded, mask, key, int(num_samples), bool(dropout),
                       bool(return_samples), std_kind)  # fmt: skip
    return result if R is None else _rotated_back(result, jnp.asarray(R))


@_partial(jax.jit, static_argnames=("graphdef", "num_samples", "dropout", "std_kind"))
def _complete_many(graphdef, params, padded, mask, keys, num_samples, dropout, std_kind):
    one = lambda x, m, k: _complete(graphdef, params, x, m, k, num_samples, dropout, False,
                                    std_kind)  # fmt: skip
    return jax.vmap(one)(padded, mask, keys)


def complete_batch(
    model_or_params: CompletionNet | tuple[nnx.GraphDef, nnx.State],
    partials,
    keys,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    dropout: bool = True,
    std_kind: str = "paper",
    mesh=None,
    up=None,
) -> CompletionResult:
    """`complete` of B partial clouds in one jitted call, each with its own key; with a
    `jaxgrasp.parallel.data_mesh` the clouds are split over its devices (padded to a
    multiple of them). Each cloud gets what `complete(model, cloud, key, ...)` gives it
    (up to float rounding). up (3,): the clouds' common up direction, as for `complete`.
    Returns a CompletionResult whose arrays have a leading (B,) axis (no samples).
    """
    graphdef, params, cfg = _resolve(model_or_params, num_samples, std_kind)
    std_kind = STD_ALIASES.get(std_kind, std_kind)
    keys = [_as_key(k) for k in keys]
    if len(keys) != len(partials) or not partials:
        raise InputError(f"complete_batch: {len(partials)} clouds but {len(keys)} keys")
    prepared = [
        prepare_partial(p, cfg.num_input, seed=_key_seed(k))
        for p, k in zip(partials, keys, strict=True)
    ]
    size = max(len(x) for x, _ in prepared)
    padded = np.zeros((len(prepared), size, 3), np.float32)
    mask = np.zeros((len(prepared), size), bool)
    R = None if up is None else up_rotation(up)
    for i, (x, m) in enumerate(prepared):
        padded[i, : len(x)], mask[i, : len(m)] = x if R is None else x @ R.T, m
    key_arr = jnp.stack(keys)
    n = len(prepared)
    if mesh is not None:
        from jaxgrasp import parallel

        padded, _ = parallel.pad_to_devices(padded, mesh)
        mask, _ = parallel.pad_to_devices(mask, mesh)
        key_arr = jnp.concatenate([key_arr, jnp.repeat(key_arr[-1:], len(padded) - n, axis=0)])
        padded, mask, key_arr = parallel.shard((padded, mask, key_arr), mesh)
        params = parallel.replicate(params, mesh)
    out = _complete_many(graphdef, params, padded, mask, key_arr, int(num_samples), bool(dropout),
                         std_kind)  # fmt: skip
    out = jax.tree.map(lambda a: a[:n], out)
    if R is None:
        return out
    R = jnp.asarray(R)
    out = _rotated_back(out, R)
    return dataclasses.replace(out, norm_rotation=jnp.broadcast_to(R, (n, 3, 3)))
