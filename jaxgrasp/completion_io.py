"""Completion files (.npz, the "Completion file" of docs/contracts.md): their arrays, reading
them, and reading the input of `jaxgrasp grasp` (a completion file or a raw cloud). Making
them from cloud files is `perception.complete_files`."""

from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from jaxgrasp.errors import InputError


def completion_arrays(
    result, seed: int, num_samples: int, checkpoint_info: dict, std_kind: str = "paper",
    support_plane=None,
) -> dict:
    """The arrays of a completion file from a CompletionResult (all in the caller's frame);
    support_plane (4,): the table of a scene the object was found on, kept for its grasps."""
    from jaxgrasp.models.inference import STD_ALIASES

    out = {
        "points": np.asarray(result.points, np.float32),
        "std": np.asarray(result.std, np.float32),
        "is_input": np.asarray(result.is_input, bool),
        "partial": np.asarray(result.partial, np.float32),
        "num_samples": np.array(num_samples),
        "seed": np.array(seed),
        "checkpoint": np.array(f"{checkpoint_info['name']} sha256:{checkpoint_info['sha256']}"),
        "norm_center": np.asarray(result.norm_center, np.float32),
        "norm_scale": np.asarray(result.norm_scale, np.float32),
        "norm_rotation": np.asarray(getattr(result, "norm_rotation", np.eye(3)), np.float32),
        "std_kind": np.array(STD_ALIASES.get(std_kind, std_kind)),  # one name a kind
    }
    if result.samples is not None:
        out["samples"] = np.asarray(result.samples, np.float16)
    if support_plane is not None:
        out["support_plane"] = np.asarray(support_plane, np.float32)
    return out


def load_completion(path: str | os.PathLike) -> dict:
    """The arrays of a completion file; InputError for a missing or malformed one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise InputError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    missing = {"points", "std", "is_input"} - set(data)
    if missing:
        raise InputError(f"{path}: not a completion file, missing {sorted(missing)}")
    return data


_COMPLETION_KEYS = {"points", "std", "is_input"}


def is_completion_file(path: str | os.PathLike) -> bool:
    """Whether `path` is an .npz holding a completion's points, std and is_input."""
    path = Path(path)
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return _COMPLETION_KEYS <= set(z.files)
    except Exception:  # unreadable: read_cloud reports it with the reason
        return False


@dataclasses.dataclass(frozen=True)
class GraspInput:
    """The input of `jaxgrasp grasp` or `complete`, in meters and the file's frame.

    points (N, 3); std (N,) or None (not a completion); kind: "completion", "cloud" or
    "depth" (a depth image, back-projected: the camera's frame); support_plane (4,) or None:
    the table a scene's completion file was completed on."""

    points: np.ndarray
    std: np.ndarray | None
    kind: str
    support_plane: np.ndarray | None = None


def read_grasp_input(path: str | os.PathLike, min_points: int = 2, fx=None, fy=None,
                     cx=None, cy=None) -> GraspInput:  # fmt: skip
    """A completion .npz (its MC mean points and per-point std), a depth image (.png, or
    .npz with depth and K: `data.depth_io.read_depth`, fx ... cy its intrinsics) or a raw
    cloud (.ply, .pcd, .npy, .npz). InputError for a missing or malformed file, or fewer than
    `min_points` points."""
    from jaxgrasp.data.cloud_io import read_cloud
    from jaxgrasp.data.depth_io import is_depth_file, read_depth
    from jaxgrasp.validate import check_cloud

    path = Path(path)
    if is_depth_file(path):
        points, _ = read_depth(path, fx, fy, cx, cy)
        return GraspInput(check_cloud(points, str(path), min_points), None, "depth")
    if not is_completion_file(path):
        return GraspInput(read_cloud(path, min_points=min_points), None, "cloud")
    data = load_completion(path)
    points = check_cloud(data["points"], f"{path}: points", min_points=min_points)
    std = np.asarray(data["std"], np.float32)
    if std.shape != (len(points),):
        raise InputError(f"{path}: std has shape {std.shape}, expected ({len(points)},)")
    plane = data.get("support_plane")
    return GraspInput(points, std, "completion", None if plane is None else np.asarray(plane))
