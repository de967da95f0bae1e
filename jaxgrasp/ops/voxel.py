"""Voxel-grid downsampling to a fixed number of output slots.

Points get integer voxel keys floor((p - min) / voxel_size); a lexicographic sort on the
three keys groups each voxel's points together, a cumulative sum of "key changed" flags
numbers the voxels 0, 1, ... in key order, and segment sums give each voxel's centroid.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_points, is_concrete, resolve_mask

# Sort key for masked-out points: after every real voxel key (keys are >= 0).
_PAD_KEY = jnp.iinfo(jnp.int32).max


@partial(jax.jit, static_argnames=("max_points",))
def _voxel_downsample(points, mask, voxel_size, max_points: int):
    big = jnp.finfo(points.dtype).max
    origin = jnp.min(jnp.where(mask[:, None], points, big), axis=0)
    origin = jnp.where(jnp.any(mask), origin, 0.0)
    local = points - origin
    keys = jnp.floor(local / voxel_size).astype(jnp.int32)
    keys = jnp.where(mask[:, None], keys, _PAD_KEY)

    kx, ky, kz, order = jax.lax.sort(
        (keys[:, 0], keys[:, 1], keys[:, 2], jnp.arange(points.shape[0])), num_keys=3
    )
    sorted_keys = jnp.stack([kx, ky, kz], axis=-1)
    changed = jnp.any(sorted_keys[1:] != sorted_keys[:-1], axis=-1)
    voxel_id = jnp.cumsum(jnp.concatenate([jnp.zeros((1,), jnp.int32), changed.astype(jnp.int32)]))
    # Masked points (sorted last) and voxels beyond max_points go to an out-of-range segment,
    # which segment_sum drops.
    voxel_id = jnp.where(mask[order], voxel_id, max_points)

    sums = jax.ops.segment_sum(local[order], voxel_id, num_segments=max_points)
    counts = jax.ops.segment_sum(jnp.ones_like(voxel_id), voxel_id, num_segments=max_points)
    out_mask = counts > 0
    centroids = sums / jnp.maximum(counts, 1)[:, None] + origin
    return jnp.where(out_mask[:, None], centroids, 0.0), out_mask


def voxel_downsample(
    points: Float[ArrayLike, "N 3"],
    voxel_size: float | Float[ArrayLike, ""],
    mask: Bool[ArrayLike, " N"] | None = None,
    max_points: int | None = None,
) -> tuple[Float[Array, "max_points 3"], Bool[Array, " max_points"]]:
    """One point per occupied voxel: the centroid of the voxel's valid points.

    Args:
      points: (N, 3) cloud, meters, any frame.
      voxel_size: edge of the cubic voxels in meters, > 0 (traced: changing it does not
        recompile). The grid is anchored at the valid points' minimum corner.
      mask: (N,) bool, False for padding points (ignored).
      max_points: number of output slots (static); defaults to N. When more voxels are
        occupied, those last in (x, y, z) key order are dropped.

    Returns:
      out: (max_points, 3) centroids in slots 0..V-1 (V = occupied voxels, in key order),
        zeros after.
      out_mask: (max_points,) bool, True for the first min(V, max_points) slots.
    """
    check_points(points, "points")
    size = jnp.shape(points)[0]
    max_points = size if max_points is None else max_points
    if max_points < 1:
        raise InputError(f"voxel_downsample: max_points must be >= 1, got {max_points}")
    if is_concrete(voxel_size) and not float(voxel_size) > 0:
        raise InputError(f"voxel_downsample: voxel_size must be > 0 m, got {float(voxel_size)}")
    mask = resolve_mask(mask, size, "mask")
    voxel_size = jnp.asarray(voxel_size, dtype=jnp.float32)
    return _voxel_downsample(jnp.asarray(points, dtype=jnp.float32), mask, voxel_size, max_points)
