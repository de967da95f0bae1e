"""GPD's 15-channel grasp image (ten Pas et al. 2017), computed as GPD computes it.

One grasp: the neighbourhood points and normals of a sample and the shadow (occluded space)
points, all in the cloud frame, go to the hand frame `p' = R^T (p - s)`, are cropped to the
image volume in front of the hand and mapped to unit coordinates (u0 approach, u1 closing,
u2 hand axis). Each of three projections (rows, cols, depth) = (u0, u1, u2), (u2, u1, u0),
(u2, u0, u1) gives 5 channels: |n'x|, |n'y|, |n'z| (GPD's running update
v <- v + (|n'| - v) / ||v||, not a mean), 1 - the running mean depth of the points, and
max - the mean depth of the shadow points (GPD's running mean, or by default the sum over
the count: `_shadow_means` says why); then per group (normals, depth, shadow)
a 3x3 dilation, a joint min-max normalisation, x255, rounding and saturation to uint8.

GPD accumulates per pixel in float32 (cv::Mat / float arrays) but does the geometry and the
per-update arithmetic in float64. Here the accumulators are float32 and the geometry runs in
the dtype of the inputs: float64 inputs inside `with jax.enable_x64(True):` reproduce GPD's
test images bit for bit; the default float32 path differs only where a point lies within
float32 resolution (~1e-7 relative) of a pixel or crop edge (tests/test_gpd.py gives the
count on GPD's test scenes: 0 on a sphere, 599 of 54000 values on a pixel-aligned box).

The per-pixel sequences are order dependent (non-associative), so they are evaluated exactly
but in parallel over pixels: points are stably sorted by pixel, and step k of a while loop
applies, in every pixel at once, that pixel's k-th point (k < the largest pixel count).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, UInt8

from jaxgrasp.errors import InputError

# Channels per projection: |n'x|, |n'y|, |n'z|, depth, shadow (GPD's Image15ChannelsStrategy).
CHANNELS_PER_PROJECTION = 5
NUM_PROJECTIONS = 3
# Unit-coordinate axes (rows, cols, depth) of each projection, GPD's row swaps (0,2) then (1,2).
PROJECTIONS = ((0, 1, 2), (2, 1, 0), (2, 0, 1))
# cv::normalize(NORM_MINMAX) leaves an image of range <= DBL_EPSILON at zero.
_DBL_EPSILON = float(np.finfo(np.float64).eps)
# GPD's shadow voxel size, HandSet::calculateShadow (m).
SHADOW_VOXEL_SIZE = 0.003
# Std of the per-voxel jitter as a fraction of the voxel size, HandSet::shadowVoxelsToPoints.
SHADOW_JITTER = 0.3


@dataclass(frozen=True)
class ImageGeometry:
    """GPD's image volume (cfg/image_geometry_15channels.cfg, the code defaults), meters.

    The volume spans bottom..bottom+depth along the approach axis, center -/+ width/2 along
    the closing axis and -height..+height along the hand axis (height is a half-height).
    """

    volume_width: float = 0.10
    volume_depth: float = 0.06
    volume_height: float = 0.02
    image_size: int = 60
    num_channels: int = 15

    def __post_init__(self):
        if self.num_channels != NUM_PROJECTIONS * CHANNELS_PER_PROJECTION:
            raise InputError("ImageGeometry: only GPD's 15-channel image is implemented")

    @property
    def shadow_length(self) -> float:
        """Length of the shadow rays = the neighbourhood radius, max(d, h/2, w) as in GPD."""
        return max(self.volume_depth, self.volume_height / 2.0, self.volume_width)


def _dims(geom: ImageGeometry):
    """(depth, width, height) of the image volume, meters."""
    return geom.volume_depth, geom.volume_width, geom.volume_height


def _hand_frame(points, rot, sample, real):
    """p' = R^T (p - s) per point, written out so no matmul precision mode can round it."""
    d = points.astype(real) - sample.astype(real)
    r = rot.astype(real)
    return d[:, 0:1] * r[0] + d[:, 1:2] * r[1] + d[:, 2:3] * r[2]


def _unit_coords(p, mask, bottom, center, geom: ImageGeometry, real):
    """Crop to the image volume (strict inequalities) and map to unit coordinates (P, 3)."""
    bottom = jnp.asarray(bottom, real)
    center = jnp.asarray(center, real)
    depth, width, height = (jnp.asarray(v, real) for v in _dims(geom))
    half = width / 2.0
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    inside = (
        mask
        & (x > bottom)
        & (x < bottom + depth)
        & (y > center - half)
        & (y < center + half)
        & (z > -height)
        & (z < height)
    )
    u = jnp.stack(
        [(x - bottom) / depth, (y - (center - half)) / width, (z + height) / (2 * height)]
    )
    return u.T, inside


def _pixel_index(u, inside, axes, size: int, real):
    """Flat pixel (row * size + col) of each point for one projection; size**2 when cropped."""
    cell = jnp.asarray(1.0, real) / size
    a = jnp.minimum(jnp.floor(u[:, axes[0]] / cell), size - 1).astype(jnp.int32)
    b = jnp.minimum(jnp.floor(u[:, axes[1]] / cell), size - 1).astype(jnp.int32)
    flat = (size - 1 - a) * size + b
    return jnp.where(inside, flat, size * size)


def _segments(flat, num_pixels: int):
    """Stable order of points by pixel, each pixel's first position in it, and its count.

    One sort of the unique int32 keys pixel * n + index (cheaper than a stable argsort).
    """
    n = flat.shape[0]
    counts = jnp.zeros((num_pixels + 1,), jnp.int32).at[flat].add(1)[:num_pixels]
    if (num_pixels + 1) * n < 2**31:
        order = jnp.sort(flat * n + jnp.arange(n, dtype=jnp.int32)) % n
    else:
        order = jnp.argsort(flat, stable=True)
    starts = jnp.cumsum(counts) - counts
    return order, starts, counts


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
    (order, starts, counts) of `_segments` stacked over the 3 projections, init the per-pixel
    state (3, NPIX, ...). One loop step updates all pixels of all projections at once; the
    loop runs as many steps as the fullest pixel has points.
    """
    _, starts, counts = seg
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
    _, starts, counts = seg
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
    after its last point. The same steps in the same order as `_per_pixel_scan`, so the
    same bits, but the work is one step per point instead of one per pixel and per point of
    the fullest pixel: the faster order on a CPU.
    """
    _, starts, counts = seg
    n = vals.shape[1]
    npix = counts.shape[1]
    # pixel of every sorted position: the pixel whose [start, start + count) holds it
    ends = starts + counts
    pos = jnp.arange(n, dtype=jnp.int32)
    pix = jax.vmap(lambda e: jnp.searchsorted(e, pos, side="right"))(ends)  # (3, n)
    pix_c = jnp.minimum(pix, npix - 1)
    rank = pos[None] - jnp.take_along_axis(starts, pix_c, axis=1)
    zero = jnp.zeros_like(init[:, 0])

    def body(state, x):
        v, k = x
        first = (k == 0).reshape(k.shape + (1,) * (state.ndim - 1))
        new = step(jnp.where(first, zero, state), v, k)
        return new, new

    _, out = jax.lax.scan(body, zero, (jnp.moveaxis(vals, 1, 0), rank.T))
    out = jnp.moveaxis(out, 0, 1)  # (3, n, ...)
    last = jnp.clip(ends - 1, 0, n - 1)
    final = jax.vmap(lambda o, i: o[i])(out, last)
    hit = (counts > 0).reshape(counts.shape + (1,) * (final.ndim - 2))
    return jnp.where(hit, final, init)


def _scan(order: str):
    """The per-pixel evaluation of `order` (see ORDERS; the same bits whichever)."""
    return {"points": _segment_scan, "pixels": _cascade_scan, "pixels-dense": _per_pixel_scan}[
        order
    ]


def _accumulate(abs_n, dep_p, seg_p, real, order: str):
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


def _shadow_means(u, inside, size: int, real, shadow_mean: str, order: str):
    """Mean shadow depth per pixel (3, NPIX) float32 and the pixel counts (3, NPIX).

    "running": GPD's createShadowImage loop, avg += (d - avg) / count per point in its order
    (float64 arithmetic, float32 storage), evaluated like the points' loops. "sum": the sum
    of the pixel's depths over its count, one scatter-add and no sort. The two differ by
    float32 rounding (~1e-7 relative), which moves a uint8 shadow value by 1 only where it
    lies that close to a rounding edge; GPD's own shadow points carry a fresh random jitter
    in every run (`gpd_shadow`), far larger than that; on GPD's two test scenes the images
    are the same bits either way. Single views have thousands of shadow points per hand
    (a mug view: 1000 on average, 6700 at most), so "sum" is the default: the images of
    that view's 2048 hands took 1.9 s instead of 2.9 s on a 2-core CPU.
    """
    npix = size * size
    if shadow_mean == "running":
        dep, seg = _streams(u, inside, size, real)
        take = jax.vmap(lambda v, i: v[i])
        step = lambda state, value, k: _running_mean_step(state, value, k, real)
        zeros = jnp.zeros((NUM_PROJECTIONS, npix), jnp.float32)
        return _scan(order)(step, take(dep, seg[0]), seg, zeros), seg[2]
    dep, flat = _projected(u, inside, size, real)
    scatter = jax.vmap(lambda f, v: jnp.zeros((npix + 1,), v.dtype).at[f].add(v)[:npix])
    counts = scatter(flat, jnp.ones_like(flat))
    sums = scatter(flat, dep)
    mean = sums / jnp.maximum(counts, 1).astype(real)
    return jnp.where(counts > 0, mean, 0).astype(jnp.float32), counts


def _dilate_normalise_u8(img: Float[Array, "h w c"], real) -> UInt8[Array, "h w c"]:
    """3x3 max filter, joint min-max to [0, 1] (cv::normalize, CV_32F), x255, round, uint8."""
    # All values are >= 0, so zero padding equals OpenCV's ignoring of outside pixels.
    pad = jnp.pad(img, ((1, 1), (1, 1), (0, 0)))
    rows = jnp.maximum(jnp.maximum(pad[:-2], pad[1:-1]), pad[2:])
    dil = jnp.maximum(jnp.maximum(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:])
    lo, hi = dil.min(), dil.max()
    rng = hi.astype(real) - lo.astype(real)
    scale = jnp.where(rng > _DBL_EPSILON, 1.0 / rng, 0.0).astype(jnp.float32)
    shift = -(lo.astype(real) * scale.astype(real)).astype(jnp.float32)
    y = dil * scale + shift
    return jnp.clip(jnp.round(y * jnp.float32(255.0)), 0, 255).astype(jnp.uint8)


def _geometry_dtype(points, rots):
    """The dtype the hand-frame geometry is computed in: the points' and rotations' dtype,
    at least float32 (float64 under x64 inputs)."""
    return jnp.promote_types(jnp.promote_types(points.dtype, rots.dtype), jnp.float32)


def grasp_image(
    points: Float[ArrayLike, "p 3"],
    normals: Float[ArrayLike, "p 3"],
    mask: Bool[ArrayLike, " p"],
    shadow: Float[ArrayLike, "s 3"],
    shadow_mask: Bool[ArrayLike, " s"],
    rot: Float[ArrayLike, "3 3"],
    sample: Float[ArrayLike, " 3"],
    bottom: Float[ArrayLike, ""],
    center: Float[ArrayLike, ""],
    geom: ImageGeometry = ImageGeometry(),
    order: str | None = None,
    shadow_mean: str = "sum",
) -> UInt8[Array, "size size 15"]:
    """GPD's 15-channel grasp image of one grasp (Image15ChannelsStrategy::createImage).

    points, normals (P, 3) and shadow (S, 3) are in the cloud frame (m), in GPD's order
    (the order decides the running updates); masks mark the valid rows. rot (3, 3) has
    columns [approach, binormal (closing), hand axis]; sample s (3,) is the hand frame's
    origin; bottom and center (m) are GPD's FingerHand values along approach and closing.
    Geometry runs in the widest float dtype of points/rot (float64 only under x64).
    Returns uint8 (size, size, 15), channel 5 * projection + [nx, ny, nz, depth, shadow];
    all zeros when nothing lies in the volume. Pure; vmap it over grasps.
    order: how GPD's per-pixel running updates are evaluated, with the same result bit for
    bit: "pixels" (pixels in parallel, one step per point of the fullest pixel, each step
    on the pixels that still have points: for GPUs), "pixels-dense" (the same on every
    pixel at every step), "points" (one sequential pass over the points in pixel order:
    for CPUs); None picks by the default backend.
    shadow_mean: "sum" (default) or "running" (GPD's loop; bit for bit under x64): how the
    shadow channel's per-pixel mean depth is computed (see `_shadow_means`).
    """
    order = _order(order)
    if shadow_mean not in SHADOW_MEANS:
        raise InputError(f"shadow_mean must be one of {SHADOW_MEANS}, got {shadow_mean!r}")
    points, rot = jnp.asarray(points), jnp.asarray(rot)
    _check_shapes(points, normals, mask, shadow, shadow_mask, rot, sample)
    real = _geometry_dtype(points, rot)
    hand = (rot, jnp.asarray(sample), bottom, center)
    return _interleave(_point_channels(points, normals, mask, hand, geom, real, order),
                       _shadow_channels(shadow, shadow_mask, hand, geom, real, order,
                                        shadow_mean))  # fmt: skip


def _point_channels(points, normals, mask, hand, geom, real, order):
    """uint8 (size, size, 12): [nx, ny, nz, depth] of each projection, from the points."""
    size = geom.image_size
    dep_p, seg_p = _streams(*_cropped_unit(points, mask, *hand, geom, real), size, real)
    n_hand = _hand_frame(jnp.asarray(normals), hand[0], jnp.zeros((3,), real), real)
    abs_n = jnp.abs(n_hand).astype(jnp.float32)
    nrm, davg = _accumulate(abs_n, dep_p, seg_p, real, order)
    depth = jnp.where(seg_p[2] > 0, (1.0 - davg.astype(real)).astype(jnp.float32), 0.0)
    groups = []
    for i in range(NUM_PROJECTIONS):
        for img in (nrm[i], depth[i][:, None]):
            groups.append(_dilate_normalise_u8(img.reshape(size, size, -1), real))
    return jnp.concatenate(groups, axis=-1)


def _shadow_channels(shadow, shadow_mask, hand, geom, real, order, shadow_mean):
    """uint8 (size, size, 3): the shadow channel of each projection."""
    size = geom.image_size
    savg, count_s = _shadow_means(*_cropped_unit(shadow, shadow_mask, *hand, geom, real), size,
                                  real, shadow_mean, order)  # fmt: skip
    hit_s = count_s > 0
    smax = jnp.max(jnp.where(hit_s, savg, -jnp.inf), axis=1, keepdims=True)
    shade = jnp.where(hit_s, smax - savg, 0.0)
    return jnp.concatenate(
        [_dilate_normalise_u8(shade[i].reshape(size, size, 1), real)
         for i in range(NUM_PROJECTIONS)], axis=-1)  # fmt: skip


def _interleave(point_ch, shadow_ch):
    """(..., 12) point and (..., 3) shadow channels -> GPD's (..., 15): 5 per projection."""
    parts = []
    for i in range(NUM_PROJECTIONS):
        parts += [point_ch[..., 4 * i : 4 * i + 4], shadow_ch[..., i : i + 1]]
    return jnp.concatenate(parts, axis=-1)


# "pixels": pixels in parallel, each loop step on the pixels that still have points
# (`_cascade_scan`: for GPUs); "pixels-dense": every pixel at every step (`_per_pixel_scan`,
# kept for comparison); "points": one pass over the points in pixel order (for CPUs).
ORDERS = ("pixels", "pixels-dense", "points")


def _order(order: str | None) -> str:
    if order is None:
        return "points" if jax.default_backend() == "cpu" else "pixels"
    if order not in ORDERS:
        raise InputError(f"order must be one of {ORDERS} or None, got {order!r}")
    return order


def _cropped_unit(points, mask, rot, sample, bottom, center, geom, real):
    """Unit coordinates (P, 3) of the points and whether each is valid and in the volume."""
    p = _hand_frame(jnp.asarray(points), rot, sample, real)
    return _unit_coords(p, jnp.asarray(mask, bool), bottom, center, geom, real)


def _projected(u, inside, size: int, real):
    """Depth (3, P) and flat pixel index (3, P) of the points in the 3 projections."""
    flat = jnp.stack([_pixel_index(u, inside, ax, size, real) for ax in PROJECTIONS])
    dep = jnp.stack([u[:, ax[2]] for ax in PROJECTIONS])
    return dep, flat


def _streams(u, inside, size: int, real):
    """Depth (3, P) and pixel segments (order, starts, counts) of the 3 projections."""
    dep, flat = _projected(u, inside, size, real)
    # One 1-D sort per projection: XLA:CPU sorts a batch of rows several times slower.
    segs = [_segments(f, size * size) for f in flat]
    return dep, tuple(jnp.stack(parts) for parts in zip(*segs, strict=True))


def _check_shapes(points, normals, mask, shadow, shadow_mask, rot, sample) -> None:
    """Raise InputError (at trace time) for inconsistent shapes."""
    p, s = jnp.shape(points), jnp.shape(shadow)
    want = {
        "points": (jnp.shape(points), (p[0] if p else -1, 3)),
        "normals": (jnp.shape(normals), (p[0] if p else -1, 3)),
        "mask": (jnp.shape(mask), (p[0] if p else -1,)),
        "shadow": (s, (s[0] if s else -1, 3)),
        "shadow_mask": (jnp.shape(shadow_mask), (s[0] if s else -1,)),
        "rot": (jnp.shape(rot), (3, 3)),
        "sample": (jnp.shape(sample), (3,)),
    }
    for name, (got, expected) in want.items():
        if tuple(got) != expected:
            raise InputError(f"grasp_image: {name} has shape {tuple(got)}, expected {expected}")


def _compact(points, normals, mask, hand, geom, real, size: int):
    """The first `size` rows (in their order) of the points inside one hand's image volume,
    and which slots are real. A point outside the volume adds nothing to the image and the
    order of those inside is kept, so the image of the compacted rows is the same."""
    _, inside = _cropped_unit(points, mask, *hand, geom, real)
    idx = jnp.nonzero(inside, size=size, fill_value=0)[0]
    keep = jnp.arange(size) < jnp.sum(inside)
    return points[idx], None if normals is None else normals[idx], keep


@partial(jax.jit, static_argnames=("geom", "batch_size"))
def volume_counts(
    points: Float[ArrayLike, "p 3"],
    mask: Bool[ArrayLike, " p"],
    shadow: Float[ArrayLike, "s 3"],
    shadow_mask: Bool[ArrayLike, " s"],
    rots: Float[ArrayLike, "g 3 3"],
    samples: Float[ArrayLike, "g 3"],
    bottoms: Float[ArrayLike, " g"],
    centers: Float[ArrayLike, " g"],
    geom: ImageGeometry = ImageGeometry(),
    batch_size: int = 64,
) -> tuple[Int[Array, " g"], Int[Array, " g"]]:
    """Points and shadow points inside each grasp's image volume, (G,) each: the sizes to
    pass to `grasp_images` as max_points / max_shadow (their maximum, or a bucket above)."""
    points, rots = jnp.asarray(points), jnp.asarray(rots)
    real = _geometry_dtype(points, rots)

    def one(hand):
        _, ip = _cropped_unit(points, jnp.asarray(mask, bool), *hand, geom, real)
        _, is_ = _cropped_unit(jnp.asarray(shadow), jnp.asarray(shadow_mask, bool), *hand, geom,
                               real)  # fmt: skip
        return jnp.sum(ip, dtype=jnp.int32), jnp.sum(is_, dtype=jnp.int32)

    hands = (rots, jnp.asarray(samples), jnp.asarray(bottoms), jnp.asarray(centers))
    return jax.lax.map(one, hands, batch_size=batch_size)


@partial(
    jax.jit,
    static_argnames=("geom", "batch_size", "max_points", "max_shadow", "order", "shadow_mean"),
)
def grasp_images(
    points: Float[ArrayLike, "p 3"],
    normals: Float[ArrayLike, "p 3"],
    mask: Bool[ArrayLike, " p"],
    shadow: Float[ArrayLike, "s 3"],
    shadow_mask: Bool[ArrayLike, " s"],
    rots: Float[ArrayLike, "g 3 3"],
    samples: Float[ArrayLike, "g 3"],
    bottoms: Float[ArrayLike, " g"],
    centers: Float[ArrayLike, " g"],
    geom: ImageGeometry = ImageGeometry(),
    batch_size: int | None = None,
    max_points: int | None = None,
    max_shadow: int | None = None,
    order: str | None = None,
    shadow_mean: str = "sum",
) -> UInt8[Array, "g size size 15"]:
    """`grasp_image` for G grasps sharing one neighbourhood and shadow (GPD's HandSet).

    Grasps go `batch_size` at a time through one vmap (lax.map), None = all at once; a
    smaller batch bounds memory (about 40 bytes per point or shadow point per grasp).
    max_points / max_shadow: first compact each grasp's points (shadow points) to those
    inside its image volume, in their order, padded to this many: the same images when no
    grasp has more inside (`volume_counts`), and the sorts and gathers then run over the
    volume's few hundred points, not the whole cloud. None: every point, as given.
    order, shadow_mean: see `grasp_image` (order: same images either way).
    """
    order = _order(order)
    rots = jnp.asarray(rots)
    points, normals = jnp.asarray(points), jnp.asarray(normals)
    mask, shadow = jnp.asarray(mask, bool), jnp.asarray(shadow)
    shadow_mask = jnp.asarray(shadow_mask, bool)
    real = _geometry_dtype(points, rots)
    if batch_size is None:
        batch_size = max(rots.shape[0], 1)

    def one(hand):
        pts, nrm, m, sh, shm = points, normals, mask, shadow, shadow_mask
        if max_points is not None:
            pts, nrm, m = _compact(pts, nrm, m, hand, geom, real, max_points)
        if max_shadow is not None:
            sh, _, shm = _compact(sh, None, shm, hand, geom, real, max_shadow)
        return grasp_image(pts, nrm, m, sh, shm, *hand, geom, order, shadow_mean)

    hands = (rots, jnp.asarray(samples), jnp.asarray(bottoms), jnp.asarray(centers))
    return jax.lax.map(one, hands, batch_size=batch_size)


def quarter_octave(n: int, step: int = 64, minimum: int = 256) -> int:
    """n rounded up to a quarter-octave size (2^(k/4), then to a multiple of `step`), at
    least `minimum`: at most 19% padding, and a few compiled sizes per octave, so that
    clouds and hands of any size reuse a handful of compiled programs."""
    n = max(int(n), minimum)
    size = 2.0 ** (np.ceil(4 * np.log2(n) - 1e-9) / 4)
    return max(int(step * -(-int(np.ceil(size)) // step)), n)


# Hands per compiled call of `hand_images`: a fixed size, so that the compiled programs
# depend on the cloud's and the volume's sizes only, never on how many hands come. On a
# 2-core CPU, three mug views' first calls took 49.4 s with 512 (67.7 s with 4 groups of
# each call's own size), warm calls 13.6 s (14.0 s); 256 gave 57.5 s and 13.0 s. On the
# complete 8192-point mug (bench/grasp.py) 512 compiles in 9.8 s (15.8 s) but scores its
# 1539 hands in 3.15 s (2.89 s): coarser chunks pad more.
HAND_CHUNK = 512


@partial(jax.jit, static_argnames=("geom", "batch_size", "max_points", "order", "real"))
def _point_images(points, normals, mask, rots, samples, bottoms, centers, geom, batch_size,
                  max_points, order, real):  # fmt: skip
    def one(hand):
        pts, nrm, m = _compact(points, normals, mask, hand, geom, real, max_points)
        return _point_channels(pts, nrm, m, hand, geom, real, order)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)


@partial(
    jax.jit,
    static_argnames=("geom", "batch_size", "max_shadow", "order", "shadow_mean", "real"),
)
def _shadow_images(shadow, shadow_mask, rots, samples, bottoms, centers, geom, batch_size,
                   max_shadow, order, shadow_mean, real):  # fmt: skip
    def one(hand):
        sh, _, shm = _compact(shadow, None, shadow_mask, hand, geom, real, max_shadow)
        return _shadow_channels(sh, shm, hand, geom, real, order, shadow_mean)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)


def _chunked(fn, counts: np.ndarray, hands, chunk: int, limit: int) -> Array:
    """fn(hands_of_chunk, size) over the hands sorted by `counts`, largest first, `chunk`
    at a time, each chunk compacted to its own largest count (rounded up by `quarter_octave`,
    at most `limit`); the outputs back in the hands' order. The last chunk, the one of the
    fewest points, holds the rest, padded with copies of its last hand to a quarter-octave
    count of hands (at most 19% more)."""
    g = len(counts)
    order = np.argsort(-np.asarray(counts, np.int64), kind="stable")
    outs = []
    for start in range(0, g, chunk):
        sel = order[start : start + chunk]
        if len(sel) < chunk:
            n = min(quarter_octave(len(sel), step=16, minimum=16), chunk)
            sel = np.concatenate([sel, np.repeat(sel[-1:], n - len(sel))])
        size = min(quarter_octave(counts[sel].max(initial=0)), limit)
        outs.append(fn(tuple(h[sel] for h in hands), size))
    return jnp.concatenate(outs)[:g][np.argsort(order)]


def hand_images(points, normals, mask, shadow, shadow_mask, rots, samples, bottoms, centers,
                geom: ImageGeometry = ImageGeometry(), batch_size: int | None = 32,
                order: str | None = None, shadow_mean: str = "sum",
                chunk: int | None = None) -> UInt8[Array, "g size size 15"]:  # fmt: skip
    """`grasp_images`, each image built from the points inside its hand's volume only: the
    same bits.

    `volume_counts` gives the points (and shadow points) each hand's volume holds (one host
    sync). The point channels and the shadow channels are imaged apart: hands sorted by
    their count go `chunk` at a time (None: HAND_CHUNK, 512) through a compiled
    call whose rows are compacted to the chunk's largest count, rounded up by
    `quarter_octave`. The counts vary about 2x between hands, so a hand with few points no
    longer pays for the fullest one; and since a compiled call depends only on the cloud's
    (or shadow's) padded size and one rounded count, a few programs serve any number of
    hands and views.
    batch_size: hands per lax.map step inside a chunk (memory: about 40 B per point per
    hand); None: the whole chunk in one vmap, the volume counts a chunk at a time too.
    """
    if shadow_mean not in SHADOW_MEANS:
        raise InputError(f"shadow_mean must be one of {SHADOW_MEANS}, got {shadow_mean!r}")
    order = _order(order)
    hands = tuple(jnp.asarray(h) for h in (rots, samples, bottoms, centers))
    g, size = int(hands[0].shape[0]), geom.image_size
    chunk = max(1, int(HAND_CHUNK if chunk is None else chunk))  # fewer hands: one padded chunk
    count_batch = 64 if batch_size is not None else max(min(g, chunk), 1)
    n_pts, n_sh = (np.asarray(c) for c in volume_counts(points, mask, shadow, shadow_mask, *hands,
                                                        batch_size=count_batch))  # fmt: skip
    if g == 0:
        return jnp.zeros((0, size, size, 5 * NUM_PROJECTIONS), jnp.uint8)
    batch = min(chunk, g) if batch_size is None else min(batch_size, chunk, g)
    pts, nrm, msk = jnp.asarray(points), jnp.asarray(normals), jnp.asarray(mask, bool)
    sh, shm = jnp.asarray(shadow), jnp.asarray(shadow_mask, bool)
    real = _geometry_dtype(pts, hands[0])  # one for both halves, as `grasp_image` has

    def point_ch(h, n):
        return _point_images(pts, nrm, msk, *h, geom, batch, n, order, real)

    def shadow_ch(h, n):
        return _shadow_images(sh, shm, *h, geom, batch, n, order, shadow_mean, real)

    return _interleave(_chunked(point_ch, n_pts, hands, chunk, np.shape(points)[0]),
                       _chunked(shadow_ch, n_sh, hands, chunk, np.shape(shadow)[0]))  # fmt: skip


def gpd_shadow(
    points: Float[ArrayLike, "p 3"],
    cameras: Float[ArrayLike, "c 3"],
    seed: int | np.random.Generator | None = 0,
    geom: ImageGeometry = ImageGeometry(),
    deterministic: bool = False,
) -> np.ndarray:
    """Shadow (occluded space) points of a neighbourhood, GPD's HandSet::calculateShadow.

    points (P, 3): the neighbourhood in the cloud frame (m); cameras (C, 3): the positions of
    the cameras that saw it. From each point, floor(L / 3 mm) samples p + t * v along
    v = L * (c - cam) / |c - cam| (c the neighbourhood's mean, L = geom.shadow_length) are
    voxelised at 3 mm (truncation toward zero, as GPD's cast to int); the voxel sets of
    the cameras are intersected; each voxel becomes voxel * 3 mm plus one N(0, 1) * 0.9 mm
    offset on x, y and z alike. GPD draws t with its own LCG and the offsets from an
    unseeded mt19937; here both come from `seed` (a numpy Generator or its seed).
    `deterministic=True` uses t = j / n and no offset, as GPD's test vectors do.
    Returns float64 (M, 3), voxels in lexicographic order (GPD's is its hash-set order).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    cams = np.asarray(cameras, np.float64).reshape(-1, 3)
    if len(pts) == 0 or len(cams) == 0:
        return np.zeros((0, 3))
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    length = geom.shadow_length
    n = int(np.floor(length / SHADOW_VOXEL_SIZE))
    center = pts.sum(axis=0) / len(pts)
    voxels = None
    for cam in cams:
        vec = center - cam
        vec = length * vec / np.linalg.norm(vec)
        if deterministic:
            t = np.broadcast_to(np.arange(n) / n, (len(pts), n))
        else:  # GPD's fastrand() / 32767: integers 0..32767 over 32767
            t = rng.integers(0, 32768, size=(len(pts), n)) / 32767.0
        ray = pts[:, None, :] + t[..., None] * vec
        vox = np.trunc(ray * (1.0 / SHADOW_VOXEL_SIZE)).astype(np.int64).reshape(-1, 3)
        vox = np.unique(vox, axis=0)
        if voxels is None:
            voxels = vox
        else:
            both, seen = np.unique(np.concatenate([voxels, vox]), axis=0, return_counts=True)
            voxels = both[seen == 2]
    out = voxels.astype(np.float64) * SHADOW_VOXEL_SIZE
    if not deterministic:
        out += rng.standard_normal((len(out), 1)) * (SHADOW_VOXEL_SIZE * SHADOW_JITTER)
    return out
