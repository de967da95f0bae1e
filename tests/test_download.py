"""download_ycb against a local HTTP server serving small fake google_16k archives."""

from __future__ import annotations

import functools
import hashlib
import http.server
import importlib.util
import io
import json
import socket
import tarfile
import threading

import numpy as np
import pytest
import trimesh

from jaxgrasp.data import download, ycb
from jaxgrasp.errors import InputError

BOX = "003_cracker_box"
BALL = "055_baseball"
BOX_EXTENTS = (0.06, 0.16, 0.21)


def _textured_obj(mesh: trimesh.Trimesh) -> str:
    """A textured OBJ like the YCB scans: every face corner has its own UV (seams everywhere)."""
    lines = ["mtllib textured.mtl", "usemtl material_0"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.3f} {u / 2:.3f}" for u in np.linspace(0, 1, 3 * len(mesh.faces))]
    lines += ["vn 0 0 1" for _ in range(len(mesh.vertices))]
    for i, (a, b, c) in enumerate(mesh.faces + 1):
        t = 3 * i + 1
        lines.append(f"f {a}/{t}/{a} {b}/{t + 1}/{b} {c}/{t + 2}/{c}")
    return "\n".join(lines) + "\n"


def _tgz(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _archive(name: str, mesh: trimesh.Trimesh) -> bytes:
    return _tgz(
        {
            f"{name}/google_16k/textured.obj": _textured_obj(mesh).encode(),
            f"{name}/google_16k/textured.mtl": b"newmtl material_0\nmap_Kd texture_map.png\n",
            f"{name}/google_16k/texture_map.png": b"\x89PNG not really",
        }
    )


MESHES = {
    BOX: trimesh.creation.box(BOX_EXTENTS).apply_translation((0.01, -0.02, 0.105)),
    BALL: trimesh.creation.icosphere(subdivisions=2, radius=0.037).apply_translation((0, 0, 0.037)),
}


@pytest.fixture()
def server(tmp_path):
    """(base_url, served folder, list of requested paths)."""
    served = tmp_path / "served"
    served.mkdir()
    for name, mesh in MESHES.items():
        (served / f"{name}{download.ARCHIVE_SUFFIX}").write_bytes(_archive(name, mesh))
    requests: list[str] = []

    class Handler(http.server.SimpleHTTPRequestHandler):
        def do_GET(self):
            requests.append(self.path)
            super().do_GET()

        def log_message(self, *args):
            pass

    httpd = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Handler, directory=str(served))
    )
    thread = threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/", served, requests
    httpd.shutdown()
    httpd.server_close()


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_download_layout_manifest_and_readback(server, tmp_path, monkeypatch):
    base_url, _, requests = server
    out = download.download_ycb(
        tmp_path / "out", objects=[BOX, BALL], base_url=base_url, progress=False
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(["MANIFEST.json", BOX, BALL])
    manifest = json.loads((out / "MANIFEST.json").read_text())
    assert (
        manifest["count"] == 2 and manifest["units"] == "m" and "CC BY 4.0" in manifest["license"]
    )
    entries = {e["name"]: e for e in manifest["objects"]}
    box = entries[BOX]
    assert (box["n_vertices"], box["n_faces"], box["watertight"]) == (8, 12, True)
    np.testing.assert_allclose(box["extents_m"], BOX_EXTENTS, atol=1e-6)
    np.testing.assert_allclose(box["bounds_m"], MESHES[BOX].bounds, atol=1e-6)
    assert box["mass_kg"] is None and base_url in box["source"]
    assert box["sha256_mesh"] == _sha(out / BOX / "mesh.obj")
    assert box["sha256_collision"] == _sha(out / BOX / "collision_vhacd.obj")
    assert entries[BALL]["n_vertices"] == len(MESHES[BALL].vertices)
    if importlib.util.find_spec("vhacdx") is None:
        assert box["n_collision_parts"] == 1 and "convex hull" in box["quirks"][0]
    monkeypatch.setenv(ycb.ENV_VAR, str(out))
    mesh = ycb.load_ycb_mesh(BOX, verify=True)
    assert mesh.is_watertight  # the UV seams of the textured OBJ did not split vertices
    np.testing.assert_allclose(mesh.vertices, MESHES[BOX].vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, MESHES[BOX].faces)
    parts = ycb.load_ycb_collision_parts(BALL, verify=True)
    assert len(parts) == entries[BALL]["n_collision_parts"]
    assert sum(p.volume for p in parts) == pytest.approx(MESHES[BALL].convex_hull.volume, rel=1e-3)
    assert len(requests) == 2


def test_second_call_skips_and_resumes(server, tmp_path):
    base_url, _, requests = server
    out = tmp_path / "out"
    download.download_ycb(out, objects=[BOX], base_url=base_url, progress=False)
    download.download_ycb(out, objects=[BOX, BALL], base_url=base_url, progress=False)
    assert len(requests) == 2
    stamp = (out / "MANIFEST.json").stat().st_mtime_ns
    download.download_ycb(out, objects=[BALL, BOX], base_url=base_url, progress=False)
    assert len(requests) == 2 and (out / "MANIFEST.json").stat().st_mtime_ns == stamp
    (out / BALL / "mesh.obj").write_text("v 0 0 0\n")  # damaged: fetched again, box skipped
    download.download_ycb(out, objects=[BOX, BALL], base_url=base_url, progress=False)
    assert requests[2:] == [f"/{BALL}{download.ARCHIVE_SUFFIX}"]
    assert json.loads((out / "MANIFEST.json").read_text())["count"] == 2
    assert len(ycb.load_ycb_mesh(BALL, out, verify=True).faces) == len(MESHES[BALL].faces)


def _no_trace(out, name):
    """No object folder, no temporary file, and no manifest entry for `name`."""
    assert not (out / name).exists()
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]
    if (out / "MANIFEST.json").exists():
        assert name not in ycb.load_manifest(out)


def test_404_is_input_error(server, tmp_path):
    base_url, _, _ = server
    with pytest.raises(InputError, match=r"006_mustard_bottle.*404.*006_mustard_bottle_google"):
        download.download_ycb(tmp_path / "out", objects=["006_mustard_bottle"], base_url=base_url)
    _no_trace(tmp_path / "out", "006_mustard_bottle")


@pytest.mark.parametrize("kind", ["truncated", "garbage", "no_mesh"])
def test_bad_archive_leaves_nothing(server, tmp_path, kind):
    base_url, served, _ = server
    name = "006_mustard_bottle"
    good = _archive(name, MESHES[BOX])
    data = {
        "truncated": good[: len(good) // 2],
        "garbage": b"<html>not found</html>" * 20,
        "no_mesh": _tgz({f"{name}/google_16k/kinbody.xml": b"<kinbody/>"}),
    }[kind]
    (served / f"{name}{download.ARCHIVE_SUFFIX}").write_bytes(data)
    out = tmp_path / "out"
    download.download_ycb(out, objects=[BOX], base_url=base_url, progress=False)
    with pytest.raises(InputError, match=rf"bad archive for {name}.*{base_url}"):
        download.download_ycb(out, objects=[name], base_url=base_url, progress=False)
    _no_trace(out, name)
    assert ycb.ycb_names(out) == [BOX]


def test_interrupted_write_leaves_nothing(server, tmp_path, monkeypatch):
    base_url, _, _ = server

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # after both files were written to the temporary folder

    monkeypatch.setattr(download, "_entry", interrupted)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        download.download_ycb(out, objects=[BOX], base_url=base_url, progress=False)
    assert list(out.iterdir()) == []


def test_network_error_and_unknown_id(tmp_path):
    with socket.socket() as s:  # a port nobody listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(InputError, match=rf"download of {BOX} failed.*127.0.0.1:{port}"):
        download.download_ycb(tmp_path / "out", [BOX], base_url=f"http://127.0.0.1:{port}/")
    with pytest.raises(InputError, match="025_mug"):
        download.download_ycb(tmp_path / "out", ["025_mugg"])
    ids = download.ycb_object_ids()
    assert len(ids) == len(set(ids)) == 79 and set(ycb.PAPER_OBJECTS) <= set(ids)


def test_decomposition_parts_written_as_groups(server, tmp_path, monkeypatch):
    base_url, _, _ = server
    halves = [
        trimesh.creation.box((0.03, 0.16, 0.21)).apply_translation((dx, -0.02, 0.105))
        for dx in (-0.005, 0.025)
    ]
    fake = lambda mesh, **kw: [{"vertices": h.vertices, "faces": h.faces} for h in halves]
    monkeypatch.setattr(trimesh.decomposition, "convex_decomposition", fake)
    out = download.download_ycb(tmp_path / "out", [BOX], base_url=base_url, progress=False)
    entry = ycb.load_manifest(out)[BOX]
    assert entry["n_collision_parts"] == 2 and entry["quirks"] == []
    parts = ycb.load_ycb_collision_parts(BOX, out)
    for part, half in zip(parts, halves, strict=True):
        np.testing.assert_allclose(part.bounds, half.bounds, atol=1e-6)
    assert "o convex_1" in (out / BOX / "collision_vhacd.obj").read_text()


def test_download_gpd_from_a_mirror_of_gpds_repository(gpd_root, tmp_path, monkeypatch):
    """`jaxgrasp data download-gpd` fetches GPD's parameter files (checked by size) into a
    folder the gpd scorer reads; a second call fetches nothing; a file of the wrong size is
    an error that leaves nothing behind."""
    import shutil

    from jaxgrasp.cli import main
    from jaxgrasp.grasp.gpd_net import read_gpd_params

    mirror = tmp_path / "mirror"
    params = mirror / download.GPD_PARAMS_DIR
    params.mkdir(parents=True)
    for f in (gpd_root / "params").glob("*.bin"):
        shutil.copy(f, params / f.name)
    (mirror / "LICENSE.md").write_text("BSD-2-Clause\n")
    out = tmp_path / "gpd"
    assert main(["data", "download-gpd", str(out), "--base-url", mirror.as_uri()]) == 0
    ours, theirs = read_gpd_params(out), read_gpd_params(gpd_root)
    assert set(ours) == set(theirs) and all(np.array_equal(ours[k], theirs[k]) for k in ours)
    assert (out / "LICENSE-GPD").read_text() == "BSD-2-Clause\n"
    fetched = []
    monkeypatch.setattr(download, "_fetch", lambda url, *a, **k: fetched.append(url))
    download.download_gpd(out, mirror.as_uri())
    bins = [u.rsplit("/", 1)[1] for u in fetched if u.endswith(".bin")]
    assert bins == ["ip1_weights.bin"]  # the rest are there already; the mirror lacks ip1
    monkeypatch.undo()
    (params / "conv1_biases.bin").write_bytes(b"\0" * 8)
    (out / "params" / "conv1_biases.bin").unlink()
    with pytest.raises(InputError, match="conv1_biases.bin: 8 bytes"):
        download.download_gpd(out, mirror.as_uri())
    assert not (out / "params" / "conv1_biases.bin").exists()
    assert not list((out / "params").glob(".*"))
