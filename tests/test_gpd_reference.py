"""jaxgrasp.experiments.gpd_reference: GPD's recorded runs and the "same grasp" overlap."""

import numpy as np
import pytest

from jaxgrasp.data.cloud_io import read_cloud
from jaxgrasp.errors import InputError
from jaxgrasp.experiments.gpd_reference import (
    VOXEL_M,
    camera_of,
    found,
    gpd_candidates,
    gpd_voxelize,
    read_hand,
    read_runs,
    reference_cloud,
    reference_dir,
    same_hand,
)
from jaxgrasp.grasp.gripper import GPD_2F85_REFERENCE, GPD_DEFAULT


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def _found_one(pos_b, rot_b, pos_tol=0.01, angle_tol=15.0) -> bool:
    """Whether the hand at the origin with the identity rotation is found among b's hands."""
    hit = found(np.zeros((1, 3)), np.eye(3)[None], np.asarray(pos_b, float)[None],
                np.asarray(rot_b, float)[None], pos_tol, angle_tol)  # fmt: skip
    assert hit.shape == (1,) and hit.dtype == bool
    return bool(hit[0])


def test_found_matches_within_tolerance():
    assert _found_one([0.005, 0.004, 0.0], _rot_z(10.0))  # 6.4 mm, 10 deg


def test_found_misses_by_position():
    assert not _found_one([0.012, 0.0, 0.0], np.eye(3))  # 1.2 cm off, same rotation
    assert _found_one([0.012, 0.0, 0.0], np.eye(3), pos_tol=0.015)


def test_found_misses_by_angle():
    # approach and closing axis both 20 deg off (a turn about the hand axis)
    assert not _found_one([0.0, 0.0, 0.0], _rot_z(20.0))
    # approach kept, closing axis 20 deg off (a turn about the approach)
    assert not _found_one([0.0, 0.0, 0.0], _rot_x(20.0))
    assert _found_one([0.0, 0.0, 0.0], _rot_x(20.0), angle_tol=25.0)


def test_found_closing_axis_up_to_sign_not_the_approach():
    # the hand turned half round its approach: closing and hand axes flipped, the same grasp
    assert _found_one([0.0, 0.0, 0.0], _rot_x(180.0))
    # the approach reversed is another grasp
    assert not _found_one([0.0, 0.0, 0.0], np.diag([-1.0, -1.0, 1.0]))


def test_found_per_candidate_and_empty_sets():
    pos_a = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    rot_a = np.stack([np.eye(3), np.eye(3)])
    pos_b = np.array([[0.1, 0.003, 0.0], [0.5, 0.0, 0.0]])
    rot_b = np.stack([_rot_x(180.0), np.eye(3)])
    np.testing.assert_array_equal(found(pos_a, rot_a, pos_b, rot_b, 0.01, 15.0), [False, True])
    np.testing.assert_array_equal(found(pos_a, rot_a, pos_b[:0], rot_b[:0], 0.01, 15.0),
                                  [False, False])  # fmt: skip
    assert found(pos_a[:0], rot_a[:0], pos_b, rot_b, 0.01, 15.0).shape == (0,)


def test_gpd_voxelize_snaps_to_cell_corners_once_each_in_first_seen_order():
    lo = np.array([0.1, -0.2, 0.3], np.float32)
    # cells (in 3 mm steps from the minimum corner lo): 2, 0, 1, 0 again, 1 again along x
    offsets = np.array([[0.0071, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0041, 0.0011, 0.0005],
                        [0.0012, 0.0023, 0.0029], [0.0035, 0.0002, 0.0001]],
                       np.float32)  # fmt: skip
    out = gpd_voxelize(lo + offsets)
    cell = np.float32(VOXEL_M)
    expected = lo + cell * np.array([[2, 0, 0], [0, 0, 0], [1, 0, 0]], np.float32)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, expected.astype(np.float32))


def test_read_hand_of_a_cfg(tmp_path):
    cfg = tmp_path / "hand.cfg"
    cfg.write_text(
        "# a GPD hand file\n"
        "finger_width = 0.01\n"
        "hand_outer_diameter = 0.105  # aperture 0.085 + 2 fingers\n"
        "hand_depth = 0.06\n"
        "hand_height = 0.02\n"
        "init_bite = 0.01\n"
        "\n"
        "deepen_hand = 1\n"  # not a hand parameter: ignored
    )
    hand = read_hand(cfg)
    assert hand.hand_outer_diameter == 0.105 and hand.max_aperture == 0.085
    assert same_hand(hand, GPD_2F85_REFERENCE) and not same_hand(hand, GPD_DEFAULT)


def test_reference_dir_says_what_is_missing(tmp_path):
    with pytest.raises(InputError, match="JAXGRASP_GPD_ROOT"):
        reference_dir(tmp_path)


def test_reference_runs_read_back(gpd_root):
    ref = reference_dir(gpd_root)
    runs = read_runs(ref)
    assert same_hand(read_hand(ref / "hand_geometry_2f85.cfg"), GPD_2F85_REFERENCE)
    pcds = {}
    for run in runs:
        pcds.setdefault(run["pcd"], run)
    assert len(pcds) == 20  # 10 objects, a single view and a full cloud each
    for run in pcds.values():
        raw = read_cloud(ref / run["pcd"])
        assert raw.dtype == np.float32 and raw.shape == (run["counts"]["points_loaded"], 3)
        if run["cloud"] == "full":
            assert raw.shape == (8192, 3)
        points = reference_cloud(ref, run)
        # GPD keeps some repeats of a cell (its set's comparator), so it keeps at least as many
        assert 0 < len(points) <= run["counts"]["points_voxelized"]
        assert camera_of(run).shape == (3,)
    pos, rot, samples = gpd_candidates(ref, runs[0])
    assert pos.shape == samples.shape == (len(pos), 3) and rot.shape == (len(pos), 3, 3)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-4)
