"""The scene: an object resting on the table and the wrist camera looking at it.

World frame: z up, table top at z = 0 (meters). `T_world_obj` (4,4) maps the mesh's own
coordinates to the world; `T_world_cam` (4,4) is an OpenCV camera pose (see camera.py).

Stable resting poses are computed here with the quasi-static model that
trimesh.poses.compute_stable_poses also uses (that function needs networkx, which is not a
dependency): every convex-hull triangle gets the solid angle it subtends at the centre of
mass; a triangle whose supporting plane does not hold the centre of mass above it topples
across the edge the centre of mass lies beyond; a pose's probability is the total solid angle
of the triangles that end on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from jaxgrasp.data.camera import look_at
from jaxgrasp.errors import InputError

# The table top in the world frame, as a support plane (a, b, c, d): a x + b y + c z + d = 0
# with (a, b, c) pointing up, toward the objects on it.
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)
# Hull triangles whose normals differ by less than this are one resting pose (a box face is
# two triangles; a finely tessellated round side gives many near-identical ones).
POSE_MERGE_DEG = 3.0
# The centre of mass may sit this far outside a support triangle and still count as stable.
STABLE_TOL_M = 1e-6
# Stable poses kept per mesh in the cache (sorted by probability).
MAX_CACHED_POSES = 64
_POSE_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}
_POSE_CACHE_SIZE = 256


@dataclass(frozen=True)
class PlacementConfig:
    """Where and how an object is put on the table (meters)."""

    xy_center: tuple[float, float] = (0.0, 0.0)  # table point the object is placed around
    xy_range: float = 0.1  # uniform offset in [-xy_range, xy_range] along x and y
    stable_poses: bool = True  # False: keep the mesh's own upright frame, only yaw + shift
    n_poses: int = 8  # most likely stable poses sampled from

    def __post_init__(self):
        if self.xy_range < 0 or self.n_poses < 1:
            raise InputError(f"placement: need xy_range >= 0 and n_poses >= 1, got {self}")


@dataclass(frozen=True)
class ViewConfig:
    """Random wrist-camera viewpoints around the object (meters, degrees).

    The camera sits at `distance` from the target, `elevation` above the horizontal plane
    through it, at `azimuth` about world z, looks at the target and is rolled by `roll`
    about its optical axis. The target is the object's bounding-box centre plus a uniform
    offset in [-target_jitter, target_jitter] per axis.
    """

    distance: tuple[float, float] = (0.35, 0.7)
    elevation_deg: tuple[float, float] = (15.0, 45.0)
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    roll_deg: tuple[float, float] = (0.0, 0.0)
    target_jitter: float = 0.02

    def __post_init__(self):
        for name in ("distance", "elevation_deg", "azimuth_deg", "roll_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise InputError(f"view: {name} range ({lo}, {hi}) has min > max")
        if self.distance[0] <= 0:
            raise InputError(f"view: distance must be positive, got {self.distance}")
        if not (-90.0 < self.elevation_deg[0] and self.elevation_deg[1] < 90.0):
            raise InputError(f"view: elevation must lie in (-90, 90), got {self.elevation_deg}")
        if self.target_jitter < 0:
            raise InputError(f"view: target_jitter must be >= 0, got {self.target_jitter}")


# Columns of the `view_params` array returned by sample_camera.
VIEW_PARAM_NAMES = (
    "distance_m",
    "elevation_deg",
    "azimuth_deg",
    "roll_deg",
    "target_x",
    "target_y",
    "target_z",
)


def mesh_key(mesh: trimesh.Trimesh) -> str:
    """A cache key for a mesh's content: trimesh's hash of its vertex and face arrays.

    trimesh keeps that hash on its tracked arrays until they change, so this is ~free after
    the first call (a sha1 of the arrays would cost ~1 ms per call for a YCB mesh).
    """
    return f"{hash(mesh):x}-{len(mesh.vertices)}-{len(mesh.faces)}"


def _rotation_to_down(normal: np.ndarray) -> np.ndarray:
    """(3,3) rotation taking the unit vector `normal` to (0, 0, -1)."""
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(normal, down)
    s, c = np.linalg.norm(axis), float(np.dot(normal, down))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return trimesh.transformations.rotation_matrix(np.arctan2(s, c), axis / s)[:3, :3]


def _rest_transform(mesh: trimesh.Trimesh, R: np.ndarray) -> np.ndarray:
    """(4,4): rotate by R, then shift so min z = 0 and the xy bounding-box centre is at 0."""
    v = mesh.vertices @ R.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    return T


def _neighbour_across_edges(faces: np.ndarray) -> np.ndarray:
    """(F,3) index of the face across edge k (the edge opposite vertex k) of each face."""
    edges = np.sort(faces[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2), axis=1)
    _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    if np.any(counts != 2):
        raise ValueError("convex hull is not a closed 2-manifold")
    order = np.argsort(inv.ravel(), kind="stable")
    pairs = (order // 3).reshape(-1, 2)[inv.ravel()]
    own = np.arange(len(faces)).repeat(3)
    return np.where(pairs[:, 0] == own, pairs[:, 1], pairs[:, 0]).reshape(-1, 3)


def _solid_angles(tri: np.ndarray) -> np.ndarray:
    """(F,) solid angle of each triangle (F,3,3) seen from the origin (Van Oosterom-Strackee)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return 2.0 * np.arctan2(num, den)


def _compute_stable_poses(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """All stable resting poses (P,4,4) and probabilities (P,), most likely first."""
    hull = mesh.convex_hull
    com = mesh.center_mass if mesh.is_volume else hull.center_mass
    tri = hull.vertices[hull.faces] - com  # (F,3,3), centre of mass at the origin
    n = hull.face_normals
    # Centre of mass projected on each face's plane, and its signed distance to each edge
    # line (positive on the inner side; edge k runs from vertex k+1 to vertex k+2).
    p = np.einsum("ij,ij->i", tri[:, 0], n)[:, None] * n
    a, b = tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]
    inward = np.cross(n[:, None, :], b - a)
    inward /= np.maximum(np.linalg.norm(inward, axis=2, keepdims=True), 1e-300)
    s = np.einsum("fkj,fkj->fk", p[:, None, :] - a, inward)
    stable = s.min(axis=1) >= -STABLE_TOL_M
    nxt = np.where(
        stable,
        np.arange(len(tri)),
        _neighbour_across_edges(hull.faces)[np.arange(len(tri)), s.argmin(axis=1)],
    )
    for _ in range(int(np.ceil(np.log2(len(tri) + 1))) + 1):  # pointer jumping to the end
        nxt = nxt[nxt]
    mass = np.bincount(nxt, weights=_solid_angles(tri), minlength=len(tri))
    roots = np.flatnonzero(stable & (mass > 0))
    if len(roots) == 0:
        raise ValueError("no stable face found")
    # Merge roots with near-identical normals into one pose; the heaviest root speaks for it.
    close = (n[roots] @ n[roots].T) > np.cos(np.deg2rad(POSE_MERGE_DEG))
    _, group = connected_components(coo_matrix(close), directed=False)
    prob = np.bincount(group, weights=mass[roots])
    order = np.lexsort((-mass[roots], group))
    first = order[np.r_[True, group[order][1:] != group[order][:-1]]]
    rank = np.argsort(-prob, kind="stable")[:MAX_CACHED_POSES]
    reps = roots[first[rank]]
    T = np.stack([_rest_transform(mesh, _rotation_to_down(n[r])) for r in reps])
    return T, prob[rank] / prob.sum()


def stable_resting_poses(mesh: trimesh.Trimesh, n_max: int = 8):
    """The `n_max` most likely resting poses of `mesh` on a horizontal table.

    Returns transforms (P,4,4) float64, each rotating the mesh onto a stable face and
    shifting it so min z = 0 with its xy bounding-box centre at the origin, and their
    probabilities (P,) float64 (renormalised to sum to 1), P <= n_max. Cached per mesh
    content; a mesh whose hull fails gets its own upright frame (identity rotation) alone.
    """
    key = mesh_key(mesh)
    if key not in _POSE_CACHE:
        try:
            result = _compute_stable_poses(mesh)
        except (ValueError, IndexError, np.linalg.LinAlgError):
            result = (_rest_transform(mesh, np.eye(3))[None], np.ones(1))
        if len(_POSE_CACHE) >= _POSE_CACHE_SIZE:
            _POSE_CACHE.pop(next(iter(_POSE_CACHE)))
        _POSE_CACHE[key] = result
    T, prob = _POSE_CACHE[key]
    return T[:n_max].copy(), prob[:n_max] / prob[:n_max].sum()


def place_on_table(mesh: trimesh.Trimesh, rng: np.random.Generator, cfg=PlacementConfig()):
    """T_world_obj (4,4) float64: a random resting pose, yaw and position on the table.

    Draws, in order: the pose (by its probability), a yaw in [0, 2 pi), the xy offset. The
    posed mesh's lowest vertex lies exactly at z = 0.
    """
    if cfg.stable_poses:
        poses, prob = stable_resting_poses(mesh, cfg.n_poses)
        T0 = poses[rng.choice(len(prob), p=prob)]
    else:
        T0 = _rest_transform(mesh, np.eye(3))
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    xy = np.asarray(cfg.xy_center, dtype=np.float64) + rng.uniform(-1, 1, 2) * cfg.xy_range
    T = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]) @ T0
    T[:2, 3] += xy
    T[2, 3] -= (mesh.vertices @ T[2, :3]).min() + T[2, 3]
    return T


def sample_camera(rng: np.random.Generator, target, cfg: ViewConfig = ViewConfig()):
    """A random camera pose looking at `target` (3,) world meters.

    Returns T_world_cam (4,4) float64 (OpenCV) and view_params (7,) float32 with columns
    VIEW_PARAM_NAMES: distance (m, eye to the jittered target), elevation (deg), azimuth
    (deg), roll (deg), then the jittered look-at target x, y, z (world m). Draws, in order:
    distance, elevation, azimuth, roll (uniform in their ranges), the target offset (3,).
    """
    dist = rng.uniform(*cfg.distance)
    elev = rng.uniform(*cfg.elevation_deg)
    azim = rng.uniform(*cfg.azimuth_deg)
    roll = rng.uniform(*cfg.roll_deg)
    aim = np.asarray(target, dtype=np.float64) + rng.uniform(-1, 1, 3) * cfg.target_jitter
    el, az = np.deg2rad(elev), np.deg2rad(azim)
    eye = aim + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    T = look_at(eye, aim)
    T[:3, :3] = (
        T[:3, :3] @ trimesh.transformations.rotation_matrix(np.deg2rad(roll), [0, 0, 1])[:3, :3]
    )
    params = np.array([dist, elev, azim, roll, *aim], dtype=np.float32)
    return T, params
