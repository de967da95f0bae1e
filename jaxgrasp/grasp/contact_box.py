"""The closing box of a grasp: the oriented box spanned by its 8 contact points.

Algorithm 1 (`rescore`), the robust score's support quality (`robust`) and the input checks
(`checks`) all work on this box. Contact points may come in any corner order: the box frame
is found from the corners alone. Everything in meters, in the frame of the points.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

NUM_CONTACTS = 8  # 4 corners of each inner finger face (docs/contracts.md, "Contact points")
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
    half = jnp.stack([jnp.max(jnp.abs(x)) for x in box_coords(c, center, axes)])
    return center, axes, half


def box_coords(points, center, axes):
    """Box-frame coordinates as 3 arrays (N,), one per axis: elementwise products (no matmul
    precision applies) and no (N, 3) stack, which is twice as fast under vmap on CPU."""
    d0, d1, d2 = (points[:, j] - center[j] for j in range(3))
    return tuple(d0 * axes[k, 0] + d1 * axes[k, 1] + d2 * axes[k, 2] for k in range(3))


def inside_box(local, half):
    """(N,) bool: box-frame coordinates within the half extents (plus CROP_TOL)."""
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
    inside = inside_box(box_coords(points, center, axes), half)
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
    local = jnp.stack(box_coords(contact_points, center, axes), axis=1)
    return jnp.max(jnp.abs(jnp.abs(local) - half))
