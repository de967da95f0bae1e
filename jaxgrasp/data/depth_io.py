"""Depth images as inputs: a 16-bit PNG in millimetres with its intrinsics, or an .npz with
`depth` and `K` (the layout of Contact-GraspNet's test scenes), back-projected into the
camera's frame (OpenCV axes: x right, y down, z along the optical axis; meters).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.data.camera import CameraIntrinsics, backproject
from jaxgrasp.errors import InputError

# Integer depth images store millimetres (RealSense's and Kinect's convention); a 16-bit
# PNG holds up to 65.5 m that way.
DEPTH_UNIT_M = 0.001
NPZ_KEYS = ("depth", "K")


def is_depth_file(path: str | os.PathLike) -> bool:
    """Whether `path` is a depth image this module reads: a .png, or an .npz holding
    `depth` and `K`."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        return True
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return set(NPZ_KEYS) <= set(z.files)
    except Exception:  # unreadable: the cloud reader reports it with the reason
        return False


def _intrinsics(shape, K) -> CameraIntrinsics:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(f"K: expected a finite 3x3 camera matrix, got shape {K.shape}")
    return CameraIntrinsics(width=shape[1], height=shape[0], fx=float(K[0, 0]),
                            fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))  # fmt: skip


def _depth_m(depth: np.ndarray, path: Path) -> np.ndarray:
    """Depth (H, W) in meters: integers are millimetres, floats meters; 0 / NaN = none."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"{path}: depth must be one channel (H, W), got shape {depth.shape}")
    if np.issubdtype(depth.dtype, np.integer):
        return depth.astype(np.float32) * np.float32(DEPTH_UNIT_M)
    out = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if np.nanmax(out, initial=0.0) > 100.0:
        raise InputError(f"{path}: float depth up to {np.nanmax(out):.0f}: looks like "
                         "millimetres; store meters as floats (or millimetres as integers)")
    return out


def read_depth(path: str | os.PathLike, fx=None, fy=None, cx=None, cy=None):
    """(points (N, 3) float32 in the camera frame, m; CameraIntrinsics) of a depth image.

    .png: 16-bit, millimetres; fx, fy, cx, cy (pixels) are required. .npz: `depth` (H, W)
    (floats in meters or integers in millimetres) and `K` (3, 3); fx ... cy, when given,
    replace K's. Pixels without depth (0) are left out. InputError for a missing file,
    missing intrinsics or a malformed image.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    given = (fx, fy, cx, cy)
    if path.suffix.lower() == ".png":
        if any(v is None for v in given):
            raise InputError(f"{path}: a depth PNG needs its intrinsics: pass --fx --fy --cx --cy "
                             "(pixels)")  # fmt: skip
        from PIL import Image

        try:
            with Image.open(path) as im:
                depth = np.asarray(im)
        except Exception as e:  # PIL raises many kinds
            raise InputError(f"{path}: cannot read the PNG ({e})") from None
        if not np.issubdtype(depth.dtype, np.integer) or depth.ndim != 2:
            raise InputError(f"{path}: expected a 16-bit one-channel depth PNG, got "
                             f"{depth.dtype} {depth.shape}")  # fmt: skip
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    else:
        with np.load(path, allow_pickle=False) as z:
            depth, K = z["depth"], np.array(z["K"], np.float64)
        if all(v is not None for v in given):
            K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    depth = _depth_m(depth, path)
    intr = _intrinsics(depth.shape, K)
    points, _ = backproject(depth, intr)
    if len(points) == 0:
        raise InputError(f"{path}: the depth image holds no valid pixel")
    return points.astype(np.float32), intr
