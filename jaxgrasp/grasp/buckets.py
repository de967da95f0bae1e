"""Padded sizes for the grasp stage: clouds, scored candidates and shadow points are padded
(and masked) to a few bucket sizes, so that clouds and candidate sets of nearby sizes share
compiled programs instead of compiling one each.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxgrasp.grasp.gpd_images import quarter_octave

MIN_BUCKET = 16  # smallest padded count of scored candidates / shadow points
BUCKET_STEP = 1024  # above this, padded counts are multiples of it


def bucket(n: int) -> int:
    """The padded size for n items: the next power of two, at least MIN_BUCKET, and above
    BUCKET_STEP the next multiple of it (few compiled sizes, at most a 2x excess)."""
    if n > BUCKET_STEP:
        return BUCKET_STEP * -(-n // BUCKET_STEP)
    return max(MIN_BUCKET, 1 << max(n - 1, 0).bit_length())


def candidate_bucket(n: int) -> int:
    """The padded count of scored candidates. On a CPU, where each padded candidate costs
    its full scoring time (a GPD image: ~1 ms), the quarter-octave size (at most 19% excess,
    a few compiled sizes per octave); elsewhere `bucket(n)`, which compiles fewer sizes,
    since a GPU's run time per candidate is small next to its compile time."""
    if jax.default_backend() == "cpu":
        return quarter_octave(n, step=MIN_BUCKET, minimum=MIN_BUCKET)
    return bucket(n)


def pad_indices(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """idx (K,) padded (repeating its first entry) to `candidate_bucket(K)`, and which slots
    are real (K' ,) bool."""
    size = candidate_bucket(len(idx))
    out = np.full(size, idx[0], np.int32)
    out[: len(idx)] = idx
    return out, np.arange(size) < len(idx)


def pad_cloud(pts, std, samples, xp=np):
    """The cloud (N, 3) padded to `bucket(N)` points (copies of its first point, masked
    out), with its std (N,) and MC samples (T, N, 3) when given: (pts, std, samples, mask).
    xp: the array module (numpy; jax.numpy inside jit)."""
    n = pts.shape[0]
    size = bucket(n)
    mask = np.arange(size) < n
    if size == n:
        return pts, std, samples, mask
    first = np.zeros(1, np.int32)
    pad = lambda a, axis: xp.concatenate(
        [a, xp.repeat(xp.take(a, first, axis=axis), size - n, axis=axis)], axis=axis)  # fmt: skip
    pts = pad(xp.asarray(pts, np.float32), 0)
    std = None if std is None else pad(std, 0)
    samples = None if samples is None else pad(xp.asarray(samples), 1)
    return pts, std, samples, mask
