"""Farthest point sampling: greedy picks that each maximise the distance to those before.

A running minimum distance (N,) to the picked set is kept; each step is O(N), the whole
sample O(n N) time and O(N) memory, as one `lax.scan`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.ops.knn import check_points, is_concrete, resolve_mask

GPU_UNROLL = 16  # FPS steps per loop iteration on accelerators (see _fps)


@partial(jax.jit, static_argnames=("n", "unroll"))
def _fps(points, mask, start, n: int, unroll: int | None = None):
    start = jnp.asarray(start, dtype=jnp.int32)
    start = jnp.where(mask[start], start, jnp.argmax(mask).astype(jnp.int32))
    # -inf for masked points: minimum() keeps them -inf, so argmax never picks them while a
    # valid point remains, and picks an already covered valid point (distance 0) after that.
    dmin = jnp.where(mask, jnp.inf, -jnp.inf)

    def step(carry, _):
        dmin, last = carry
        diff = points - points[last]
        dmin = jnp.minimum(dmin, jnp.sum(diff * diff, axis=-1))
        nxt = jnp.argmax(dmin).astype(jnp.int32)
        return (dmin, nxt), nxt

    # On a GPU each loop iteration costs a kernel launch and a copy of the loop predicate to
    # the host (~7.6 us, more than the step itself). 2048 -> 512 points on an H100: 3.9 ms,
    # 1.6 ms unrolled 8 steps per iteration, 1.5 ms unrolled 32. A CPU gains nothing.
    if unroll is None:
        unroll = 1 if jax.default_backend() == "cpu" else GPU_UNROLL
    _, rest = jax.lax.scan(step, (dmin, start), None, length=n - 1, unroll=unroll)
    return jnp.concatenate([start[None], rest])


def farthest_point_sample(
    points: Float[ArrayLike, "N 3"],
    n: int,
    mask: Bool[ArrayLike, " N"] | None = None,
    start: int | Int[ArrayLike, ""] = 0,
) -> Int[Array, " n"]:
    """Indices of `n` points chosen by farthest point sampling.

    Args:
      points: (N, 3) cloud, meters, any frame.
      n: number of samples (static), n >= 1; may exceed N (see below).
      mask: (N,) bool, False for padding points; those are never picked while valid points
        remain uncovered.
      start: index of the first pick; when `mask[start]` is False the first valid index is
        used instead.

    Returns:
      (n,) int32 indices into `points`, in pick order. When fewer than n points are valid,
      every valid point is picked first and the remaining slots repeat valid indices (the
      lowest-index point at distance 0 from the picked set). With no valid point at all the
      result is meaningless (all `start`/0); callers should mask such clouds out.
    """
    check_points(points, "points")
    size = jnp.shape(points)[0]
    if n < 1:
        raise InputError(f"farthest_point_sample: n must be >= 1, got {n}")
    if is_concrete(start) and not 0 <= int(start) < size:
        raise InputError(f"farthest_point_sample: start {int(start)} outside [0, {size})")
    mask = resolve_mask(mask, size, "mask")
    return _fps(jnp.asarray(points, dtype=jnp.float32), mask, start, n)


def fps_points(
    points: Float[ArrayLike, "N 3"],
    n: int,
    mask: Bool[ArrayLike, " N"] | None = None,
) -> Float[Array, "n 3"]:
    """The (n, 3) points picked by `farthest_point_sample(points, n, mask)`."""
    idx = farthest_point_sample(points, n, mask)
    return jnp.asarray(points, dtype=jnp.float32)[idx]
