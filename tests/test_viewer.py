"""`jaxgrasp view`: the viser viewer, opened in headless Chromium as a person would, and the
logic behind it (live re-ranking, bad files, the command line)."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from jaxgrasp.atomic import write_json, write_npz
from jaxgrasp.cli import main
from jaxgrasp.completion_io import completion_arrays
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, contact_points
from jaxgrasp.grasp.rescore import rescore
from jaxgrasp.viz import viewer_data as vd

pytest.importorskip("viser", reason='viser is an optional extra: pip install -e ".[viz]"')
from jaxgrasp.viz.viewer import serve  # noqa: E402

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# WebGL without a GPU: SwiftShader through ANGLE; a fixed window for the screenshot.
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--window-size=1280,800", "--no-first-run",
                  "--no-default-browser-check", "--disable-extensions",
                  "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0")  # fmt: skip
RENDER_TIMEOUT_S = 40.0
SHOT_ENV = "JAXGRASP_VIEWER_SHOT"  # copy the screenshot to this path (for a person to look)


# ---------------------------------------------------------------------------- inputs


def _cloud(n: int = 2048, seed: int = 0):
    """An ellipsoid (0.08 x 0.08 x 0.12 m) standing on z = 0, seen from +x: the +x cap is
    the input (std 0), the std grows to 6 mm towards -x."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = (d * [0.04, 0.04, 0.06] + [0.0, 0.0, 0.06]).astype(np.float32)
    is_input = d[:, 0] > 0.3
    std = np.where(is_input, 0.0, 0.001 + 0.005 * np.clip(-d[:, 0], 0, 1)).astype(np.float32)
    samples = points[None] + rng.normal(size=(4, n, 3)) * std[None, :, None]
    return points, std, is_input, samples.astype(np.float32)


def _write_completion(path: Path, with_samples: bool = True) -> Path:
    """A completion file written with the project's own writers."""
    points, std, is_input, samples = _cloud()
    result = SimpleNamespace(points=points, std=std, is_input=is_input, partial=points[is_input],
                             samples=samples if with_samples else None,
                             norm_center=np.zeros(3), norm_scale=np.float32(1.0))  # fmt: skip
    info = {"name": "synthetic", "sha256": "0" * 64}
    return write_npz(path, **completion_arrays(result, 0, 4, info))


def _grasps(num: int = 12, seed: int = 1) -> vd.ViewerGrasps:
    """Horizontal grasps all round the ellipsoid's middle, approach towards its axis."""
    rng = np.random.default_rng(seed)
    poses = []
    for a in np.linspace(0, 2 * np.pi, num, endpoint=False):
        approach = np.array([-np.cos(a), -np.sin(a), 0.0])
        closing = np.array([-np.sin(a), np.cos(a), 0.0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([approach, closing, np.cross(approach, closing)], axis=1)
        pose[:3, 3] = [0.03 * np.cos(a), 0.03 * np.sin(a), 0.06]
        poses.append(pose)
    poses = np.asarray(poses, np.float32)
    widths = np.full(num, 0.07, np.float32)
    cps = np.asarray(contact_points(poses, widths, ROBOTIQ_2F85))
    scores = rng.uniform(0.5, 1.0, num).astype(np.float32)
    return vd.ViewerGrasps(poses, widths, scores, cps, "antipodal", 0.1)


# ---------------------------------------------------------------------------- logic


def test_rerank_gives_the_order_of_rescore():
    points, std, _, _ = _cloud()
    g = _grasps()
    for w_u in (0.0, 0.1, 1.0, 30.0):
        ours = vd.rerank(g, points, std, w_u)
        ref = rescore(g.scores, g.contact_points, points, std, w_u)
        np.testing.assert_array_equal(np.asarray(ours.order_after), np.asarray(ref.order_after))
        np.testing.assert_allclose(ours.score_uncertainty, ref.score_uncertainty, rtol=1e-6)
    heavy = vd.rerank(g, points, std, 30.0)
    assert not np.array_equal(heavy.order_after, heavy.order_before)  # W_u does re-rank


def test_slider_reranks_live_and_samples_switch(tmp_path):
    path = _write_completion(tmp_path / "c.npz")
    points, std, _, _ = _cloud()
    g = _grasps()
    handle = serve(path, g, port=0, block=False)
    try:
        assert handle.url.startswith("http://127.0.0.1:")
        for w_u in (0.0, 0.5, 1.0):
            handle.set_w_u(w_u)
            ref = rescore(g.scores, g.contact_points, points, std, w_u)
            np.testing.assert_array_equal(handle.order(), np.asarray(ref.order_after))
        handle.set_ranking(after=False)
        np.testing.assert_array_equal(handle.order(), np.argsort(-g.scores, kind="stable"))
        handle.set_sample(3)
        handle.set_sample(None)
    finally:
        handle.stop()


def test_file_without_samples_disables_the_slider(tmp_path):
    path = _write_completion(tmp_path / "c.npz", with_samples=False)
    handle = serve(path, _grasps(), port=0, block=False)
    try:
        assert handle._viewer.sample.disabled
        with pytest.raises(InputError, match="no MC samples"):
            handle.set_sample(0)
    finally:
        handle.stop()


def test_wireframe_spans_the_fingers():
    g = _grasps(1)
    seg = vd.gripper_segments(g.poses[0], g.contact_points[0])
    assert seg.ndim == 3 and seg.shape[1:] == (2, 3)
    along = (seg.reshape(-1, 3) - g.poses[0][:3, 3]) @ g.poses[0][:3, 0]
    tip = ROBOTIQ_2F85.pad / 2  # the fingertips, ahead of the TCP
    back = ROBOTIQ_2F85.hand_depth - ROBOTIQ_2F85.pad / 2 + vd.STEM_M  # the stem's end
    np.testing.assert_allclose([along.max(), -along.min()], [tip, back], atol=1e-6)


def _raw(path: Path, content: bytes) -> Path:
    path.write_bytes(content)
    return path


def _bad_npz(path: Path, **change) -> Path:
    arrays = dict(np.load(_write_completion(path.with_suffix(".ok.npz"))))
    arrays.update(change)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    return write_npz(path, **arrays)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p / "missing.npz", "no such file"),
        (lambda p: _raw(p / "junk.npz", b"not a zip at all"), "not a readable"),
        (lambda p: _raw(p / "empty.npz", b""), "not a readable"),
        (lambda p: _raw(p / "zip.npz", b"PK\x03\x04garbage"), "not a readable"),
        (lambda p: _bad_npz(p / "k.npz", std=None), "missing"),
        (lambda p: _bad_npz(p / "s.npz", std=np.zeros(7, np.float32)), "std has shape"),
        (lambda p: _bad_npz(p / "n.npz", std=np.full(2048, -1.0, np.float32)), ">= 0"),
        (lambda p: _bad_npz(p / "t.npz", samples=np.zeros((2, 5, 3), np.float16)),
         "samples has shape"),
        (lambda p: _bad_npz(p / "p.npz", points=np.zeros((2048, 2), np.float32)), "(N, 3)"),
    ],
)  # fmt: skip
def test_bad_completion_files(tmp_path, make, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        vd.read_completion(make(tmp_path))


def _grasp_doc(g: vd.ViewerGrasps, shift=(0.0, 0.0, 0.0)) -> dict:
    """The Grasp JSON fields the viewer reads, grasps moved by `shift` (m)."""
    shift = np.asarray(shift, np.float32)
    poses = g.poses.copy()
    poses[:, :3, 3] += shift
    rows = zip(poses, g.widths, g.scores, g.contact_points, strict=True)
    grasps = [{"pose": p.tolist(), "width": float(w), "score": float(s), "w_u": g.w_u,
               "scorer": g.scorer, "contact_points": (c + shift).tolist()}
              for p, w, s, c in rows]  # fmt: skip
    return {"grasps": grasps, "filters": {}}


def test_grasp_json_round_trip(tmp_path):
    g = _grasps()
    back = vd.read_grasp_json(write_json(tmp_path / "g.json", _grasp_doc(g)))
    for name in ("poses", "widths", "scores", "contact_points"):
        np.testing.assert_allclose(getattr(back, name), getattr(g, name), atol=1e-7)
    assert (back.scorer, back.w_u) == (g.scorer, g.w_u)


def test_bad_grasp_files(tmp_path):
    comp = vd.read_completion(_write_completion(tmp_path / "c.npz"))
    with pytest.raises(InputError, match="no such file"):
        vd.read_grasp_json(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not a readable grasp JSON"):
        vd.read_grasp_json(tmp_path / "bad.json")
    write_json(tmp_path / "nocp.json", {"grasps": [{"pose": np.eye(4).tolist(), "width": 0.05,
                                                    "score": 1.0}]})  # fmt: skip
    with pytest.raises(InputError, match="contact_points"):
        vd.read_grasp_json(tmp_path / "nocp.json")
    doc = _grasp_doc(_grasps(3), shift=(2.0, 0.0, 0.0))  # grasps of a cloud 2 m away
    write_json(tmp_path / "far.json", doc)
    far = vd.read_grasp_json(tmp_path / "far.json")
    with pytest.raises(InputError, match="not grasps of this cloud"):
        vd.check_grasps_near(far, comp["points"], "far.json")


def test_cli_view_bad_input_exits_2(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.npz"), "--port", "0"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["view", "--port", "0"]) == 2
    assert "exactly one of RESULT" in capsys.readouterr().err
    assert main(["view", "--object", "no_such_thing", "--port", "0"]) == 2
    assert "no_such_thing" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "c.npz"), "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err


def test_cli_view_serves_a_file_and_its_grasp_json(tmp_path, monkeypatch, capsys):
    from jaxgrasp.viz.viewer import ViewerHandle

    path = _write_completion(tmp_path / "c.npz")
    grasps = write_json(tmp_path / "g.json", _grasp_doc(_grasps()))
    monkeypatch.setattr(ViewerHandle, "wait", ViewerHandle.stop)  # no Ctrl+C to wait for
    assert main(["view", str(path), "--grasps", str(grasps), "--port", "0", "--top", "3"]) == 0
    assert "jaxgrasp view: open http://127.0.0.1:" in capsys.readouterr().out


def test_missing_viser_names_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(__import__("sys").modules, "viser", None)  # import viser fails
    assert main(["view", str(_write_completion(tmp_path / "c.npz"))]) == 2
    assert 'pip install -e ".[viz]"' in capsys.readouterr().err


# ---------------------------------------------------------------------------- the browser


class Chromium:
    """Headless Chromium driven through the DevTools protocol (viser's `websockets`)."""

    def __init__(self, exe: str):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="jaxgrasp-chromium-")
        self.proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
                                      "about:blank"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
        try:
            port = self._devtools_port(deadline=time.monotonic() + 20)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=5) as r:
                page = next(t for t in json.load(r) if t["type"] == "page")
            self.ws = connect(page["webSocketDebuggerUrl"], max_size=64 << 20, open_timeout=10)
        except BaseException:
            self.close()
            raise
        self.next_id = 0

    def _devtools_port(self, deadline: float) -> int:
        path = Path(self.profile) / "DevToolsActivePort"
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self.proc.returncode}")
            lines = path.read_text().split() if path.exists() else []
            if len(lines) >= 2:
                return int(lines[0])
            time.sleep(0.1)
        raise TimeoutError("chromium did not open its DevTools port")

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:  # skip events until our reply
            reply = json.loads(self.ws.recv(timeout=30))
            if reply.get("id") == self.next_id:
                return reply.get("result", {})

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")), png

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, 9)  # the browser and its helper processes
        self.proc.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)


def _near(img: np.ndarray, rgb, tol: float = 30.0) -> int:
    """Pixels within `tol` (RGB distance) of a colour."""
    return int(np.sum(np.linalg.norm(img.astype(float) - rgb, axis=-1) < tol))


def _scene_drawn(img: np.ndarray, mid, high) -> dict:
    """Counts on the 3-D canvas (the GUI panel on the right cut off)."""
    from jaxgrasp.viz.viewer import PARTIAL_RGB

    canvas = img[:, : int(img.shape[1] * 0.72)]
    colours = np.unique(canvas.reshape(-1, 3) // 8, axis=0)
    return {"distinct": len(colours), "partial": _near(canvas, PARTIAL_RGB),
            "mid std": _near(canvas, mid), "high std": _near(canvas, high),
            "rank 1 grasp": _near(canvas, (255, 0, 0), 60.0)}  # fmt: skip


def _rendered(c: dict) -> bool:
    return min(c["partial"], c["mid std"], c["high std"]) > 200 and c["rank 1 grasp"] > 20


def test_viewer_renders_in_chromium(tmp_path):
    exe = next((p for p in map(shutil.which, BROWSERS) if p), None)
    if exe is None:
        pytest.skip(f"no browser installed (looked for {', '.join(BROWSERS)})")
    comp = vd.read_completion(_write_completion(tmp_path / "c.npz"))
    lo, hi = vd.std_range(comp["std"])
    mid, high = vd.colormap_rgb(np.array([(lo + hi) / 2, hi]), lo, hi)
    t0 = time.monotonic()
    handle = serve(tmp_path / "c.npz", port=0, block=False)  # candidates by detect_grasps
    browser = None
    try:
        assert len(handle.grasps) > 0
        browser = Chromium(exe)
        browser.call("Emulation.setDeviceMetricsOverride", width=1280, height=800,
                     deviceScaleFactor=1, mobile=False)  # fmt: skip
        browser.call("Page.navigate", url=handle.url)
        deadline, counts = time.monotonic() + RENDER_TIMEOUT_S, {}
        while time.monotonic() < deadline:  # the scene arrives over viser's websocket
            time.sleep(0.5)
            if handle.num_clients() == 0:
                continue
            img, png = browser.screenshot()
            counts = _scene_drawn(img, mid, high)
            if _rendered(counts):
                break
        (tmp_path / "shot.png").write_bytes(png if counts else b"")
        if os.environ.get(SHOT_ENV) and counts:
            Path(os.environ[SHOT_ENV]).write_bytes(png)
        assert handle.num_clients() >= 1, "the page never connected to the viewer"
        assert counts["distinct"] > 30, f"blank canvas: {counts}"
        assert _rendered(counts), f"partial, std colours or grasps missing: {counts}"
    finally:
        if browser is not None:
            browser.close()
        handle.stop()
    assert time.monotonic() - t0 < 90
