"""The robust score: each grasp's quality on each of the T Monte Carlo samples of the
completed cloud, mean - kappa * std over T (see jaxgrasp.grasp.rescore for when to prefer it
to Algorithm 1), and two weight-free qualities to use it with.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.contact_box import box_coords, box_frame, crop_masks, inside_box
from jaxgrasp.grasp.rescore import rank_scores
from jaxgrasp.validate import as_float32, check_nonnegative, check_shape, is_concrete, resolve_mask

SUPPORT_CELLS = 4  # cells per box axis of `support_quality`'s occupancy grid (4^3 = 64)


def crop_count(points, contact_points, point_mask=None) -> Float[Array, " g"]:
    """Number of points (float) in each grasp's box, (G,): a quality for `robust_score`."""
    return jnp.sum(crop_masks(contact_points, points, point_mask), axis=1).astype(jnp.float32)


def _occupancy(contact_points, points, point_mask, cells: int):
    center, axes, half = box_frame(contact_points)
    local = box_coords(points, center, axes)
    inside = inside_box(local, half) & point_mask
    u = [
        jnp.clip(jnp.floor((x + h) / jnp.maximum(2.0 * h, 1e-9) * cells), 0, cells - 1)
        for x, h in zip(local, half, strict=True)
    ]
    cell = ((u[0] * cells + u[1]) * cells + u[2]).astype(jnp.int32)
    occupied = (
        jnp.zeros((cells**3,), bool).at[jnp.where(inside, cell, cells**3)].set(True, mode="drop")
    )
    return jnp.mean(occupied.astype(jnp.float32))


@partial(jax.jit, static_argnames=("cells",))
def support_quality(points, contact_points, point_mask=None, cells: int = SUPPORT_CELLS):
    """Share of each grasp's closing region holding surface points, in [0, 1], (G,).

    The box of the 8 contact points is cut into cells^3 equal cells along its own axes; the
    quality is the share of cells with at least one valid point. Needs no learned weights.
    points (N, 3) comes first so it fits `robust_score(support_quality, samples, cps, mask)`.
    """
    if point_mask is None:
        point_mask = jnp.ones((jnp.shape(points)[0],), bool)
    return jax.vmap(_occupancy, in_axes=(0, None, None, None))(
        contact_points, points, point_mask, cells
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RobustResult:
    """Robust score of G grasps over T MC samples (ranks: 0 = best, invalid grasps last).

    quality: (T, G) the quality of each grasp on each sample. mean, std: (G,) over T
    (population std, ddof 0). score: (G,) mean - kappa * std. rank: (G,) by score.
    order: (G,) grasp indices best first.
    """

    quality: Float[Array, "t g"]
    mean: Float[Array, " g"]
    std: Float[Array, " g"]
    score: Float[Array, " g"]
    rank: Int[Array, " g"]
    order: Int[Array, " g"]


@partial(jax.jit, static_argnames=("quality_fn", "sample_batch"))
def _robust(quality_fn, samples, quality_args, kappa, grasp_mask, sample_batch):
    def one(pts):
        return quality_fn(pts, *quality_args)

    if sample_batch is None:
        q = jax.vmap(one)(samples)
    else:
        q = jax.lax.map(one, samples, batch_size=sample_batch)
    q = q.astype(jnp.float32)
    mean, std = jnp.mean(q, axis=0), jnp.std(q, axis=0)
    score = mean - kappa * std
    rank, order = rank_scores(score, grasp_mask)
    return RobustResult(q, mean, std, score, rank, order)


def robust_score(
    quality_fn,
    samples: Float[ArrayLike, "t n 3"],
    *quality_args,
    kappa: float = 1.0,
    grasp_mask: Bool[ArrayLike, " g"] | None = None,
    sample_batch: int | None = None,
) -> RobustResult:
    """Each grasp's quality on each MC sample of the completed cloud; mean - kappa * std over T.

    quality_fn(points (N, 3), *quality_args) -> (G,): any jittable per-cloud grasp quality
    (`support_quality`, `crop_count`, a scorer). It is a static argument: pass the same
    function object each time (a new lambda per call compiles anew); put arrays such as the
    contact points in `quality_args`. samples: (T, N, 3) in meters (float16 is accepted).
    kappa >= 0: how many standard deviations to subtract. sample_batch: evaluate this many
    samples at a time (bounds memory to sample_batch x one evaluation); None = all at once.
    """
    k = check_nonnegative(kappa, "kappa")
    if sample_batch is not None and (not isinstance(sample_batch, int) or sample_batch < 1):
        raise InputError(f"sample_batch: expected a positive int or None, got {sample_batch!r}")
    samples = as_float32(samples, "samples")
    check_shape(samples, (None, None, 3), "samples", "(T, N, 3)")
    if 0 in samples.shape:
        raise InputError(f"samples: empty, shape {tuple(samples.shape)}")
    if is_concrete(samples) and not bool(jnp.all(jnp.isfinite(samples))):
        raise InputError("samples: NaN or Inf coordinates")
    g_shape = jax.eval_shape(lambda s: quality_fn(s, *quality_args), samples[0]).shape
    if len(g_shape) != 1:
        raise InputError(f"quality_fn: must return shape (G,), returned {g_shape}")
    grasp_mask = resolve_mask(grasp_mask, g_shape[0], "grasp_mask")
    return _robust(
        quality_fn, samples, tuple(quality_args), jnp.float32(k), grasp_mask, sample_batch
    )
