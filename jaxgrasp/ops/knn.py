"""k nearest neighbours between point clouds, computed in chunks of query rows.

The full (M, N) distance matrix is never built: query rows go through `lax.map` a chunk at
a time, so peak memory is about chunk x N floats (2048 x 16384 x 4 B = 128 MiB). Indices
come from the chunked squared-distance matrix; the returned distances are then recomputed
from the gathered points, which makes them exact (no ||a||^2 + ||b||^2 - 2ab cancellation)
and differentiable with respect to both clouds without back-propagating through the matrix.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_points, resolve_mask

# Query rows handled per chunk: 2048 x 16384 float32 distances = 128 MiB, small on any device.
DEFAULT_CHUNK = 2048


def masked_mean_point(points: Float[Array, "n 3"], mask: Bool[Array, " n"]) -> Float[Array, " 3"]:
    """Mean of the valid points; the origin when none is valid."""
    w = mask.astype(points.dtype)
    return jnp.sum(points * w[:, None], axis=0) / jnp.maximum(jnp.sum(w), 1.0)


def pairwise_sq_dists(
    a: Float[Array, "m 3"], b: Float[Array, "n 3"], method: str | None = None
) -> Float[Array, "m n"]:
    """Squared Euclidean distances ||a_i - b_j||^2 (m, n).

    method "matmul": by the matmul identity, clamped at 0, the faster form on a CPU;
    "direct": the sum of squared differences, which a GPU fuses into one elementwise kernel
    (a matmul of inner size 3 at full float32 precision took 170 us for 2048 x 2048 points
    on an H100; the direct form is exact and far cheaper there). None: "matmul" on a CPU
    backend, "direct" elsewhere.
    """
    if method is None:
        method = "matmul" if jax.default_backend() == "cpu" else "direct"
    if method == "direct":
        diff = a[:, None, :] - b[None, :, :]
        return jnp.sum(diff * diff, axis=-1)
    if method != "matmul":
        raise InputError(f"pairwise_sq_dists: method must be matmul, direct or None: {method!r}")
    ab = jnp.matmul(a, b.T, precision=jax.lax.Precision.HIGHEST)
    aa = jnp.sum(a * a, axis=-1)
    bb = jnp.sum(b * b, axis=-1)
    return jnp.maximum(aa[:, None] + bb[None, :] - 2.0 * ab, 0.0)


@partial(jax.jit, static_argnames=("k", "chunk"))
def _knn_indices(query, ref, ref_mask, k: int, chunk: int) -> Int[Array, "m k"]:
    # Indices are discrete: no gradient through the (chunk, N) matrix is wanted or needed.
    query = jax.lax.stop_gradient(query)
    ref = jax.lax.stop_gradient(ref)
    # Centring on the reference cloud keeps the matmul identity accurate for clouds far
    # from the origin (float32 cancellation grows with |p|^2).
    center = masked_mean_point(ref, ref_mask)
    query = query - center
    ref = ref - center
    m = query.shape[0]
    size = min(chunk, m)
    n_chunks = -(-m // size)
    padded = jnp.pad(query, ((0, n_chunks * size - m), (0, 0)))

    def one_chunk(q):
        d2 = pairwise_sq_dists(q, ref)
        d2 = jnp.where(ref_mask[None, :], d2, jnp.inf)
        if k == 1:  # a plain reduction: several times faster than top_k, on CPU above all
            return jnp.argmin(d2, axis=1).astype(jnp.int32)[:, None]
        return jax.lax.top_k(-d2, k)[1].astype(jnp.int32)

    idx = jax.lax.map(one_chunk, padded.reshape(n_chunks, size, 3))
    return idx.reshape(n_chunks * size, k)[:m]


@partial(jax.jit, static_argnames=("k", "chunk"))
def _knn(query, ref, ref_mask, k: int, chunk: int):
    idx = _knn_indices(query, ref, ref_mask, k, chunk)
    diff = query[:, None, :] - ref[idx]
    d2 = jnp.sum(diff * diff, axis=-1)
    d2 = jnp.where(ref_mask[idx], d2, jnp.inf)
    # Exact recomputed distances may reorder near-ties of the matmul distances; re-sort.
    d2, idx = jax.lax.sort((d2, idx), dimension=1, num_keys=1)
    return d2, idx


def knn(
    query: Float[ArrayLike, "m 3"],
    ref: Float[ArrayLike, "n 3"],
    k: int,
    ref_mask: Bool[ArrayLike, " n"] | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[Float[Array, "m k"], Int[Array, "m k"]]:
    """The k nearest reference points of every query point.

    Args:
      query: (M, 3) points, any frame (same as `ref`), meters.
      ref: (N, 3) reference points.
      k: neighbours per query point (static), 1 <= k <= N.
      ref_mask: (N,) bool, False for padding points of `ref`; they get +inf distance.
      chunk: query rows per chunk (static); the query is padded to a multiple of it.

    Returns:
      dist2: (M, k) float32 squared distances in m^2, ascending along k; differentiable with
        respect to `query` and `ref`. When fewer than k reference points are valid, the last
        entries are +inf and their indices point at masked-out reference points.
      idx: (M, k) int32 indices into `ref`.

    jit-, vmap- and grad-able; under vmap the chunk memory is multiplied by the batch size.
    """
    check_points(query, "query")
    check_points(ref, "ref")
    n = jnp.shape(ref)[0]
    if not 1 <= k <= n:
        raise InputError(f"knn: k must be between 1 and the {n} reference points, got {k}")
    if chunk < 1:
        raise InputError(f"knn: chunk must be positive, got {chunk}")
    mask = resolve_mask(ref_mask, n, "ref_mask")
    query = jnp.asarray(query, dtype=jnp.float32)
    ref = jnp.asarray(ref, dtype=jnp.float32)
    return _knn(query, ref, mask, k, chunk)
