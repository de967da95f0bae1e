"""The one object registry: every object the package can use, by name.

Four sources, tried in this order:
- "file": a path to your own mesh file (.obj, .ply, .stl, .off, .glb, .gltf), in meters,
- "builtin": a fixed shape of `jaxgrasp.data.procedural` (`builtin_names()`),
- "procedural": `proc_<family>_<seed>`, a generated shape of that family and seed,
- "ycb": a YCB id (e.g. `025_mug`) from the folder in $JAXGRASP_YCB_ROOT (or `ycb_root`).

Built-in, procedural and YCB meshes are in meters, z up, resting on z = 0 in their own frame
(YCB: the scan frame). A mesh file is used in its own frame; views and trials place every
object in one of its stable poses on the table anyway.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from jaxgrasp.data import ycb
from jaxgrasp.errors import InputError
from jaxgrasp.validate import MAX_EXTENT_M

SOURCES = ("file", "builtin", "procedural", "ycb")
PROCEDURAL_PREFIX = "proc_"
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
# Smallest extent of a mesh file: below 5 mm it is almost certainly in the wrong unit (or
# nothing a 2F-85 could hold); above MAX_EXTENT_M it is millimetres.
MIN_MESH_EXTENT_M = 0.005


@dataclass(frozen=True)
class ObjectSpec:
    """An object name and where it comes from ("builtin" | "procedural" | "ycb")."""

    name: str
    source: str


def _procedural():
    # Imported lazily: procedural.py is optional for YCB-only use and heavier to import.
    from jaxgrasp.data import procedural

    return procedural


def _unknown(name: str, ycb_root) -> InputError:
    builtins = list(_procedural().builtin_names())
    try:
        names = ycb.ycb_names(ycb_root)
        ycb_note = ""
    except InputError as e:
        names, ycb_note = [], f"; YCB ids need the YCB folder ({e})"
    msg = ycb.unknown_name_message("object", name, builtins + names)
    return InputError(
        f"{msg}: not a built-in, a procedural name {PROCEDURAL_PREFIX}<family>_<seed> "
        f"or a YCB id{ycb_note}"
    )


def object_spec(name: str, ycb_root: str | os.PathLike | None = None) -> ObjectSpec:
    """Where object `name` comes from; InputError (with close matches) if it is unknown."""
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"object name must be a non-empty string, got {name!r}")
    if name.lower().endswith(MESH_SUFFIXES):
        if not os.path.isfile(name):
            raise InputError(f"mesh file {name} not found")
        return ObjectSpec(name, "file")
    proc = _procedural()
    if name in proc.builtin_names():
        return ObjectSpec(name, "builtin")
    if proc.parse_procedural_name(name) is not None:
        return ObjectSpec(name, "procedural")
    if name.startswith(PROCEDURAL_PREFIX):
        example = proc.procedural_name(proc.FAMILIES[0], 42)
        raise InputError(
            f"bad procedural object name {name!r}: expected {PROCEDURAL_PREFIX}<family>_<seed>"
            f" like {example}, family one of {', '.join(proc.FAMILIES)}"
        )
    try:
        known = name in ycb.ycb_names(ycb_root)
    except InputError:
        known = False
    if known:
        return ObjectSpec(name, "ycb")
    raise _unknown(name, ycb_root)


def load_object(name: str, ycb_root: str | os.PathLike | None = None) -> trimesh.Trimesh:
    """The mesh of object `name` (meters, z up, resting on z = 0); a fresh copy each call."""
    spec = object_spec(name, ycb_root)
    if spec.source == "file":
        return load_mesh_file(name)
    if spec.source == "ycb":
        return ycb.load_ycb_mesh(name, ycb_root)
    proc = _procedural()
    if spec.source == "builtin":
        return proc.make_builtin(name)
    family, seed = proc.parse_procedural_name(name)
    return proc.make_object(family, seed)


def load_mesh_file(path: str | os.PathLike) -> trimesh.Trimesh:
    """Your own mesh (a fresh copy), checked: parseable, not degenerate, and in meters
    (extent between MIN_MESH_EXTENT_M and validate.MAX_EXTENT_M, else InputError naming the
    likely unit). Its frame is kept."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file {path} not found")
    mesh = ycb._read_mesh(*ycb._file_key(path)).copy()
    extent = float(np.max(mesh.extents))
    if extent > MAX_EXTENT_M:
        raise InputError(
            f"mesh file {path}: extent {extent:.1f} exceeds {MAX_EXTENT_M:.0f} m; the mesh "
            "looks like millimetres, scale it to meters (divide by 1000)"
        )
    if extent < MIN_MESH_EXTENT_M:
        raise InputError(
            f"mesh file {path}: extent {extent * 1000:.2f} mm is below "
            f"{MIN_MESH_EXTENT_M * 1000:.0f} mm; is it in kilometres or a wrong unit? "
            "Pass meters"
        )
    return mesh


def mesh_files(folder: str | os.PathLike) -> list[str]:
    """The mesh files (MESH_SUFFIXES) directly inside `folder`, sorted by name."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"mesh folder {root} not found")
    files = sorted(str(p) for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"mesh folder {root} holds no mesh file ({', '.join(MESH_SUFFIXES)})")
    return files


def procedural_names(n: int, seed: int = 0) -> list[str]:
    """n distinct procedural names, deterministic: families cycled, seeds counted from `seed`.

    Name i is `procedural.procedural_name(FAMILIES[i % F], seed + i // F)` for F families.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise InputError(f"number of procedural objects must be an integer >= 0, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"procedural seed must be an integer >= 0, got {seed!r}")
    proc = _procedural()
    families = tuple(proc.FAMILIES)
    return [
        proc.procedural_name(families[i % len(families)], seed + i // len(families))
        for i in range(n)
    ]


def _split_names(split: str, ycb_root) -> list[str]:
    splits = ycb.load_split()
    if split not in splits:
        raise InputError(f"unknown YCB split {split!r}; one of {', '.join(ycb.SPLITS)}")
    present = set(ycb.ycb_names(ycb_root))
    missing = [n for n in splits[split] if n not in present]
    if missing:
        raise InputError(
            f"YCB split {split!r}: {len(missing)} object(s) not in the YCB folder "
            f"(e.g. {', '.join(missing[:3])}); run `jaxgrasp data download-ycb DIR` for all 79"
        )
    return list(splits[split])


def _procedural_count(spec: str) -> list[str]:
    count = spec.partition(":")[2].strip()
    if not count.isdigit():
        raise InputError(
            f"bad object list {spec!r}: expected procedural:<count>, e.g. procedural:100"
        )
    return procedural_names(int(count))


def resolve_object_list(spec: str, ycb_root: str | os.PathLike | None = None) -> list[str]:
    """Object names for a command line's `--objects` value.

    "builtin" (all built-ins), "ycb" (every YCB object in the manifest), "ycb:train" /
    "ycb:val" / "ycb:test" (a split of the shipped split file), "procedural:<n>" (n procedural
    names, `procedural_names(n)`), "dir:<folder>" (every mesh file in the folder), or
    comma-separated names and mesh file paths, each checked (duplicates dropped).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InputError("empty object list: give builtin, ycb, ycb:<split> or names a,b,c")
    spec = spec.strip()
    if spec == "builtin":
        return list(_procedural().builtin_names())
    if spec == "ycb":
        return ycb.ycb_names(ycb_root)
    if spec.startswith("ycb:"):
        return _split_names(spec[len("ycb:") :].strip(), ycb_root)
    if spec.startswith("procedural:"):
        return _procedural_count(spec)
    if spec.startswith("dir:"):
        return mesh_files(spec[len("dir:") :].strip())
    names = list(dict.fromkeys(n.strip() for n in spec.split(",") if n.strip()))
    if not names:
        raise InputError(f"empty object list {spec!r}")
    for name in names:
        object_spec(name, ycb_root)
    return names
