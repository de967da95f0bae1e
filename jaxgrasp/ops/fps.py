"""Farthest point sampling: greedy picks that each maximise the distance to those before.

A running minimum distance (N,) to the picked set is kept; each step is O(N), the whole
sample O(n N) time and O(N) memory, as one `lax.scan`. On a GPU, clouds of at most
KERNEL_MAX_POINTS points run as one Pallas kernel instead (`_fps_kernel`): the whole loop
inside one program, the cloud and its distances in registers, the same picks.
"""

from __future__ import annotations

import contextlib
import os
from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_points, is_concrete, resolve_mask

GPU_UNROLL = 16  # FPS steps per loop iteration on accelerators (see _fps)
# Largest cloud `_fps_kernel` takes on a GPU: 4 floats a point in the registers of one
# program (4096 points: 128 a thread at 4 warps); larger clouds run `_fps`.
KERNEL_MAX_POINTS = 4096
# JAXGRASP_FPS_KERNEL=0 in the environment turns the kernel off (the XLA scan everywhere).
_KERNEL = {"enabled": os.environ.get("JAXGRASP_FPS_KERNEL", "1") != "0"}


@contextlib.contextmanager
def fps_kernel(enabled: bool):
    """Within the block, FPS traced on a GPU uses the Pallas kernel (True) or the XLA scan
    (False); for benchmarks that time both. Functions traced before keep their choice."""
    before = _KERNEL["enabled"]
    _KERNEL["enabled"] = bool(enabled)
    try:
        yield
    finally:
        _KERNEL["enabled"] = before


def _use_kernel(size: int) -> bool:
    return _KERNEL["enabled"] and jax.default_backend() == "gpu" and size <= KERNEL_MAX_POINTS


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
    points = jnp.asarray(points, dtype=jnp.float32)
    if _use_kernel(size):
        return _fps_kernel(points, mask, start, n)
    return _fps(points, mask, start, n)


def fps_points(
    points: Float[ArrayLike, "N 3"],
    n: int,
    mask: Bool[ArrayLike, " N"] | None = None,
) -> Float[Array, "n 3"]:
    """The (n, 3) points picked by `farthest_point_sample(points, n, mask)`."""
    idx = farthest_point_sample(points, n, mask)
    return jnp.asarray(points, dtype=jnp.float32)[idx]


def _pow2(n: int) -> int:
    return max(16, 1 << (max(n, 1) - 1).bit_length())


def _fps_program(x_ref, y_ref, z_ref, dmin_ref, start_ref, out_ref, *, n: int):
    """The whole FPS loop in one Pallas program: coordinates and distances as (S,) vectors,
    the picks as an (n_pad,) vector written once at the end."""
    x, y, z, dmin = x_ref[...], y_ref[...], z_ref[...], dmin_ref[...]
    size, slots = x.shape[0], out_ref.shape[0]
    iota = jax.lax.broadcasted_iota(jnp.int32, (size,), 0)
    slot = jax.lax.broadcasted_iota(jnp.int32, (slots,), 0)
    start = start_ref[0]

    def step(i, carry):
        dmin, last, picks = carry
        at = iota == last  # the last pick's coordinates, by a masked sum (no dynamic index)
        dx = x - jnp.sum(jnp.where(at, x, 0.0))
        dy = y - jnp.sum(jnp.where(at, y, 0.0))
        dz = z - jnp.sum(jnp.where(at, z, 0.0))
        dmin = jnp.minimum(dmin, dx * dx + dy * dy + dz * dz)
        # argmax as max, then the lowest index holding it: jnp.argmax's tie rule
        nxt = jnp.min(jnp.where(dmin == jnp.max(dmin), iota, size))
        return dmin, nxt, jnp.where(slot == i, nxt, picks)

    init = (dmin, start, jnp.where(slot == 0, start, 0))
    out_ref[...] = jax.lax.fori_loop(1, n, step, init)[2]


@partial(jax.jit, static_argnames=("n", "interpret"))
def _fps_kernel(points, mask, start, n: int, interpret: bool = False):
    """`_fps` as one Pallas kernel (the same picks). The cloud is padded to a power of two
    with masked points, which are never picked: their distance stays -inf."""
    from jax.experimental import pallas as pl

    size, count = _pow2(points.shape[0]), points.shape[0]
    pad = jnp.zeros((size, 3), jnp.float32).at[:count].set(points)
    mask = jnp.zeros((size,), bool).at[:count].set(mask)
    start = jnp.asarray(start, dtype=jnp.int32)
    start = jnp.where(mask[start], start, jnp.argmax(mask).astype(jnp.int32))
    dmin = jnp.where(mask, jnp.inf, -jnp.inf)
    picks = pl.pallas_call(
        partial(_fps_program, n=n),
        out_shape=jax.ShapeDtypeStruct((_pow2(n),), jnp.int32),
        interpret=interpret,
    )(pad[:, 0], pad[:, 1], pad[:, 2], dmin, start[None])
    return picks[:n]
