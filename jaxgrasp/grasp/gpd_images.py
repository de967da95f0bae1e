"""GPD's grasp images of many hands at once, and the shadow points they share.

`hand_images` is what detection calls: each hand's image from the points inside its own
image volume only (the same bits as `grasp_images` over the whole cloud), hands chunked by
how many points their volume holds so that a few compiled programs serve any number of
hands and views. `gpd_shadow` is GPD's occluded-space sampling. One image: `gpd_image`.
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, UInt8

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gpd_image import (
    DEFAULT_GEOMETRY,
    ImageGeometry,
    compact_to_volume,
    cropped_unit,
    geometry_dtype,
    grasp_image,
    hand_frame,
    interleave,
    point_channels,
    shadow_channels,
    shadow_channels_rows,
)
from jaxgrasp.grasp.gpd_pixels import NUM_PROJECTIONS, SHADOW_MEANS, resolve_order

# GPD's shadow voxel size, HandSet::calculateShadow (m).
SHADOW_VOXEL_SIZE = 0.003

# Std of the per-voxel jitter as a fraction of the voxel size, HandSet::shadowVoxelsToPoints.
SHADOW_JITTER = 0.3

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
    geom: ImageGeometry = DEFAULT_GEOMETRY,
    batch_size: int = 64,
) -> tuple[Int[Array, " g"], Int[Array, " g"]]:
    """Points and shadow points inside each grasp's image volume, (G,) each: the sizes to
    pass to `grasp_images` as max_points / max_shadow (their maximum, or a bucket above)."""
    points, rots = jnp.asarray(points), jnp.asarray(rots)
    real = geometry_dtype(points, rots)
    shadow, shadow_mask = jnp.asarray(shadow), jnp.asarray(shadow_mask, bool)

    def one(hand):
        return (_volume_count(points, mask, hand, geom, real),
                _volume_count(shadow, shadow_mask, hand, geom, real))  # fmt: skip

    hands = (rots, jnp.asarray(samples), jnp.asarray(bottoms), jnp.asarray(centers))
    return jax.lax.map(one, hands, batch_size=batch_size)


def _volume_count(points, mask, hand, geom: ImageGeometry, real) -> Int[Array, ""]:
    """How many of `points` (under `mask`) lie inside one hand's image volume."""
    return jnp.sum(cropped_unit(points, jnp.asarray(mask, bool), *hand, geom, real)[1],
                   dtype=jnp.int32)  # fmt: skip

@partial(jax.jit, static_argnames=("geom", "batch_size"))
def point_counts(points, mask, rots, samples, bottoms, centers, geom=DEFAULT_GEOMETRY,
                 batch_size: int = 64) -> Int[Array, " g"]:  # fmt: skip
    """Points inside each grasp's image volume (G,): `volume_counts` without the shadow."""
    points, rots = jnp.asarray(points), jnp.asarray(rots)
    real = geometry_dtype(points, rots)

    def one(hand):
        return _volume_count(points, mask, hand, geom, real)

    hands = (rots, jnp.asarray(samples), jnp.asarray(bottoms), jnp.asarray(centers))
    return jax.lax.map(one, hands, batch_size=batch_size)


# Shadow points per spatial block (`shadow_blocks`): each hand's shadow channels read only
# the blocks whose bounding sphere meets its image volume: on the baseball view at 500
# samples 408 of 897 blocks on average (6500 of its 13 700 shadow points, 3900 of them inside
# the volume), on the clamp view at 30 samples at most 554 of 1985. 16 points per block was
# at least as fast as 32, 64 or 128 on the chips can and baseball views (2-core CPU,
# 2026-12-24).
SHADOW_BLOCK = 16

# Cells of the Morton (Z-order) curve the blocks follow: the shadow's voxel size.
_MORTON_BITS = 10


def _morton(cells: np.ndarray) -> np.ndarray:
    """Z-order key of non-negative integer cells (N, 3) below 2^_MORTON_BITS."""
    key = np.zeros(len(cells), np.int64)
    for bit in range(_MORTON_BITS):
        for axis in range(3):
            key |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return key


def shadow_blocks(shadow, shadow_mask, block: int = SHADOW_BLOCK):
    """The valid shadow points in blocks along a Z-order curve, for `hand_images`.

    Returns (blocks (B, block, 3) float32, mask (B, block), centres (B, 3), radii (B,)):
    each block's points lie within its radius of its centre (its bounding box's middle).
    B = ceil(S / block) + 1 for the padded shadow of S rows, so that shapes follow the
    shadow's bucket; the unused blocks and the last one are empty (mask False, radius
    -1: no volume meets them), and the last is what a hand's unused block slots read.
    The order of the points changes, which the "sum" shadow mean does not see.
    """
    sh = np.asarray(shadow, np.float32).reshape(-1, 3)
    valid = np.asarray(shadow_mask, bool).reshape(-1)
    pts = sh[valid]
    nb = -(-len(sh) // block) + 1
    blocks = np.zeros((nb * block, 3), np.float32)
    mask = np.zeros(nb * block, bool)
    if len(pts):
        lo = pts.min(axis=0)
        cells = np.clip(np.floor((pts - lo) / SHADOW_VOXEL_SIZE), 0, 2**_MORTON_BITS - 1)
        pts = pts[np.argsort(_morton(cells.astype(np.int64)), kind="stable")]
        blocks[: len(pts)], mask[: len(pts)] = pts, True
    blocks, mask = blocks.reshape(nb, block, 3), mask.reshape(nb, block)
    big = np.float32(np.finfo(np.float32).max)
    top = np.where(mask[..., None], blocks, -big).max(axis=1)
    bot = np.where(mask[..., None], blocks, big).min(axis=1)
    full = mask.any(axis=1)
    centres = np.where(full[:, None], (top.astype(np.float64) + bot) / 2, 0.0)
    dist = np.linalg.norm(blocks - centres[:, None], axis=-1)
    # 1 um of slack covers the float32 rounding of the hit test's hand frame.
    radii = np.where(full, np.where(mask, dist, 0).max(axis=1) + 1e-6, -1.0)
    return blocks, mask, centres.astype(np.float32), radii.astype(np.float32)


def _block_hits(centres, radii, hand, geom: ImageGeometry, real):
    """Which blocks' bounding spheres meet one hand's image volume (conservative: every
    block holding a point inside the volume is among them)."""
    rot, sample, bottom, center = hand
    c = hand_frame(centres, rot, sample, real)
    depth, width, height = (jnp.asarray(v, real) for v in
                            (geom.volume_depth, geom.volume_width, geom.volume_height))  # fmt: skip
    bottom, center = jnp.asarray(bottom, real), jnp.asarray(center, real)
    lo = jnp.stack([bottom, center - width / 2, -height])
    hi = jnp.stack([bottom + depth, center + width / 2, height])
    gap = jnp.maximum(jnp.maximum(lo - c, c - hi), 0)
    r = radii.astype(real)
    return (jnp.sum(gap * gap, axis=-1) <= r * r) & (r >= 0)


@partial(jax.jit, static_argnames=("geom", "batch_size"))
def block_counts(centres, radii, rots, samples, bottoms, centers, geom=DEFAULT_GEOMETRY,
                 batch_size: int = 64) -> Int[Array, " g"]:  # fmt: skip
    """Shadow blocks (`shadow_blocks`) whose sphere meets each grasp's image volume (G,)."""
    real = geometry_dtype(jnp.asarray(centres), jnp.asarray(rots))

    def one(hand):
        return jnp.sum(_block_hits(centres, radii, hand, geom, real), dtype=jnp.int32)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)


@partial(jax.jit, static_argnames=("geom", "batch_size", "max_blocks", "real"))
def shadow_block_images(block_rows, block_mask, centres, radii, rots, samples, bottoms, centers,
                        geom, batch_size, max_blocks, real):  # fmt: skip
    """The shadow channels ("sum" mean) of each hand from the `max_blocks` blocks its volume
    meets (the empty last block fills the unused slots): the same bits as from every
    shadow point, since points outside the volume add nothing and the sum has no order.
    block_rows (3, B, block): the blocks of `shadow_blocks` as coordinate rows."""
    empty = block_mask.shape[0] - 1

    def one(hand):
        hit = _block_hits(centres, radii, hand, geom, real)
        ids = jnp.nonzero(hit, size=max_blocks, fill_value=empty)[0]
        xyz, shm = block_rows[:, ids].reshape(3, -1), block_mask[ids].reshape(-1)
        return shadow_channels_rows(xyz, shm, hand, geom, real)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)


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
    geom: ImageGeometry = DEFAULT_GEOMETRY,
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
    order = resolve_order(order)
    rots = jnp.asarray(rots)
    points, normals = jnp.asarray(points), jnp.asarray(normals)
    mask, shadow = jnp.asarray(mask, bool), jnp.asarray(shadow)
    shadow_mask = jnp.asarray(shadow_mask, bool)
    real = geometry_dtype(points, rots)
    if batch_size is None:
        batch_size = max(rots.shape[0], 1)

    def one(hand):
        pts, nrm, m, sh, shm = points, normals, mask, shadow, shadow_mask
        if max_points is not None:
            pts, nrm, m = compact_to_volume(pts, nrm, m, hand, geom, real, max_points)
        if max_shadow is not None:
            sh, _, shm = compact_to_volume(sh, None, shm, hand, geom, real, max_shadow)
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
def point_channel_images(points, normals, mask, rots, samples, bottoms, centers, geom, batch_size,
                  max_points, order, real):  # fmt: skip
    def one(hand):
        pts, nrm, m = compact_to_volume(points, normals, mask, hand, geom, real, max_points)
        return point_channels(pts, nrm, m, hand, geom, real, order)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)

@partial(
    jax.jit,
    static_argnames=("geom", "batch_size", "max_shadow", "order", "shadow_mean", "real"),
)
def shadow_channel_images(shadow, shadow_mask, rots, samples, bottoms, centers, geom, batch_size,
                   max_shadow, order, shadow_mean, real):  # fmt: skip
    def one(hand):
        sh, _, shm = compact_to_volume(shadow, None, shadow_mask, hand, geom, real, max_shadow)
        return shadow_channels(sh, shm, hand, geom, real, order, shadow_mean)

    return jax.lax.map(one, (rots, samples, bottoms, centers), batch_size=batch_size)

def volume_chunks(counts: np.ndarray, chunk: int, limit: int, step: int = 64,
                  minimum: int = 256) -> tuple[list[tuple[np.ndarray, int]], np.ndarray]:
    """The hands sorted by `counts`, largest first, `chunk` at a time: [(hand indices, size)]
    with each chunk's largest count rounded up by `quarter_octave` (`step`, `minimum`, at
    most `limit`), and the permutation that puts the chunks' concatenated rows back in the
    hands' order. The last chunk, the one of the fewest points, holds the rest, padded with
    copies of its last hand to a quarter-octave count of hands (at most 19% more)."""
    g = len(counts)
    order = np.argsort(-np.asarray(counts, np.int64), kind="stable")
    plan = []
    for start in range(0, g, chunk):
        sel = order[start : start + chunk]
        if len(sel) < chunk:
            n = min(quarter_octave(len(sel), step=16, minimum=16), chunk)
            sel = np.concatenate([sel, np.repeat(sel[-1:], n - len(sel))])
        plan.append((sel, min(quarter_octave(counts[sel].max(initial=0), step, minimum), limit)))
    return plan, np.argsort(order)


# Compiled calls on a CPU run one at a time when dispatched from one thread, and XLA's own
# threads gain little on the images' small steps: on a 2-core CPU two chunks of 512 hands
# took 0.41-0.44 s one after the other and 0.34-0.35 s from two threads (a chunk alone
# 0.21 s; 0.31 s on one core). So on a CPU the chunks go to up to this many threads.
MAX_CHUNK_WORKERS = 8


def chunk_workers(workers: int | None, like) -> int:
    """Threads for `run_calls`: `workers`, or where None, one per CPU core this process may
    use (at most MAX_CHUNK_WORKERS) when `like` lives on a CPU, else 1 (an accelerator's
    calls are queued asynchronously from one thread anyway)."""
    if workers is not None:
        return max(1, int(workers))
    if {d.platform for d in jnp.asarray(like).devices()} != {"cpu"}:
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks (macOS)
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_CHUNK_WORKERS))


def run_calls(calls, workers: int) -> list:
    """The results of the thunks `calls`, in order: called one after the other (workers 1),
    or on `workers` threads, each call run to completion (`block_until_ready`) on its
    thread so that the compiled calls run side by side. Same results either way."""
    if workers <= 1 or len(calls) <= 1:
        return [call() for call in calls]
    with ThreadPoolExecutor(min(workers, len(calls)), thread_name_prefix="jaxgrasp-images") as pool:
        futures = [pool.submit(lambda call=call: jax.block_until_ready(call())) for call in calls]
        return [f.result() for f in futures]


def by_volume_chunks(fn, counts: np.ndarray, hands, chunk: int, limit: int, step: int = 64,
                     minimum: int = 256) -> Array:
    """fn(hands_of_chunk, size) over the chunks of `volume_chunks`, one after the other, the
    outputs back in the hands' order (one half of `hand_images`, for timing it alone)."""
    plan, back = volume_chunks(counts, chunk, limit, step, minimum)
    return jnp.concatenate([fn(tuple(h[sel] for h in hands), size) for sel, size in plan])[back]

def hand_images(points, normals, mask, shadow, shadow_mask, rots, samples, bottoms, centers,
                geom: ImageGeometry = DEFAULT_GEOMETRY, batch_size: int | None = 32,
                order: str | None = None, shadow_mean: str = "sum",
                chunk: int | None = None,
                workers: int | None = None) -> UInt8[Array, "g size size 15"]:  # fmt: skip
    """`grasp_images`, each image built from the points inside its hand's volume only: the
    same bits.

    The point channels and the shadow channels are imaged apart, hands sorted by how much
    of the cloud (of the shadow) their volume holds, `chunk` at a time (None: HAND_CHUNK,
    512), each chunk a compiled call sized by its largest count, rounded up by
    `quarter_octave`: a hand with few points no longer pays for the fullest one, and since
    a compiled call depends only on the cloud's (the shadow's) padded size and one rounded
    count, a few programs serve any number of hands and views.
    Points: `point_counts` gives each volume's count (one host sync), and each hand's rows
    are compacted in their order to those inside its volume. Shadow, "sum" mean: the shadow
    goes into spatial blocks once (`shadow_blocks`) and each hand reads only the blocks its
    volume meets (`block_counts`, `shadow_block_images`), since the sum needs no order; a
    view's shadow has tens of thousands of points and a hand's volume holds a few percent
    of them. "running" mean: compacted in order, like the points (`volume_counts`).
    On a CPU the chunks of both halves run side by side on the cores (`run_calls`), and one
    compiled call puts the halves back in the hands' order and interleaves them
    (`_assemble`).
    batch_size: hands per lax.map step inside a chunk (memory: about 40 B per point per
    hand); None: the whole chunk in one vmap, the counts a chunk at a time too.
    workers: threads the chunks' calls run on (`run_calls`); None: one per core on a CPU
    (`chunk_workers`), else 1. The same images whatever the number.
    """
    if shadow_mean not in SHADOW_MEANS:
        raise InputError(f"shadow_mean must be one of {SHADOW_MEANS}, got {shadow_mean!r}")
    order = resolve_order(order)
    hands = tuple(jnp.asarray(h) for h in (rots, samples, bottoms, centers))
    g, size = int(hands[0].shape[0]), geom.image_size
    chunk = max(1, int(HAND_CHUNK if chunk is None else chunk))  # fewer hands: one padded chunk
    count_batch = 64 if batch_size is not None else max(min(g, chunk), 1)
    pts, nrm, msk = jnp.asarray(points), jnp.asarray(normals), jnp.asarray(mask, bool)
    real = geometry_dtype(pts, hands[0])  # one for both halves, as `grasp_image` has
    if shadow_mean == "sum":
        blocks = shadow_blocks(shadow, shadow_mask, SHADOW_BLOCK)
        blocks = tuple(jnp.asarray(b) for b in (np.moveaxis(blocks[0], 2, 0), *blocks[1:]))
        n_sh = block_counts(*blocks[2:], *hands, geom, batch_size=count_batch)
        n_pts = point_counts(pts, msk, *hands, geom, batch_size=count_batch)
    else:
        n_pts, n_sh = volume_counts(pts, msk, shadow, shadow_mask, *hands, geom,
                                    batch_size=count_batch)  # fmt: skip
    n_pts, n_sh = np.asarray(n_pts), np.asarray(n_sh)
    if g == 0:
        return jnp.zeros((0, size, size, 5 * NUM_PROJECTIONS), jnp.uint8)
    batch = min(chunk, g) if batch_size is None else min(batch_size, chunk, g)

    def point_ch(h, n):
        return point_channel_images(pts, nrm, msk, *h, geom, batch, n, order, real)

    point_plan = volume_chunks(n_pts, chunk, np.shape(points)[0])
    if shadow_mean == "sum":
        def shadow_ch(h, n):
            return shadow_block_images(*blocks, *h, geom, batch, n, real)

        shadow_plan = volume_chunks(n_sh, chunk, max(blocks[1].shape[0] - 1, 1), step=4,
                                    minimum=4)  # fmt: skip
    else:
        sh, shm = jnp.asarray(shadow), jnp.asarray(shadow_mask, bool)

        def shadow_ch(h, n):
            return shadow_channel_images(sh, shm, *h, geom, batch, n, order, shadow_mean, real)

        shadow_plan = volume_chunks(n_sh, chunk, np.shape(shadow)[0])
    plans = (point_plan, shadow_plan)
    queue = []  # (half, call): both halves' chunks, the fullest first, alternating
    for steps in itertools.zip_longest(*(plan for plan, _ in plans)):
        for half, (fn, step) in enumerate(zip((point_ch, shadow_ch), steps, strict=True)):
            if step is not None:
                sel, n = step
                queue.append((half, partial(fn, tuple(h[sel] for h in hands), n)))
    outs = run_calls([call for _, call in queue], chunk_workers(workers, pts))
    halves = tuple(tuple(o for o, (k, _) in zip(outs, queue, strict=True) if k == half)
                   for half in (0, 1))  # fmt: skip
    return _assemble(*halves, *(jnp.asarray(back) for _, back in plans))


@jax.jit
def _assemble(point_outs, shadow_outs, point_back, shadow_back):
    """The chunks' point and shadow channels back in the hands' order and interleaved, in
    one compiled call: XLA writes the images once (on a 2-core CPU 0.06 s for 4096 hands,
    where concatenating, reordering and interleaving one after the other took 0.6 s)."""
    return interleave(jnp.concatenate(point_outs)[point_back],
                      jnp.concatenate(shadow_outs)[shadow_back])  # fmt: skip


def _unique_rows(v: np.ndarray, counts: bool = False):
    """np.unique(v, axis=0) of integer rows (N, 3), the same rows in the same (lexicographic)
    order, through one int64 key per row: several times faster than a structured sort."""
    if len(v) == 0:
        return (v, np.zeros(0, np.int64)) if counts else v
    lo = v.min(axis=0)
    span = v.max(axis=0) - lo + 1
    if np.prod(span.astype(float)) >= 2.0**62:  # too wide to pack: numpy's own
        return np.unique(v, axis=0, return_counts=counts)
    d = v - lo
    key = (d[:, 0] * span[1] + d[:, 1]) * span[2] + d[:, 2]
    out = np.unique(key, return_counts=counts)
    key, n = out if counts else (out, None)
    rows = np.stack([key // (span[1] * span[2]), key // span[2] % span[1], key % span[2]], 1)
    return (rows + lo, n) if counts else rows + lo


def gpd_shadow(
    points: Float[ArrayLike, "p 3"],
    cameras: Float[ArrayLike, "c 3"],
    seed: int | np.random.Generator | None = 0,
    geom: ImageGeometry = DEFAULT_GEOMETRY,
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
        vox = _unique_rows(vox)
        if voxels is None:
            voxels = vox
        else:
            both, seen = _unique_rows(np.concatenate([voxels, vox]), counts=True)
            voxels = both[seen == 2]
    out = voxels.astype(np.float64) * SHADOW_VOXEL_SIZE
    if not deterministic:
        out += rng.standard_normal((len(out), 1)) * (SHADOW_VOXEL_SIZE * SHADOW_JITTER)
    return out
