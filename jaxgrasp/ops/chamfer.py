"""Chamfer distances and F-score between point clouds, as defined by PoinTr.

PoinTr (Yu et al., ICCV 2021, `extensions/chamfer_dist`) defines, with d1 the squared
distance from each point of `a` to its nearest point of `b` and d2 the reverse:
  CD-l1 = (mean sqrt(d1) + mean sqrt(d2)) / 2        (meters)
  CD-l2 = mean d1 + mean d2                          (square meters)
and the F-score at a distance threshold as the harmonic mean of precision (share of
predicted points within the threshold of the ground truth) and recall (the reverse).
All are differentiable (used as training losses); means are over valid points only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxgrasp.ops.knn import DEFAULT_CHUNK, knn
from jaxgrasp.validate import check_points, resolve_mask


def safe_sqrt(x: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
    """sqrt with a zero (not NaN/inf) gradient at x = 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def _masked_mean(x: Float[Array, " n"], mask: Bool[Array, " n"]) -> Float[Array, ""]:
    # where (not multiply) so an +inf distance of a masked point cannot make 0 * inf = NaN.
    total = jnp.sum(jnp.where(mask, x, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1)


def nearest_sq_dists(
    a: Float[ArrayLike, "n 3"],
    b: Float[ArrayLike, "m 3"],
    mask_a: Bool[ArrayLike, " n"] | None = None,
    mask_b: Bool[ArrayLike, " m"] | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[Float[Array, " n"], Float[Array, " m"]]:
    """Squared distance (m^2) from each point of `a` to the nearest valid point of `b` (d1,
    shape (n,)) and from each point of `b` to the nearest valid point of `a` (d2, (m,)).

    Entries are computed for masked-out points too (ignore them); +inf when the other cloud
    has no valid point.
    """
    check_points(a, "a")
    check_points(b, "b")
    mask_a = resolve_mask(mask_a, jnp.shape(a)[0], "mask_a")
    mask_b = resolve_mask(mask_b, jnp.shape(b)[0], "mask_b")
    d1, _ = knn(a, b, 1, ref_mask=mask_b, chunk=chunk)
    d2, _ = knn(b, a, 1, ref_mask=mask_a, chunk=chunk)
    return d1[:, 0], d2[:, 0]


def _both_ways(a, b, mask_a, mask_b):
    mask_a = resolve_mask(mask_a, jnp.shape(a)[0], "mask_a")
    mask_b = resolve_mask(mask_b, jnp.shape(b)[0], "mask_b")
    d1, d2 = nearest_sq_dists(a, b, mask_a, mask_b)
    return d1, d2, mask_a, mask_b


@jax.jit
def chamfer_l1(
    a: Float[ArrayLike, "n 3"],
    b: Float[ArrayLike, "m 3"],
    mask_a: Bool[ArrayLike, " n"] | None = None,
    mask_b: Bool[ArrayLike, " m"] | None = None,
) -> Float[Array, ""]:
    """PoinTr's CD-l1: (mean_a ||a - nn_b(a)|| + mean_b ||b - nn_a(b)||) / 2, in meters."""
    d1, d2, mask_a, mask_b = _both_ways(a, b, mask_a, mask_b)
    return 0.5 * (_masked_mean(safe_sqrt(d1), mask_a) + _masked_mean(safe_sqrt(d2), mask_b))


@jax.jit
def chamfer_l2(
    a: Float[ArrayLike, "n 3"],
    b: Float[ArrayLike, "m 3"],
    mask_a: Bool[ArrayLike, " n"] | None = None,
    mask_b: Bool[ArrayLike, " m"] | None = None,
) -> Float[Array, ""]:
    """PoinTr's CD-l2: mean_a ||a - nn_b(a)||^2 + mean_b ||b - nn_a(b)||^2, in m^2."""
    d1, d2, mask_a, mask_b = _both_ways(a, b, mask_a, mask_b)
    return _masked_mean(d1, mask_a) + _masked_mean(d2, mask_b)


@jax.jit
def fscore(
    a_pred: Float[ArrayLike, "n 3"],
    b_gt: Float[ArrayLike, "m 3"],
    threshold: float | Float[ArrayLike, ""],
    mask_pred: Bool[ArrayLike, " n"] | None = None,
    mask_gt: Bool[ArrayLike, " m"] | None = None,
) -> Float[Array, ""]:
    """F-score at `threshold` (meters): 2 P R / (P + R), 0 when P + R = 0.

    P = share of valid predicted points within `threshold` of a ground-truth point,
    R = share of valid ground-truth points within `threshold` of a predicted point.
    A distance exactly at the threshold does not count (strict <). Not differentiable
    (a step function of the distances); use it as a metric.
    """
    d1, d2, mask_a, mask_b = _both_ways(a_pred, b_gt, mask_pred, mask_gt)
    th2 = jnp.square(jnp.asarray(threshold, dtype=jnp.float32))
    precision = _masked_mean((d1 < th2).astype(jnp.float32), mask_a)
    recall = _masked_mean((d2 < th2).astype(jnp.float32), mask_b)
    denom = precision + recall
    return jnp.where(denom > 0, 2.0 * precision * recall / jnp.where(denom > 0, denom, 1.0), 0.0)
