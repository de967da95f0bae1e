"""One depth view of an object on the table, as a robot's wrist camera sees it.

`observe` is the whole sensing chain, written once: ray-cast depth of the posed mesh and the
table (camera.py), the sensor model (noise, quantisation, dropout), back-projection, the
world frame, then table removal by RANSAC and the object's cluster (segment.py). Dataset
views (`views.make_partial_view`) and the simulated trials (`jaxgrasp.sim`) both call it.
Meters; world frame z up with the table top at z = 0; camera poses in OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from jaxgrasp.data.camera import (
    HIT_OBJECT,
    CameraIntrinsics,
    SensorConfig,
    apply_sensor,
    backproject,
    object_window,
    render_depth,
)
from jaxgrasp.data.segment import SegmentConfig, largest_cluster, remove_table
from jaxgrasp.errors import InputError

DEFAULT_SENSOR = SensorConfig()
DEFAULT_INTRINSICS = CameraIntrinsics()
DEFAULT_SEGMENT = SegmentConfig()


class ViewRejected(Exception):
    """A view that is not usable; `reason` is a short machine-readable tag.

    Reasons: object_out_of_view, object_clipped (touches the image border),
    object_out_of_range (parts nearer or farther than the sensor range), table_not_found,
    too_few_points.
    """

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class Observation:
    """The segmented object points of one depth view.

    points (M, 3) float32 world frame and points_cam (M, 3) float32 camera frame: the
    object's points; T_world_cam (4, 4) float64; n_raw: valid depth pixels (table
    included) before segmentation.
    """

    points: np.ndarray
    points_cam: np.ndarray
    T_world_cam: np.ndarray
    n_raw: int


def _check_visibility(hit_id, depth, sensor: SensorConfig) -> None:
    """Raise ViewRejected unless the whole object lies inside the image and the range."""
    obj = hit_id == HIT_OBJECT
    if not obj.any():
        raise ViewRejected("object_out_of_view", "no pixel sees the object")
    border = obj[0].any() or obj[-1].any() or obj[:, 0].any() or obj[:, -1].any()
    if border:
        raise ViewRejected("object_clipped", "the object touches the image border")
    z = depth[obj]
    if z.min() < sensor.min_depth or z.max() > sensor.max_depth:
        raise ViewRejected("object_out_of_range", f"object depth {z.min():.3f}-{z.max():.3f} m")


def segment_object(points, depth, rng, sensor: SensorConfig, seg: SegmentConfig) -> np.ndarray:
    """Indices (K,) of the object's points in a back-projected view (world frame, z up):
    the table removed by RANSAC within each point's noise band, then the main cluster and
    those near it. ViewRejected("table_not_found") when RANSAC finds no table."""
    sigma = seg.noise_sigmas * sensor.sigma(depth) + sensor.depth_unit
    band = np.maximum(seg.table_threshold, sigma)
    try:
        above = remove_table(points, rng, band, seg.ransac_iters, seg.max_tilt_deg,
                             seg.min_table_inliers)  # fmt: skip
    except InputError as e:
        raise ViewRejected("table_not_found", str(e)) from None
    keep = np.flatnonzero(above)
    if len(keep) == 0:
        return keep
    return keep[largest_cluster(points[keep], seg.cluster_radius, seg.cluster_min_points,
                                seg.merge_gap)]  # fmt: skip


def observe(
    mesh: trimesh.Trimesh,
    T_world_obj: np.ndarray,
    T_world_cam: np.ndarray,
    rng: np.random.Generator,
    sensor: SensorConfig = DEFAULT_SENSOR,
    intr: CameraIntrinsics = DEFAULT_INTRINSICS,
    seg: SegmentConfig = DEFAULT_SEGMENT,
    require_visible: bool = False,
    transform_dtype=np.float32,
) -> Observation:
    """One depth view of `mesh` (its own frame) at T_world_obj on the table z = 0, seen from
    T_world_cam: render -> sensor -> back-project -> world frame -> segment.

    With seg.roi_margin set, only the window around the object's projected box is rendered
    (ViewRejected "object_out_of_view" when that box lies outside the image).
    require_visible: also reject views whose object touches the image border or the range
    limits (a dataset wants whole objects; a robot takes what it sees). transform_dtype: the
    arithmetic of the camera-to-world transform, np.float32 (the dataset views': float32
    holds world coordinates within 3 m to ~0.2 um, far below the sensor noise) or np.float64
    (the trials': rounded to float32 once); the two differ by at most a float32 ulp, kept
    apart so that each gives the points it always gave. The rng draws, in order: the
    sensor's noise and dropout, then RANSAC's samples.
    """
    T_world_cam = np.asarray(T_world_cam, np.float64)
    window = None
    if seg.roi_margin is not None:
        window = object_window(mesh, T_world_cam, intr, T_world_obj, seg.roi_margin,
                               seg.roi_min_margin_px)  # fmt: skip
        if window is None:
            raise ViewRejected("object_out_of_view", "the object's box is outside the image")
    depth, normal_dot, hit_id = render_depth(mesh, T_world_cam, intr, T_world_mesh=T_world_obj,
                                             window=window)  # fmt: skip
    if require_visible:
        _check_visibility(hit_id, depth, sensor)
    if window is not None:
        u0, u1, v0, v1 = window
        depth, normal_dot = depth[v0:v1, u0:u1], normal_dot[v0:v1, u0:u1]
    depth = apply_sensor(depth, normal_dot, sensor, rng)
    pts_cam, _ = backproject(depth, intr, window)
    R, t = T_world_cam[:3, :3].astype(transform_dtype), T_world_cam[:3, 3].astype(transform_dtype)
    pts = (pts_cam @ R.T + t).astype(np.float32)
    keep = segment_object(pts, pts_cam[:, 2], rng, sensor, seg)
    return Observation(pts[keep], pts_cam[keep], T_world_cam, len(pts_cam))
