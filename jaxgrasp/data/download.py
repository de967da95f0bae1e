"""Download the YCB google_16k meshes into the folder layout that `jaxgrasp.data.ycb` reads.

For each object the official YCB server has `<id>_google_16k.tgz`, holding
`<id>/google_16k/textured.obj` (plus nontextured.ply, textures, ...). This module keeps the
geometry only: `<out>/<id>/mesh.obj` (vertices + triangles, meters), a convex decomposition
`<out>/<id>/collision_vhacd.obj` (one `o convex_<i>` group per part) and `<out>/MANIFEST.json`.

Every write is atomic: an object is built in a temporary folder inside `out` and renamed into
place, the manifest is written to a temporary file and renamed; an interrupted run leaves no
half-written object, and a second run skips the objects that are complete (resume).
"""

from __future__ import annotations

import hashlib
import http.client
import io
import json
import os
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
import zlib
from pathlib import Path

import numpy as np
import trimesh

from jaxgrasp.atomic import atomic_path
from jaxgrasp.data import ycb
from jaxgrasp.errors import InputError
from jaxgrasp.validate import MAX_EXTENT_M

# The public YCB object-set data server (Calli et al. 2015); per-object archives
# `<id>_google_16k.tgz` under this folder.
DEFAULT_BASE_URL = "http://ycb-benchmarks.s3-website-us-east-1.amazonaws.com/data/google/"
ARCHIVE_SUFFIX = "_google_16k.tgz"
MESH_FILE = "mesh.obj"
COLLISION_FILE = "collision_vhacd.obj"
TIMEOUT_S = 60.0
_CHUNK_BYTES = 1 << 16

_LICENSE = (
    "YCB models: Creative Commons Attribution 4.0 (CC BY 4.0); cite Calli et al. 2015, "
    "The YCB object and model set"
)
_FRAME = "YCB scan object frame (as in the google_16k meshes), not re-centred"
_HULL_QUIRK = (
    "no convex decomposition tool (vhacdx) was available: collision_vhacd.obj is the convex "
    "hull of the mesh, a single part"
)


def ycb_object_ids() -> list[str]:
    """The 79 YCB ids of the shipped split (what "all" downloads), sorted; needs no network."""
    return sorted(n for names in ycb.load_split().values() for n in names)


def archive_url(name: str, base_url: str = DEFAULT_BASE_URL) -> str:
    """URL of object `name`'s google_16k archive under `base_url`."""
    return base_url.rstrip("/") + "/" + name + ARCHIVE_SUFFIX


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fetch(url: str, dest: Path, name: str, progress: bool) -> None:
    """Stream `url` into the file `dest`; InputError naming the object and URL on failure."""
    from tqdm import tqdm

    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as resp, open(dest, "wb") as out:
            total = resp.headers.get("Content-Length")
            total = int(total) if total and total.isdigit() else None
            done = 0
            with tqdm(
                total=total, unit="B", unit_scale=True, desc=name, disable=not progress
            ) as bar:
                while chunk := resp.read(_CHUNK_BYTES):
                    out.write(chunk)
                    done += len(chunk)
                    bar.update(len(chunk))
    except urllib.error.HTTPError as e:
        raise InputError(f"download of {name} failed: HTTP {e.code} {e.reason} ({url})") from None
    except (urllib.error.URLError, http.client.HTTPException, OSError) as e:
        reason = getattr(e, "reason", e)
        raise InputError(
            f"download of {name} failed: {reason} ({url}); check the network or the base URL"
        ) from None
    if total is not None and done != total:
        raise InputError(f"download of {name} incomplete: {done} of {total} bytes ({url})")


def _find_member(tar: tarfile.TarFile, name: str) -> tarfile.TarInfo | None:
    members = {m.name.lstrip("./"): m for m in tar.getmembers() if m.isfile()}
    for wanted in ("google_16k/textured.obj", "google_16k/nontextured.ply"):
        if f"{name}/{wanted}" in members:
            return members[f"{name}/{wanted}"]
        for key, member in members.items():
            if key.endswith("/" + wanted) or key == wanted:
                return member
    return None


def _geometry_only_obj(data: bytes) -> str:
    """Keep only `v` and `f` lines, faces reduced to vertex indices.

    Loading a textured OBJ as is would split vertices along UV seams (the mesh would stop being
    watertight); dropping `vt`/`vn` indices keeps the scan's own vertex indexing.
    """
    lines = []
    for raw in data.decode("utf-8", errors="replace").splitlines():
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "v":
            lines.append(" ".join(parts[:4]))
        elif parts[0] == "f":
            lines.append("f " + " ".join(p.split("/")[0] for p in parts[1:]))
    return "\n".join(lines) + "\n"


def _read_archive_mesh(archive: Path, name: str, url: str) -> tuple[trimesh.Trimesh, str]:
    """The mesh inside a google_16k archive and its member path; InputError if unusable."""
    bad = f"bad archive for {name} ({url})"
    try:
        with tarfile.open(archive, mode="r:*") as tar:
            member = _find_member(tar, name)
            if member is None:
                raise InputError(f"{bad}: no google_16k/textured.obj inside")
            data = tar.extractfile(member).read()
        if member.name.endswith(".obj"):
            text = _geometry_only_obj(data)
            mesh = trimesh.load(io.StringIO(text), file_type="obj", process=False, force="mesh")
        else:
            mesh = trimesh.load(io.BytesIO(data), file_type="ply", process=False, force="mesh")
    except InputError:
        raise
    except (tarfile.TarError, EOFError, OSError, zlib.error) as e:
        raise InputError(f"{bad}: {type(e).__name__}: {e}") from None
    except Exception as e:  # a parse failure of the mesh itself
        raise InputError(f"{bad}: cannot parse {member.name}: {e}") from None
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) == 0 or len(f) == 0 or not np.isfinite(v).all() or not mesh.area > 0:
        raise InputError(f"{bad}: {member.name} is empty or degenerate")
    if float(mesh.extents.max()) > MAX_EXTENT_M:
        raise InputError(f"{bad}: extent {mesh.extents.max():.1f} is not in meters")
    return mesh, member.name


def _convex_parts(mesh: trimesh.Trimesh) -> tuple[list[trimesh.Trimesh], list[str]]:
    """A convex decomposition (V-HACD via vhacdx when installed) or the hull as one part."""
    from trimesh import decomposition

    try:
        pieces = decomposition.convex_decomposition(mesh)
    except ImportError:
        return [mesh.convex_hull], [_HULL_QUIRK]
    except Exception as e:  # the decomposition library failed on this mesh
        return [mesh.convex_hull], [f"convex decomposition failed ({e}); {_HULL_QUIRK}"]
    parts = [trimesh.Trimesh(p["vertices"], p["faces"], process=False) for p in pieces]
    parts = [p for p in parts if len(p.faces) > 0]
    if not parts:
        return [mesh.convex_hull], [f"convex decomposition gave no parts; {_HULL_QUIRK}"]
    return parts, []


def _obj_text(groups: list[tuple[str | None, np.ndarray, np.ndarray]], header: str) -> str:
    """OBJ text for (group name, vertices (V,3) m, faces (F,3) 0-based) groups, 6 decimals."""
    buf = io.StringIO()
    buf.write("".join(f"# {line}\n" for line in header.splitlines()))
    offset = 0
    for group, verts, faces in groups:
        if group is not None:
            buf.write(f"o {group}\n")
        np.savetxt(buf, np.asarray(verts, dtype=np.float64), fmt="v %.6f %.6f %.6f")
        np.savetxt(buf, np.asarray(faces, dtype=np.int64) + 1 + offset, fmt="f %d %d %d")
        offset += len(verts)
    return buf.getvalue()


def _entry(name: str, folder: Path, parts: list, source: str, quirks: list[str]) -> dict:
    """The manifest entry of a written object, measured from its files as a reader loads them."""
    mesh = trimesh.load(folder / MESH_FILE, process=False, force="mesh")
    quirks = list(quirks) + ([] if mesh.is_watertight else ["mesh.obj is not watertight"])
    return {
        "name": name,
        "mesh": f"{name}/{MESH_FILE}",
        "collision": f"{name}/{COLLISION_FILE}",
        "n_vertices": len(mesh.vertices),
        "n_faces": len(mesh.faces),
        "extents_m": np.round(mesh.extents, 6).tolist(),
        "bounds_m": np.round(mesh.bounds, 6).tolist(),
        "watertight": bool(mesh.is_watertight),
        "mass_kg": None,
        "n_collision_parts": len(parts),
        "collision_n_vertices": sum(len(p.vertices) for p in parts),
        "mesh_kind": "google_16k",
        "source": source,
        "quirks": quirks,
        "sha256_mesh": _sha256(folder / MESH_FILE),
        "sha256_collision": _sha256(folder / COLLISION_FILE),
    }


def _write_object(out: Path, name: str, mesh: trimesh.Trimesh, source: str) -> dict:
    """Write `<out>/<name>/` via a temporary folder renamed into place; return its entry."""
    parts, quirks = _convex_parts(mesh)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=out))
    try:
        header = f"YCB {name} google_16k mesh (geometry only), units: meters\nsource: {source}"
        (tmp / MESH_FILE).write_text(_obj_text([(None, mesh.vertices, mesh.faces)], header))
        groups = [(f"convex_{i}", p.vertices, p.faces) for i, p in enumerate(parts)]
        coll_header = f"YCB {name} convex decomposition, units: meters"
        (tmp / COLLISION_FILE).write_text(_obj_text(groups, coll_header))
        entry = _entry(name, tmp, parts, source, quirks)
        final = out / name
        if final.exists():  # a stale folder without a manifest entry: set it aside first
            stale = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".old", dir=out))
            os.replace(final, stale / name)
            shutil.rmtree(stale, ignore_errors=True)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return entry


def _read_existing(out: Path) -> dict[str, dict]:
    path = out / ycb.MANIFEST_NAME
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {e["name"]: e for e in data["objects"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(
            f"cannot read {path} ({e}); delete it to start the download anew"
        ) from None


def _write_manifest(out: Path, entries: dict[str, dict], base_url: str) -> None:
    manifest = {
        "count": len(entries),
        "units": "m",
        "frame": _FRAME,
        "source": f"YCB object and model set (google_16k scans, Calli et al. 2015) from {base_url}",
        "mass_note": "mass_kg is null: the YCB google_16k archives give no mass",
        "license": _LICENSE,
        "objects": [entries[k] for k in sorted(entries)],
    }
    with atomic_path(out / ycb.MANIFEST_NAME) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")


def _is_complete(out: Path, entry: dict | None) -> bool:
    if entry is None:
        return False
    files = [(entry.get("mesh"), entry.get("sha256_mesh"))]
    files.append((entry.get("collision"), entry.get("sha256_collision")))
    for rel, digest in files:
        if not isinstance(rel, str) or not (out / rel).is_file() or _sha256(out / rel) != digest:
            return False
    return True


def _requested(objects) -> list[str]:
    known = ycb_object_ids()
    if objects is None:
        return known
    names = [objects] if isinstance(objects, str) else list(objects)
    for n in names:
        if n not in known:
            raise InputError(ycb.unknown_name_message("YCB object", str(n), known))
    return list(dict.fromkeys(names))


def _download_one(out: Path, name: str, base_url: str, progress: bool) -> dict:
    url = archive_url(name, base_url)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tgz.part", dir=out)
    os.close(fd)
    try:
        _fetch(url, Path(tmp), name, progress)
        mesh, member = _read_archive_mesh(Path(tmp), name, url)
    finally:
        os.remove(tmp)
    return _write_object(out, name, mesh, f"{url} {member}")


def download_ycb(
    out_dir: str | os.PathLike,
    objects: list[str] | None = None,
    base_url: str = DEFAULT_BASE_URL,
    progress: bool = True,
) -> Path:
    """Download YCB google_16k meshes into `out_dir` (meters, YCB frame); return the folder.

    objects: YCB ids (default: all 79 of the shipped split). Objects already complete in
    `out_dir` (manifest entry and files with matching sha256) are skipped. Raises InputError
    for an unknown id, a network error or a bad archive, naming the object and URL; objects
    finished before the error stay in the folder and its manifest.
    """
    names = _requested(objects)
    out = Path(out_dir).expanduser()
    if out.exists() and not out.is_dir():
        raise InputError(f"download folder {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    entries = _read_existing(out)
    for name in names:
        if _is_complete(out, entries.get(name)):
            continue
        entries[name] = _download_one(out, name, base_url, progress)
        _write_manifest(out, entries, base_url)
    if not (out / ycb.MANIFEST_NAME).exists():
        _write_manifest(out, entries, base_url)
    return out


# GPD's trained LeNet (A. ten Pas et al. 2017, github.com/atenpas/gpd, BSD-2-Clause) at the
# commit the project's reference runs used: models/lenet/15channels/params/*.bin and LICENSE.md.
GPD_COMMIT = "6327f20eabfcba41a05fdd2e2ba408153dc2e958"
GPD_BASE_URL = f"https://raw.githubusercontent.com/atenpas/gpd/{GPD_COMMIT}/"
GPD_PARAMS_DIR = "models/lenet/15channels/params"
# ip1's weights (14.4 MB) are not needed by the shipped scorer, which trains its own dense
# layers on GPD's convolutions: a mirror without them still gives a usable folder.
GPD_OPTIONAL = ("ip1_weights.bin",)


def download_gpd(out_dir: str | os.PathLike, base_url: str = GPD_BASE_URL,
                 progress: bool = True) -> Path:  # fmt: skip
    """Download GPD's trained LeNet parameters into `out_dir`/params/ (and its licence), the
    folder that JAXGRASP_GPD_ROOT names for `--scorer gpd`; return the folder.

    Each file is checked against its expected size (`gpd_net.GPD_PARAM_SHAPES`) and written
    atomically; files already there with the right size are kept. InputError naming the URL
    for a network error or a file of the wrong size (ip1_weights.bin may be missing: the
    shipped gpd scorer does not use it).
    """
    from jaxgrasp.grasp.gpd_net import GPD_PARAM_FILES, GPD_PARAM_SHAPES

    out = Path(out_dir).expanduser()
    if out.exists() and not out.is_dir():
        raise InputError(f"download folder {out} exists and is not a folder")
    (out / "params").mkdir(parents=True, exist_ok=True)
    base = base_url.rstrip("/") + "/"
    for key, name in GPD_PARAM_FILES.items():
        dest = out / "params" / name
        size = 4 * int(np.prod(GPD_PARAM_SHAPES[key]))
        if dest.is_file() and dest.stat().st_size == size:
            continue
        url = f"{base}{GPD_PARAMS_DIR}/{name}"
        try:
            with atomic_path(dest) as tmp:  # an error inside leaves nothing behind
                _fetch(url, tmp, name, progress)
                if tmp.stat().st_size != size:
                    raise InputError(f"{url}: {tmp.stat().st_size} bytes, expected {size} "
                                     f"(float32 {GPD_PARAM_SHAPES[key]})")  # fmt: skip
        except InputError:
            if name not in GPD_OPTIONAL:
                raise
    try:
        with atomic_path(out / "LICENSE-GPD") as tmp:
            _fetch(f"{base}LICENSE.md", tmp, "LICENSE.md", progress)
    except InputError:
        with atomic_path(out / "LICENSE-GPD") as tmp:
            tmp.write_text(f"GPD, BSD-2-Clause: {GPD_BASE_URL}LICENSE.md\n")
    return out
