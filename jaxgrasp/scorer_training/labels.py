"""Ground-truth grasp labels against the full object mesh: GPD's rule and PointNetGPD's rule.

Grasp candidates are found on a partial (or complete) cloud; their labels come from the object's
whole mesh, posed in the same frame. Both rules start from one ray cast per finger: the open
hand (inner finger faces at y = -+gap/2 about the TCP, in docs/contracts.md's grasp frame) closes
its fingers along the closing direction y, and every finger casts a grid of rays over its pad
(x in [-pad/2, pad/2] along the approach, z in [-hand_height, hand_height], the hand's height
band) toward the other finger. The first triangle each ray meets within the gap is where the
finger touches the object; its outward face normal is the contact normal. A ray whose first
triangle faces away (the ray started inside the mesh) means the finger is in collision with
the object's unseen part: such a grasp is negative under both rules.

GPD (ten Pas, Gualtieri, Saenko, Platt, "Grasp Pose Detection in Point Clouds", IJRR 2017)
labels a candidate positive when it is a frictional antipodal grasp on the full model. Its
code (atenpas/gpd `Antipodal::evaluateGrasp`, parameters `friction_coeff = 20` (degrees, the
friction cone's half-angle, i.e. mu = tan 20 deg = 0.364) and `min_viable = 6` of
cfg/eigen_params.cfg, `extremal_thresh = 0.003` m of `HandSet::labelHypothesis`) makes that
concrete: among the points the fingers meet, those within 3 mm of the first contact of the
left (right) finger whose outward normal lies within 20 degrees of -y (+y) are viable, and the
grasp is antipodal when at least 6 viable points of each side lie in the overlap of both sides'
(x, z) extents. Here the points are the ray hits; the rays are at most 3 mm apart (GPD's
voxel size; 2.9 x 2.4 mm on the 2F-85's 37.5 x 22 mm pad), so "6 points" means about the
same contact area as in GPD's voxelised clouds.

PointNetGPD (Liang et al., ICRA 2019; lianghongzhuo/PointNetGPD, dex-net/apps/
generate-dataset-canny.py with dex-net's test/config.yaml and grasping/quality.py) closes two
point contacts along the grasp axis (the line through the TCP: the middle ray of each grid),
tests force closure at the friction coefficients MU_LIST with Nguyen's two-contact test (both
normals within atan(mu) of the line joining the contacts), keeps the smallest mu at which the
grasp is force closure (`level`), computes the Ferrari-Canny L1 quality restricted to forces
at that mu (8 cone edges, no soft fingers, `ferrari_canny_L1_force_only`) and scores
s = level + 0.01 * canny. The 3 classes of main_1v_mc.py: s >= 1.2 bad (0), else s <= 0.5
good (2), else middle (1); with the Canny term a grasp at mu = 0.5 is middle, as upstream.
Upstream never stores a grasp that is not force closure at mu = 2.0 (or whose contacts are
not found); candidates here include such grasps, and they are labelled bad (class 0).

Everything is vectorised over candidates (one embree call per chunk of candidates); there is
no loop over grasps.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry

# PointNetGPD's friction coefficients, descending (generate-dataset-canny.py with
# less_class=False: arange(2.0, 0.75, -0.4) then arange(0.5, 0.36, -0.05)).
MU_LIST = (2.0, 1.6, 1.2, 0.8, 0.5, 0.45, 0.4)
CANNY_WEIGHT = 0.01  # s = level + 0.01 * canny (PointNetGPD's label score)
THRESH_BAD = 1.2  # main_1v_mc.py thresh_bad: s >= 1.2 -> class 0
THRESH_GOOD = 0.5  # main_1v_mc.py thresh_good: s <= 0.5 -> class 2
NUM_CONE_FACES = 8  # dex-net test/config.yaml num_cone_faces (both metrics)
BAD, MIDDLE, GOOD = 0, 1, 2  # PointNetGPD's 3 classes
# GPD: cfg/eigen_params.cfg friction_coeff (degrees) and min_viable; HandSet::labelHypothesis.
GPD_FRICTION_DEG = 20.0
GPD_MIN_VIABLE = 6
GPD_EXTREMAL = 0.003  # m
GPD_VOXEL = 0.003  # m, GPD's voxel size: the spacing of the finger rays
# A first hit whose face normal points along the ray by more than this (cosine) is an exit:
# the ray started inside the mesh. Grazing hits (|cos| below it) are ignored either way.
_INSIDE_COS = 0.05
_RAYS_PER_CALL = 400_000  # embree call size (memory: ~100 bytes per ray)
_TRIPLES = np.array(list(itertools.combinations(range(2 * NUM_CONE_FACES), 3)))


@dataclass(frozen=True)
class LabelConfig:
    """Constants of both labelling rules (sources in the module docstring)."""

    friction_deg: float = GPD_FRICTION_DEG
    min_viable: int = GPD_MIN_VIABLE
    extremal_thresh: float = GPD_EXTREMAL
    ray_spacing: float = GPD_VOXEL
    mu_list: tuple[float, ...] = MU_LIST
    canny_weight: float = CANNY_WEIGHT
    thresh_bad: float = THRESH_BAD
    thresh_good: float = THRESH_GOOD
    num_cone_faces: int = NUM_CONE_FACES

    def __post_init__(self):
        if not self.ray_spacing > 0 or not 0 < self.friction_deg < 90:
            raise InputError("LabelConfig: ray_spacing must be > 0, friction_deg in (0, 90)")
        if list(self.mu_list) != sorted(self.mu_list, reverse=True) or min(self.mu_list) <= 0:
            raise InputError("LabelConfig.mu_list must be positive and descending")
        if self.num_cone_faces != NUM_CONE_FACES:
            raise InputError(f"LabelConfig.num_cone_faces: only {NUM_CONE_FACES} is implemented")


@dataclass
class FingerContacts:
    """Where the closing fingers of G grasps touch the mesh. Side 0 is the finger at -y
    (moving +y), side 1 the one at +y; K rays per finger on the pad grid.

    points, normals (G, 2, K, 3): hit points and outward unit face normals, input frame.
    local, local_normals (G, 2, K, 3): the same in the grasp frame. hit (G, 2, K): the ray
    met a front face within the gap. collides (G,): some ray started inside the mesh.
    grid (K, 2): the rays' (x, z) in the grasp frame; center: the ray through the TCP.
    """

    points: np.ndarray
    normals: np.ndarray
    local: np.ndarray
    local_normals: np.ndarray
    hit: np.ndarray
    collides: np.ndarray
    grid: np.ndarray
    center: int


@dataclass
class GraspLabels:
    """Both labels of G grasps (numpy arrays, shape (G,)).

    gpd: GPD's frictional antipodal label on the full mesh. level: the smallest mu of
    MU_LIST at which the grasp is force closure (inf when it is not at the largest, or its
    contacts are missing). canny: Ferrari-Canny L1 (forces only) at that mu (0 if none).
    score: level + 0.01 canny (inf if none). pointnet_class: PointNetGPD's class 0/1/2.
    collides: a finger starts inside the object. contacts: both axis contacts were found.
    """

    gpd: np.ndarray
    level: np.ndarray
    canny: np.ndarray
    score: np.ndarray
    pointnet_class: np.ndarray
    collides: np.ndarray
    contacts: np.ndarray


def pad_grid(geom: HandGeometry, spacing: float) -> np.ndarray:
    """(K, 2) cell-centred (x, z) ray positions over the pad, an odd count per axis so that
    the middle ray passes through the TCP (x = z = 0); spacing about `spacing` (m)."""

    def axis(length):
        n = max(1, math.ceil(length / spacing))
        n += 1 - n % 2
        return (np.arange(n) + 0.5) * (length / n) - length / 2

    xs, zs = axis(geom.pad), axis(2.0 * geom.hand_height)
    return np.stack(np.meshgrid(xs, zs, indexing="ij"), axis=-1).reshape(-1, 2)


def _check_poses(poses) -> np.ndarray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.isfinite(T).all():
        raise InputError(f"poses: expected finite (G, 4, 4) grasp poses, got shape {T.shape}")
    return T


def finger_rays(poses, geom: HandGeometry, spacing: float = GPD_VOXEL):
    """Ray origins and unit directions (G, 2, K, 3) of both fingers, input frame, and the
    (K, 2) grid: side 0 starts at y = -gap/2 and points +y, side 1 the reverse."""
    T = _check_poses(poses)
    grid = pad_grid(geom, spacing)
    half = geom.gap / 2.0
    local = np.zeros((2, len(grid), 3))
    local[:, :, 0], local[:, :, 2] = grid[:, 0], grid[:, 1]
    local[0, :, 1], local[1, :, 1] = -half, half
    R, t = T[:, :3, :3], T[:, :3, 3]
    origins = np.einsum("gij,skj->gski", R, local) + t[:, None, None, :]
    y = R[:, :, 1]
    dirs = np.stack([y, -y], axis=1)[:, :, None, :]
    return origins, np.broadcast_to(dirs, origins.shape), grid


def _first_hits(mesh: trimesh.Trimesh, origins, dirs):
    """Distance (R,), face index (R,) of each ray's first hit (inf / -1 where none)."""
    n = len(origins)
    dist, tri = np.full(n, np.inf), np.full(n, -1)
    for start in range(0, n, _RAYS_PER_CALL):
        sl = slice(start, min(n, start + _RAYS_PER_CALL))
        loc, ray, face = mesh.ray.intersects_location(origins[sl], dirs[sl], multiple_hits=False)
        if len(ray):
            ray = ray + start
            dist[ray] = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray])
            tri[ray] = face
    return dist, tri


def _inside(mesh: trimesh.Trimesh, origins, dirs, exits) -> np.ndarray:
    """Which ray origins lie inside the mesh, among those whose first hit is an exit (a
    back face): confirmed when the reverse ray leaves through a back face too, so a ray
    that only grazes an edge (embree may report the far face there) does not count."""
    inside = np.zeros(len(origins), bool)
    idx = np.flatnonzero(exits)
    if len(idx):
        back = np.ascontiguousarray(-dirs[idx])
        _, tri = _first_hits(mesh, origins[idx], back)
        cos = np.einsum("ij,ij->i", mesh.face_normals[np.maximum(tri, 0)], back)
        inside[idx] = (tri >= 0) & (cos > _INSIDE_COS)
    return inside


def cast_fingers(
    mesh: trimesh.Trimesh, poses, geom: HandGeometry = ROBOTIQ_2F85, spacing: float = GPD_VOXEL
) -> FingerContacts:
    """Close the open fingers of G grasps onto `mesh` (same frame as the poses, meters)."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError("cast_fingers: expected a non-empty trimesh.Trimesh")
    origins, dirs, grid = finger_rays(poses, geom, spacing)
    shape = origins.shape[:3]
    o, d = origins.reshape(-1, 3), np.ascontiguousarray(dirs.reshape(-1, 3))
    dist, tri = _first_hits(mesh, o, d)
    normals = np.zeros_like(o)
    found = tri >= 0
    normals[found] = mesh.face_normals[tri[found]]
    cos = np.einsum("ij,ij->i", normals, d)
    hit = found & (cos < -_INSIDE_COS) & (dist >= 0) & (dist <= geom.gap)
    inside = _inside(mesh, o, d, found & (cos > _INSIDE_COS))
    points = o + np.where(np.isfinite(dist), dist, 0.0)[:, None] * d
    T = _check_poses(poses)
    R, t = T[:, :3, :3], T[:, :3, 3]
    points, normals = points.reshape(*shape, 3), normals.reshape(*shape, 3)
    local = np.einsum("gji,gskj->gski", R, points - t[:, None, None, :])
    local_n = np.einsum("gji,gskj->gski", R, normals)
    return FingerContacts(
        points=points,
        normals=normals,
        local=local,
        local_normals=local_n,
        hit=hit.reshape(shape),
        collides=inside.reshape(shape).any(axis=(1, 2)),
        grid=grid,
        center=len(grid) // 2,
    )


def gpd_antipodal(contacts: FingerContacts, config: LabelConfig = LabelConfig()) -> np.ndarray:
    """GPD's full-antipodal test (Antipodal::evaluateGrasp) on the finger contacts: (G,) bool."""
    y = contacts.local[..., 1]
    hit = contacts.hit
    ymin = np.min(np.where(hit, y, np.inf), axis=(1, 2))[:, None]
    ymax = np.max(np.where(hit, y, -np.inf), axis=(1, 2))[:, None]
    cos_cone = math.cos(math.radians(config.friction_deg))
    ny = contacts.local_normals[..., 1]
    left = hit[:, 0] & (y[:, 0] < ymin + config.extremal_thresh) & (-ny[:, 0] > cos_cone)
    right = hit[:, 1] & (y[:, 1] > ymax - config.extremal_thresh) & (ny[:, 1] > cos_cone)
    x, z = contacts.local[..., 0], contacts.local[..., 2]

    def extent(v, side, fn, fill):
        return fn(np.where(side, v, fill), axis=-1)

    lo_x = np.maximum(extent(x[:, 0], left, np.min, np.inf), extent(x[:, 1], right, np.min, np.inf))
    hi_x = np.minimum(
        extent(x[:, 0], left, np.max, -np.inf), extent(x[:, 1], right, np.max, -np.inf)
    )
    lo_z = np.maximum(extent(z[:, 0], left, np.min, np.inf), extent(z[:, 1], right, np.min, np.inf))
    hi_z = np.minimum(
        extent(z[:, 0], left, np.max, -np.inf), extent(z[:, 1], right, np.max, -np.inf)
    )

    def count(side, xs, zs):
        box = (xs >= lo_x[:, None]) & (xs <= hi_x[:, None])
        box &= (zs >= lo_z[:, None]) & (zs <= hi_z[:, None])
        return np.sum(side & box, axis=-1)

    n_left, n_right = count(left, x[:, 0], z[:, 0]), count(right, x[:, 1], z[:, 1])
    return (n_left >= config.min_viable) & (n_right >= config.min_viable) & ~contacts.collides


def force_closure_level(p1, n1, p2, n2, mu_list=MU_LIST) -> np.ndarray:
    """Smallest mu of `mu_list` at which two point contacts are force closure (G,), inf if none.

    Nguyen's test as dex-net's `PointGraspMetrics3D.force_closure` (use_abs_value): each
    contact's normal (either sign) lies within atan(mu) of the line joining the contacts.
    p1, p2 (G, 3) contact points; n1, n2 (G, 3) unit normals.
    """
    line = np.asarray(p2, np.float64) - np.asarray(p1, np.float64)
    length = np.linalg.norm(line, axis=-1)
    safe = np.where(length > 0, length, 1.0)
    cos1 = np.abs(np.einsum("gi,gi->g", n1, line)) / safe
    cos2 = np.abs(np.einsum("gi,gi->g", n2, line)) / safe
    alpha = np.arccos(np.clip(np.minimum(cos1, cos2), -1.0, 1.0))
    mus = np.asarray(mu_list, np.float64)
    ok = (alpha[:, None] <= np.arctan(mus)[None, :]) & (length[:, None] > 0)
    return np.min(np.where(ok, mus[None, :], np.inf), axis=1)


def _tangents(in_normal):
    """dex-net's contact tangents: t1 the object x axis projected on the tangent plane (its
    `align_axes`, here exact instead of a 1000-angle search), t2 = in_normal x t1."""
    ex = np.array([1.0, 0.0, 0.0])
    t1 = ex - in_normal[:, :1] * in_normal
    norm = np.linalg.norm(t1, axis=-1, keepdims=True)
    alt = np.array([0.0, 1.0, 0.0]) - in_normal[:, 1:2] * in_normal
    t1 = np.where(norm > 1e-6, t1, alt)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(in_normal, t1)


def contact_forces(n1, n2, axis, mu, num_faces: int = NUM_CONE_FACES):
    """The friction-cone edge forces (G, 2 * num_faces, 3) of dex-net's two contacts, each
    scaled by the normal force the closing direction applies, and whether no contact slips.

    n1, n2 (G, 3): outward unit normals of the contact at -axis (closing along +axis) and
    of the one at +axis; axis (G, 3) unit closing direction; mu (G,) friction coefficients.
    """
    mu = np.asarray(mu, np.float64)[:, None, None]
    theta = 2.0 * np.pi * np.arange(num_faces) / num_faces
    forces, grip = [], []
    for n, d in ((n1, axis), (n2, -np.asarray(axis))):
        in_n = -np.asarray(n, np.float64)
        t1, t2 = _tangents(in_n)
        mag = np.maximum(np.einsum("gi,gi->g", d, in_n), 0.0)
        tangential = np.linalg.norm(d - np.einsum("gi,gi->g", d, in_n)[:, None] * in_n, axis=-1)
        grip.append(mu[:, 0, 0] * mag >= tangential)
        ring = (
            np.cos(theta)[None, :, None] * t1[:, None] + np.sin(theta)[None, :, None] * t2[:, None]
        )
        forces.append(mag[:, None, None] * (in_n[:, None, :] + mu * ring))
    return np.concatenate(forces, axis=1), grip[0] & grip[1]


def ferrari_canny_force_only(forces: np.ndarray) -> np.ndarray:
    """Ferrari-Canny L1 quality of force sets (G, M, 3): the distance from the origin to the
    boundary of their convex hull when the origin is inside, else 0.

    That distance is the least support value max_j f_j . u over unit u, attained at a facet
    normal; every facet normal is the normal of some triple of the M points, so the minimum
    over all C(M, 3) triple normals (both signs) is exact, without building the hull.
    """
    f = np.asarray(forces, np.float64)
    if f.ndim != 3 or f.shape[1:] != (2 * NUM_CONE_FACES, 3):
        raise InputError(f"forces: expected (G, {2 * NUM_CONE_FACES}, 3), got {f.shape}")
    a, b, c = (f[:, _TRIPLES[:, i]] for i in range(3))
    u = np.cross(b - a, c - a)
    norm = np.linalg.norm(u, axis=-1)
    scale = np.max(np.linalg.norm(f, axis=-1), axis=1)[:, None] ** 2
    ok = norm > 1e-9 * np.maximum(scale, 1e-30)
    u = u / np.where(ok, norm, 1.0)[..., None]
    proj = np.einsum("gmi,gti->gtm", f, u)
    support = np.minimum(proj.max(axis=-1), (-proj).max(axis=-1))
    eps = np.min(np.where(ok, support, np.inf), axis=1)
    return np.where(np.isfinite(eps), np.maximum(eps, 0.0), 0.0)


def pointnetgpd_class(score, thresh_bad: float = THRESH_BAD, thresh_good: float = THRESH_GOOD):
    """PointNetGPD's 3 classes of label scores (main_1v_mc.py): s >= bad -> 0, s <= good -> 2,
    else 1. inf (no force closure) -> 0."""
    s = np.asarray(score, np.float64)
    return np.where(s >= thresh_bad, BAD, np.where(s <= thresh_good, GOOD, MIDDLE)).astype(np.int32)


def pointnetgpd_labels(contacts: FingerContacts, poses, config: LabelConfig = LabelConfig()):
    """(level, canny, score, class, contacts found) of PointNetGPD's rule, each (G,)."""
    c = contacts.center
    ok = contacts.hit[:, 0, c] & contacts.hit[:, 1, c] & ~contacts.collides
    p1, p2 = contacts.points[:, 0, c], contacts.points[:, 1, c]
    n1, n2 = contacts.normals[:, 0, c], contacts.normals[:, 1, c]
    level = np.where(ok, force_closure_level(p1, n1, p2, n2, config.mu_list), np.inf)
    canny = np.zeros(len(level))
    fc = np.isfinite(level)
    if fc.any():
        axis = _check_poses(poses)[fc, :3, 1]
        forces, grip = contact_forces(n1[fc], n2[fc], axis, level[fc], config.num_cone_faces)
        canny[fc] = np.where(grip, ferrari_canny_force_only(forces), 0.0)
    score = level + config.canny_weight * canny
    return level, canny, score, pointnetgpd_class(score, config.thresh_bad, config.thresh_good), ok


def label_grasps(
    mesh: trimesh.Trimesh,
    poses,
    geom: HandGeometry = ROBOTIQ_2F85,
    config: LabelConfig = LabelConfig(),
) -> GraspLabels:
    """GPD's and PointNetGPD's labels of G grasp poses (T_frame_grasp, (G, 4, 4)) against
    the full `mesh` posed in the same frame (meters), from one ray cast."""
    poses = _check_poses(poses)
    if len(poses) == 0:
        no, zero = np.zeros(0, bool), np.zeros(0)
        return GraspLabels(no, zero, zero, zero, np.zeros(0, np.int32), no, no)
    contacts = cast_fingers(mesh, poses, geom, config.ray_spacing)
    level, canny, score, cls, ok = pointnetgpd_labels(contacts, poses, config)
    return GraspLabels(
        gpd=gpd_antipodal(contacts, config),
        level=level,
        canny=canny,
        score=score,
        pointnet_class=cls,
        collides=contacts.collides,
        contacts=ok,
    )
