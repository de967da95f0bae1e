"""Input checks of the grasp stage's public entry points (`detect_grasps`, `rescore`, the
viewer's grasp files): grasps and their contact points, clouds with a per-point std, support
planes. Value checks run only on concrete (non-traced) arrays; each problem is an InputError
naming it. Behind these checks the grasp code trusts its inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.contact_box import BOX_TOL_ABS, BOX_TOL_REL, NUM_CONTACTS, box_error
from jaxgrasp.validate import (
    MAX_EXTENT_M,
    all_valid_or,
    as_float32,
    check_extent,
    check_mask,
    check_shape,
    is_concrete,
)


def _first(bad):
    """Index of the first True entry, -1 when none."""
    return jnp.where(jnp.any(bad), jnp.argmax(bad), -1)


@jax.jit
def grasp_stats(scores, cps, grasp_mask):
    """Problems of valid grasps, computed in one call (then one transfer to the host)."""
    diag = jnp.linalg.norm(cps.max(axis=1) - cps.min(axis=1), axis=1)
    off_box = jax.vmap(box_error)(cps) - BOX_TOL_REL * diag > BOX_TOL_ABS
    return dict(
        bad_scores=jnp.sum(grasp_mask & ~jnp.isfinite(scores)),
        bad_cps=_first(grasp_mask & ~jnp.isfinite(cps).all(axis=(1, 2))),
        off_box=_first(grasp_mask & off_box),
    )


@jax.jit
def cloud_stats(points, std, point_mask):
    """Problems of a cloud's valid points and their std, in one call."""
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


def grasp_arrays(scores, contact_points, grasp_mask):
    """float32 scores (G,), contact points (G, 8, 3) and bool mask (G,) or None; shapes
    checked."""
    scores, cps = as_float32(scores, "scores"), as_float32(contact_points, "contact_points")
    check_shape(scores, (None,), "scores", "(G,)")
    g = scores.shape[0]
    if g == 0:
        raise InputError("scores: no grasp given")
    check_shape(cps, (g, NUM_CONTACTS, 3), "contact_points", f"({g}, 8, 3) for {g} scores")
    return scores, cps, check_mask(grasp_mask, g, "grasp_mask")


def raise_grasp_problems(st) -> None:
    """InputError for the first problem that `grasp_stats` found, if any."""
    if st["bad_scores"]:
        raise InputError(f"scores: {st['bad_scores']} valid grasp(s) have NaN or Inf scores")
    if st["bad_cps"] >= 0:
        raise InputError(f"contact_points: NaN or Inf in grasp {st['bad_cps']}")
    if st["off_box"] >= 0:
        raise InputError(f"contact_points: the 8 points of grasp {st['off_box']} do not form a box")


def check_grasps(scores, contact_points, grasp_mask=None):
    """Validated float32 scores (G,), contact points (G, 8, 3) and bool grasp mask (G,).

    Valid grasps need finite scores and 8 contact points that form a box; invalid ones
    (padding) may hold anything. Value checks run only on concrete (non-traced) arrays.
    """
    scores, cps, grasp_mask = grasp_arrays(scores, contact_points, grasp_mask)
    grasp_mask = all_valid_or(grasp_mask, scores.shape[0])
    if not is_concrete(scores, cps, grasp_mask):
        return scores, cps, grasp_mask
    raise_grasp_problems(jax.device_get(grasp_stats(scores, cps, grasp_mask)))
    return scores, cps, grasp_mask


def cloud_arrays(points, std, point_mask):
    """float32 points (N, 3), std (N,) and bool mask (N,) or None; shapes checked."""
    points, std = as_float32(points, "points"), as_float32(std, "std")
    check_shape(points, (None, 3), "points", "(N, 3)")
    n = points.shape[0]
    if n == 0:
        raise InputError("points: the cloud is empty")
    check_shape(std, (n,), "std", f"({n},) for {n} points")
    return points, std, check_mask(point_mask, n, "point_mask")


def raise_cloud_problems(st) -> None:
    """InputError for the first problem that `cloud_stats` found, if any."""
    if st["n_valid"] == 0:
        raise InputError("points: no valid point")
    if st["bad_points"]:
        raise InputError(f"points: {st['bad_points']} valid point(s) have NaN or Inf values")
    if st["extent"] > MAX_EXTENT_M:
        check_extent(float(st["extent"]), "points")
    if st["nan_std"]:
        raise InputError(f"std: {st['nan_std']} NaN value(s)")
    if st["min_std"] < 0:
        raise InputError(f"std: negative value {st['min_std']:.3g}; std must be >= 0")
    if st["inf_std"]:
        raise InputError("std: infinite value(s)")


def check_points_std(points, std, point_mask=None):
    """Validated float32 points (N, 3), std (N,) in meters (finite, >= 0) and bool mask (N,).

    Invalid (padding) points may hold anything. Value checks run only on concrete arrays.
    """
    points, std, point_mask = cloud_arrays(points, std, point_mask)
    point_mask = all_valid_or(point_mask, points.shape[0])
    if not is_concrete(points, std, point_mask):
        return points, std, point_mask
    raise_cloud_problems(jax.device_get(cloud_stats(points, std, point_mask)))
    return points, std, point_mask


def check_support_plane(plane) -> tuple[float, float, float, float] | None:
    """(a, b, c, d) of the plane a x + b y + c z + d = 0, (a, b, c) pointing to the object's
    side, in the cloud's frame and meters -> the same plane with a unit normal (float32
    values as Python floats), or None."""
    if plane is None:
        return None
    try:
        p = np.asarray(plane, np.float64).reshape(-1)
    except (TypeError, ValueError):
        p = np.zeros(0)
    if p.shape != (4,) or not np.isfinite(p).all() or np.linalg.norm(p[:3]) < 1e-9:
        raise InputError(f"support_plane: expected 4 finite numbers (a, b, c, d) with (a, b, c) "
                         f"not zero, got {np.asarray(plane).tolist()}")  # fmt: skip
    return tuple(float(v) for v in (p / np.linalg.norm(p[:3])).astype(np.float32))
