"""Algorithm 1: uncertainty-aware rescoring of grasps, plus a robust score over MC samples.

The method's step 5: for each grasp, crop the completed-cloud points inside the box spanned
by the gripper's 8 contact points (4 corners of each inner finger face; `contact_box`), sum
their per-point std and rescore S' = S - W_u * sum(std); re-rank by S'. Here all G grasps are
cropped at once as a (G, N) mask and reduced in one jitted call.

Which variant to use (`robust_score` lives in jaxgrasp.grasp.robust):
- `rescore(..., reduction="sum")`: the paper's Algorithm 1. Needs one scorer evaluation on
  the MC mean cloud and the per-point std; W_u must suit the scorer's scale
  (`scorers.default_w_u`).
- `rescore(..., reduction="mean")`: the mean std of the cropped points. The sum grows with
  point density (a denser completion, or a grasp over more surface, pays more for the same
  uncertainty); the mean does not, so prefer it when clouds of different density are compared.
  W_u then weighs meters of std, not meters times points: the paper's values do not carry over.
  "max", "predicted" and "pads" (REDUCTIONS) are further ways to reduce the same crop.
- `robust_score`: each grasp's quality on each of the T MC samples, mean - kappa * std over T.
  Needs the samples and T quality evaluations (T times the scorer's cost), but kappa is in
  units of the quality's own spread (no W_u to calibrate per scorer) and it sees errors that
  move many points together (a whole far side shifted), which a per-point std cannot.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.checks import (
    cloud_arrays,
    cloud_stats,
    grasp_arrays,
    grasp_stats,
    raise_cloud_problems,
    raise_grasp_problems,
)
from jaxgrasp.grasp.contact_box import crop_masks
from jaxgrasp.validate import all_valid_or, check_nonnegative, is_concrete

# How the std of a grasp's cropped points becomes its uncertainty U (S' = S - W_u * U):
#   sum        the paper's Algorithm 1: the sum over the closing region
#   mean       their mean (0 for an empty crop): independent of the point density
#   max        their largest std
#   predicted  the mean over the predicted points only (a completion's input points, the
#              ones the camera saw, have std exactly 0)
#   pads       the sum weighted by exp(-d / PAD_DECAY_M), d the distance to the nearer
#              finger pad's face: the std where the fingers touch
REDUCTIONS = ("sum", "mean", "max", "predicted", "pads")
# Decay length (m) of the "pads" weights: the few millimetres next to a pad face decide
# whether the fingers meet the surface where the completion put it.
PAD_DECAY_M = 0.005


# ---------------------------------------------------------------- ranking and results


def rank_scores(
    values: Float[Array, " g"], valid: Bool[Array, " g"]
) -> tuple[Int[Array, " g"], Int[Array, " g"]]:
    """(rank, order): rank 0 = highest value; invalid entries last; ties by original index."""
    g = values.shape[0]
    idx = jnp.arange(g, dtype=jnp.int32)
    key = -jnp.where(valid, values, 0.0)
    order = jax.lax.sort(((~valid).astype(jnp.int32), key, idx), num_keys=3)[2]
    rank = jnp.zeros((g,), jnp.int32).at[order].set(idx)
    return rank, order


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RescoreResult:
    """Algorithm 1 for G grasps (ranks: 0 = best, invalid grasps last, ties by index).

    score: (G,) S as given. score_uncertainty: (G,) S' = S - w_u * uncertainty.
    uncertainty: (G,) U of the reduction (m; REDUCTIONS). std_sum: (G,) sum of the cropped
    points' std (m). std_mean: (G,) their mean (m; 0 for an empty crop). n_cropped: (G,)
    number of cropped points. rank_before / rank_after: (G,)
    rank of each grasp by S / by S'. order_before / order_after: (G,) grasp indices best
    first by S / by S'. Invalid grasps keep their computed values but rank last.
    """

    score: Float[Array, " g"]
    score_uncertainty: Float[Array, " g"]
    uncertainty: Float[Array, " g"]
    std_sum: Float[Array, " g"]
    std_mean: Float[Array, " g"]
    n_cropped: Int[Array, " g"]
    rank_before: Int[Array, " g"]
    rank_after: Int[Array, " g"]
    order_before: Int[Array, " g"]
    order_after: Int[Array, " g"]


@partial(jax.jit, static_argnames=("reduction",))
def rescore_arrays(
    scores, contact_points, points, std, w_u, point_mask, grasp_mask, reduction: str = "sum"
) -> RescoreResult:
    """Algorithm 1 on checked arrays (no validation; for use inside other jitted code).

    scores (G,), contact_points (G, 8, 3), points (N, 3), std (N,), w_u (), point_mask (N,)
    bool, grasp_mask (G,) bool. One (G, N) masked reduction.
    """
    mask = crop_masks(contact_points, points, point_mask)
    std_sum = jnp.sum(jnp.where(mask, std[None, :], 0.0), axis=1)
    n = jnp.sum(mask, axis=1, dtype=jnp.int32)
    std_mean = jnp.where(n > 0, std_sum / jnp.maximum(n, 1), 0.0)
    penalty = _reduce(reduction, mask, std, std_sum, std_mean, contact_points, points)
    s_prime = scores - w_u * penalty
    rank_b, order_b = rank_scores(scores, grasp_mask)
    rank_a, order_a = rank_scores(s_prime, grasp_mask)
    return RescoreResult(scores, s_prime, penalty, std_sum, std_mean, n, rank_b, rank_a, order_b,
                         order_a)  # fmt: skip


def pad_distance(contact_points, points):
    """(G, N) distance (m) of each point from the nearer pad face of each grasp, measured
    along the closing axis (0 on a face, half the width midway). The pads are the faces of
    contact points 0-3 and 4-7 (`gripper.contact_points`' order)."""
    a, b = jnp.mean(contact_points[:, :4], axis=1), jnp.mean(contact_points[:, 4:], axis=1)
    gap = b - a
    half = 0.5 * jnp.linalg.norm(gap, axis=-1)
    axis = gap / jnp.maximum(2.0 * half, 1e-9)[:, None]
    y = jnp.einsum("gnk,gk->gn", points[None] - (0.5 * (a + b))[:, None], axis)
    return jnp.maximum(half[:, None] - jnp.abs(y), 0.0)


def _reduce(reduction: str, mask, std, std_sum, std_mean, contact_points, points):
    """U (G,) of each grasp's cropped points (mask (G, N)) by `reduction` (REDUCTIONS)."""
    if reduction == "sum":
        return std_sum
    if reduction == "mean":
        return std_mean
    cropped = jnp.where(mask, std[None, :], 0.0)
    if reduction == "max":
        return jnp.max(cropped, axis=1)
    if reduction == "predicted":
        k = jnp.sum(mask & (std[None, :] > 0), axis=1)
        return jnp.where(k > 0, std_sum / jnp.maximum(k, 1), 0.0)
    w = jnp.exp(-pad_distance(contact_points, points) / PAD_DECAY_M)
    return jnp.sum(cropped * w, axis=1)


# ---------------------------------------------------------------- public Algorithm 1


def rescore(
    scores: Float[ArrayLike, " g"],
    contact_points: Float[ArrayLike, "g 8 3"],
    points: Float[ArrayLike, "n 3"],
    std: Float[ArrayLike, " n"],
    w_u: float,
    reduction: str = "sum",
    point_mask: Bool[ArrayLike, " n"] | None = None,
    grasp_mask: Bool[ArrayLike, " g"] | None = None,
) -> RescoreResult:
    """Algorithm 1: S' = S - w_u * sum (or mean) of the std of each grasp's cropped points.

    scores: (G,) grasp scores S (any scale; pick w_u for it, see `scorers.default_w_u`).
    contact_points: (G, 8, 3) the 8 contact points of each grasp, in the cloud's frame (m).
    points: (N, 3) the completed cloud (m); std: (N,) per-point std (m, >= 0).
    w_u: weight of the uncertainty (>= 0). reduction: one of REDUCTIONS ("sum": the paper).
    point_mask / grasp_mask: validity of points / grasps (padding); invalid grasps rank last.
    Raises InputError for bad shapes, NaN or negative std, w_u < 0, unknown reduction.
    """
    if reduction not in REDUCTIONS:
        raise InputError(f"reduction: expected one of {REDUCTIONS}, got {reduction!r}")
    w = check_nonnegative(w_u, "w_u")
    scores, cps, grasp_mask = grasp_arrays(scores, contact_points, grasp_mask)
    points, std, point_mask = cloud_arrays(points, std, point_mask)
    args = (scores, cps, points, std, jnp.float32(w), point_mask, grasp_mask)
    if not is_concrete(*args):
        g, n = scores.shape[0], points.shape[0]
        masks = all_valid_or(point_mask, n), all_valid_or(grasp_mask, g)
        return rescore_arrays(*args[:5], *masks, reduction=reduction)
    # One call computes the checks' statistics and the result, and one transfer brings the
    # statistics to the host: on a GPU each separate call and transfer costs more than the
    # reduction itself.
    grasp_st, cloud_st, result = _checked_rescore(*args, reduction=reduction)
    grasp_st, cloud_st = jax.device_get((grasp_st, cloud_st))
    raise_grasp_problems(grasp_st)
    raise_cloud_problems(cloud_st)
    return result


@partial(jax.jit, static_argnames=("reduction",))
def _checked_rescore(scores, cps, points, std, w_u, point_mask, grasp_mask, reduction: str):
    """(grasp statistics, cloud statistics, RescoreResult) of checked arrays, in one call;
    a None mask is all valid (built here, inside the call)."""
    point_mask = all_valid_or(point_mask, points.shape[0])
    grasp_mask = all_valid_or(grasp_mask, scores.shape[0])
    result = rescore_arrays(
        scores, cps, points, std, w_u, point_mask, grasp_mask, reduction=reduction
    )
    return grasp_stats(scores, cps, grasp_mask), cloud_stats(points, std, point_mask), result
