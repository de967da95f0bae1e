"""Surface normals, curvature axes and curvature by local PCA over k nearest neighbours (or
over a radius, `estimate_normals_radius`).

Per point: the covariance of its k neighbours (itself included) gives the normal (the
eigenvector of the smallest eigenvalue) and the surface variation lambda_min / sum(lambda)
(Pauly et al. 2002), 0 on a plane, at most 1/3.

The curvature axis follows GPD (ten Pas et al. 2017, `LocalFrame`): the direction along
which the surface curves least, e.g. the axis of a cylinder. The neighbours' normals are all
nearly orthogonal to it, so it is the eigenvector of the smallest eigenvalue of the second
moment sum_j n_j n_j^T of the neighbours' normals. (The largest-eigenvalue direction of
the point covariance is the same axis only when the neighbourhood happens to be elongated
along it; on a uniformly sampled cylinder the two in-surface spreads are nearly equal, so
that choice would be a coin toss.) The axis is made orthogonal to the point's normal.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxgrasp.errors import InputError
from jaxgrasp.ops.knn import knn, masked_mean_point
from jaxgrasp.validate import check_points, resolve_mask

# Neighbourhood size: k = 16 is a common default for PCA normals (Open3D's tutorials use 30,
# PCL examples 10-20); small enough to keep detail on a 2048-8192 point object.
DEFAULT_K = 16


def _weighted_second_moment(vecs, w, center):
    """sum_j w_j (v_j - c)(v_j - c)^T / sum_j w_j for (N, k, 3) vecs, (N, k) w, (N, 3) c."""
    centered = (vecs - center[:, None, :]) * w[..., None]
    moment = jnp.einsum("nki,nkj->nij", centered, vecs - center[:, None, :])
    return moment / jnp.maximum(jnp.sum(w, axis=1), 1.0)[:, None, None]


def _orient(normals, points, mask, viewpoint, has_viewpoint: bool):
    if has_viewpoint:
        toward = viewpoint[None, :] - points
    else:
        toward = points - masked_mean_point(points, mask)[None, :]
    sign = jnp.where(jnp.sum(normals * toward, axis=-1) < 0, -1.0, 1.0)
    return normals * sign[:, None]


@partial(jax.jit, static_argnames=("k", "has_viewpoint"))
def _estimate(points, mask, viewpoint, k: int, has_viewpoint: bool):
    d2, idx = knn(points, points, k, ref_mask=mask)
    w = jnp.isfinite(d2).astype(points.dtype)
    nbrs = points[idx]
    mean = jnp.sum(nbrs * w[..., None], axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)[:, None]
    evals, evecs = jnp.linalg.eigh(_weighted_second_moment(nbrs, w, mean))
    normals = _orient(evecs[:, :, 0], points, mask, viewpoint, has_viewpoint)

    nbr_normals = normals[idx]
    zero = jnp.zeros_like(points)
    _, axes = jnp.linalg.eigh(_weighted_second_moment(nbr_normals, w, zero))
    axis = axes[:, :, 0]
    axis = axis - jnp.sum(axis * normals, axis=-1, keepdims=True) * normals
    axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)

    evals = jnp.maximum(evals, 0.0)
    total = jnp.sum(evals, axis=-1)
    curvature = jnp.where(total > 0, evals[:, 0] / jnp.where(total > 0, total, 1.0), 0.0)

    valid = mask[:, None]
    return (
        jnp.where(valid, normals, 0.0),
        jnp.where(valid, axis, 0.0),
        jnp.where(mask, curvature, 0.0),
    )


def _viewpoint(viewpoint) -> tuple[Array, bool]:
    """(viewpoint as float32 (3,), or zeros when None; whether one was given)."""
    if viewpoint is None:
        return jnp.zeros((3,), dtype=jnp.float32), False
    v = jnp.asarray(viewpoint, dtype=jnp.float32)
    if v.shape != (3,):
        raise InputError(f"viewpoint: expected shape (3,), got {v.shape}")
    return v, True


def estimate_normals(
    points: Float[ArrayLike, "N 3"],
    k: int = DEFAULT_K,
    mask: Bool[ArrayLike, " N"] | None = None,
    viewpoint: Float[ArrayLike, " 3"] | None = None,
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"], Float[Array, " N"]]:
    """Unit normals, curvature axes and surface variation of every point.

    Args:
      points: (N, 3) cloud, meters, any frame.
      k: neighbours per point (static), itself included; 3 <= k <= N.
      mask: (N,) bool, False for padding points (they are nobody's neighbour).
      viewpoint: (3,) a point in the same frame (e.g. the camera centre); normals are
        flipped to face it. Without it, normals point away from the valid points' centroid
        (right for convex-ish objects).

    Returns:
      normals: (N, 3) unit vectors.
      curvature_axis: (N, 3) unit vectors orthogonal to the normals, sign arbitrary; on a
        plane any in-plane direction.
      curvature: (N,) lambda_min / (lambda_0 + lambda_1 + lambda_2), in [0, 1/3].
      Masked-out points get zeros in all three.
    """
    check_points(points, "points")
    size = jnp.shape(points)[0]
    if not 3 <= k <= size:
        raise InputError(f"estimate_normals: k must be between 3 and the {size} points, got {k}")
    mask = resolve_mask(mask, size, "mask")
    viewpoint, has_viewpoint = _viewpoint(viewpoint)
    return _estimate(jnp.asarray(points, dtype=jnp.float32), mask, viewpoint, k, has_viewpoint)


@partial(jax.jit, static_argnames=("has_viewpoint", "chunk"))
def _estimate_radius(points, mask, viewpoint, radius, has_viewpoint: bool, chunk: int):
    n = points.shape[0]
    hi = jax.lax.Precision.HIGHEST
    # Centred on the valid points' mean so the raw second moments stay well conditioned.
    p = points - masked_mean_point(points, mask)[None, :]
    pad = (-n) % chunk
    rows = jnp.pad(p, ((0, pad), (0, 0))).reshape(-1, chunk, 3)
    r2 = jnp.asarray(radius, points.dtype) ** 2
    sq = jnp.sum(p * p, axis=-1)
    # Per point: [1, x, y, z, xx, xy, xz, yy, yz, zz]; one matrix product gives every moment.
    iu = jnp.triu_indices(3)
    feats = jnp.concatenate(
        [jnp.ones((n, 1), p.dtype), p, (p[:, :, None] * p[:, None, :])[:, iu[0], iu[1]]], -1
    )

    def one(block):
        d2 = (
            jnp.sum(block * block, -1)[:, None]
            + sq[None, :]
            - 2.0 * jnp.dot(block, p.T, precision=hi)
        )
        w = ((d2 <= r2) & mask[None, :]).astype(p.dtype)
        mom = jnp.dot(w, feats, precision=hi)  # (chunk, 10)
        cnt = jnp.maximum(mom[:, 0], 1.0)
        mean = mom[:, 1:4] / cnt[:, None]
        m2 = (
            jnp.zeros((block.shape[0], 3, 3), p.dtype)
            .at[:, iu[0], iu[1]]
            .set(mom[:, 4:] / cnt[:, None])
        )
        m2 = m2 + jnp.triu(m2, 1).transpose(0, 2, 1)
        return m2 - mean[:, :, None] * mean[:, None, :], mom[:, 0]

    cov, count = jax.lax.map(one, rows)
    cov, count = cov.reshape(-1, 3, 3)[:n], count.reshape(-1)[:n]
    evals, evecs = jnp.linalg.eigh(cov)
    normals = _orient(evecs[:, :, 0], points, mask, viewpoint, has_viewpoint)
    evals = jnp.maximum(evals, 0.0)
    total = jnp.sum(evals, axis=-1)
    curvature = jnp.where(total > 0, evals[:, 0] / jnp.where(total > 0, total, 1.0), 0.0)
    return (
        jnp.where(mask[:, None], normals, 0.0),
        jnp.where(mask, curvature, 0.0),
        jnp.where(mask, count, 0.0).astype(jnp.int32),
    )


def estimate_normals_radius(
    points: Float[ArrayLike, "N 3"],
    radius: float,
    mask: Bool[ArrayLike, " N"] | None = None,
    viewpoint: Float[ArrayLike, " 3"] | None = None,
    chunk: int = 256,
) -> tuple[Float[Array, "N 3"], Float[Array, " N"], Array]:
    """Normals by PCA over every point within `radius` (meters), as PCL's NormalEstimation
    with a radius search (GPD's normals, normals_radius 3 cm).

    Brute force over all pairs, `chunk` rows at a time (memory ~ 12 * chunk * N bytes), one
    jitted call: O(N^2) work, cheap on an accelerator and well under a second on a CPU for
    10 000 points. Returns unit normals (N, 3) facing `viewpoint` (else away from the valid
    points' centroid), the surface variation (N,) and the neighbour count (N,) (itself
    included); a point with fewer than 3 neighbours gets an arbitrary unit normal.
    """
    check_points(points, "points")
    size = jnp.shape(points)[0]
    if not (isinstance(radius, int | float) and radius > 0):
        raise InputError(f"estimate_normals_radius: radius must be a positive number of meters, "
                         f"got {radius!r}")  # fmt: skip
    if not (isinstance(chunk, int) and chunk >= 1):
        raise InputError(
            f"estimate_normals_radius: chunk must be a positive integer, got {chunk!r}"
        )
    mask = resolve_mask(mask, size, "mask")
    viewpoint, has_viewpoint = _viewpoint(viewpoint)
    pts = jnp.asarray(points, dtype=jnp.float32)
    return _estimate_radius(pts, mask, viewpoint, float(radius), has_viewpoint, min(chunk, size))
