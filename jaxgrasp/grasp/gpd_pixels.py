"""GPD's per-pixel running updates, evaluated exactly and in parallel over pixels.

A grasp image's channels are per-pixel sequences of updates in GPD's point order (running
means, GPD's normals update), which are not associative. Points are stably sorted by pixel,
and each evaluation order here applies every pixel's k-th point at step k, so every order
gives GPD's result bit for bit; they differ only in how the work is laid out (ORDERS).
The geometry (hand frame, image volume, unit coordinates) is `gpd_image`'s.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from jaxgrasp.errors import InputError

NUM_PROJECTIONS = 3

# Unit-coordinate axes (rows, cols, depth) of each projection, GPD's row swaps (0,2) then (1,2).
PROJECTIONS = ((0, 1, 2), (2, 1, 0), (2, 0, 1))

def _segments(flat, num_pixels: int):
    """Stable order of points by pixel, each pixel's first position in it, its count, and
    the pixel of every position in that order (num_pixels for the cropped points, last).

    One sort of the unique int32 keys pixel * n + index (cheaper than a stable argsort).
    """
    n = flat.shape[0]
    counts = jnp.zeros((num_pixels + 1,), jnp.int32).at[flat].add(1)[:num_pixels]
    if (num_pixels + 1) * n < 2**31:
        keys = jnp.sort(flat * n + jnp.arange(n, dtype=jnp.int32))
        order, pixel = keys % n, keys // n
    else:
        order = jnp.argsort(flat, stable=True)
        pixel = flat[order]
    starts = jnp.cumsum(counts) - counts
    return order, starts, counts, pixel

def _projected(u, inside, size: int, real):
    """Depth (3, P) and flat pixel index (3, P) of the points (unit coordinates (P, 3)) in
    the 3 projections."""
    return _projected_rows((u[:, 0], u[:, 1], u[:, 2]), inside, size, real)

def _projected_rows(u, inside, size: int, real):
    """`_projected` of unit coordinates given as rows (u0, u1, u2): each axis' cell once,
    the flat pixel (row * size + col) per projection, size**2 where cropped."""
    cell = jnp.asarray(1.0, real) / size
    cells = [jnp.minimum(jnp.floor(ui / cell), size - 1).astype(jnp.int32) for ui in u]
    flat = jnp.stack([jnp.where(inside, (size - 1 - cells[rows]) * size + cells[cols], size * size)
                      for rows, cols, _ in PROJECTIONS])  # fmt: skip
    dep = jnp.stack([u[d] for _, _, d in PROJECTIONS])
    return dep, flat

def pixel_streams(u, inside, size: int, real):
    """Depth (3, P) and pixel segments (order, starts, counts, pixel) of the 3 projections."""
    dep, flat = _projected(u, inside, size, real)
    # One 1-D sort per projection: XLA:CPU sorts a batch of rows several times slower.
    segs = [_segments(f, size * size) for f in flat]
    return dep, tuple(jnp.stack(parts) for parts in zip(*segs, strict=True))

def _running_mean_step(avg, value, k, real):
    """GPD's avg += (value - avg) * (1.0 / count) in float64, stored back to float32."""
    a = avg.astype(real)
    return (a + (value - a) * (jnp.asarray(1.0, real) / (k + 1).astype(real))).astype(jnp.float32)

def _normals_step(v, n, real):
    """GPD's normals update: first |n'| sets v; later v += (|n'| - v) * (1.0 / ||v||)."""
    empty = (v[..., 0] == 0) & (v[..., 1] == 0) & (v[..., 2] == 0)
    ss = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2]
    inv = jnp.asarray(1.0, real) / jnp.sqrt(ss.astype(real))
    upd = v + ((n - v).astype(real) * inv[..., None]).astype(jnp.float32)
    return jnp.where(empty[..., None], n, upd)

def _per_pixel_scan(step, vals, seg, init):
    """Apply `step(state, value, k)` to every pixel's k-th value, k = 0, 1, ...; exact GPD order.

    vals (3, n, ...) are per-point values already in each projection's pixel order, seg =
    (order, starts, counts, pixel) of `_segments` stacked over the 3 projections, init the
    per-pixel state (3, NPIX, ...). One loop step updates all pixels of all projections at once; the
    loop runs as many steps as the fullest pixel has points.
    """
    starts, counts = seg[1], seg[2]
    take = jax.vmap(lambda v, i: v[i])

    def body(carry):
        k, state = carry
        value = take(vals, jnp.minimum(starts + k, vals.shape[1] - 1))
        new = step(state, value, k)
        active = (k < counts).reshape(counts.shape + (1,) * (new.ndim - counts.ndim))
        return k + 1, jnp.where(active, new, state)

    return jax.lax.while_loop(lambda c: c[0] < counts.max(), body, (jnp.int32(0), init))[1]

def _first_true(m, size: int, fill: int):
    """Positions of the first `size` True entries of m, then `fill`."""
    return jnp.nonzero(m, size=size, fill_value=fill)[0]

# Pixel steps k in [CASCADE[i], CASCADE[i + 1]) run on the pixels holding more than
# CASCADE[i] points only: at most n / (CASCADE[i] + 1) of them for n points (see
# `_cascade_scan`); the last stage runs to the fullest pixel.
CASCADE = (0, 1, 2, 4, 8, 16)

def _cascade_scan(step, vals, seg, init):
    """`_per_pixel_scan`'s result (the same steps in the same order, so the same bits), with
    every loop step on the pixels that still have points only.

    A pixel with more than k points uses k + 1 of the n points, so at most n // (k + 1)
    pixels take part in step k. The steps run in stages (CASCADE): before stage i, the
    pixels with more than CASCADE[i] points are gathered into a set of that size, their
    states carried along; the stage's loop steps update the set only, and each pixel's
    state goes back to its image slot when its stage ends. Most pixels hold one or two
    points, so the loop's work falls from (pixels x steps of the fullest pixel) to about
    n per stage.
    """
    starts, counts = seg[1], seg[2]
    n, npix = vals.shape[1], counts.shape[1]
    take = jax.vmap(lambda v, i: v[i])
    put = jax.vmap(lambda o, i, x: o.at[i].set(x, mode="drop"))
    fill = jnp.int32(npix)  # a set's empty slots: a pixel id past the image
    ids = jax.vmap(partial(_first_true, size=min(n, npix), fill=npix))(counts > 0)
    ids = ids.astype(jnp.int32)

    def pad(a, v):  # one more slot per projection, holding v
        return jnp.concatenate([a, jnp.full(a.shape[:1] + (1,) + a.shape[2:], v, a.dtype)], 1)

    starts_x, counts_x = pad(starts, 0), pad(counts, 0)  # the fill id reads start 0, count 0
    init_x = pad(init, 0)
    out = init_x
    state = take(init_x, ids)
    bounds = CASCADE + (None,)
    for i, lo in enumerate(CASCADE):
        hi = bounds[i + 1]
        if i:  # keep the pixels with more than `lo` points, at most n // (lo + 1) of them
            size = max(min(n // (lo + 1), ids.shape[1]), 1)
            more = take(counts_x, ids) > lo
            last = ids.shape[1]  # the padded slot: fill id, state 0
            keep = jax.vmap(partial(_first_true, size=size, fill=last))(more)
            ids = take(pad(ids, fill), keep)
            state = take(pad(state, 0), keep)
        s_c, c_c = take(starts_x, ids), take(counts_x, ids)
        top = jnp.max(c_c) if hi is None else jnp.minimum(jnp.max(c_c), hi)

        def body(carry, s_c=s_c, c_c=c_c):
            k, st = carry
            value = take(vals, jnp.minimum(s_c + k, n - 1))
            new = step(st, value, k)
            active = (k < c_c).reshape(c_c.shape + (1,) * (new.ndim - c_c.ndim))
            return k + 1, jnp.where(active, new, st)

        loop = (jnp.int32(lo), state)
        state = jax.lax.while_loop(lambda c, top=top: c[0] < top, body, loop)[1]
        out = put(out, ids, state)
        if hi is None or hi >= n:
            break
    return out[:, :npix]

def _segment_scan(step, vals, seg, init):
    """`_per_pixel_scan`'s result by one sequential pass over the points in pixel order.

    Point j of a projection continues its pixel's state (its rank k = j - the pixel's start)
    or, at a pixel's first point, starts from `init`; each pixel's final state is the one
    after its last point, scattered to the pixel. The same steps in the same order as
    `_per_pixel_scan`, so the same bits, but the work is one step per point instead of one
    per pixel and per point of the fullest pixel: the faster order on a CPU. (On a 2-core
    CPU, 256 baseball hands' point channels took 0.084 s so, 0.099 s gathering each pixel's
    last state and 0.116 s finding each position's pixel by a binary search: same bits.)
    """
    starts, counts = seg[1], seg[2]
    n = vals.shape[1]
    npix = counts.shape[1]
    pix = seg[3]  # the pixel of every sorted position, npix past the last
    pix_c = jnp.minimum(pix, npix - 1)
    rank = jnp.arange(n, dtype=jnp.int32)[None] - jnp.take_along_axis(starts, pix_c, axis=1)
    zero = jnp.zeros_like(init[:, 0])

    def body(state, x):
        v, k = x
        first = (k == 0).reshape(k.shape + (1,) * (state.ndim - 1))
        new = step(jnp.where(first, zero, state), v, k)
        return new, new

    _, out = jax.lax.scan(body, zero, (jnp.moveaxis(vals, 1, 0), rank.T))
    out = jnp.moveaxis(out, 0, 1)  # (3, n, ...)
    # each pixel's last position writes its state there; the other positions are dropped
    last = (rank + 1 == jnp.take_along_axis(counts, pix_c, axis=1)) & (pix < npix)
    dest = jnp.where(last, pix, npix)
    return jax.vmap(lambda o, d, v: o.at[d].set(v, mode="drop"))(init, dest, out)

def _scan(order: str):
    """The per-pixel evaluation of `order` (see ORDERS; the same bits whichever)."""
    return {"points": _segment_scan, "pixels": _cascade_scan, "pixels-dense": _per_pixel_scan}[
        order
    ]

def accumulate(abs_n, dep_p, seg_p, real, order: str):
    """Per-pixel sequential accumulations of the points of all projections (GPD's
    createNormalsImage and createDepthImage loops).

    abs_n (P, 3) float32, dep_p (3, P) depths in `real`; seg_p from `_segments` per
    projection, stacked. Returns normals (3, NPIX, 3) and depth means (3, NPIX), float32.
    """
    take = jax.vmap(lambda v, i: v[i])
    order_p, num_pixels = seg_p[0], seg_p[2].shape[1]
    # |n'| (exact in `real`) and depth side by side, in each projection's pixel order.
    per_proj_n = jnp.broadcast_to(abs_n.astype(real), (NUM_PROJECTIONS, *abs_n.shape))
    vals_p = jnp.concatenate([take(per_proj_n, order_p), take(dep_p, order_p)[..., None]], -1)

    def point_step(state, value, k):
        nrm = _normals_step(state[..., :3], value[..., :3].astype(jnp.float32), real)
        dep = _running_mean_step(state[..., 3], value[..., 3], k, real)
        return jnp.concatenate([nrm, dep[..., None]], axis=-1)

    init = jnp.zeros((NUM_PROJECTIONS, num_pixels, 4), jnp.float32)
    pts = _scan(order)(point_step, vals_p, seg_p, init)
    return pts[..., :3], pts[..., 3]

SHADOW_MEANS = ("sum", "running")

# The shadow's "sum" mean adds depths as integers of 2^-24 (u in (0, 1) inside the volume),
# split in two int32 halves of 12 bits so that thousands of points cannot overflow: integer
# sums are exact, so the mean is the same bits whatever order the points come in.
_FIXED_BITS, _HALF_BITS = 24, 12


def shadow_means(u, inside, size: int, real, shadow_mean: str, order: str):
    """Mean shadow depth per pixel (3, NPIX) float32 and the pixel counts (3, NPIX).

    "running": GPD's createShadowImage loop, avg += (d - avg) / count per point in its order
    (float64 arithmetic, float32 storage), evaluated like the points' loops. "sum": the sum
    of the pixel's depths over its count, exact in fixed point (2^-24) and independent of the
    points' order, by scatter-adds and no sort. The two differ by float32 rounding (~1e-7
    relative), which moves a uint8 shadow value by 1 only where it lies that close to a
    rounding edge; GPD's own shadow points carry a fresh random jitter in every run
    (`gpd_shadow`), far larger than that. Single views have thousands of shadow points per
    hand (a mug view: 1000 on average, 6700 at most), so "sum" is the default: it needs no
    order, so `hand_images` can take each hand's shadow points from spatial blocks.
    """
    npix = size * size
    if shadow_mean == "running":
        dep, seg = pixel_streams(u, inside, size, real)
        take = jax.vmap(lambda v, i: v[i])
        step = lambda state, value, k: _running_mean_step(state, value, k, real)
        zeros = jnp.zeros((NUM_PROJECTIONS, npix), jnp.float32)
        return _scan(order)(step, take(dep, seg[0]), seg, zeros), seg[2]
    return shadow_sums_rows((u[:, 0], u[:, 1], u[:, 2]), inside, size, real)


def shadow_sums_rows(u, inside, size: int, real):
    """`shadow_means`' "sum" mean of unit coordinates given as rows (u0, u1, u2)."""
    npix = size * size
    dep, flat = _projected_rows(u, inside, size, real)
    # One flat index over the 3 projections (each with its cropped slot npix), scalar adds.
    idx = (flat + jnp.arange(NUM_PROJECTIONS, dtype=jnp.int32)[:, None] * (npix + 1)).ravel()
    fixed = jnp.round(jnp.clip(dep, 0, 1) * (2**_FIXED_BITS)).astype(jnp.int32).ravel()
    bins = jnp.zeros((NUM_PROJECTIONS * (npix + 1),), jnp.int32)

    def scatter(v):
        return bins.at[idx].add(v).reshape(NUM_PROJECTIONS, npix + 1)[:, :npix]

    counts = scatter(jnp.ones_like(idx))
    hi = scatter(fixed >> _HALF_BITS).astype(real)
    lo = scatter(fixed & (2**_HALF_BITS - 1)).astype(real)
    sums = (hi * (2**_HALF_BITS) + lo) * (2.0**-_FIXED_BITS)
    mean = sums / jnp.maximum(counts, 1).astype(real)
    return jnp.where(counts > 0, mean, 0).astype(jnp.float32), counts


# "pixels": pixels in parallel, each loop step on the pixels that still have points
# (`_cascade_scan`: for GPUs); "pixels-dense": every pixel at every step (`_per_pixel_scan`,
# kept for comparison); "points": one pass over the points in pixel order (for CPUs).
ORDERS = ("pixels", "pixels-dense", "points")

def resolve_order(order: str | None) -> str:
    if order is None:
        return "points" if jax.default_backend() == "cpu" else "pixels"
    if order not in ORDERS:
        raise InputError(f"order must be one of {ORDERS} or None, got {order!r}")
    return order
