"""Ground-truth grasp labels on hand-built meshes whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, frame_from_axes, make_pose
from jaxgrasp.scorer_training import labels as L

GEOM = ROBOTIQ_2F85
# A 1 cm plate, faces at x = +-5 mm: thin enough for the open hand (85 mm) to close on it at
# tilts up to 65 degrees with every finger ray starting outside.
PLATE = trimesh.creation.box((0.01, 0.2, 0.1))
BOX = trimesh.creation.box((0.05, 0.06, 0.10))


def pose(approach, closing, tcp):
    return np.asarray(make_pose(np.asarray(frame_from_axes(approach, closing)), tcp), np.float64)


def tilted(theta_deg):
    """A grasp on the plate whose closing line makes `theta_deg` with the face normals."""
    t = math.radians(theta_deg)
    return pose([0.0, 1.0, 0.0], [math.cos(t), 0.0, math.sin(t)], [0.0, -0.05, 0.0])


def expected_level(theta_deg):
    """Smallest mu of MU_LIST with atan(mu) >= theta (Nguyen), inf if none."""
    ok = [mu for mu in L.MU_LIST if math.degrees(math.atan(mu)) >= theta_deg]
    return min(ok) if ok else math.inf


TILTS = (0, 10, 23, 25, 35, 45, 52, 60, 65)


@pytest.fixture(scope="module")
def tilt_labels():
    return L.label_grasps(PLATE, np.stack([tilted(t) for t in TILTS]), GEOM)


def test_opposite_faces_are_antipodal_and_force_closure_at_lowest_mu():
    across_x = pose([0, 0, -1], [1, 0, 0], [0, 0, 0.03])  # top-down, 5 cm across
    across_y = pose([1, 0, 0], [0, 1, 0], [-0.01, 0, 0])  # from the side, 6 cm across
    lab = L.label_grasps(BOX, np.stack([across_x, across_y]), GEOM)
    assert lab.gpd.all() and lab.contacts.all() and not lab.collides.any()
    assert np.all(lab.level == min(L.MU_LIST))
    # Two antipodal point contacts, 8-edge cones of radius mu: the hull of the two octagons
    # is a prism whose side faces lie mu cos(pi / 8) from the origin.
    np.testing.assert_allclose(lab.canny, 0.4 * math.cos(math.pi / 8), rtol=1e-9)
    assert np.all(lab.pointnet_class == L.GOOD)


def test_levels_follow_the_friction_angle(tilt_labels):
    np.testing.assert_array_equal(tilt_labels.level, [expected_level(t) for t in TILTS])
    assert tilt_labels.contacts.all() and not tilt_labels.collides.any()


def test_pointnetgpd_classes_are_monotone_in_mu(tilt_labels):
    cls = tilt_labels.pointnet_class
    assert np.all(np.diff(cls) <= 0)  # a steeper closing line is never a better class
    # mu 0.4/0.45 good; 0.5 (with its Canny term) and 0.8 middle; 1.2 and up, or none, bad.
    np.testing.assert_array_equal(cls, [2, 2, 2, 1, 1, 0, 0, 0, 0])
    assert np.all(tilt_labels.canny[np.isfinite(tilt_labels.level)] > 0)


def test_gpd_label_needs_normals_within_20_degrees(tilt_labels):
    np.testing.assert_array_equal(tilt_labels.gpd, [t <= 10 for t in TILTS])


def test_steep_closing_on_an_edge_is_negative():
    # The closing line crosses the box's vertical edge region at 45 degrees: contacts on
    # the x faces with normals 45 degrees off the line.
    d = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0]
    steep = pose([0, 0, -1], d, [0, 0, 0.03])
    corner = pose([1, 1, 0], [-1, 1, 0], [-0.025, -0.03, 0.0])  # on the edge itself
    lab = L.label_grasps(BOX, np.stack([steep, corner]), GEOM)
    assert not lab.gpd.any()
    assert lab.level[0] == expected_level(45.0) and lab.pointnet_class[0] == L.BAD
    assert lab.pointnet_class[1] == L.BAD and not lab.collides.any()


def test_a_finger_inside_the_object_is_a_collision():
    inside = pose([0, 0, -1], [1, 0, 0], [0.03, 0, 0.03])  # the -x finger starts in the box
    above = pose([0, 0, -1], [1, 0, 0], [0, 0, 0.2])  # nothing between the fingers
    lab = L.label_grasps(BOX, np.stack([inside, above]), GEOM)
    np.testing.assert_array_equal(lab.collides, [True, False])
    assert not lab.gpd.any() and not lab.contacts.any()
    assert np.all(np.isinf(lab.level)) and np.all(lab.pointnet_class == L.BAD)


def test_batch_equals_one_at_a_time(tilt_labels):
    poses = np.stack([tilted(t) for t in TILTS])
    for i in (0, 3, 8):
        one = L.label_grasps(PLATE, poses[i : i + 1], GEOM)
        assert one.gpd[0] == tilt_labels.gpd[i]
        assert one.level[0] == tilt_labels.level[i]
        assert one.canny[0] == pytest.approx(tilt_labels.canny[i], abs=1e-12)


def test_ferrari_canny_matches_qhull():
    rng = np.random.default_rng(0)
    n1 = rng.normal(size=(20, 3)) * 0.3 + [-1, 0, 0]
    n2 = rng.normal(size=(20, 3)) * 0.3 + [1, 0, 0]
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
    axis = np.tile([1.0, 0.0, 0.0], (20, 1))
    forces, _ = L.contact_forces(n1, n2, axis, np.full(20, 0.8))
    ours = L.ferrari_canny_force_only(forces)
    for f, q in zip(forces, ours, strict=True):
        hull = ConvexHull(f)
        offsets = hull.equations[:, 3]  # unit outward normals: n . x + offset <= 0 inside
        want = -offsets.max() if np.all(offsets < 0) else 0.0
        assert q == pytest.approx(max(want, 0.0), abs=1e-9)
    assert (ours > 0).sum() >= 10  # the test covers the interior case


def test_force_closure_level_of_hand_built_contacts():
    p1, p2 = np.array([[0.0, 0, 0]] * 3), np.array([[0.05, 0, 0]] * 3)
    angles = np.radians([0.0, 30.0, 70.0])
    n1 = np.stack([-np.cos(angles), np.sin(angles), 0 * angles], axis=1)
    n2 = np.tile([1.0, 0, 0], (3, 1))
    np.testing.assert_array_equal(L.force_closure_level(p1, n1, p2, n2), [0.4, 0.8, np.inf])
    # The sign of a normal does not matter (dex-net's use_abs_value).
    np.testing.assert_array_equal(L.force_closure_level(p1, -n1, p2, -n2), [0.4, 0.8, np.inf])


def test_class_thresholds():
    s = [0.4, 0.5, 0.5037, 1.19, 1.2, 2.0, np.inf]
    np.testing.assert_array_equal(L.pointnetgpd_class(s), [2, 2, 1, 1, 0, 0, 0])


def test_bad_input():
    with pytest.raises(InputError):
        L.label_grasps(BOX, np.zeros((3, 3, 3)), GEOM)
    with pytest.raises(InputError):
        L.LabelConfig(mu_list=(0.4, 0.8))
    assert len(L.label_grasps(BOX, np.zeros((0, 4, 4)), GEOM).gpd) == 0
