"""A raw depth cloud of a tabletop scene, in any frame: the table plane, up, the objects.

A camera's own cloud (its frame: z along the optical axis, nothing vertical) holds the
table, one or more objects and whatever else the image saw. `segment_scene` finds the
support plane by RANSAC in any orientation (the dominant plane; with `up` given, the
dominant one within MAX_TABLE_TILT_DEG of it), orients its normal toward the sensor (the
origin of a camera-frame cloud: the camera looks down at the table), takes that normal as
up, removes the plane and what lies below it, clusters the rest and keeps the clusters that
rest on the table. Meters, the cloud's own frame throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp.data.segment import (
    MAX_TABLE_TILT_DEG,
    RANSAC_ITERS,
    TABLE_THRESHOLD_M,
    cluster_labels,
    fit_plane_ransac,
)
from jaxgrasp.errors import InputError

# Fewest table points a scene's support plane must have.
MIN_TABLE_POINTS = 500
# Scene objects: clusters linked at 2 cm (a depth camera's points on a surface seen at a
# grazing angle are several mm apart, and self-occlusion splits an object's visible side by
# about that much), at least 64 points (the completion network's smallest input), resting
# on the table (their lowest point within 3 cm of its noise band), rising at least 1 cm
# above that band, at most 0.5 m above the table, and over the table (their centre within
# 10 cm of a table point, measured in the plane; the table behind an object is hidden).
OBJECT_LINK_M = 0.02
MIN_OBJECT_POINTS = 64
REST_GAP_M = 0.03
MIN_OBJECT_RISE_M = 0.01
MAX_OBJECT_HEIGHT_M = 0.5
OVER_TABLE_M = 0.10
# The table's band: at least `threshold`, else NOISE_SIGMAS robust standard deviations of
# the distances of the points within NOISE_WINDOW_M of the plane (a depth sensor's noise
# grows with distance: the band follows the scene's own).
NOISE_SIGMAS = 4.0
NOISE_WINDOW_M = 0.02
# Self-occlusion can cut an object's visible side farther apart than OBJECT_LINK_M (a mug's
# handle beside its body): a cluster under FRAGMENT_SHARE of a neighbour's points whose
# nearest point lies within FRAGMENT_GAP_M of it is taken as a piece of that neighbour.
FRAGMENT_SHARE = 0.3
FRAGMENT_GAP_M = 0.05
# More RANSAC hypotheses than for a view of one object: a scene's plane may hold a smaller
# share of its points.
SCENE_RANSAC_ITERS = 4 * RANSAC_ITERS


@dataclass(frozen=True)
class SceneSegments:
    """plane (4,): a x + b y + c z + d = 0 of the table, unit normal (a, b, c) = up, toward
    the sensor; up (3,); table (N,) bool: the plane's points; labels (N,) int: the object
    each point belongs to (0 = the largest object), -1 for none; objects: the points' indices
    of each object, largest first."""

    plane: np.ndarray
    up: np.ndarray
    table: np.ndarray
    labels: np.ndarray
    objects: list[np.ndarray]


def _oriented(plane: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """The plane with its normal flipped to the side of the point `toward`."""
    return plane if plane[:3] @ toward + plane[3] >= 0 else -plane


def _tilted_plane(pts, rng, threshold, iters, up):
    """The dominant plane within MAX_TABLE_TILT_DEG of `up`: the cloud rotated so that up is
    +z, fit there with the tilt limit, and rotated back."""
    u = up / np.linalg.norm(up)
    helper = np.eye(3)[np.argmin(np.abs(u))]
    x = np.cross(helper, u)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(u, x), u])  # rows: the new axes, z = up
    plane, inliers = fit_plane_ransac(pts @ R.T, rng, threshold, iters, MAX_TABLE_TILT_DEG)
    return np.append(plane[:3] @ R, plane[3]), inliers


def _merge_fragments(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Cluster labels (N,) with each fragment (FRAGMENT_SHARE, FRAGMENT_GAP_M) merged into
    its neighbour, relabelled 0 = the largest."""
    labels = labels.copy()
    sizes = np.bincount(labels[labels >= 0])
    trees = {}
    for small in np.argsort(sizes):  # smallest first; a merged fragment grows its host
        idx = np.flatnonzero(labels == small)
        if len(idx) == 0:
            continue
        best, best_d = None, FRAGMENT_GAP_M
        for big in np.flatnonzero(sizes * FRAGMENT_SHARE > len(idx)):
            if big not in trees:
                trees[big] = cKDTree(points[labels == big])
            d = trees[big].query(points[idx], distance_upper_bound=best_d)[0].min()
            if d < best_d:
                best, best_d = big, d
        if best is not None:
            labels[idx] = best
            sizes[best] += len(idx)
            sizes[small] = 0
            trees.pop(best, None)
    kept = np.unique(labels[labels >= 0])
    order = kept[np.argsort(-np.bincount(labels[labels >= 0])[kept], kind="stable")]
    remap = np.full(labels.max(initial=-1) + 2, -1)
    remap[order + 1] = np.arange(len(order))
    return remap[labels + 1]


def segment_scene(
    points,
    rng: np.random.Generator,
    sensor=(0.0, 0.0, 0.0),
    up=None,
    threshold: float = TABLE_THRESHOLD_M,
    iters: int = SCENE_RANSAC_ITERS,
) -> SceneSegments:
    """The table and the objects on it of a raw scene cloud (N, 3) m in any frame.

    sensor (3,): where the camera was, in the cloud's frame (the origin for a camera-frame
    cloud); the table's normal is turned toward it. up (3,): the up direction, when known
    (`--up`, a camera pose): the plane is then searched within MAX_TABLE_TILT_DEG of it and
    oriented along it. InputError when no plane holds MIN_TABLE_POINTS points or no object
    rests on it.
    """
    pts = np.asarray(points, np.float64)
    if up is None:
        plane, table = fit_plane_ransac(pts, rng, threshold, iters)
        plane = _oriented(plane, np.asarray(sensor, np.float64))
    else:
        plane, table = _tilted_plane(pts, rng, threshold, iters, np.asarray(up, np.float64))
        plane = plane if plane[:3] @ np.asarray(up, np.float64) >= 0 else -plane
    if table.sum() < MIN_TABLE_POINTS:
        raise InputError(f"no table plane: the largest plane holds {int(table.sum())} points "
                         f"(at least {MIN_TABLE_POINTS} needed)")  # fmt: skip
    height = pts @ plane[:3] + plane[3]
    close = np.abs(height[np.abs(height) < NOISE_WINDOW_M])
    band = max(threshold, NOISE_SIGMAS * 1.4826 * float(np.median(close)))  # MAD -> sigma
    table = np.abs(height) <= band
    above = np.flatnonzero((height > band) & (height < MAX_OBJECT_HEIGHT_M))
    labels = np.full(len(pts), -1, np.int64)
    objects = []
    if len(above):
        own = _merge_fragments(pts[above], cluster_labels(pts[above], OBJECT_LINK_M, 1))
        own = np.where(np.bincount(own + 1)[own + 1] >= MIN_OBJECT_POINTS, own, -1)
        flat = pts - height[:, None] * plane[None, :3]  # projected onto the plane
        near = cKDTree(flat[np.flatnonzero(table)][:: max(1, int(table.sum()) // 20000)])
        for k in range(int(own.max(initial=-1)) + 1):
            idx = above[own == k]
            if len(idx) == 0:
                continue
            rests = height[idx].min() < band + REST_GAP_M
            rests &= height[idx].max() > band + MIN_OBJECT_RISE_M
            over = near.query(flat[idx].mean(0), distance_upper_bound=OVER_TABLE_M)[0] < np.inf
            if rests and over:
                labels[idx] = len(objects)
                objects.append(idx)
    if not objects:
        raise InputError("no object on the table: nothing of at least "
                         f"{MIN_OBJECT_POINTS} points rests on the plane found")  # fmt: skip
    return SceneSegments(plane, plane[:3].copy(), table, labels, objects)
