"""Reading point clouds from .ply, .pcd, .npy and .npz files (meters, the file's frame)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_cloud

CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".npz")
# .npz keys tried in order: a completion file, a partial-view file, a plain cloud.
_NPZ_KEYS = ("partial", "points", "xyz", "cloud")


def read_cloud(path: str | os.PathLike, min_points: int = 2) -> np.ndarray:
    """The (N, 3) float32 points of a cloud file; InputError for a missing, unreadable or
    malformed file, or a bad cloud (see jaxgrasp.validate.check_cloud)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"{path}: unknown cloud format, expected one of {CLOUD_SUFFIXES}")
    try:
        points = {".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy, ".npz": _read_npz}[
            suffix
        ](path)
    except InputError:
        raise
    except Exception as e:  # parsers raise many kinds; the user needs the file and reason
        raise InputError(f"{path}: cannot read the cloud ({e})") from None
    return check_cloud(points, name=str(path), min_points=min_points)


def _read_npy(path: Path) -> np.ndarray:
    return np.load(path, allow_pickle=False)


def _read_npz(path: Path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        for key in _NPZ_KEYS:
            if key in z.files:
                return z[key]
        shaped = [k for k in z.files if z[k].ndim == 2 and z[k].shape[-1] == 3]
        if len(shaped) == 1:
            return z[shaped[0]]
    raise InputError(f"{path}: no (N, 3) array named one of {_NPZ_KEYS}")


def _read_ply(path: Path) -> np.ndarray:
    import trimesh

    geom = trimesh.load(path, process=False)
    if not hasattr(geom, "vertices"):
        raise InputError(f"{path}: holds no vertices")
    return np.asarray(geom.vertices)


def _read_pcd(path: Path) -> np.ndarray:
    """PCL's .pcd (ascii or binary; fields x y z, float32/float64), as PCL writes them."""
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.index(b"\n", pos)
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    n = int(header["POINTS"][0])
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"{path}: the .pcd has no x y z fields ({fields})")
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        table = np.loadtxt(raw[pos:].decode("ascii").splitlines(), ndmin=2)
        cols = np.cumsum([0] + counts)
        return np.stack([table[:, cols[fields.index(a)]] for a in "xyz"], axis=1)[:n]
    if kind != "binary":
        raise InputError(f"{path}: .pcd DATA {kind} is not supported (ascii or binary)")
    codes = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(f, f"<{codes[t]}{s}", (c,)) for f, s, t, c in
                      zip(fields, sizes, types, counts, strict=True)])  # fmt: skip
    rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
    return np.stack([rec[a][:, 0] for a in "xyz"], axis=1).astype(np.float64)
