"""Realistic single-view partial clouds of an object on a table, seen by the wrist camera.

`make_partial_view` runs the whole chain a real robot would: the object rests on the table,
the wrist depth camera (camera.py) takes one image, the image is back-projected, the table
is removed by RANSAC and the object kept as the largest Euclidean cluster (segment.py).
The ground truth is a uniform sample of the whole posed surface. Meters, world frame z up
with the table top at z = 0.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass

import numpy as np
import trimesh

from jaxgrasp.data.camera import CameraIntrinsics, SensorConfig
from jaxgrasp.data.observe import (
    DEFAULT_INTRINSICS,
    DEFAULT_SEGMENT,
    DEFAULT_SENSOR,
    ViewRejected,
    observe,
)
from jaxgrasp.data.scene import (
    PlacementConfig,
    ViewConfig,
    mesh_key,
    place_on_table,
    sample_camera,
)
from jaxgrasp.data.segment import SegmentConfig
from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_cloud

# Ground-truth clouds: 8192 points, the completion network's output size (3DSGrasp / PoinTr
# setting: 2048 points in, 8192 out).
N_COMPLETE = 8192
# Fewest object points a usable view must have (the network's input is 2048 after FPS).
MIN_VIEW_POINTS = 256
# The complete cloud is sampled once per mesh in its own frame with this seed (as PCN keeps
# one ground-truth cloud per object) and posed per view: sampling even points is ~30 ms.
COMPLETE_SEED = 0
_COMPLETE_CACHE: dict[tuple[str, int], np.ndarray] = {}
_COMPLETE_CACHE_SIZE = 256
# Default configs (frozen, shared).
DEFAULT_VIEW = ViewConfig()
DEFAULT_PLACEMENT = PlacementConfig()


@dataclass
class PartialView:
    """One view of one object.

    partial_world (M,3) float32 and partial_cam (M,3) float32: the segmented object points
    in the world and camera frames; T_world_cam, T_world_obj (4,4) float64; complete_world
    (S,3) float32: uniform samples of the whole posed surface; view_params (7,) float32,
    columns scene.VIEW_PARAM_NAMES; name: the object's name; n_raw: valid depth pixels
    (table included) before segmentation.
    """

    partial_world: np.ndarray
    partial_cam: np.ndarray
    T_world_cam: np.ndarray
    T_world_obj: np.ndarray
    complete_world: np.ndarray
    view_params: np.ndarray
    name: str
    n_raw: int


@contextlib.contextmanager
def _quiet(logger: logging.Logger):
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def complete_cloud(mesh: trimesh.Trimesh, n: int = N_COMPLETE) -> np.ndarray:
    """Exactly `n` near-evenly spaced surface points (n,3) float64 in the mesh's frame.

    trimesh's sample_surface_even (area-uniform samples thinned by a minimum spacing) with
    a fixed seed; if thinning leaves fewer than n, the spacing is shrunk and it is redone.
    Cached per mesh content and n.
    """
    key = (mesh_key(mesh), n)
    if key not in _COMPLETE_CACHE:
        radius = np.sqrt(mesh.area / (3 * n))
        for _ in range(8):
            # a short draw is expected here and redone: silence trimesh's warning about it
            with _quiet(trimesh.sample.log):
                pts, _ = trimesh.sample.sample_surface_even(mesh, n, radius, seed=COMPLETE_SEED)
            if len(pts) >= n:
                break
            radius *= 0.8
        if len(pts) < n:  # a degenerate mesh: plain area-uniform samples
            pts, _ = trimesh.sample.sample_surface(mesh, n, seed=COMPLETE_SEED)
        if len(_COMPLETE_CACHE) >= _COMPLETE_CACHE_SIZE:
            _COMPLETE_CACHE.pop(next(iter(_COMPLETE_CACHE)))
        _COMPLETE_CACHE[key] = np.asarray(pts[:n], dtype=np.float64)
    return _COMPLETE_CACHE[key]


def _check_mesh(mesh) -> None:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError("make_partial_view: expected a non-empty trimesh.Trimesh")
    check_cloud(mesh.vertices, name="mesh vertices", min_points=3)


def make_partial_view(
    mesh: trimesh.Trimesh,
    rng: np.random.Generator,
    name: str = "",
    view_cfg: ViewConfig = DEFAULT_VIEW,
    sensor_cfg: SensorConfig = DEFAULT_SENSOR,
    intr: CameraIntrinsics = DEFAULT_INTRINSICS,
    n_complete: int = N_COMPLETE,
    min_points: int = MIN_VIEW_POINTS,
    place_cfg: PlacementConfig = DEFAULT_PLACEMENT,
    seg_cfg: SegmentConfig = DEFAULT_SEGMENT,
) -> PartialView:
    """One realistic partial view of `mesh` (meters, resting frame, min z = 0).

    Places the object on the table, samples a camera, renders depth, applies the sensor,
    back-projects, removes the table (RANSAC) and keeps the object cluster. The result is
    a deterministic function of the mesh and the state of `rng`. Raises ViewRejected
    (see its reasons) for an unusable view and InputError for a bad mesh.
    """
    _check_mesh(mesh)
    T_world_obj = place_on_table(mesh, rng, place_cfg)
    v_world = trimesh.transform_points(mesh.vertices, T_world_obj)
    target = v_world.min(axis=0) / 2 + v_world.max(axis=0) / 2
    T_world_cam, view_params = sample_camera(rng, target, view_cfg)
    obs = observe(mesh, T_world_obj, T_world_cam, rng, sensor_cfg, intr, seg_cfg,
                  require_visible=True)  # fmt: skip
    if len(obs.points) < min_points:
        raise ViewRejected("too_few_points", f"{len(obs.points)} object points < {min_points}")
    complete = trimesh.transform_points(complete_cloud(mesh, n_complete), T_world_obj)
    return PartialView(
        partial_world=obs.points,
        partial_cam=obs.points_cam,
        T_world_cam=T_world_cam,
        T_world_obj=T_world_obj,
        complete_world=complete.astype(np.float32),
        view_params=view_params,
        name=name,
        n_raw=obs.n_raw,
    )
