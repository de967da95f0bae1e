"""GPD's 15-channel grasp image (ten Pas et al. 2017), computed as GPD computes it.

One grasp: the neighbourhood points and normals of a sample and the shadow (occluded space)
points, all in the cloud frame, go to the hand frame `p' = R^T (p - s)`, are cropped to the
image volume in front of the hand and mapped to unit coordinates (u0 approach, u1 closing,
u2 hand axis). Each of three projections (rows, cols, depth) = (u0, u1, u2), (u2, u1, u0),
(u2, u0, u1) gives 5 channels: |n'x|, |n'y|, |n'z| (GPD's running update
v <- v + (|n'| - v) / ||v||, not a mean), 1 - the running mean depth of the points, and
max - the mean depth of the shadow points (GPD's running mean, or by default the sum over
the count: `shadow_means` says why); then per group (normals, depth, shadow)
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

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, UInt8

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gpd_pixels import (
    NUM_PROJECTIONS,
    SHADOW_MEANS,
    accumulate,
    pixel_streams,
    resolve_order,
    shadow_means,
    shadow_sums_rows,
)

# Channels per projection: |n'x|, |n'y|, |n'z|, depth, shadow (GPD's Image15ChannelsStrategy).
CHANNELS_PER_PROJECTION = 5

# cv::normalize(NORM_MINMAX) leaves an image of range <= DBL_EPSILON at zero.
_DBL_EPSILON = float(np.finfo(np.float64).eps)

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

DEFAULT_GEOMETRY = ImageGeometry()  # GPD's default image volume


def _dims(geom: ImageGeometry):
    """(depth, width, height) of the image volume, meters."""
    return geom.volume_depth, geom.volume_width, geom.volume_height

def hand_frame(points, rot, sample, real):
    """p' = R^T (p - s) per point, written out so no matmul precision mode can round it."""
    d = points.astype(real) - sample.astype(real)
    r = rot.astype(real)
    return d[:, 0:1] * r[0] + d[:, 1:2] * r[1] + d[:, 2:3] * r[2]

def hand_frame_rows(xyz, rot, sample, real):
    """`hand_frame` of points given as coordinate rows (3, P): the rows (x', y', z')."""
    r, s = rot.astype(real), sample.astype(real)
    d = [xyz[i].astype(real) - s[i] for i in range(3)]
    return tuple(d[0] * r[0, j] + d[1] * r[1, j] + d[2] * r[2, j] for j in range(3))

def _unit_coords(p, mask, bottom, center, geom: ImageGeometry, real):
    """Crop to the image volume (strict inequalities) and map to unit coordinates (P, 3)."""
    u, inside = _unit_rows((p[:, 0], p[:, 1], p[:, 2]), mask, bottom, center, geom, real)
    return jnp.stack(u).T, inside

def _unit_rows(p, mask, bottom, center, geom: ImageGeometry, real):
    """`_unit_coords` of hand-frame rows (x, y, z): the unit rows and `inside`."""
    bottom = jnp.asarray(bottom, real)
    center = jnp.asarray(center, real)
    depth, width, height = (jnp.asarray(v, real) for v in _dims(geom))
    half = width / 2.0
    x, y, z = p
    inside = (
        mask
        & (x > bottom)
        & (x < bottom + depth)
        & (y > center - half)
        & (y < center + half)
        & (z > -height)
        & (z < height)
    )
    u = ((x - bottom) / depth, (y - (center - half)) / width, (z + height) / (2 * height))
    return u, inside

def _dilate_normalise_u8(img: Float[Array, "h w c"], groups, real) -> UInt8[Array, "h w c"]:
    """Per group of channels (`groups`: (start, stop) pairs covering the channels): 3x3 max
    filter, joint min-max to [0, 1] (cv::normalize, CV_32F), x255, round, uint8.

    The filter and the rest run once over all channels (the groups' ranges broadcast to
    their channels): the same bits as image by image, in one pass instead of one per group.
    """
    # All values are >= 0, so zero padding equals OpenCV's ignoring of outside pixels.
    pad = jnp.pad(img, ((1, 1), (1, 1), (0, 0)))
    rows = jnp.maximum(jnp.maximum(pad[:-2], pad[1:-1]), pad[2:])
    dil = jnp.maximum(jnp.maximum(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:])
    top, bot = dil.max(axis=(0, 1)), dil.min(axis=(0, 1))
    hi = jnp.concatenate([jnp.broadcast_to(top[a:b].max(), (b - a,)) for a, b in groups])
    lo = jnp.concatenate([jnp.broadcast_to(bot[a:b].min(), (b - a,)) for a, b in groups])
    rng = hi.astype(real) - lo.astype(real)
    scale = jnp.where(rng > _DBL_EPSILON, 1.0 / rng, 0.0).astype(jnp.float32)
    shift = -(lo.astype(real) * scale.astype(real)).astype(jnp.float32)
    y = dil * scale + shift
    return jnp.clip(jnp.round(y * jnp.float32(255.0)), 0, 255).astype(jnp.uint8)


# Channel groups normalised together: per projection the normals image (3 channels), then
# the depth image, in `point_channels`' order; the shadow images one by one.
_POINT_GROUPS = tuple((4 * i + a, 4 * i + b) for i in range(NUM_PROJECTIONS)
                      for a, b in ((0, 3), (3, 4)))  # fmt: skip
_SHADOW_GROUPS = tuple((i, i + 1) for i in range(NUM_PROJECTIONS))


def geometry_dtype(points, rots):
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
    shadow channel's per-pixel mean depth is computed (see `shadow_means`).
    """
    order = resolve_order(order)
    if shadow_mean not in SHADOW_MEANS:
        raise InputError(f"shadow_mean must be one of {SHADOW_MEANS}, got {shadow_mean!r}")
    points, rot = jnp.asarray(points), jnp.asarray(rot)
    _check_shapes(points, normals, mask, shadow, shadow_mask, rot, sample)
    real = geometry_dtype(points, rot)
    hand = (rot, jnp.asarray(sample), bottom, center)
    return interleave(point_channels(points, normals, mask, hand, geom, real, order),
                       shadow_channels(shadow, shadow_mask, hand, geom, real, order,
                                        shadow_mean))  # fmt: skip

def point_channels(points, normals, mask, hand, geom, real, order):
    """uint8 (size, size, 12): [nx, ny, nz, depth] of each projection, from the points."""
    size = geom.image_size
    dep_p, seg_p = pixel_streams(*cropped_unit(points, mask, *hand, geom, real), size, real)
    n_hand = hand_frame(jnp.asarray(normals), hand[0], jnp.zeros((3,), real), real)
    abs_n = jnp.abs(n_hand).astype(jnp.float32)
    nrm, davg = accumulate(abs_n, dep_p, seg_p, real, order)
    depth = jnp.where(seg_p[2] > 0, (1.0 - davg.astype(real)).astype(jnp.float32), 0.0)
    raw = jnp.concatenate([part for i in range(NUM_PROJECTIONS)
                           for part in (nrm[i], depth[i][:, None])], axis=-1)  # fmt: skip
    return _dilate_normalise_u8(raw.reshape(size, size, -1), _POINT_GROUPS, real)

def shadow_channels(shadow, shadow_mask, hand, geom, real, order, shadow_mean):
    """uint8 (size, size, 3): the shadow channel of each projection."""
    if shadow_mean == "sum":
        return shadow_channels_rows(jnp.asarray(shadow).T, shadow_mask, hand, geom, real)
    size = geom.image_size
    savg, count_s = shadow_means(*cropped_unit(shadow, shadow_mask, *hand, geom, real), size,
                                  real, shadow_mean, order)  # fmt: skip
    return _shade_u8(savg, count_s, size, real)

def shadow_channels_rows(xyz, shadow_mask, hand, geom, real):
    """`shadow_channels` ("sum" mean) of shadow points given as coordinate rows (3, S).

    Row by row the hand frame, the crop and the pixels run over contiguous arrays: on a
    CPU 40% faster than over (S, 3) points (0.136 against 0.221 s for the shadow means of
    512 baseball hands, 6540 shadow points each)."""
    rot, sample, bottom, center = hand
    size = geom.image_size
    p = hand_frame_rows(xyz, rot, jnp.asarray(sample), real)
    u, inside = _unit_rows(p, jnp.asarray(shadow_mask, bool), bottom, center, geom, real)
    savg, count_s = shadow_sums_rows(u, inside, size, real)
    return _shade_u8(savg, count_s, size, real)

def _shade_u8(savg, count_s, size, real):
    hit_s = count_s > 0
    smax = jnp.max(jnp.where(hit_s, savg, -jnp.inf), axis=1, keepdims=True)
    shade = jnp.where(hit_s, smax - savg, 0.0)
    return _dilate_normalise_u8(shade.T.reshape(size, size, NUM_PROJECTIONS), _SHADOW_GROUPS,
                                real)  # fmt: skip

def interleave(point_ch, shadow_ch):
    """(..., 12) point and (..., 3) shadow channels -> GPD's (..., 15): 5 per projection.

    One concatenation of the (..., 3, 4) and (..., 3, 1) views: on a CPU, three times faster
    than concatenating the six channel slices (0.07 against 0.2 s for 4096 images)."""
    lead = point_ch.shape[:-1]
    parts = (point_ch.reshape(*lead, NUM_PROJECTIONS, 4),
             shadow_ch.reshape(*lead, NUM_PROJECTIONS, 1))  # fmt: skip
    return jnp.concatenate(parts, axis=-1).reshape(*lead, 5 * NUM_PROJECTIONS)

def cropped_unit(points, mask, rot, sample, bottom, center, geom, real):
    """Unit coordinates (P, 3) of the points and whether each is valid and in the volume."""
    p = hand_frame(jnp.asarray(points), rot, sample, real)
    return _unit_coords(p, jnp.asarray(mask, bool), bottom, center, geom, real)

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

def compact_to_volume(points, normals, mask, hand, geom, real, size: int):
    """The first `size` rows (in their order) of the points inside one hand's image volume,
    and which slots are real. A point outside the volume adds nothing to the image and the
    order of those inside is kept, so the image of the compacted rows is the same."""
    _, inside = cropped_unit(points, mask, *hand, geom, real)
    idx = jnp.nonzero(inside, size=size, fill_value=0)[0]
    keep = jnp.arange(size) < jnp.sum(inside)
    return points[idx], None if normals is None else normals[idx], keep
