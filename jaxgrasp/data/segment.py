"""Segmenting the object from a single-view cloud: RANSAC table plane, Euclidean clusters.

Points are (N,3) meters in the world frame (z up) unless stated otherwise. Everything is
vectorised numpy: RANSAC scores all hypotheses with one matrix product.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from jaxgrasp.errors import InputError

# Table inlier band (m): a few sigma of D4xx noise at half a metre (see camera.py) above the
# fitted plane; remove_table widens it per point where the noise is larger.
TABLE_THRESHOLD_M = 0.005
RANSAC_ITERS = 200
# Hypotheses are scored on at most this many points (a 640x480 view has ~300 k).
RANSAC_SCORE_POINTS = 4096
# The table is known to be roughly horizontal (the arm's base frame); planes tilted more are
# not the table (e.g. a box side).
MAX_TABLE_TILT_DEG = 20.0
MIN_TABLE_INLIERS = 200
# Euclidean clustering: 1 cm link radius (pixel spacing is ~1-2 mm at 0.35-0.7 m, ~5x more
# on surfaces seen at grazing angles). Self-occlusion splits the visible side of many objects
# (a mug handle in front of the body, a standing drill's head and base), so clusters of at
# least 20 points within 15 cm (the size of a large YCB object) of the main one are kept;
# what is dropped are specks of noise and table fringe.
CLUSTER_RADIUS_M = 0.01
CLUSTER_MIN_POINTS = 20
CLUSTER_MERGE_GAP_M = 0.15


@dataclass(frozen=True)
class SegmentConfig:
    """Table removal and clustering settings used by views.make_partial_view."""

    table_threshold: float = TABLE_THRESHOLD_M
    noise_sigmas: float = 3.5  # per-point band: max(table_threshold, k sigma(z) + depth unit)
    ransac_iters: int = RANSAC_ITERS
    max_tilt_deg: float = MAX_TABLE_TILT_DEG
    min_table_inliers: int = MIN_TABLE_INLIERS
    cluster_radius: float = CLUSTER_RADIUS_M
    cluster_min_points: int = CLUSTER_MIN_POINTS
    merge_gap: float | None = CLUSTER_MERGE_GAP_M
    # Region of interest: the object's projected box grown by this share of its size on each
    # side (at least roi_min_margin_px) is all that is processed; the table ring it keeps is
    # ample for RANSAC and spares work on the ~300k pixels of empty table. None = whole image.
    roi_margin: float | None = 0.5
    roi_min_margin_px: int = 40


def _plane_hypotheses(pts: np.ndarray, rng: np.random.Generator, iters: int):
    """Planes (iters,4) [n, d] through random point triples, n.z >= 0; valid (iters,) bool."""
    tri = pts[rng.integers(0, len(pts), size=(iters, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    valid = norm > 1e-12
    n = n / np.where(valid, norm, 1.0)[:, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", n, tri[:, 0])
    return np.concatenate([n, d[:, None]], axis=1), valid


def _refit(points: np.ndarray) -> np.ndarray:
    """Least-squares plane [n, d] (4,) with n.z >= 0 through points (K,3), K >= 3."""
    c = points.mean(axis=0)
    x = points - c
    n = np.linalg.eigh(x.T @ x)[1][:, 0]  # normal = least-variance direction
    n = -n if n[2] < 0 else n
    return np.append(n, -n @ c)


def fit_plane_ransac(
    points,
    rng: np.random.Generator,
    threshold: float = TABLE_THRESHOLD_M,
    iters: int = RANSAC_ITERS,
    max_tilt_deg: float | None = None,
    score_points: int = RANSAC_SCORE_POINTS,
):
    """The dominant plane of `points` (N,3): plane (4,) [n, d] with n.z > 0, |n| = 1.

    All `iters` hypotheses are drawn at once and scored by inlier count (|n.p + d| <
    threshold) on a random subset of `score_points` points; the best is refit by least
    squares on all its inliers. `max_tilt_deg` (optional) rejects hypotheses whose normal is
    further than that from +z. Returns (plane, inlier_mask (N,) bool) of the refit plane.
    Raises InputError for fewer than 3 points or when no hypothesis is valid.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise InputError(f"fit_plane_ransac: need (N>=3, 3) points, got {pts.shape}")
    sub = pts if len(pts) <= score_points else pts[rng.integers(0, len(pts), score_points)]
    planes, valid = _plane_hypotheses(sub, rng, iters)
    if max_tilt_deg is not None:
        valid &= planes[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))
    if not valid.any():
        raise InputError("fit_plane_ransac: no valid plane hypothesis")
    # Scoring in float32 is exact enough for a millimetre band and halves the cost.
    resid = sub.astype(np.float32) @ planes[:, :3].T.astype(np.float32)
    resid += planes[:, 3].astype(np.float32)
    score = np.where(valid, (np.abs(resid) < threshold).sum(axis=0), -1)
    best = planes[np.argmax(score)]
    inliers = np.abs(pts @ best[:3] + best[3]) < threshold
    if inliers.sum() >= 3:
        best = _refit(pts[inliers])
        inliers = np.abs(pts @ best[:3] + best[3]) < threshold
    return best, inliers


def remove_table(
    points_world,
    rng: np.random.Generator,
    threshold=TABLE_THRESHOLD_M,
    iters: int = RANSAC_ITERS,
    max_tilt_deg: float = MAX_TABLE_TILT_DEG,
    min_inliers: int = MIN_TABLE_INLIERS,
) -> np.ndarray:
    """Mask (N,) bool of the points of `points_world` (N,3) that are not the table.

    threshold: scalar or per-point (N,) band (m). The plane is fit by RANSAC (median band)
    on a random subset of RANSAC_SCORE_POINTS points; a point is kept when it lies more
    than its own band above that plane, so points below the table (noise) go too. Raises
    InputError when the best roughly horizontal plane has fewer than `min_inliers` points.
    """
    pts = np.asarray(points_world)
    pts = pts if pts.dtype in (np.float32, np.float64) else pts.astype(np.float64)
    thr = np.broadcast_to(np.asarray(threshold, dtype=pts.dtype), pts.shape[:1])
    if len(pts) < 3:
        raise InputError(f"remove_table: {len(pts)} point(s), no table plane")
    # Fit on a random subset (a refit on its ~thousands of inliers pins the plane to well
    # under a millimetre), then one pass over all points.
    sub = rng.integers(0, len(pts), min(len(pts), RANSAC_SCORE_POINTS))
    plane, _ = fit_plane_ransac(
        pts[sub].astype(np.float64), rng, float(np.median(thr[sub])), iters, max_tilt_deg
    )
    height = pts @ plane[:3].astype(pts.dtype) + pts.dtype.type(plane[3])
    if np.count_nonzero(np.abs(height) < thr) < min_inliers:
        raise InputError(f"remove_table: no table plane with {min_inliers} points")
    return height > thr


def _voxel_centroids(pts: np.ndarray, size: float):
    """Centroids (V,3) of the occupied cubes of edge `size`, and each point's cube (N,)."""
    ijk = np.floor(pts / size).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    _, inv = np.unique((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2], return_inverse=True)
    count = np.bincount(inv).astype(np.float64)
    cent = np.stack([np.bincount(inv, weights=pts[:, k]) for k in range(3)], 1) / count[:, None]
    return cent, inv


def _voxel_components(pts: np.ndarray, radius: float):
    """Cube centroids (V, 3) of edge radius / 2, each point's cube (N,), and each cube's
    connected component (V,) when centroids closer than `radius` are linked."""
    cent, vox = _voxel_centroids(pts, radius / 2)
    nv = len(cent)
    pairs = cKDTree(cent).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), bool), (pairs[:, 0], pairs[:, 1])), shape=(nv, nv))
    _, vlab = connected_components(graph, directed=False)
    return cent, vox, vlab


def cluster_labels(points, radius: float = CLUSTER_RADIUS_M, min_points: int = 1) -> np.ndarray:
    """Euclidean clusters of `points` (N, 3) m at voxel resolution (as `largest_cluster`):
    labels (N,) int, 0 for the largest cluster, 1 for the next, ...; -1 for points of
    clusters under `min_points` points."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    _, vox, vlab = _voxel_components(pts, radius)
    labels = vlab[vox]
    sizes = np.bincount(labels)
    order = np.argsort(-sizes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = rank[labels]
    return np.where(sizes[labels] >= min_points, out, -1)


def largest_cluster(
    points,
    radius: float = CLUSTER_RADIUS_M,
    min_points: int = CLUSTER_MIN_POINTS,
    merge_gap: float | None = None,
) -> np.ndarray:
    """Mask (N,) bool of the largest Euclidean cluster of `points` (N,3).

    Clustering runs at voxel resolution, so that a close-up view (~30 k points at ~1 mm
    spacing) stays fast: points are binned in cubes of edge radius / 2, cube centroids
    closer than `radius` are linked (cKDTree.query_pairs), clusters are the connected
    components. The largest cluster (by points) is kept: after table removal the object
    the camera looks at is the biggest one. With `merge_gap`, clusters of at least
    `min_points` points whose centroids come within `merge_gap` of it are kept too. A
    largest cluster under `min_points` points gives an all-False mask.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    cent, vox, vlab = _voxel_components(pts, radius)
    labels = vlab[vox]
    sizes = np.bincount(labels)
    main = int(np.argmax(sizes))
    if sizes[main] < min_points:
        return np.zeros(len(pts), dtype=bool)
    keep_v = vlab == main
    if merge_gap is not None:
        cand = np.flatnonzero((sizes[vlab] >= min_points) & ~keep_v)
        if len(cand):
            dist, _ = cKDTree(cent[keep_v]).query(cent[cand], distance_upper_bound=merge_gap)
            near = np.zeros(len(sizes), dtype=bool)
            near[vlab[cand[np.isfinite(dist)]]] = True
            keep_v |= near[vlab]
    return keep_v[vox]
