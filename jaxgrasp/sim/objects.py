"""The object as a simulated rigid body: convex collision hulls, mass, inertia.

MuJoCo collides a mesh geom through its convex hull, so a non-convex object is a set of convex
pieces, each its own geom. MJX's convex-convex collision (the object's hulls against the
gripper's boxes and the arm's link hulls) runs a fixed-size support search over every vertex
of both hulls; MJX's documentation asks for at most 32 vertices per hull for mesh-mesh
collisions (64 against primitives), so every hull here has at most MAX_HULL_VERTICES.

Where the hulls come from:
- YCB: the V-HACD parts of collision_vhacd.obj (up to 64 vertices each); a part with more
  than MAX_HULL_VERTICES is thinned to that many of its vertices (`thin_hull`, least volume
  lost first) when that keeps MIN_THINNED_VOLUME of its volume, else cut by planes into
  convex pieces (`split_hull`: exact, the pieces' union is the part) until each piece is
  within the limit (`fit_hull` chooses). Thinning keeps the hull count low: the gelatin box
  is 1 hull instead of 25 pieces, the cracker box 2 instead of 37.
- built-in / procedural: a convex mesh whose hull is already small is its own hull (the box:
  8 vertices); any other is decomposed by CoACD (Wei et al. 2022) with max_ch_vertex =
  MAX_HULL_VERTICES; results are cached on disk by mesh content (CACHE_ENV).
- custom hulls (`sim_object_from_hulls`) are checked, never changed: a hull over the limit is
  refused with a message saying how to fix it.

Frames: the object's own (mesh) frame, meters, which is also the frame of its free body.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from jaxgrasp.atomic import write_npz
from jaxgrasp.errors import InputError
from jaxgrasp.sim.config import PhysicsConfig
from jaxgrasp.validate import check_cloud

# MJX (mujoco/mjx/_src/collision_convex.py) searches every hull vertex for convex-convex
# contacts; the MJX documentation's guidance is <= 32 vertices per hull for mesh-mesh pairs.
MAX_HULL_VERTICES = 32
# Each hull is a geom; MJX compiles one collision function per (hull, robot geom) pair, so
# compile time and memory grow with the count. The densest YCB decompositions (bowl, chain)
# have 80 parts, ~100 after splitting.
MAX_HULLS = 128
# A hull with more than MAX_HULL_VERTICES vertices is first thinned (`thin_hull`: the
# vertices whose removal loses least volume go first); when the thinned hull keeps at least
# this share of the volume (0.95: about 0.3 mm of surface on a 6 cm object, below the
# camera's noise), it replaces the hull, else the hull is cut into exact pieces
# (`split_hull`). Cutting multiplies the hulls (a 64-vertex V-HACD part of a box became 12-25
# pieces), and MJX's cost grows with every hull x robot geom pair.
MIN_THINNED_VOLUME = 0.95
THIN_FROM = 128  # larger hulls are first reduced to this many extreme vertices
# A hull thinner than this (m^3) is degenerate: MuJoCo's qhull fails or gives a flat mesh.
MIN_HULL_VOLUME = 1e-10
# A mesh whose volume is this close to its hull's is treated as convex.
CONVEX_RATIO = 0.99
# CoACD settings: concavity threshold 0.05 (CoACD's default), at most 16 parts (hand-sized
# objects need fewer), each decimated to MAX_HULL_VERTICES, a fixed seed (reproducible).
COACD_THRESHOLD = 0.05
COACD_MAX_HULLS = 16
COACD_SEED = 0
CACHE_ENV = "JAXGRASP_CACHE_DIR"
_MAX_SPLIT_DEPTH = 6
DEFAULT_PHYSICS = PhysicsConfig()


@dataclass(frozen=True)
class SimObject:
    """A rigid object for the trials, in its own frame (meters, kg).

    mesh: the surface (rendered by the camera model). hulls: convex pieces, each (V_i, 3)
    float64 with 4 <= V_i <= MAX_HULL_VERTICES. mass (kg), com (3,) and inertia (3, 3) about
    the com: from the mesh's volume at the given density (or the hulls' when the mesh is not a
    closed volume). source: "builtin" | "procedural" | "ycb" | "custom".
    """

    name: str
    mesh: trimesh.Trimesh
    hulls: tuple[np.ndarray, ...]
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    source: str

    @property
    def n_hull_vertices(self) -> tuple[int, ...]:
        return tuple(len(h) for h in self.hulls)


def _hull(vertices: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(vertices, dtype=np.float64))


def _cut(hull: trimesh.Trimesh, normal: np.ndarray, offset: float) -> list[np.ndarray]:
    """Vertices of the two convex pieces of `hull` on either side of the plane n.x = offset."""
    v = hull.vertices
    s = v @ normal - offset
    e = hull.edges_unique
    crossing = (s[e[:, 0]] > 0) != (s[e[:, 1]] > 0)
    a, b = v[e[crossing, 0]], v[e[crossing, 1]]
    t = (s[e[crossing, 0]] / (s[e[crossing, 0]] - s[e[crossing, 1]]))[:, None]
    section = a + t * (b - a)
    return [np.vstack([v[s > 0], section]), np.vstack([v[s <= 0], section])]


def reduce_hull(vertices, max_vertices: int = MAX_HULL_VERTICES) -> np.ndarray:
    """Hull vertices (V, 3), V <= max_vertices, of a subset of `vertices` chosen by farthest
    point sampling from the vertex farthest from their centroid: a convex piece inside the
    hull of `vertices` that keeps its extremes (the fallback of `split_hull`)."""
    v = np.asarray(_hull(vertices).vertices, dtype=np.float64)
    if len(v) <= max_vertices:
        return v
    chosen = [int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))]
    d = np.linalg.norm(v - v[chosen[0]], axis=1)
    while len(chosen) < max_vertices:
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(v - v[chosen[-1]], axis=1))
    return np.asarray(_hull(v[chosen]).vertices, dtype=np.float64)


def thin_hull(vertices, max_vertices: int = MAX_HULL_VERTICES) -> tuple[np.ndarray, float]:
    """(hull vertices (V, 3), V <= max_vertices, and the share of the volume they keep): a
    subset of the hull's vertices, removing one at a time the vertex whose removal loses
    least volume. The result lies inside the hull and keeps its extremes."""
    from scipy.spatial import ConvexHull

    v = np.asarray(_hull(vertices).vertices, dtype=np.float64)
    full = ConvexHull(v).volume
    if len(v) > THIN_FROM:  # the greedy search is quadratic: start from the extremes
        v = reduce_hull(v, THIN_FROM)
    keep = list(range(len(v)))
    while len(keep) > max_vertices:
        vols = [ConvexHull(v[keep[:i] + keep[i + 1 :]]).volume for i in range(len(keep))]
        keep.pop(int(np.argmax(vols)))
    out = np.asarray(_hull(v[keep]).vertices, dtype=np.float64)
    return out, float(ConvexHull(out).volume / full)


def fit_hull(vertices, max_vertices: int = MAX_HULL_VERTICES) -> list:
    """Convex pieces within max_vertices for one convex part: the part itself when small
    enough, else its thinned hull (`thin_hull`) when that keeps MIN_THINNED_VOLUME of the
    volume, else the exact pieces of `split_hull`."""
    hull = _hull(vertices)
    if len(hull.vertices) <= max_vertices:
        return [np.asarray(hull.vertices, dtype=np.float64)]
    thinned, kept = thin_hull(hull.vertices, max_vertices)
    if kept >= MIN_THINNED_VOLUME:
        return [thinned]
    return split_hull(hull.vertices, max_vertices)


def split_hull(vertices, max_vertices: int = MAX_HULL_VERTICES, _depth: int = 0) -> list:
    """Convex pieces (list of (V_i, 3) hull vertices, V_i <= max_vertices) whose union is the
    convex hull of `vertices`: recursive cuts through the centroid, each along the principal
    axis that leaves the smaller largest piece. Exact, no shrinking."""
    hull = _hull(vertices)
    if len(hull.vertices) <= max_vertices:
        return [np.asarray(hull.vertices, dtype=np.float64)]
    if _depth >= _MAX_SPLIT_DEPTH:
        # Cuts add section vertices; a sliver that keeps more than max_vertices after
        # _MAX_SPLIT_DEPTH cuts is simplified instead: the hull of max_vertices of its
        # vertices (farthest-point chosen), which lies inside it.
        return [reduce_hull(hull.vertices, max_vertices)]
    v = hull.vertices
    centre = v.mean(axis=0)
    _, _, axes = np.linalg.svd(v - centre, full_matrices=False)
    best = None
    for axis in axes:
        pieces = _cut(hull, axis, float(axis @ centre))
        sizes = [len(_hull(p).vertices) if len(p) >= 4 else 0 for p in pieces]
        if min(len(p) for p in pieces) >= 4 and (best is None or max(sizes) < best[0]):
            best = (max(sizes), pieces)
    if best is None:
        raise InputError("a convex part is degenerate (flat): it cannot be simulated")
    out = []
    for piece in best[1]:
        if _hull(piece).volume > MIN_HULL_VOLUME:
            out += split_hull(piece, max_vertices, _depth + 1)
    return out


def check_hulls(hulls, name: str = "object") -> tuple[np.ndarray, ...]:
    """The hulls as float64 arrays, or InputError if any is outside MJX's limits.

    Each hull (V, 3) meters needs 4 <= V <= MAX_HULL_VERTICES vertices (after taking its
    convex hull) and a volume; at most MAX_HULLS hulls.
    """
    hulls = list(hulls)
    if not hulls:
        raise InputError(f"{name}: no collision hulls")
    if len(hulls) > MAX_HULLS:
        raise InputError(
            f"{name}: {len(hulls)} collision hulls, more than MJX's practical limit of "
            f"{MAX_HULLS}; merge parts or decompose more coarsely"
        )
    out = []
    for i, h in enumerate(hulls):
        pts = check_cloud(h, name=f"{name}: hull {i}", min_points=4)
        try:
            hull = _hull(pts)
        except Exception as e:  # qhull raises several types on flat input
            raise InputError(f"{name}: hull {i} is degenerate ({type(e).__name__})") from None
        n = len(hull.vertices)
        if n > MAX_HULL_VERTICES:
            raise InputError(
                f"{name}: hull {i} has {n} vertices, over MJX's limit of {MAX_HULL_VERTICES} "
                "per convex hull for mesh-mesh collisions; split it "
                "(jaxgrasp.sim.objects.split_hull) or decimate it"
            )
        if not hull.volume > MIN_HULL_VOLUME:
            raise InputError(f"{name}: hull {i} is flat (volume {hull.volume:.2e} m^3)")
        out.append(np.asarray(hull.vertices, dtype=np.float64))
    return tuple(out)


# Published masses of YCB objects (Calli et al. 2015, "The YCB object and model set"), kg.
# A YCB object listed here gets this mass (its mesh's density scaled to it: same centre of
# mass, inertia scaled alike); others get PhysicsConfig.density over the mesh volume.
YCB_MASS_KG = {
    "001_chips_can": 0.205, "002_master_chef_can": 0.414, "003_cracker_box": 0.411,
    "004_sugar_box": 0.514, "005_tomato_soup_can": 0.349, "006_mustard_bottle": 0.603,
    "009_gelatin_box": 0.097, "010_potted_meat_can": 0.370, "013_apple": 0.068,
    "019_pitcher_base": 0.178, "021_bleach_cleanser": 1.131, "025_mug": 0.118,
    "035_power_drill": 0.895, "052_extra_large_clamp": 0.202, "055_baseball": 0.148,
}  # fmt: skip


def _mass_properties(mesh: trimesh.Trimesh, hulls, density: float, min_mass: float):
    if mesh.is_volume and mesh.volume > 0:
        body = mesh.copy()
    else:  # not a closed surface: the union of the hulls (overlaps counted twice)
        body = trimesh.util.concatenate([_hull(h) for h in hulls])
    body.density = density
    mass = float(body.mass)
    com = np.asarray(body.center_mass, dtype=np.float64)
    inertia = np.asarray(body.moment_inertia, dtype=np.float64)
    if mass < min_mass:
        inertia = inertia * (min_mass / mass)
        mass = min_mass
    return mass, com, inertia


def _cache_dir() -> Path:
    value = os.environ.get(CACHE_ENV, "").strip()
    base = Path(value) if value else Path.home() / ".cache" / "jaxgrasp"
    return base / "hulls"


def _coacd_hulls(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    key = hashlib.sha256(
        np.ascontiguousarray(mesh.vertices, np.float64).tobytes()
        + np.ascontiguousarray(mesh.faces, np.int64).tobytes()
        + f"{COACD_THRESHOLD}-{COACD_MAX_HULLS}-{MAX_HULL_VERTICES}-{COACD_SEED}".encode()
    ).hexdigest()[:24]
    path = _cache_dir() / f"coacd_{key}.npz"
    if path.is_file():
        with np.load(path) as z:
            return [z[k] for k in sorted(z.files, key=lambda s: int(s[1:]))]
    try:
        import coacd
    except ImportError:
        raise InputError(
            "a non-convex object needs the CoACD convex decomposition: pip install coacd"
        ) from None
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
        threshold=COACD_THRESHOLD, max_convex_hull=COACD_MAX_HULLS,
        max_ch_vertex=MAX_HULL_VERTICES, decimate=True, seed=COACD_SEED,
    )  # fmt: skip
    hulls = [np.asarray(_hull(v).vertices) for v, _ in parts]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_npz(path, **{f"h{i}": h for i, h in enumerate(hulls)})
    return hulls


def procedural_hulls(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Hulls of a procedural mesh: its own hull when convex and small, else CoACD's parts."""
    hull = mesh.convex_hull
    convex = mesh.is_volume and mesh.volume >= CONVEX_RATIO * hull.volume
    if convex and len(hull.vertices) <= MAX_HULL_VERTICES:
        return [np.asarray(hull.vertices, dtype=np.float64)]
    return _coacd_hulls(mesh)


def ycb_hulls(name: str, ycb_root=None) -> list[np.ndarray]:
    """The V-HACD parts of a YCB object, each within MAX_HULL_VERTICES (`fit_hull`)."""
    from jaxgrasp.data.ycb import load_ycb_collision_parts

    hulls = []
    for part in load_ycb_collision_parts(name, ycb_root):
        if part.convex_hull.volume > MIN_HULL_VOLUME:
            hulls += fit_hull(part.vertices)
    return hulls


def sim_object_from_hulls(
    name: str,
    mesh: trimesh.Trimesh,
    hulls,
    physics: PhysicsConfig = DEFAULT_PHYSICS,
    source: str = "custom",
) -> SimObject:
    """A SimObject of given hulls (checked by `check_hulls`, never changed) and mesh; mass
    from physics.density, or YCB_MASS_KG for a listed YCB object."""
    hulls = check_hulls(hulls, name)
    check_cloud(mesh.vertices, name=f"{name}: mesh vertices", min_points=3)
    mass, com, inertia = _mass_properties(mesh, hulls, physics.density, physics.min_mass)
    known = YCB_MASS_KG.get(name) if source == "ycb" else None
    if known is not None:
        mass, inertia = known, inertia * (known / mass)
    return SimObject(name, mesh, hulls, mass, com, inertia, source)


def sim_object(name: str, physics: PhysicsConfig = DEFAULT_PHYSICS, ycb_root=None) -> SimObject:
    """The SimObject of a built-in, procedural or YCB object name (InputError if unknown)."""
    from jaxgrasp.data.objects import load_object, object_spec

    spec = object_spec(name, ycb_root)
    mesh = load_object(name, ycb_root)
    hulls = ycb_hulls(name, ycb_root) if spec.source == "ycb" else procedural_hulls(mesh)
    return sim_object_from_hulls(name, mesh, hulls, physics, spec.source)


# A padding hull (`pad_hulls`): a regular tetrahedron of this circumradius (m) at most, a
# quarter of the depth of the point it sits on inside the object.
PAD_HULL_RADIUS = 1e-3


def _deepest_point(hulls) -> tuple[np.ndarray, float]:
    """Of the hulls' vertex centroids, the one deepest inside its own hull, and its depth
    (distance to the nearest face of that hull, m)."""
    best, depth = None, -np.inf
    for h in hulls:
        hull = _hull(np.asarray(h, np.float64))
        c = np.asarray(h, np.float64).mean(axis=0)
        # outward normals n_i through points p_i of the faces: depth = min n_i . (p_i - c)
        d = float(np.min(np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0] - c)))
        if d > depth:
            best, depth = c, d
    return best, depth


def pad_hulls(obj: SimObject, count: int) -> SimObject:
    """`obj` with `count` hulls: the extra ones are tiny tetrahedra deep inside it.

    Several objects padded to one hull count have scenes of one structure (the same geoms,
    meshes and collision pairs), so MJX can step them in one compiled program with their
    hulls and mass properties as per-world data (`many_objects.rollout_many`). A padding hull sits
    at the point deepest inside the object's hulls (the vertex centroid of one hull, at
    least 4x its circumradius from that hull's faces), so nothing touches it unless it
    penetrates the object that deep; its mass is nothing (the body's inertia is the object's,
    explicit). The C engine's trials of a padded scene match the object's own.
    """
    if count < len(obj.hulls):
        raise InputError(f"{obj.name}: cannot pad {len(obj.hulls)} hulls to {count}")
    if count == len(obj.hulls):
        return obj
    centre, depth = _deepest_point(obj.hulls)
    r = min(PAD_HULL_RADIUS, depth / 4.0)
    tetra = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
    pad = centre + tetra * (r / np.sqrt(3.0))
    extra = tuple(pad.copy() for _ in range(count - len(obj.hulls)))
    return dataclasses.replace(obj, hulls=tuple(obj.hulls) + extra)
