"""What the command line takes in, checked once: the up direction, a camera pose, and
whether an input is one object or a scene to segment.

A cloud is taken as a scene (a table and objects, `perception.perceive_scene`) when it is a
depth image, when --scene yes says so, or, with --scene auto, when it spans more than any
object the gripper can take (`validate.MAX_OBJECT_EXTENT_M`). One object's cloud must have
an object's size (`validate.object_extent_problem` says what is wrong otherwise).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.validate import MAX_OBJECT_EXTENT_M, check_vector3, object_extent_problem

UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
SCENE_MODES = ("auto", "yes", "no")


def up_vector(up) -> np.ndarray | None:
    """The unit up direction of `--up`: 3 numbers, or an axis name ("+z", "-y", ...);
    None when not given. InputError for anything else or a zero vector."""
    if up is None:
        return None
    tokens = [up] if isinstance(up, str) else list(up)
    if len(tokens) == 1 and str(tokens[0]) in UP_AXES:
        v = np.zeros(3)
        v["xyz".index(tokens[0][1])] = 1.0 if tokens[0][0] == "+" else -1.0
        return v
    try:
        v = check_vector3([float(t) for t in tokens], "--up")
    except (TypeError, ValueError):
        raise InputError(f"--up: expected 3 numbers or one of {', '.join(UP_AXES)}, "
                         f"got {' '.join(map(str, tokens))}") from None  # fmt: skip
    if np.linalg.norm(v) < 1e-9:
        raise InputError("--up: the zero vector has no direction")
    return (v / np.linalg.norm(v)).astype(np.float64)


def read_camera_pose(path: str | os.PathLike | None) -> np.ndarray | None:
    """T_world_cam (4, 4) from a .npy or a text file of 16 numbers (row-major), for a cloud
    in the camera's frame: up is then its third row's rotation part."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--camera-pose {path}: no such file")
    try:
        T = np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
        T = np.asarray(T, np.float64).reshape(4, 4)
    except (OSError, ValueError) as e:
        raise InputError(f"--camera-pose {path}: expected a 4x4 pose ({e})") from None
    R = T[:3, :3]
    if not np.isfinite(T).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise InputError(f"--camera-pose {path}: the rotation part is not a rotation")
    return T


def resolve_up(up, camera_pose) -> np.ndarray | None:
    """--up, else the camera pose's up (world z in the camera frame), else None."""
    v = up_vector(up)
    if v is None and camera_pose is not None:
        v = camera_pose[2, :3] / np.linalg.norm(camera_pose[2, :3])
    return v


def is_scene(points, kind: str, mode: str) -> bool:
    """Whether an input goes through scene segmentation (module docstring)."""
    if mode not in SCENE_MODES:
        raise InputError(f"--scene: expected one of {', '.join(SCENE_MODES)}, got {mode!r}")
    if kind == "completion":
        if mode == "yes":
            raise InputError("--scene: a completion file holds one object already")
        return False
    if mode != "auto":
        return mode == "yes"
    if kind == "depth":
        return True
    pts = np.asarray(points)
    return float((pts.max(0) - pts.min(0)).max()) > MAX_OBJECT_EXTENT_M


def check_object(points, name: str) -> None:
    """InputError when a cloud given as one object does not have an object's size."""
    problem = object_extent_problem(points, name)
    if problem is not None:
        raise InputError(problem)
