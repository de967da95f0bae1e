"""YCB object meshes: the folder layout, its manifest, and the object-level split.

The folder (found through `JAXGRASP_YCB_ROOT`, or made by `jaxgrasp data download-ycb DIR`)
holds one sub-folder per YCB id with `mesh.obj` (the google_16k scan, geometry only) and
`collision_vhacd.obj` (a convex decomposition, one `o` group per part), plus `MANIFEST.json`
listing every object. Meshes are in meters, in the YCB scan frame: z up, z = 0 at the surface
the object stands on, x/y only roughly centred. Collision parts share that frame.

Parsed meshes are cached by (resolved path, mtime, size); every call returns a copy.
"""

from __future__ import annotations

import copy
import difflib
import functools
import hashlib
import json
import os
import re
from importlib import resources
from pathlib import Path

import numpy as np
import trimesh

from jaxgrasp.errors import InputError

ENV_VAR = "JAXGRASP_YCB_ROOT"
MANIFEST_NAME = "MANIFEST.json"
SPLIT_RESOURCE = "ycb_split.json"
SPLITS = ("train", "val", "test")

# The ten real-robot objects of the paper's Table I ("Measuring Uncertainty in Shape Completion
# to Improve Grasp Quality", 2024): YCB id -> the paper's name, as tabulated in the README of
# the YCB data folder, in the paper's column order. The drill box is not in YCB;
# 003_cracker_box is a box of similar size standing in (marked * in the tables).
PAPER_OBJECTS: dict[str, str] = {
    "001_chips_can": "Pringles",
    "003_cracker_box": "Drill box*",
    "006_mustard_bottle": "Mustard",
    "025_mug": "Mug",
    "021_bleach_cleanser": "Cleanser",
    "052_extra_large_clamp": "Clamps",
    "035_power_drill": "Drill",
    "009_gelatin_box": "Jell-o",
    "055_baseball": "Baseball",
    "019_pitcher_base": "Pitcher",
}

_HOW_TO_GET = f"set {ENV_VAR} to a YCB folder or run `jaxgrasp data download-ycb DIR`"
_MAX_CACHED_MESHES = 128


def ycb_root(root: str | os.PathLike | None = None) -> Path:
    """The YCB folder: `root` if given, else $JAXGRASP_YCB_ROOT; it must hold MANIFEST.json."""
    if root is None:
        value = os.environ.get(ENV_VAR, "").strip()
        if not value:
            raise InputError(f"no YCB folder: {ENV_VAR} is not set; {_HOW_TO_GET}")
        root, origin = value, f"{ENV_VAR}={value}"
    else:
        origin = str(root)
    path = Path(root).expanduser()
    if not path.is_dir():
        raise InputError(f"YCB folder {origin} does not exist; {_HOW_TO_GET}")
    if not (path / MANIFEST_NAME).is_file():
        raise InputError(f"YCB folder {origin} has no {MANIFEST_NAME}; {_HOW_TO_GET}")
    return path


def _file_key(path: Path) -> tuple[str, int, int]:
    """Cache key of a file: resolved path, mtime (ns) and size, so edits invalidate it."""
    st = path.stat()
    return str(path.resolve()), st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=8)
def _read_manifest(path: str, _mtime_ns: int, _size: int) -> dict[str, dict]:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"cannot read YCB manifest {path}: {e}") from None
    objects = data.get("objects") if isinstance(data, dict) else None
    if not isinstance(objects, list):
        raise InputError(f"YCB manifest {path} has no 'objects' list")
    out: dict[str, dict] = {}
    for i, entry in enumerate(objects):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise InputError(f"YCB manifest {path}: entry {i} has no 'name'")
        if not isinstance(entry.get("mesh"), str):
            raise InputError(f"YCB manifest {path}: object {entry['name']} has no 'mesh' path")
        out[entry["name"]] = entry
    return out


def load_manifest(root: str | os.PathLike | None = None) -> dict[str, dict]:
    """Manifest entries keyed by object name (see MANIFEST.json: mesh, collision, extents_m...)."""
    path = ycb_root(root) / MANIFEST_NAME
    return copy.deepcopy(_read_manifest(*_file_key(path)))


def ycb_names(root: str | os.PathLike | None = None) -> list[str]:
    """Names of the objects in the manifest, sorted."""
    return sorted(_read_manifest(*_file_key(ycb_root(root) / MANIFEST_NAME)))


def close_matches(name: str, candidates: list[str], n: int = 5) -> list[str]:
    """Candidates that contain `name`, then those difflib finds similar; at most n."""
    low = name.lower()
    subs = [c for c in candidates if low and low in c.lower()]
    fuzzy = difflib.get_close_matches(name, candidates, n=n, cutoff=0.5)
    return list(dict.fromkeys(subs + fuzzy))[:n]


def unknown_name_message(kind: str, name: str, candidates: list[str]) -> str:
    """One-line message for an unknown name, with close matches when there are any."""
    matches = close_matches(name, candidates)
    hint = f"; did you mean {', '.join(matches)}?" if matches else ""
    return f"unknown {kind} {name!r}{hint} ({len(candidates)} known)"


def _entry(name: str, root: str | os.PathLike | None) -> tuple[Path, dict]:
    base = ycb_root(root)
    manifest = _read_manifest(*_file_key(base / MANIFEST_NAME))
    if name not in manifest:
        raise InputError(unknown_name_message("YCB object", name, sorted(manifest)))
    return base, manifest[name]


def _object_file(base: Path, entry: dict, field: str) -> Path:
    rel = entry.get(field)
    if not isinstance(rel, str):
        raise InputError(f"YCB manifest entry {entry['name']} has no {field!r} path")
    path = base / rel
    if not path.is_file():
        raise InputError(f"YCB file missing: {path} (object {entry['name']}); {_HOW_TO_GET}")
    return path


def _verify_sha256(path: Path, expected: str | None) -> None:
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if expected is None or digest != expected:
        raise InputError(
            f"checksum mismatch for {path}: sha256 {digest[:12]}..., manifest says "
            f"{(expected or 'nothing')[:12]}...; the file is corrupt or changed, download it again"
        )


def _check_mesh(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    """Refuse an empty or degenerate mesh (a corrupt or truncated file), naming the file."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"mesh file {path} is corrupt: no vertices or faces after parsing")
    if not np.isfinite(v).all():
        raise InputError(f"mesh file {path} is corrupt: NaN or Inf vertex coordinates")
    if f.min() < 0 or f.max() >= len(v) or not mesh.area > 0.0:
        raise InputError(f"mesh file {path} is corrupt: degenerate faces (zero area)")
    return mesh


def _parse(path: Path, **kwargs):
    try:
        return trimesh.load(str(path), process=False, **kwargs)
    except Exception as e:  # trimesh raises many types on a bad file; all mean "corrupt"
        raise InputError(f"cannot parse mesh file {path}: {type(e).__name__}: {e}") from None


@functools.lru_cache(maxsize=_MAX_CACHED_MESHES)
def _read_mesh(path: str, _mtime_ns: int, _size: int) -> trimesh.Trimesh:
    mesh = _parse(Path(path), force="mesh")
    return _check_mesh(mesh, Path(path))


def _natural_key(text: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


@functools.lru_cache(maxsize=_MAX_CACHED_MESHES)
def _read_parts(path: str, _mtime_ns: int, _size: int) -> tuple[trimesh.Trimesh, ...]:
    # One part per OBJ `o` group (V-HACD writes `o convex_<i>`); a file without groups is
    # split into connected components instead (each convex hull is its own component).
    loaded = _parse(Path(path), split_objects=True, group_material=False)
    if isinstance(loaded, trimesh.Scene) and len(loaded.geometry) > 1:
        parts = [loaded.geometry[k] for k in sorted(loaded.geometry, key=_natural_key)]
        parts = [p for p in parts if isinstance(p, trimesh.Trimesh)]
    else:
        whole = _parse(Path(path), force="mesh")
        parts = list(_check_mesh(whole, Path(path)).split(only_watertight=False))
    if not parts:
        raise InputError(f"mesh file {path} is corrupt: no convex parts found")
    return tuple(_check_mesh(p, Path(path)) for p in parts)


def load_ycb_mesh(
    name: str,
    root: str | os.PathLike | None = None,
    collision: bool = False,
    verify: bool = False,
) -> trimesh.Trimesh:
    """The mesh of YCB object `name` (meters, YCB scan frame, z up) as loaded with process=False.

    collision=True gives the convex decomposition merged into one mesh (not watertight as a
    whole). verify=True checks the file's sha256 against the manifest first.
    """
    base, entry = _entry(name, root)
    field = "collision" if collision else "mesh"
    path = _object_file(base, entry, field)
    if verify:
        _verify_sha256(path, entry.get(f"sha256_{field}"))
    return _read_mesh(*_file_key(path)).copy()


def load_ycb_collision_parts(
    name: str, root: str | os.PathLike | None = None, verify: bool = False
) -> list[trimesh.Trimesh]:
    """The convex parts of YCB object `name`'s collision mesh (meters, same frame as the mesh)."""
    base, entry = _entry(name, root)
    path = _object_file(base, entry, "collision")
    if verify:
        _verify_sha256(path, entry.get("sha256_collision"))
    return [p.copy() for p in _read_parts(*_file_key(path))]


@functools.lru_cache(maxsize=1)
def _read_split() -> dict[str, tuple[str, ...]]:
    text = resources.files("jaxgrasp.data").joinpath(SPLIT_RESOURCE).read_text(encoding="utf-8")
    data = json.loads(text)
    return {s: tuple(data[s]) for s in SPLITS}


def load_split() -> dict[str, list[str]]:
    """The shipped object-level split: {"train": [...], "val": [...], "test": [...]} of YCB ids."""
    return {s: list(names) for s, names in _read_split().items()}


def split_of(name: str) -> str:
    """The split ("train", "val" or "test") that YCB object `name` belongs to."""
    split = _read_split()
    for s, names in split.items():
        if name in names:
            return s
    every = sorted(n for names in split.values() for n in names)
    raise InputError(unknown_name_message("YCB object", name, every))
