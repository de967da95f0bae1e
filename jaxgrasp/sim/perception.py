"""What the robot sees and which grasps it picks: the perception half of a trial.

At the initial pose the Gen3's wrist camera (its pose from the same kinematic chain as the
simulation, in OpenCV axes) takes one depth image of the settled object with the project's
camera model (jaxgrasp.data.camera: D4xx-like intrinsics, noise, dropout), the table is
removed and the object cluster kept (jaxgrasp.data.segment) as in the dataset's views. The
pipeline then completes the cloud when a completion checkpoint is given (MC dropout,
jaxgrasp.models.complete) and runs `jaxgrasp.grasp.pipeline.detect_grasps` (candidates,
scorer, Algorithm 1); the top grasps come back in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from jaxgrasp.data.camera import (
    CameraIntrinsics,
    SensorConfig,
    apply_sensor,
    backproject,
    object_window,
    render_depth,
)
from jaxgrasp.data.segment import SegmentConfig, largest_cluster, remove_table
from jaxgrasp.errors import InputError
from jaxgrasp.sim import kinematics as kin
from jaxgrasp.sim.arm import initial_pose
from jaxgrasp.sim.scene import Scene

# Fewest object points the pipeline is run on (the completion network's smallest input).
MIN_VIEW_POINTS = 64
# MC dropout passes (the paper's T).
NUM_MC_SAMPLES = 60
DEFAULT_SENSOR, DEFAULT_INTR, DEFAULT_SEGMENT = SensorConfig(), CameraIntrinsics(), SegmentConfig()


@dataclass(frozen=True)
class Perception:
    """One trial's view and grasps (world frame).

    cloud (M, 3): the segmented partial cloud; T_world_cam (4, 4). poses (G, 4, 4), widths
    (G,), scores (G,) (S' of Algorithm 1 when a std was available, else S), valid (G,) bool
    (fewer than G grasps found: the rest are padding). completed: a completion was used.
    message: why no grasp was found, if so.
    """

    cloud: np.ndarray
    T_world_cam: np.ndarray
    poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    valid: np.ndarray
    completed: bool
    message: str


# The world frame of the scene: the table top is the plane z = 0 (hands reaching below it are
# removed before scoring; GPD itself has no such test).
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)


def camera_pose(scene: Scene) -> np.ndarray:
    """T_world_cam (4, 4) of the wrist camera at the initial pose (OpenCV axes)."""
    return kin.forward_np(scene.camera, initial_pose(scene))


def _segment(pts, depth, rng, sensor: SensorConfig, seg: SegmentConfig) -> np.ndarray:
    sigma = seg.noise_sigmas * sensor.sigma(depth) + sensor.depth_unit
    band = np.maximum(seg.table_threshold, sigma)
    try:
        above = remove_table(pts, rng, band, seg.ransac_iters, seg.max_tilt_deg,
                             seg.min_table_inliers)  # fmt: skip
    except InputError:
        return np.zeros(0, np.int64)
    keep = np.flatnonzero(above)
    if len(keep) == 0:
        return keep
    return keep[largest_cluster(pts[keep], seg.cluster_radius, seg.cluster_min_points,
                                seg.merge_gap)]  # fmt: skip


def partial_view(
    scene: Scene,
    T_world_obj,
    rng: np.random.Generator,
    sensor: SensorConfig = DEFAULT_SENSOR,
    intr: CameraIntrinsics = DEFAULT_INTR,
    seg: SegmentConfig = DEFAULT_SEGMENT,
) -> tuple[np.ndarray, np.ndarray]:
    """(partial cloud (M, 3) float32 world frame, T_world_cam) of the object at T_world_obj."""
    mesh = scene.obj.mesh
    T_cam = camera_pose(scene)
    window = object_window(mesh, T_cam, intr, T_world_obj, seg.roi_margin, seg.roi_min_margin_px)
    if window is None:
        return np.zeros((0, 3), np.float32), T_cam
    depth, normal_dot, _ = render_depth(mesh, T_cam, intr, T_world_mesh=T_world_obj, window=window)
    u0, u1, v0, v1 = window
    depth = apply_sensor(depth[v0:v1, u0:u1], normal_dot[v0:v1, u0:u1], sensor, rng)
    pts_cam, _ = backproject(depth, intr, window)
    pts = (pts_cam @ T_cam[:3, :3].T + T_cam[:3, 3]).astype(np.float32)
    keep = _segment(pts, pts_cam[:, 2], rng, sensor, seg)
    return pts[keep], T_cam


def load_completion(checkpoint=None):
    """(model, message): the given or the shipped completion checkpoint; (None, why) when no
    checkpoint is given and none is shipped (the trials then grasp the partial cloud)."""
    from pathlib import Path

    from jaxgrasp.models import default_checkpoint_dir, load_checkpoint

    if checkpoint is None:
        shipped = default_checkpoint_dir(must_exist=False)
        if not (shipped / "config.json").is_file():
            return None, (
                "no completion checkpoint is shipped with this version: grasps are found on "
                "the partial cloud (pass --checkpoint DIR for the completion)"
            )
        checkpoint = shipped
    model, _, info = load_checkpoint(Path(checkpoint))
    return model, f"completion: {info['name']} ({info['preset']})"


def grasps_of_view(cloud, T_world_cam, num: int, scorer: str = "antipodal", completion=None,
                   seed: int = 0, scorer_weights=None) -> Perception:  # fmt: skip
    """The `num` best grasps of a partial cloud (world frame), padded to `num`."""
    from jaxgrasp.grasp.pipeline import detect_grasps

    poses, widths = np.tile(np.eye(4), (num, 1, 1)), np.zeros(num)
    scores, valid = np.zeros(num), np.zeros(num, bool)
    cloud = np.asarray(cloud, np.float32)
    if len(cloud) < MIN_VIEW_POINTS:
        msg = f"the camera sees {len(cloud)} object points (< {MIN_VIEW_POINTS})"
        return Perception(cloud, T_world_cam, poses, widths, scores, valid, False, msg)
    points, std, cam = cloud, None, T_world_cam[:3, 3]
    if completion is not None:
        from jaxgrasp.models import complete

        result = complete(completion, cloud, jax.random.key(seed), num_samples=NUM_MC_SAMPLES)
        points, std, cam = np.asarray(result.points), np.asarray(result.std), None
    res = detect_grasps(points, std, scorer=scorer, seed=seed, camera_position=cam,
                        scorer_weights=scorer_weights, support_plane=TABLE_PLANE)  # fmt: skip
    k = min(num, len(res))
    poses[:k], widths[:k], valid[:k] = res.poses[:k], res.widths[:k], True
    scores[:k] = res.scores_uncertainty[:k]
    msg = "" if k else f"no grasp found: {res.message}"
    return Perception(cloud, T_world_cam, poses, widths, scores, valid, completion is not None, msg)
