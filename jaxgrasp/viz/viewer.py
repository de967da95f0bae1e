"""`jaxgrasp view`: the completion and its grasps in the browser, with viser (optional extra).

The scene, in meters and in the frame of the completion file: the partial view (grey; while
it is shown, the completion's copies of its points, whose std is 0, are left out), the
completed cloud (MC mean, or one MC sample) coloured by its per-point std with a colour bar
in mm, and the top grasps as Robotiq 2F-85 wireframes (rank 1 red, then towards orange,
numbered). GUI: the ranking shown (by the scorer's S, before rescoring, or by Algorithm 1's
S' = S - W_u * sum of std in the closing region, after), a W_u slider that re-ranks the
candidates live through the jitted `rescore.rescore_arrays`, the number of grasps shown, and
a slider over the MC samples (disabled for files saved without them).

    handle = serve("completion.npz", block=False)   # returns once serving
    print(handle.url); handle.set_w_u(0.5); handle.stop()
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.detect import GraspResult
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85
from jaxgrasp.viz import viewer_data as vd
from jaxgrasp.viz.viewer_data import ViewerGrasps

INSTALL_HINT = 'pip install -e ".[viz]"'
DEFAULT_HOST = "127.0.0.1"  # loopback: the viewer is not exposed unless asked
DEFAULT_PORT = 8080
MAX_SHOWN = 15  # the "grasps shown" slider goes up to the paper's 15 rescored grasps
AFTER, BEFORE = "after rescoring (S')", "before rescoring (S)"
MEAN, SAMPLE = "MC mean", "MC sample t"
PARTIAL_RGB = (140, 140, 140)
GRASP_COLORMAP, GRASP_COLOR_SPAN = "autumn", 0.6  # red (rank 1) to orange: apart from viridis
LINE_PX = 3.0  # wireframe thickness, screen pixels
CAMERA_FOV = np.pi / 3  # vertical field of view of the initial camera, radians


def import_viser():
    """The viser module; InputError naming the install command when it is missing."""
    try:
        import viser
    except ImportError:
        raise InputError(f"the viewer needs viser, an optional extra: {INSTALL_HINT}") from None
    return viser


class _Viewer:
    """The scene and GUI of one server; callbacks run on viser's threads, under `lock`."""

    def __init__(self, server, completion: dict, grasps: ViewerGrasps, top: int, title: str):
        self.server, self.c, self.g = server, completion, grasps
        self.lock = threading.RLock()
        pts = completion["points"]
        self.vmin, self.vmax = vd.std_range(completion["std"])
        self.colors = vd.colormap_rgb(completion["std"], self.vmin, self.vmax)
        self.point_size = float(np.clip(0.015 * np.ptp(pts, axis=0).max(), 5e-4, 0.01))
        self.arrays = (jnp.asarray(pts), jnp.asarray(completion["std"]))
        self.result = None
        self.labels: list[Any] = []
        self._gui(top, title)
        with self.lock:
            self._draw_clouds()
            self._rerank()

    # ------------------------------------------------------------------ GUI

    def _gui(self, top: int, title: str) -> None:
        gui, c, g = self.server.gui, self.c, self.g
        t = 0 if c["samples"] is None else len(c["samples"])
        gui.add_markdown(f"**{title}**  \n{len(c['points'])} points, {len(c['partial'])} in "
                         f"the partial view, {t} MC samples; {len(g)} candidate grasps "
                         f"({g.scorer}). Meters, the file's frame.")  # fmt: skip
        with gui.add_folder("Clouds"):
            self.show_partial = gui.add_checkbox("partial view", True)
            self.show_completion = gui.add_checkbox("completion", True)
            self.cloud = gui.add_dropdown("completion shows", (MEAN, SAMPLE), initial_value=MEAN,
                                          disabled=t == 0)  # fmt: skip
            hint = "sample t of the MC dropout passes" if t else (
                "this file has no MC samples (jaxgrasp complete --save-samples)")  # fmt: skip
            self.sample = gui.add_slider("MC sample t", 0, max(t - 1, 0), 1, 0,
                                         disabled=t == 0, hint=hint)  # fmt: skip
            std_max = float(c["std"].max())
            gui.add_html(vd.colorbar_html(self.vmin, self.vmax, std_max))
        with gui.add_folder("Grasps"):
            self.ranking = gui.add_dropdown("ranking", (AFTER, BEFORE), initial_value=AFTER)
            w0 = g.w_u if g.w_u > 0 else vd.default_w_u(g.scorer)
            self.w_u = gui.add_slider("W_u", 0.0, 10.0 * w0, w0 / 100.0, float(g.w_u),
                                      hint="S' = S - W_u * sum of std (m) in the closing "
                                      "region (Algorithm 1)")  # fmt: skip
            most = max(min(len(g), MAX_SHOWN), 1)
            self.shown = gui.add_slider("grasps shown", 1, most, 1, min(top, most),
                                        disabled=len(g) == 0)  # fmt: skip
            self.table = gui.add_markdown("")
        for handle, fn in ((self.show_partial, self._draw_clouds), (self.cloud,
                           self._draw_completion), (self.show_completion, self._draw_completion),
                           (self.w_u, self._rerank), (self.ranking, self._draw_grasps),
                           (self.shown, self._draw_grasps)):  # fmt: skip
            handle.on_update(self._locked(fn))
        self.sample.on_update(self._locked(self._on_sample))

    def _locked(self, fn):
        def cb(_event) -> None:
            with self.lock:
                fn()

        return cb

    # ------------------------------------------------------------------ drawing

    def _draw_clouds(self) -> None:
        self._draw_partial()
        self._draw_completion()

    def _draw_partial(self) -> None:
        self.server.scene.add_point_cloud(
            "/partial", self.c["partial"], PARTIAL_RGB, point_size=self.point_size,
            point_shape="circle", visible=self.show_partial.value,
        )  # fmt: skip

    def _on_sample(self) -> None:
        if self.cloud.value != SAMPLE and not self.cloud.disabled:
            self.cloud.value = SAMPLE  # its callback redraws; we hold the lock already
            return
        self._draw_completion()

    def _draw_completion(self) -> None:
        if self.cloud.value == SAMPLE and self.c["samples"] is not None:
            pts = np.asarray(self.c["samples"][int(self.sample.value)], np.float32)
        else:
            pts = self.c["points"]
        keep = ~self.c["is_input"] if self.show_partial.value else slice(None)
        self.server.scene.add_point_cloud(
            "/completion", pts[keep], self.colors[keep], point_size=self.point_size,
            point_shape="circle",
            visible=self.show_completion.value,
        )  # fmt: skip

    def _rerank(self) -> None:
        if len(self.g):
            self.result = vd.rerank(self.g, *self.arrays, float(self.w_u.value))
        self._draw_grasps()

    def order(self) -> np.ndarray:
        """Candidate indices, best first, in the ranking the GUI shows."""
        if self.result is None:
            return np.zeros(0, np.int32)
        key = self.result.order_after if self.ranking.value == AFTER else self.result.order_before
        return np.asarray(key)

    def _draw_grasps(self) -> None:
        for label in self.labels:
            label.remove()
        self.labels = []
        shown = self.order()[: int(self.shown.value)]
        if len(shown) == 0:
            self.server.scene.add_line_segments("/grasps", np.zeros((0, 2, 3), np.float32),
                                                (0, 0, 0))  # fmt: skip
            self.table.content = "no grasp found"
            return
        from matplotlib import colormaps

        rgb = colormaps[GRASP_COLORMAP](np.linspace(0.0, GRASP_COLOR_SPAN, len(shown)))[:, :3]
        segments, colours = [], []
        behind = ROBOTIQ_2F85.hand_depth - ROBOTIQ_2F85.pad / 2 + vd.STEM_M
        for rank, i in enumerate(shown):
            pose = self.g.poses[i]
            seg = vd.gripper_segments(pose, self.g.contact_points[i])
            segments.append(seg)
            colours.append(np.broadcast_to((rgb[rank] * 255).astype(np.uint8), seg.shape))
            tail = pose[:3, 3] - behind * pose[:3, 0]
            label = self.server.scene.add_label(f"/grasp_labels/{rank}", str(rank + 1),
                                                position=tail, anchor="bottom-center")  # fmt: skip
            self.labels.append(label)
        self.server.scene.add_line_segments(
            "/grasps", np.concatenate(segments), np.concatenate(colours), thickness=LINE_PX,
            thickness_units="screen",
        )  # fmt: skip
        self.table.content = self._table(shown)

    def _table(self, shown: np.ndarray) -> str:
        r = self.result
        rows = ["| rank | by S | S | S' | std sum mm |", "|---:|---:|---:|---:|---:|"]
        for i in shown:
            rows.append(f"| {int(r.rank_after[i]) + 1} | {int(r.rank_before[i]) + 1} | "
                        f"{float(r.score[i]):.4g} | {float(r.score_uncertainty[i]):.4g} | "
                        f"{float(r.std_sum[i]) * 1e3:.1f} |")  # fmt: skip
        return "\n".join(rows)


@dataclasses.dataclass
class ViewerHandle:
    """A running viewer: its viser server, its URL; `stop()` ends it."""

    server: Any
    url: str
    _viewer: _Viewer

    @property
    def grasps(self) -> ViewerGrasps:
        """The candidates being ranked (completion frame, meters, raw scores S)."""
        return self._viewer.g

    def order(self) -> np.ndarray:
        """(G,) candidate indices, best first, in the ranking currently shown."""
        with self._viewer.lock:
            return self._viewer.order()

    def set_w_u(self, w_u: float) -> None:
        """Move the W_u slider (clients see it, the grasps re-rank)."""
        self._viewer.w_u.value = float(w_u)

    def set_ranking(self, after: bool) -> None:
        """Show the ranking after (S') or before (S) rescoring."""
        self._viewer.ranking.value = AFTER if after else BEFORE

    def set_sample(self, t: int | None) -> None:
        """Show MC sample t (None: the MC mean)."""
        v = self._viewer
        if t is None:
            v.cloud.value = MEAN
        elif v.c["samples"] is None:
            raise InputError("this completion has no MC samples")
        else:
            v.sample.value = int(np.clip(t, 0, len(v.c["samples"]) - 1))
            v.cloud.value = SAMPLE

    def num_clients(self) -> int:
        """Browsers connected now."""
        return len(self.server.get_clients())

    def wait(self) -> None:
        """Block until Ctrl+C, then stop."""
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the server and its threads."""
        self.server.stop()


def _grasps(grasps, completion: dict, scorer, num, w_u, seed, support_plane, weights):
    if grasps is None:
        g = vd.find_candidates(completion["points"], completion["std"], scorer, num, w_u, seed,
                               support_plane, weights)  # fmt: skip
    elif isinstance(grasps, GraspResult):
        g = vd.grasps_from_result(grasps)
    elif isinstance(grasps, ViewerGrasps):
        g = vd.check_viewer_grasps(grasps)
    else:
        g = vd.read_grasp_json(grasps)
    if w_u is not None:
        g = dataclasses.replace(g, w_u=vd.check_nonnegative(w_u, "w_u"))
    vd.check_grasps_near(g, completion["points"], "grasps")
    return g


def serve(
    completion: dict | str | os.PathLike,
    grasps: ViewerGrasps | GraspResult | str | os.PathLike | None = None,
    *,
    top: int = vd.DEFAULT_TOP,
    scorer: str = "antipodal",
    num_candidates: int = vd.DEFAULT_CANDIDATES,
    w_u: float | None = None,
    seed: int = 0,
    support_plane=None,
    scorer_weights=None,
    up="+z",
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    title: str | None = None,
    block: bool = True,
) -> ViewerHandle:
    """Start the viewer of a completion and its grasps; returns once serving (block=False) or
    when stopped by Ctrl+C (block=True).

    completion: a completion file's path or its arrays (`completion_io.load_completion`).
    grasps: a Grasp JSON path, a GraspResult or ViewerGrasps, or None: `num_candidates`
    grasps found on the completion by `scorer` (`detect.detect_grasps`; `support_plane`
    as there, in the file's frame). w_u: initial W_u (None: the grasps', else the paper's
    for the scorer). top: grasps drawn at first. up: the scene's up axis ("+z" for the
    world frame of jaxgrasp data, "-y" for a camera frame). port 0 picks a free one (a
    taken port moves to the next free one; `handle.url` says which).
    InputError for bad files or arguments, or when viser is not installed.
    """
    viser = import_viser()
    for name, v, lo in (("top", top, 1), ("num_candidates", num_candidates, 1), ("port", port, 0)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or not lo <= v <= 65535:
            raise InputError(f"{name}: expected an integer in [{lo}, 65535], got {v!r}")
    up = vd.up_vector(up)
    if isinstance(completion, dict):
        comp = vd.check_completion(completion, title or "completion")
    else:
        comp = vd.read_completion(completion)
        title = title or Path(completion).name
    g = _grasps(grasps, comp, scorer, num_candidates, w_u, seed, support_plane, scorer_weights)
    server = viser.ViserServer(host=host, port=port, label="jaxgrasp view")
    try:
        server.scene.set_up_direction(tuple(float(x) for x in up))
        pads = g.contact_points[np.argsort(-g.scores)[:top]].reshape(-1, 3)  # stems may stick out
        framed = np.concatenate([comp["points"], pads])
        position, look_at = vd.camera_view(framed, comp["partial"], up, CAMERA_FOV)
        cam = server.initial_camera
        cam.fov, cam.near = CAMERA_FOV, 1e-3
        cam.look_at, cam.position = look_at, position
        viewer = _Viewer(server, comp, g, int(top), title or "completion")
    except BaseException:
        server.stop()
        raise
    shown_host = "127.0.0.1" if host in ("0.0.0.0", "") else host
    handle = ViewerHandle(server, f"http://{shown_host}:{server.get_port()}", viewer)
    if block:
        handle.wait()
    return handle
