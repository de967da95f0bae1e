"""What the robot sees and which grasps it picks: the perception half of a trial.

At the initial pose the Gen3's wrist camera (its pose from the same kinematic chain as the
simulation, in OpenCV axes) takes one depth image of the settled object: `partial_view` is
`jaxgrasp.perception.observe` from that camera (D4xx-like intrinsics, noise, dropout; the
table removed and the object's cluster kept, as in the dataset's views). `grasps_of_view`
then perceives the cloud (`jaxgrasp.perception.perceive`: the MC completion when a model is
given, the grasps, Algorithm 1); the top grasps come back in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxgrasp.data.camera import CameraIntrinsics, SensorConfig
from jaxgrasp.data.scene import TABLE_PLANE
from jaxgrasp.data.segment import SegmentConfig
from jaxgrasp.grasp.detect import DetectConfig
from jaxgrasp.perception import PerceiveConfig, ViewRejected, observe, perceive
from jaxgrasp.sim import kinematics as kin
from jaxgrasp.sim.arm import initial_pose
from jaxgrasp.sim.scene import Scene

# Fewest object points the pipeline is run on (the completion network's smallest input).
MIN_VIEW_POINTS = 64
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


def camera_pose(scene: Scene) -> np.ndarray:
    """T_world_cam (4, 4) of the wrist camera at the initial pose (OpenCV axes)."""
    return kin.forward_np(scene.camera, initial_pose(scene))


def partial_view(
    scene: Scene,
    T_world_obj,
    rng: np.random.Generator,
    sensor: SensorConfig = DEFAULT_SENSOR,
    intr: CameraIntrinsics = DEFAULT_INTR,
    seg: SegmentConfig = DEFAULT_SEGMENT,
) -> tuple[np.ndarray, np.ndarray]:
    """(partial cloud (M, 3) float32 world frame, T_world_cam) of the object at T_world_obj;
    an empty cloud when the camera sees no object or no table (the robot sees nothing)."""
    T_cam = camera_pose(scene)
    try:
        obs = observe(scene.obj.mesh, T_world_obj, T_cam, rng, sensor, intr, seg,
                      transform_dtype=np.float64)
        return obs.points, T_cam
    except ViewRejected:
        return np.zeros((0, 3), np.float32), T_cam


def grasp_config(scorer: str = "antipodal", **changes) -> PerceiveConfig:
    """The trials' perception: T = 60 MC passes, `scorer` with its paper W_u, the table as
    the support plane (hands reaching below it are removed before scoring; GPD itself has no
    such test); `changes` replace DetectConfig fields."""
    return PerceiveConfig(detect=DetectConfig(scorer=scorer, support_plane=TABLE_PLANE,
                                              **changes))  # fmt: skip


def grasps_of_view(cloud, T_world_cam, num: int, config: PerceiveConfig, completion=None,
                   seed: int = 0, scorer_model=None) -> Perception:  # fmt: skip
    """The `num` best grasps of a partial cloud (world frame), padded to `num`: the cloud
    completed by `completion` (a model; None: the cloud itself, seen from the camera)."""
    poses, widths = np.tile(np.eye(4), (num, 1, 1)), np.zeros(num)
    scores, valid = np.zeros(num), np.zeros(num, bool)
    cloud = np.asarray(cloud, np.float32)
    if len(cloud) < MIN_VIEW_POINTS:
        msg = f"the camera sees {len(cloud)} object points (< {MIN_VIEW_POINTS})"
        return Perception(cloud, T_world_cam, poses, widths, scores, valid, False, msg)
    cam = None if completion is not None else T_world_cam[:3, 3]
    res = perceive(cloud, completion, seed, config, camera_position=cam,
                   scorer_model=scorer_model).grasps  # fmt: skip
    k = min(num, len(res))
    poses[:k], widths[:k], valid[:k] = res.poses[:k], res.widths[:k], True
    scores[:k] = res.scores_uncertainty[:k]
    msg = "" if k else f"no grasp found: {res.message}"
    return Perception(cloud, T_world_cam, poses, widths, scores, valid, completion is not None, msg)
