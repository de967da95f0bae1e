"""Algorithm 1: uncertainty-aware rescoring of grasps, plus a robust score over MC samples.

The method's step 5 (DESIGN.md section 1): for each grasp, crop the completed-cloud points
inside the box spanned by the gripper's 8 contact points (4 corners of each inner finger
face), sum their per-point std and rescore S' = S - W_u * sum(std); re-rank by S'. Here all
G grasps are cropped at once as a (G, N) mask and reduced in one jitted call.

Which variant to use (`robust_score` lives in jaxgrasp.grasp.robust):
- `rescore(..., reduction="sum")`: the paper's Algorithm 1. Needs one scorer evaluation on
  the MC mean cloud and the per-point std; W_u must suit the scorer's scale (`default_w_u`).
- `rescore(..., reduction="mean")`: the mean std of the cropped points. The sum grows with
  point density (a denser completion, or a grasp over more surface, pays more for the same
  uncertainty); the mean does not, so prefer it when clouds of different density are compared.
  W_u then weighs meters of std, not meters times points: the paper's values do not carry over.
- `robust_score`: each grasp's quality on each of the T MC samples, mean - kappa * std over T.
  Needs the samples and T quality evaluations (T times the scorer's cost), but kappa is in
  units of the quality's own spread (no W_u to calibrate per scorer) and it sees errors that
  move many points together (a whole far side shifted), which a per-point std cannot.

Contact points may come in any corner order: the box frame is found from the corners alone.
"""

from __future__ import annotations

import dataclasses
import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import MAX_EXTENT_M, InputError

# "Measuring Uncertainty in Shape Completion to Improve Grasp Quality" (2024), Algorithm 1:
W_U_GPD = 1e5  # W_u for GPD scores (CNN logit differences, hundreds to thousands)
W_U_PROB = 0.1  # W_u for scores in [0, 1] (PointNetGPD probabilities)
_W_U_BY_SCORER = {"gpd": W_U_GPD, "pointnet": W_U_PROB, "antipodal": W_U_PROB}
REDUCTIONS = ("sum", "mean")
NUM_CONTACTS = 8  # 4 corners of each inner finger face (DESIGN.md, "Contact points")
# Corners may be off their box by this share of the box diagonal (float32 pose transforms
# are ~1e-7 relative; anything near 1e-3 is not a box) plus an absolute floor in meters.
BOX_TOL_REL, BOX_TOL_ABS = 1e-3, 1e-6
# Points on a face of the box count as inside up to this distance (m): a grasp's width is
# its contact points' extent (GPD), so the contacts lie exactly on the pad faces, where
# float32 rounding (~1e-8 m at 0.1 m) would otherwise drop them at random.
CROP_TOL = 1e-6
_EPS = 1e-12  # squared length (m^2) below which a box edge counts as degenerate
# Triples of the 7 differences corner_k - corner_0: exactly one (the 3 edges at corner 0)
# sums to the space diagonal.
_TRIPLES = np.array(list(itertools.combinations(range(NUM_CONTACTS - 1), 3)))


def default_w_u(scorer: str) -> float:
    """The paper's W_u for a scorer name: "gpd" -> W_U_GPD; "pointnet", "antipodal" -> W_U_PROB."""
    if scorer not in _W_U_BY_SCORER:
        raise InputError(f"scorer: unknown {scorer!r}; expected one of {sorted(_W_U_BY_SCORER)}")
    return _W_U_BY_SCORER[scorer]


# ---------------------------------------------------------------- the box of a grasp


def _unit_or(v, fallback):
    n2 = jnp.sum(v * v)
    return jnp.where(n2 > _EPS, v / jnp.sqrt(jnp.where(n2 > _EPS, n2, 1.0)), fallback)


def _any_orthogonal(a):
    """A unit vector orthogonal to the unit vector `a`."""
    helper = jnp.eye(3, dtype=a.dtype)[jnp.argmin(jnp.abs(a))]
    return _unit_or(helper - jnp.dot(helper, a) * a, helper)


@jax.jit
def box_frame(
    contact_points: Float[Array, "8 3"],
) -> tuple[Float[Array, " 3"], Float[Array, "3 3"], Float[Array, " 3"]]:
    """Centre (3,), axes (3, 3) (rows, orthonormal, right-handed) and half extents (3,), meters.

    Works for any corner order: of the 7 differences to corner 0, the longest is the space
    diagonal and the 3 edges at corner 0 are the one triple summing to it. The axes are the
    edges, longest first, orthonormalised (a degenerate edge gets an orthogonal fallback);
    the half extents are the largest |local coordinate| of the corners.
    """
    c = contact_points
    diffs = c[1:] - c[0]
    diag = jnp.argmax(jnp.sum(diffs * diffs, axis=1))
    triples = jnp.asarray(_TRIPLES)
    resid = jnp.sum((jnp.sum(diffs[triples], axis=1) - diffs[diag]) ** 2, axis=1)
    resid = jnp.where(jnp.any(triples == diag, axis=1), jnp.inf, resid)
    edges = diffs[triples[jnp.argmin(resid)]]
    edges = edges[jnp.argsort(-jnp.sum(edges * edges, axis=1))]
    a0 = _unit_or(edges[0], jnp.eye(3, dtype=c.dtype)[0])
    a1 = _unit_or(edges[1] - jnp.dot(edges[1], a0) * a0, _any_orthogonal(a0))
    axes = jnp.stack([a0, a1, jnp.cross(a0, a1)])
    center = jnp.mean(c, axis=0)
    half = jnp.stack([jnp.max(jnp.abs(x)) for x in _local(c, center, axes)])
    return center, axes, half


def _local(points, center, axes):
    """Box-frame coordinates as 3 arrays (N,), one per axis: elementwise products (no matmul
    precision applies) and no (N, 3) stack, which is twice as fast under vmap on CPU."""
    d0, d1, d2 = (points[:, j] - center[j] for j in range(3))
    return tuple(d0 * axes[k, 0] + d1 * axes[k, 1] + d2 * axes[k, 2] for k in range(3))


def _inside(local, half):
    h = half + CROP_TOL
    return (jnp.abs(local[0]) <= h[0]) & (jnp.abs(local[1]) <= h[1]) & (jnp.abs(local[2]) <= h[2])


@jax.jit
def crop_mask(
    contact_points: Float[ArrayLike, "8 3"],
    points: Float[ArrayLike, "n 3"],
    point_mask: Bool[ArrayLike, " n"] | None = None,
) -> Bool[Array, " n"]:
    """The points inside the (oriented) box spanned by one grasp's 8 contact points, (N,).

    Both in the same frame (meters). A point is inside when |local coordinate| <= half
    extent on each box axis (boundary included); invalid points (`point_mask` False) never.
    For G grasps use `crop_masks` (a vmap of this).
    """
    contact_points, points = jnp.asarray(contact_points), jnp.asarray(points)
    center, axes, half = box_frame(contact_points)
    inside = _inside(_local(points, center, axes), half)
    return inside if point_mask is None else inside & point_mask


@jax.jit
def crop_masks(
    contact_points: Float[ArrayLike, "g 8 3"],
    points: Float[ArrayLike, "n 3"],
    point_mask: Bool[ArrayLike, " n"] | None = None,
) -> Bool[Array, "g n"]:
    """`crop_mask` for every grasp at once: (G, N)."""
    return jax.vmap(crop_mask, in_axes=(0, None, None))(contact_points, points, point_mask)


def box_error(contact_points: Float[Array, "8 3"]) -> Float[Array, ""]:
    """Largest distance (m) along a box axis from a corner to its box face: 0 for a box."""
    center, axes, half = box_frame(contact_points)
    local = jnp.stack(_local(contact_points, center, axes), axis=1)
    return jnp.max(jnp.abs(jnp.abs(local) - half))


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

    score: (G,) S as given. score_uncertainty: (G,) S' = S - w_u * (std_sum or std_mean).
    std_sum: (G,) sum of the cropped points' std (m). std_mean: (G,) their mean (m; 0 for an
    empty crop). n_cropped: (G,) number of cropped points. rank_before / rank_after: (G,)
    rank of each grasp by S / by S'. order_before / order_after: (G,) grasp indices best
    first by S / by S'. Invalid grasps keep their computed values but rank last.
    """

    score: Float[Array, " g"]
    score_uncertainty: Float[Array, " g"]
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
    penalty = std_sum if reduction == "sum" else std_mean
    s_prime = scores - w_u * penalty
    rank_b, order_b = rank_scores(scores, grasp_mask)
    rank_a, order_a = rank_scores(s_prime, grasp_mask)
    return RescoreResult(scores, s_prime, std_sum, std_mean, n, rank_b, rank_a, order_b, order_a)


# ---------------------------------------------------------------- boundary checks


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _shape(x, expected: tuple, name: str, dims: str):
    shape = tuple(np.shape(x))
    same = len(shape) == len(expected)
    if not same or any(e not in (None, s) for e, s in zip(expected, shape, strict=False)):
        raise InputError(f"{name}: expected shape {dims}, got {shape}")


def _float(x, name: str) -> Array:
    try:
        return jnp.asarray(x, dtype=jnp.float32)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None


def _mask_or_none(mask, n: int, name: str) -> Array | None:
    """The mask as a bool array of shape (n,), or None (all valid) when not given."""
    if mask is None:
        return None
    _shape(mask, (n,), name, f"({n},)")
    return jnp.asarray(mask).astype(bool)


def _or_all_valid(mask, n: int) -> Array:
    """`mask`, or all True (n,) for None; inside or outside jit."""
    return jnp.ones((n,), dtype=bool) if mask is None else mask


def _mask(mask, n: int, name: str) -> Array:
    """The mask as a bool array of shape (n,); all True when not given."""
    return _or_all_valid(_mask_or_none(mask, n, name), n)


def check_nonnegative(x, name: str) -> float:
    """x as a float; InputError unless it is a finite number >= 0 (a weight, kappa, ...)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {x!r}") from None
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{name}: must be a finite number >= 0, got {v}")
    return v


def _first(bad):
    """Index of the first True entry, -1 when none."""
    return jnp.where(jnp.any(bad), jnp.argmax(bad), -1)


@jax.jit
def _grasp_stats(scores, cps, grasp_mask):
    """Problems of valid grasps, computed in one call (then one transfer to the host)."""
    diag = jnp.linalg.norm(cps.max(axis=1) - cps.min(axis=1), axis=1)
    off_box = jax.vmap(box_error)(cps) - BOX_TOL_REL * diag > BOX_TOL_ABS
    return dict(
        bad_scores=jnp.sum(grasp_mask & ~jnp.isfinite(scores)),
        bad_cps=_first(grasp_mask & ~jnp.isfinite(cps).all(axis=(1, 2))),
        off_box=_first(grasp_mask & off_box),
    )


@jax.jit
def _cloud_stats(points, std, point_mask):
    valid = point_mask[:, None]
    lo = jnp.min(jnp.where(valid, points, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(valid, points, -jnp.inf), axis=0)
    return dict(
        n_valid=jnp.sum(point_mask),
        bad_points=jnp.sum(point_mask & ~jnp.isfinite(points).all(axis=1)),
        extent=jnp.max(hi - lo),
        nan_std=jnp.sum(point_mask & jnp.isnan(std)),
        min_std=jnp.min(jnp.where(point_mask, std, 0.0)),
        inf_std=jnp.sum(point_mask & jnp.isinf(std)),
    )


def check_grasps(scores, contact_points, grasp_mask=None):
    """Validated float32 scores (G,), contact points (G, 8, 3) and bool grasp mask (G,).

    Valid grasps need finite scores and 8 contact points that form a box; invalid ones
    (padding) may hold anything. Value checks run only on concrete (non-traced) arrays.
    """
    scores, cps, grasp_mask = _grasp_arrays(scores, contact_points, grasp_mask)
    grasp_mask = _or_all_valid(grasp_mask, scores.shape[0])
    if not _concrete(scores, cps, grasp_mask):
        return scores, cps, grasp_mask
    _raise_grasp_problems(jax.device_get(_grasp_stats(scores, cps, grasp_mask)))
    return scores, cps, grasp_mask


def _grasp_arrays(scores, contact_points, grasp_mask):
    """float32 scores (G,), contact points (G, 8, 3) and bool mask (G,) or None; shapes
    checked."""
    scores, cps = _float(scores, "scores"), _float(contact_points, "contact_points")
    _shape(scores, (None,), "scores", "(G,)")
    g = scores.shape[0]
    if g == 0:
        raise InputError("scores: no grasp given")
    _shape(cps, (g, NUM_CONTACTS, 3), "contact_points", f"({g}, 8, 3) for {g} scores")
    return scores, cps, _mask_or_none(grasp_mask, g, "grasp_mask")


def _raise_grasp_problems(st) -> None:
    """InputError for the first problem that `_grasp_stats` found, if any."""
    if st["bad_scores"]:
        raise InputError(f"scores: {st['bad_scores']} valid grasp(s) have NaN or Inf scores")
    if st["bad_cps"] >= 0:
        raise InputError(f"contact_points: NaN or Inf in grasp {st['bad_cps']}")
    if st["off_box"] >= 0:
        raise InputError(f"contact_points: the 8 points of grasp {st['off_box']} do not form a box")


def check_points_std(points, std, point_mask=None):
    """Validated float32 points (N, 3), std (N,) in meters (finite, >= 0) and bool mask (N,).

    Invalid (padding) points may hold anything. Value checks run only on concrete arrays.
    """
    points, std, point_mask = _cloud_arrays(points, std, point_mask)
    point_mask = _or_all_valid(point_mask, points.shape[0])
    if not _concrete(points, std, point_mask):
        return points, std, point_mask
    _raise_cloud_problems(jax.device_get(_cloud_stats(points, std, point_mask)))
    return points, std, point_mask


def _cloud_arrays(points, std, point_mask):
    """float32 points (N, 3), std (N,) and bool mask (N,) or None; shapes checked."""
    points, std = _float(points, "points"), _float(std, "std")
    _shape(points, (None, 3), "points", "(N, 3)")
    n = points.shape[0]
    if n == 0:
        raise InputError("points: the cloud is empty")
    _shape(std, (n,), "std", f"({n},) for {n} points")
    return points, std, _mask_or_none(point_mask, n, "point_mask")


def _raise_cloud_problems(st) -> None:
    """InputError for the first problem that `_cloud_stats` found, if any."""
    if st["n_valid"] == 0:
        raise InputError("points: no valid point")
    if st["bad_points"]:
        raise InputError(f"points: {st['bad_points']} valid point(s) have NaN or Inf values")
    if st["extent"] > MAX_EXTENT_M:
        raise InputError(
            f"points: extent {st['extent']:.1f} exceeds {MAX_EXTENT_M:.0f} m; "
            "values look like millimetres, pass meters (divide by 1000)"
        )
    if st["nan_std"]:
        raise InputError(f"std: {st['nan_std']} NaN value(s)")
    if st["min_std"] < 0:
        raise InputError(f"std: negative value {st['min_std']:.3g}; std must be >= 0")
    if st["inf_std"]:
        raise InputError("std: infinite value(s)")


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

    scores: (G,) grasp scores S (any scale; pick w_u for it, see `default_w_u`).
    contact_points: (G, 8, 3) the 8 contact points of each grasp, in the cloud's frame (m).
    points: (N, 3) the completed cloud (m); std: (N,) per-point std (m, >= 0).
    w_u: weight of the uncertainty (>= 0). reduction: "sum" (the paper) or "mean".
    point_mask / grasp_mask: validity of points / grasps (padding); invalid grasps rank last.
    Raises InputError for bad shapes, NaN or negative std, w_u < 0, unknown reduction.
    """
    if reduction not in REDUCTIONS:
        raise InputError(f"reduction: expected one of {REDUCTIONS}, got {reduction!r}")
    w = check_nonnegative(w_u, "w_u")
    scores, cps, grasp_mask = _grasp_arrays(scores, contact_points, grasp_mask)
    points, std, point_mask = _cloud_arrays(points, std, point_mask)
    args = (scores, cps, points, std, jnp.float32(w), point_mask, grasp_mask)
    if not _concrete(*args):
        g, n = scores.shape[0], points.shape[0]
        masks = _or_all_valid(point_mask, n), _or_all_valid(grasp_mask, g)
        return rescore_arrays(*args[:5], *masks, reduction=reduction)
    # One call computes the checks' statistics and the result, and one transfer brings the
    # statistics to the host: on a GPU each separate call and transfer costs more than the
    # reduction itself.
    grasp_st, cloud_st, result = _checked_rescore(*args, reduction=reduction)
    grasp_st, cloud_st = jax.device_get((grasp_st, cloud_st))
    _raise_grasp_problems(grasp_st)
    _raise_cloud_problems(cloud_st)
    return result


@partial(jax.jit, static_argnames=("reduction",))
def _checked_rescore(scores, cps, points, std, w_u, point_mask, grasp_mask, reduction: str):
    """(grasp statistics, cloud statistics, RescoreResult) of checked arrays, in one call;
    a None mask is all valid (built here, inside the call)."""
    point_mask = _or_all_valid(point_mask, points.shape[0])
    grasp_mask = _or_all_valid(grasp_mask, scores.shape[0])
    result = rescore_arrays(
        scores, cps, points, std, w_u, point_mask, grasp_mask, reduction=reduction
    )
    return _grasp_stats(scores, cps, grasp_mask), _cloud_stats(points, std, point_mask), result
