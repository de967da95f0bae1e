"""Completion files (.npz, the "Completion file" of docs/contracts.md): their arrays, reading
them, and reading the input of `jaxgrasp grasp` (a completion file or a raw cloud). Making
them from cloud files is `perception.complete_files`."""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from jaxgrasp.errors import InputError


def completion_arrays(
    result, seed: int, num_samples: int, checkpoint_info: dict, std_kind: str = "point"
) -> dict:
    """The arrays of a completion file from a CompletionResult (all in the caller's frame)."""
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
        "std_kind": np.array(std_kind),
    }
    if result.samples is not None:
        out["samples"] = np.asarray(result.samples, np.float16)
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


def read_grasp_input(path: str | os.PathLike, min_points: int = 2):
    """(points (N, 3), std (N,) or None, is_completion) of the input of `jaxgrasp grasp`, in
    meters and the file's frame: a completion .npz gives its MC mean points and per-point
    std; a raw cloud (.ply, .pcd, .npy, .npz) its points and std None (unknown). InputError
    for a missing or malformed file, or fewer than `min_points` points."""
    from jaxgrasp.data.cloud_io import read_cloud
    from jaxgrasp.validate import check_cloud

    path = Path(path)
    if not is_completion_file(path):
        return read_cloud(path, min_points=min_points), None, False
    data = load_completion(path)
    points = check_cloud(data["points"], f"{path}: points", min_points=min_points)
    std = np.asarray(data["std"], np.float32)
    if std.shape != (len(points),):
        raise InputError(f"{path}: std has shape {std.shape}, expected ({len(points)},)")
    return points, std, True
