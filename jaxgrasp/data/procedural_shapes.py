"""Geometry of the procedural household objects: one builder per family, plus the primitives.

Every `build_<family>(**dims)` takes that family's dimensions (meters, or fractions where
named `*_frac`) and returns a watertight, outward-wound trimesh.Trimesh in the object frame:
z up, resting on its base at min z = 0, bounds centre at x = y = 0 (the YCB convention, see
docs/contracts.md). Round shapes are surfaces of revolution of an (r, z) profile; parts are
joined with the manifold boolean engine. No randomness here: `procedural.py` draws the dims.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

# Segments around an axis of revolution: the chords stray r (1 - cos(pi / 48)) = 0.2% of the
# radius from the circle (0.09 mm at 4 cm), well under a depth camera's ~1 mm noise.
SEGMENTS = 48
ARC_POINTS = 8  # points on each rounded corner of a profile
MAX_PROFILE_STEP_M = 0.005  # longest profile segment: keeps long walls from being slivers
MIN_PROFILE_STEP_M = 2e-5  # closer profile points are merged (they would make specks)
MIN_FACES = 1000  # flat-sided shapes are subdivided up to at least this many faces
ICOSPHERE_SUBDIVISIONS = 4  # 5120 faces, about 80 edges around the equator
MUG_HANDLE_POINTS = 32  # samples along the handle's half-ellipse
CLAMP_PAD_THICKNESS_M = 0.003


# ---------------------------------------------------------------------------- primitives


def finish(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Move `mesh` so that min z = 0 and its bounds centre has x = y = 0 (in place; returned)."""
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def fillet(points: np.ndarray, radii: np.ndarray, arc_points: int = ARC_POINTS) -> np.ndarray:
    """Round the corners of a 2D polyline (K, 2) with per-vertex radii (K,) -> (K', 2).

    A quarter turn gets `arc_points` points, other turns proportionally many.
    End points and vertices with radius 0 stay sharp. A radius is shrunk where its arc would
    use more than half of either neighbouring segment, so neighbouring arcs never overlap.
    """
    out = [points[0]]
    for k in range(1, len(points) - 1):
        p, r = points[k], float(radii[k])
        da, db = points[k - 1] - p, points[k + 1] - p
        la, lb = np.linalg.norm(da), np.linalg.norm(db)
        u, v = da / la, db / lb
        half = 0.5 * np.arccos(np.clip(u @ v, -1.0, 1.0))  # half the angle at the corner
        if r <= 0 or half > np.pi / 2 - 1e-3:
            out.append(p)
            continue
        t = min(r / np.tan(half), 0.5 * la, 0.5 * lb)
        r = t * np.tan(half)
        bis = (u + v) / np.linalg.norm(u + v)
        c = p + bis * r / np.sin(half)
        a0, a1 = (np.arctan2(*(q - c)[::-1]) for q in (p + u * t, p + v * t))
        sweep = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi  # the short way round, |sweep| < pi
        n = max(2, int(np.ceil(arc_points * abs(sweep) / (np.pi / 2))))
        ang = a0 + sweep * np.linspace(0.0, 1.0, n)
        out.extend(c + r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    out.append(points[-1])
    return np.asarray(out)


def _resample(points: np.ndarray, max_step: float) -> np.ndarray:
    """Split polyline segments longer than `max_step`; merge points closer than
    MIN_PROFILE_STEP_M (where two fillet arcs nearly meet). The end points are kept."""
    out = [points[0]]
    for b in points[1:]:
        d = np.linalg.norm(b - out[-1])
        if d >= MIN_PROFILE_STEP_M:
            n = int(np.ceil(d / max_step))
            out.extend(out[-1] + (b - out[-1]) * (np.arange(1, n + 1)[:, None] / n))
    out[-1] = points[-1]
    return np.asarray(out)


def revolve(profile: np.ndarray, segments: int = SEGMENTS) -> trimesh.Trimesh:
    """Solid of revolution about z of a closed (r, z) profile (K, 2) running axis to axis.

    profile[0] and profile[-1] lie on the axis (r = 0); every other point has r > 0 and the
    profile must not cross itself. Long segments are split to MAX_PROFILE_STEP_M.
    """
    prof = _resample(np.asarray(profile, dtype=np.float64), MAX_PROFILE_STEP_M)
    rings = prof[1:-1]
    k, s = len(rings), segments
    theta = 2 * np.pi * np.arange(s) / s
    ring_xyz = np.stack(
        [
            rings[:, :1] * np.cos(theta),
            rings[:, :1] * np.sin(theta),
            np.broadcast_to(rings[:, 1:], (k, s)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    poles = np.array([[0.0, 0.0, prof[0, 1]], [0.0, 0.0, prof[-1, 1]]])
    verts = np.concatenate([poles[:1], ring_xyz, poles[1:]])
    j, jn = np.arange(s), (np.arange(s) + 1) % s
    idx = 1 + np.arange(k)[:, None] * s  # first vertex of each ring
    a, b = idx[:-1], idx[1:]
    quads = np.concatenate(
        [
            np.stack([a + j, b + j, b + jn], axis=-1).reshape(-1, 3),
            np.stack([a + j, b + jn, a + jn], axis=-1).reshape(-1, 3),
        ]
    )
    bottom = np.stack([np.zeros(s, int), 1 + j, 1 + jn], axis=-1)
    top = np.stack([idx[-1, 0] + j, np.full(s, len(verts) - 1), idx[-1, 0] + jn], axis=-1)
    faces = np.concatenate([bottom, quads, top])
    return _outward(trimesh.Trimesh(verts, faces, process=False))


def sweep_tube(path_xz: np.ndarray, radius_xz: float, radius_y: float) -> trimesh.Trimesh:
    """Capped tube along a smooth path (P, 2) in the xz-plane with an elliptical section.

    The section has semi-axis `radius_xz` in the path's plane and `radius_y` along y; the path's
    radius of curvature must exceed `radius_xz` everywhere for the tube not to fold.
    """
    p = np.asarray(path_xz, dtype=np.float64)
    tan = np.gradient(p, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    centres = np.stack([p[:, 0], np.zeros(len(p)), p[:, 1]], axis=1)
    normal = np.stack([-tan[:, 1], np.zeros(len(p)), tan[:, 0]], axis=1)
    phi = 2 * np.pi * np.arange(SEGMENTS // 2) / (SEGMENTS // 2)
    rings = (
        centres[:, None]
        + radius_xz * np.cos(phi)[None, :, None] * normal[:, None]
        + radius_y * np.sin(phi)[None, :, None] * np.array([0.0, 1.0, 0.0])
    )
    n, s = rings.shape[:2]
    verts = np.concatenate([centres[:1], rings.reshape(-1, 3), centres[-1:]])
    j, jn = np.arange(s), (np.arange(s) + 1) % s
    idx = 1 + np.arange(n)[:, None] * s
    a, b = idx[:-1], idx[1:]
    faces = np.concatenate(
        [
            np.stack([np.zeros(s, int), 1 + jn, 1 + j], axis=-1),
            np.stack([a + j, a + jn, b + jn], axis=-1).reshape(-1, 3),
            np.stack([a + j, b + jn, b + j], axis=-1).reshape(-1, 3),
            np.stack([idx[-1, 0] + j, idx[-1, 0] + jn, np.full(s, len(verts) - 1)], axis=-1),
        ]
    )
    return _outward(trimesh.Trimesh(verts, faces, process=False))


def union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Boolean union (manifold engine) of watertight meshes -> one watertight mesh.

    Where two curved surfaces cross, the boolean leaves a few sliver triangles (heights down
    to 1e-9 m); `procedural.remove_slivers`, run on every built object, removes them.
    """
    return _outward(trimesh.boolean.union(meshes, engine="manifold"))


def refine(mesh: trimesh.Trimesh, min_faces: int = MIN_FACES) -> trimesh.Trimesh:
    """Split every face in four until there are at least `min_faces` (stays watertight)."""
    while len(mesh.faces) < min_faces:
        mesh = mesh.subdivide()
    return mesh


def box_at(extents, centre) -> trimesh.Trimesh:
    """Axis-aligned box with the given extents (3,) and centre (3,), meters."""
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    return box


def _cylinder_z(radius: float, z0: float, z1: float, x: float = 0.0) -> trimesh.Trimesh:
    cyl = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=SEGMENTS)
    cyl.apply_translation([x, 0.0, (z0 + z1) / 2])
    return cyl


# ------------------------------------------------------------------------ family builders


def build_box(width: float, depth: float, height: float) -> trimesh.Trimesh:
    """Box of width (x) x depth (y) x height (z)."""
    return finish(refine(trimesh.creation.box(extents=[width, depth, height])))


def build_can(radius: float, height: float, edge_radius: float) -> trimesh.Trimesh:
    """Cylinder with rounded rims (edge_radius) at the bottom and top."""
    prof = np.array([[0, 0], [radius, 0], [radius, height], [0, height]])
    return finish(revolve(fillet(prof, np.array([0, edge_radius, edge_radius, 0]))))


def build_bottle(
    radius: float,
    body_height: float,
    shoulder_height: float,
    neck_frac: float,
    neck_height: float,
    cap_frac: float,
    cap_height: float,
) -> trimesh.Trimesh:
    """Bottle: cylindrical body, cosine shoulder to a neck of neck_frac*radius, a capped top.

    The shoulder r(z) = rn + (radius - rn) (1 + cos(pi s)) / 2 has vertical tangents at both
    ends, so it joins body and neck smoothly. The cap has radius cap_frac * neck radius.
    """
    rn, rc = neck_frac * radius, cap_frac * neck_frac * radius
    s = np.linspace(0.0, 1.0, 24)
    shoulder = np.stack(
        [rn + (radius - rn) * (1 + np.cos(np.pi * s)) / 2, body_height + shoulder_height * s], 1
    )
    z_neck = body_height + shoulder_height + neck_height
    top = z_neck + cap_height
    head = np.array([[rn, z_neck], [rc, z_neck], [rc, top], [0, top]])
    prof = np.concatenate([[[0, 0], [radius, 0]], shoulder, head])
    radii = np.zeros(len(prof))
    radii[1] = 0.15 * radius  # rounded heel of the bottle
    radii[-3:-1] = 0.2 * rc  # rounded cap edges
    return finish(revolve(fillet(prof, radii)))


def build_vase(
    height: float,
    max_radius: float,
    r0: float,
    r1: float,
    r2: float,
    r3: float,
    r4: float,
    wall: float,
    depth_frac: float,
) -> trimesh.Trimesh:
    """Vase: smooth monotone-cubic profile through radii max_radius*(r0..r4) at 5 heights.

    An opening of depth depth_frac*height is cut at the top where the narrowest radius over
    that depth leaves a cavity of at least 4 mm radius inside a wall of `wall`.
    """
    knots = np.linspace(0.0, height, 5)
    curve = PchipInterpolator(knots, max_radius * np.array([r0, r1, r2, r3, r4]))
    z = np.linspace(0.0, height, 40)
    r = curve(z)
    outer = np.concatenate([[[0.0, 0.0]], np.stack([r, z], 1)])
    depth = depth_frac * height
    cavity_r = r[z >= height - depth].min() - wall
    if cavity_r >= 0.004:
        inner = np.array([[cavity_r, height], [cavity_r, height - depth], [0, height - depth]])
    else:
        inner = np.array([[0.0, height]])
    prof = np.concatenate([outer, inner])
    radii = np.zeros(len(prof))
    radii[1] = 0.1 * r[0]
    if len(inner) > 1:
        radii[len(outer) - 1 : len(outer) + 1] = wall / 2  # rounded lip
        radii[len(outer) + 1] = 0.5 * cavity_r
    return finish(revolve(fillet(prof, radii)))


def _cup_profile(radius: float, height: float, wall: float, bottom: float) -> np.ndarray:
    """Profile of an open cylindrical cup with rounded heel, rim and inner corner."""
    ri = radius - wall
    prof = np.array(
        [[0, 0], [radius, 0], [radius, height], [ri, height], [ri, bottom], [0, bottom]]
    )
    return fillet(prof, np.array([0, 0.003, wall, wall, 0.5 * ri, 0]))


def build_mug(
    radius: float,
    height: float,
    wall: float,
    bottom: float,
    handle_top_frac: float,
    handle_bottom_frac: float,
    handle_reach_frac: float,
    handle_thickness: float,
    handle_width_frac: float,
) -> trimesh.Trimesh:
    """Open cylindrical mug (outer radius, wall, bottom thickness) with a handle on +x.

    The handle is a tube along a half-ellipse from height handle_top_frac*height to
    handle_bottom_frac*height, reaching out handle_reach_frac times its half-span; its ends
    run horizontally into the middle of the wall (not into the cavity). Section semi-axes:
    handle_thickness in the xz-plane, handle_width_frac*handle_thickness along y.
    """
    body = revolve(_cup_profile(radius, height, wall, bottom))
    z_top, z_bot = handle_top_frac * height, handle_bottom_frac * height
    half_span = (z_top - z_bot) / 2
    t = np.linspace(0.0, np.pi, MUG_HANDLE_POINTS)
    arc = np.stack(
        [radius + handle_reach_frac * half_span * np.sin(t), z_bot + half_span * (1 + np.cos(t))], 1
    )
    x_in = radius - wall / 2
    path = np.concatenate([[[x_in, z_top]], arc, [[x_in, z_bot]]])
    path = _resample(path, 0.5 * wall)  # short steps on the stubs keep the tangents smooth
    handle = sweep_tube(path, handle_thickness, handle_width_frac * handle_thickness)
    return finish(union([body, handle]))


def build_bowl(
    radius: float, height: float, base_frac: float, wall: float, bottom: float
) -> trimesh.Trimesh:
    """Bowl: quarter-ellipse wall from a flat base (base_frac*radius) up to a rounded rim.

    The inner surface is a smaller quarter-ellipse (semi-axes shrunk by wall and bottom),
    which lies strictly inside the outer one, so the profile never crosses itself.
    """
    rb = base_frac * radius
    rbi = 0.8 * rb
    th = np.linspace(0.0, np.pi / 2, 24)
    outer = np.stack([rb + (radius - rb) * np.sin(th), height * (1 - np.cos(th))], 1)
    lip_ang = np.linspace(0.0, np.pi, ARC_POINTS)[1:-1]
    lip = np.stack(
        [radius - wall / 2 + wall / 2 * np.cos(lip_ang), height + wall / 2 * np.sin(lip_ang)], 1
    )
    inner = np.stack(
        [rbi + (radius - wall - rbi) * np.sin(th), bottom + (height - bottom) * (1 - np.cos(th))], 1
    )[::-1]
    prof = np.concatenate([[[0.0, 0.0]], outer, lip, inner, [[0.0, bottom]]])
    return finish(revolve(prof))


def build_ball(radius: float, y_scale: float, z_scale: float) -> trimesh.Trimesh:
    """Sphere of `radius`, squashed along y and z by the given scales (an ellipsoid if < 1)."""
    ball = trimesh.creation.icosphere(subdivisions=ICOSPHERE_SUBDIVISIONS, radius=radius)
    ball.apply_scale([1.0, y_scale, z_scale])
    return finish(ball)


def build_lblock(
    length: float, width: float, arm_x: float, arm_y: float, height: float
) -> trimesh.Trimesh:
    """Flat L-shaped prism of thickness `height` (z): a bar `length` long on x, `arm_x` wide
    on y, and a bar `width` long on y, `arm_y` wide on x, sharing one corner."""
    bar_x = box_at([length, arm_x, height], [length / 2, arm_x / 2, height / 2])
    bar_y = box_at([arm_y, width, height], [arm_y / 2, width / 2, height / 2])
    return finish(refine(union([bar_x, bar_y])))


def build_tblock(
    bar_length: float, bar_width: float, stem_length: float, stem_width: float, height: float
) -> trimesh.Trimesh:
    """Flat T-shaped prism of thickness `height` (z): a bar along x and a stem along -y from
    its middle (the stem sticks out `stem_length` beyond the bar)."""
    bar = box_at([bar_length, bar_width, height], [0, bar_width / 2, height / 2])
    stem = box_at(
        [stem_width, stem_length + bar_width / 2, height],
        [0, -stem_length / 2 + bar_width / 4, height / 2],
    )
    return finish(refine(union([bar, stem])))


def build_clamp(
    length: float,
    height: float,
    arm_thickness: float,
    spine_thickness: float,
    depth: float,
    screw_radius: float,
    screw_above: float,
    screw_reach_frac: float,
    pad_frac: float,
) -> trimesh.Trimesh:
    """C-clamp standing on its lower arm: a C frame in the xz-plane (`depth` thick along y)
    and a vertical screw through the upper arm, `screw_above` proud of it, reaching
    screw_reach_frac of the gap down with a pad of pad_frac*screw_radius at its end."""
    top = height - arm_thickness / 2
    parts = [
        box_at([length, depth, arm_thickness], [length / 2, 0, arm_thickness / 2]),
        box_at([length, depth, arm_thickness], [length / 2, 0, top]),
        box_at([spine_thickness, depth, height], [spine_thickness / 2, 0, height / 2]),
    ]
    x_s = spine_thickness + 0.65 * (length - spine_thickness)
    gap = height - 2 * arm_thickness
    z_tip = height - arm_thickness - screw_reach_frac * gap
    parts.append(_cylinder_z(screw_radius, z_tip, height + screw_above, x_s))
    pad_r = pad_frac * screw_radius
    parts.append(_cylinder_z(pad_r, z_tip - CLAMP_PAD_THICKNESS_M, z_tip + 1e-3, x_s))
    return finish(refine(union(parts)))


def build_tool(
    handle_length: float,
    handle_radius: float,
    head_length: float,
    head_width_frac: float,
    head_height_frac: float,
) -> trimesh.Trimesh:
    """Hammer lying on the table: a capsule handle along x and a box head across y at +x.

    The head is centred on the handle's far hemisphere, head_width_frac (> 1) times the
    handle diameter wide on x and head_height_frac (>= 1) times it tall, so it swallows the
    handle's end; both parts rest on z = 0.
    """
    handle = trimesh.creation.capsule(
        height=handle_length - 2 * handle_radius,
        radius=handle_radius,
        count=[SEGMENTS // 2, SEGMENTS],
    )
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    handle.apply_translation([0, 0, handle_radius])
    x_head = handle_length / 2 - handle_radius
    size = 2 * handle_radius * np.array([head_width_frac, 0.0, head_height_frac])
    size[1] = head_length
    head = box_at(size, [x_head, 0, size[2] / 2])
    return finish(refine(union([handle, head])))
