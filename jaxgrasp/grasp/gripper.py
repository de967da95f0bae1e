"""The parallel-jaw hand: GPD-style geometry, the grasp frame, contact points, converters.

Grasp frame (docs/contracts.md): a 4x4 pose T_frame_grasp whose rotation columns are x = approach
(from the palm toward the object), y = closing direction (the fingers move along +-y),
z = x cross y; its origin is the tool centre point (TCP), midway between the two finger pads'
centres. width is the opening along y, 0..max_aperture.

GPD (ten Pas et al. 2017) describes a hand by its rotation [approach, binormal, axis], which is
exactly our rotation (GPD builds it as [normal, binormal, curvature axis] rotated by pi about
the binormal and by an angle about the axis: right-handed, approach x binormal = axis), and by
its `position`, the hand base: the point on the palm face midway between the fingers
(`Hand::calculateGraspPositions`: position = sample + R [bottom, center, 0]). The fingers run
from the palm (GPD's `bottom`) to the fingertips (`top` = bottom + hand_depth); the pads are the
last `pad_length` of each finger, so

    TCP = position + tcp_depth * approach,   tcp_depth = hand_depth - pad_length / 2,

i.e. TCP = sample + R [top - pad_length / 2, center, 0]. With GPD's own hand (the whole inner
finger face is the pad) tcp_depth = hand_depth / 2.

GPD treats `hand_height` as a half-height: `PointList::cropByHandHeight` keeps |z| < height,
so the fingers span z in (-hand_height, hand_height). The same holds here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jaxgrasp.errors import InputError

# graspnetAPI (graspnet/graspnetAPI, graspnetAPI/grasp.py): a grasp is the 17-vector
# [score, width, height, depth, rotation_matrix(9), translation(3), object_id], the rotation
# stored row-major (`grasp_array[4:13].reshape((3, 3))`). Its gripper (utils/utils.py,
# `plot_gripper_pro_max`) has its fingers along +x (approach) ending `depth` ahead of the
# translation and separated along y by `width`, so its rotation columns are ours.
GRASPNET_COLUMNS = 17
# Contact-GraspNet (NVlabs/contact_graspnet, `build_6d_grasp`): R = [baseline, approach x
# baseline, approach], t = contact + width / 2 * baseline - gripper_depth * approach, the
# contact point lying on the baseline between the pads (our TCP's depth).
NO_OBJECT_ID = -1  # graspnetAPI's default object id


@dataclass(frozen=True)
class HandGeometry:
    """GPD's hand geometry (cfg/hand_geometry.cfg), meters.

    finger_width: finger thickness along the closing direction.
    hand_outer_diameter: distance between the fingers' outer faces when open (GPD: maximum
      aperture + 2 finger widths); the finger search spans it.
    hand_depth: finger length from the palm face (GPD's hand base) to the fingertip.
    hand_height: half the fingers' extent along the hand axis z (GPD crops |z| < hand_height).
    init_bite: the least depth of object the fingertips must cover (GPD's first bite).
    max_aperture, min_aperture: the accepted grasp widths (GPD's aperture filter).
    pad_length: length of the finger pads along the approach, ending at the fingertip; None =
      the whole finger (GPD's model).
    """

    finger_width: float
    hand_outer_diameter: float
    hand_depth: float
    hand_height: float
    init_bite: float
    max_aperture: float = 0.085
    min_aperture: float = 0.0
    pad_length: float | None = None

    def __post_init__(self):
        for name in ("finger_width", "hand_outer_diameter", "hand_depth", "hand_height"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(f"HandGeometry.{name} must be a positive number of m, got {value}")
        if not 0 <= self.init_bite < self.hand_depth:
            raise InputError(
                f"HandGeometry.init_bite must be in [0, hand_depth = {self.hand_depth}), "
                f"got {self.init_bite}"
            )
        if self.gap <= 0:
            raise InputError("HandGeometry: hand_outer_diameter must exceed 2 * finger_width")
        if not 0 <= self.min_aperture <= self.max_aperture:
            raise InputError("HandGeometry: need 0 <= min_aperture <= max_aperture")
        if self.pad_length is not None and not 0 < self.pad_length <= self.hand_depth:
            raise InputError(
                f"HandGeometry.pad_length must be in (0, hand_depth], got {self.pad_length}"
            )

    @property
    def gap(self) -> float:
        """Opening between the fingers' inner faces during GPD's finger search (m)."""
        return self.hand_outer_diameter - 2.0 * self.finger_width

    @property
    def pad(self) -> float:
        """Pad length along the approach (m); the whole finger when pad_length is None."""
        return self.hand_depth if self.pad_length is None else self.pad_length

    @property
    def tcp_depth(self) -> float:
        """Distance along the approach from GPD's hand base (palm face) to the TCP (m)."""
        return self.hand_depth - self.pad / 2.0

    @property
    def search_radius(self) -> float:
        """GPD's hand-search neighbourhood radius, max(outer - fw, depth, height / 2)
        (HandSearch's constructor) (m)."""
        return max(
            self.hand_outer_diameter - self.finger_width, self.hand_depth, self.hand_height / 2
        )


# GPD's own hand, cfg/hand_geometry.cfg; max_aperture 0.085 from cfg/eigen_params.cfg.
GPD_DEFAULT = HandGeometry(
    finger_width=0.01, hand_outer_diameter=0.12, hand_depth=0.06, hand_height=0.02, init_bite=0.01
)

# The hand of GPD's reference runs (../shared/gpd/reference_runs/hand_geometry_2f85.cfg):
# outer diameter = max aperture 0.085 + 2 * finger width; the rest GPD's defaults.
GPD_2F85_REFERENCE = HandGeometry(
    finger_width=0.01, hand_outer_diameter=0.105, hand_depth=0.06, hand_height=0.02, init_bite=0.01
)

# Robotiq 2F-85, measured on MuJoCo Menagerie's robotiq_2f85_v4/2f85.xml settled fully open
# (ctrl 0), its base frame z = approach, x = closing direction:
#   pads: two boxes per finger (half sizes 0.002 x 0.011 x 0.009375, stacked along z) whose
#     inner faces sit at x = +-0.04333 (open gap 0.0867 >= the 0.085 of Robotiq's spec) and
#     which span z 0.1215..0.1590, the fingertip: pad_length = 2 * 2 * 0.009375 = 0.0375,
#     pad half-width 0.011 along the hand axis -> hand_height = 0.011.
#   palm face: the base meshes end at z = 0.1008; hand_depth = 0.1590 - 0.1008 = 0.058.
#   finger thickness along the closing direction over the distal 40 mm (z 0.119..0.159: the
#     tongue, pad and follower): outer face at |x| <= 0.0630, inner at 0.0434 -> 0.0196. The
#     linkage (driver, coupler) is up to 34 mm thick but only within 18 mm of the palm face;
#     that part is not modelled (GPD's hand is one box per finger).
#   hand_outer_diameter = max_aperture + 2 * finger_width, GPD's definition.
#   init_bite: GPD's default (a search parameter, not a property of the hand).
# When closing, the pads also advance 14 mm along the approach (pad centre z 0.1403 open,
# 0.1546 closed); the grasp frame and contact points use the open hand.
_2F85_FINGER_WIDTH = 0.0196
ROBOTIQ_2F85 = HandGeometry(
    finger_width=_2F85_FINGER_WIDTH,
    hand_outer_diameter=0.085 + 2 * _2F85_FINGER_WIDTH,
    hand_depth=0.058,
    hand_height=0.011,
    init_bite=0.01,
    max_aperture=0.085,
    pad_length=0.0375,
)

PRESETS = {"robotiq_2f85": ROBOTIQ_2F85, "gpd": GPD_DEFAULT, "gpd_2f85": GPD_2F85_REFERENCE}


def _check_pose(T) -> Array:
    T = jnp.asarray(T, dtype=jnp.float32)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T_frame_grasp: expected shape (..., 4, 4), got {T.shape}")
    return T


def make_pose(
    rotation: Float[ArrayLike, "*b 3 3"], tcp: Float[ArrayLike, "*b 3"]
) -> Float[Array, "*b 4 4"]:
    """The 4x4 grasp pose(s) with rotation [approach, closing, z] and origin `tcp`."""
    rotation = jnp.asarray(rotation, dtype=jnp.float32)
    tcp = jnp.asarray(tcp, dtype=jnp.float32)
    top = jnp.concatenate([rotation, tcp[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def frame_from_axes(
    approach: Float[ArrayLike, "*b 3"], closing: Float[ArrayLike, "*b 3"]
) -> Float[Array, "*b 3 3"]:
    """Right-handed rotation [x, y, z]: x = approach normalised, y = `closing` made orthogonal
    to it (Gram-Schmidt) and normalised, z = x cross y."""
    a = jnp.asarray(approach, dtype=jnp.float32)
    b = jnp.asarray(closing, dtype=jnp.float32)
    x = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    y = b - jnp.sum(b * x, axis=-1, keepdims=True) * x
    y = y / jnp.linalg.norm(y, axis=-1, keepdims=True)
    return jnp.stack([x, y, jnp.cross(x, y)], axis=-1)


def contact_points_grasp_frame(
    geom: HandGeometry, width: Float[ArrayLike, "*b"]
) -> Float[Array, "*b 8 3"]:
    """The 8 corners of the two inner finger (pad) faces in the grasp frame (m).

    The faces lie at y = -width/2 (points 0-3) and y = +width/2 (points 4-7); each spans
    x in [-pad/2, +pad/2] about the TCP and z in [-hand_height, +hand_height]. Per face the
    order is (x-, z-), (x-, z+), (x+, z-), (x+, z+). The box they span is `closing_region`.
    """
    w = jnp.asarray(width, dtype=jnp.float32)
    half = jnp.array(
        [[sy, sx, sz] for sy in (-1, 1) for sx in (-1, 1) for sz in (-1, 1)], jnp.float32
    )
    xs = half[:, 1] * (geom.pad / 2.0)
    zs = half[:, 2] * geom.hand_height
    ys = half[:, 0] * (w[..., None] / 2.0)
    shape = ys.shape
    return jnp.stack([jnp.broadcast_to(xs, shape), ys, jnp.broadcast_to(zs, shape)], axis=-1)


def contact_points(
    T_frame_grasp: Float[ArrayLike, "*b 4 4"],
    width: Float[ArrayLike, "*b"],
    geom: HandGeometry,
) -> Float[Array, "*b 8 3"]:
    """The 8 contact points of `contact_points_grasp_frame` in the frame of T (m).

    jit- and vmap-able; leading dimensions of T and width broadcast.
    """
    T = _check_pose(T_frame_grasp)
    local = contact_points_grasp_frame(geom, width)
    return jnp.einsum("...ij,...kj->...ki", T[..., :3, :3], local) + T[..., None, :3, 3]


def closing_region(geom: HandGeometry, width: float):
    """The box between the pads in the grasp frame, as PointNetGPD's `ClosingRegion`.

    depth = pad length along x (centred on the TCP), width = the opening along y, height =
    2 * hand_height along z: exactly the box spanned by the 8 contact points.
    """
    from jaxgrasp.grasp.pointnet import ClosingRegion  # flax is only needed here

    return ClosingRegion(
        depth=float(geom.pad), width=float(width), height=2.0 * geom.hand_height, x_center=0.0
    )


# ---------------------------------------------------------------------------------------------
# Converters


def to_gpd(
    T_frame_grasp: Float[ArrayLike, "*b 4 4"], geom: HandGeometry
) -> tuple[Float[Array, "*b 3"], Float[Array, "*b 3 3"]]:
    """GPD's (position, rotation) of the hand centred on our TCP.

    position = the hand base (palm face, midway between the fingers) = TCP - tcp_depth *
    approach; rotation columns [approach, binormal, axis] = ours unchanged.
    """
    T = _check_pose(T_frame_grasp)
    R = T[..., :3, :3]
    return T[..., :3, 3] - geom.tcp_depth * R[..., :, 0], R


def from_gpd(
    position: Float[ArrayLike, "*b 3"], rotation: Float[ArrayLike, "*b 3 3"], geom: HandGeometry
) -> Float[Array, "*b 4 4"]:
    """Our pose from GPD's hand base `position` and rotation [approach, binormal, axis]."""
    R = jnp.asarray(rotation, dtype=jnp.float32)
    p = jnp.asarray(position, dtype=jnp.float32)
    return make_pose(R, p + geom.tcp_depth * R[..., :, 0])


def to_graspnet(
    T_frame_grasp: Float[ArrayLike, "*b 4 4"],
    width: Float[ArrayLike, "*b"],
    geom: HandGeometry,
    score: Float[ArrayLike, "*b"] = 0.0,
    object_id: int | Float[ArrayLike, "*b"] = NO_OBJECT_ID,
    depth: float | None = None,
) -> Float[Array, "*b 17"]:
    """graspnetAPI's 17 columns [score, width, height, depth, R (row-major), t, object_id].

    GraspNet's fingertips lie `depth` ahead of its translation along the approach; ours lie
    pad/2 ahead of the TCP. depth defaults to pad/2, so t = TCP; another depth moves t by
    pad/2 - depth along the approach (same fingertips). height = 2 * hand_height.
    """
    T = _check_pose(T_frame_grasp)
    depth = geom.pad / 2.0 if depth is None else float(depth)
    R = T[..., :3, :3]
    t = T[..., :3, 3] + (geom.pad / 2.0 - depth) * R[..., :, 0]
    lead = T.shape[:-2]
    col = lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float32), lead)[..., None]
    parts = [col(score), col(width), col(2.0 * geom.hand_height), col(depth)]
    parts += [R.reshape(lead + (9,)), t, col(object_id)]
    return jnp.concatenate(parts, axis=-1)


def from_graspnet(
    grasps: Float[ArrayLike, "*b 17"], geom: HandGeometry
) -> tuple[Float[Array, "*b 4 4"], Float[Array, "*b"], Float[Array, "*b"], Float[Array, "*b"]]:
    """(T_frame_grasp, width, score, object_id) from graspnetAPI rows; the TCP is placed so
    the fingertips stay where GraspNet's are (t + (depth - pad/2) * approach)."""
    g = jnp.asarray(grasps, dtype=jnp.float32)
    if g.shape[-1:] != (GRASPNET_COLUMNS,):
        raise InputError(f"GraspNet grasps: expected shape (..., 17), got {g.shape}")
    R = g[..., 4:13].reshape(g.shape[:-1] + (3, 3))
    tcp = g[..., 13:16] + (g[..., 3:4] - geom.pad / 2.0) * R[..., :, 0]
    return make_pose(R, tcp), g[..., 1], g[..., 0], g[..., 16]


def to_contact_graspnet(
    T_frame_grasp: Float[ArrayLike, "*b 4 4"], width: Float[ArrayLike, "*b"]
) -> tuple[Float[Array, "*b 3"], Float[Array, "*b 3"], Float[Array, "*b 3"], Float[Array, "*b"]]:
    """Contact-GraspNet's (contact point, approach, baseline, width).

    The contact point is the -y pad's contact, TCP - width/2 * y; the baseline is +y (from that
    contact toward the other finger); the approach is x.
    """
    T = _check_pose(T_frame_grasp)
    R = T[..., :3, :3]
    w = jnp.broadcast_to(jnp.asarray(width, jnp.float32), T.shape[:-2])
    contact = T[..., :3, 3] - (w[..., None] / 2.0) * R[..., :, 1]
    return contact, R[..., :, 0], R[..., :, 1], w


def from_contact_graspnet(
    contact: Float[ArrayLike, "*b 3"],
    approach: Float[ArrayLike, "*b 3"],
    baseline: Float[ArrayLike, "*b 3"],
    width: Float[ArrayLike, "*b"],
) -> Float[Array, "*b 4 4"]:
    """Our pose from Contact-GraspNet's grasp: TCP = contact + width/2 * baseline, x = the
    approach, y = the baseline made orthogonal to it."""
    R = frame_from_axes(approach, baseline)
    w = jnp.asarray(width, jnp.float32)
    tcp = jnp.asarray(contact, jnp.float32) + (w[..., None] / 2.0) * R[..., :, 1]
    return make_pose(R, tcp)
