"""What `jaxgrasp view` shows, without the browser: checked completions, candidate grasps,
Algorithm 1's live re-ranking, std colours, 2F-85 wireframes and the initial camera.

Everything is in meters and in the frame of the completion file; nothing here imports viser.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.checks import check_grasps
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry
from jaxgrasp.grasp.rescore import RescoreResult, rescore_arrays
from jaxgrasp.grasp.scorers import default_w_u
from jaxgrasp.inputs import up_vector
from jaxgrasp.validate import check_cloud, check_nonnegative
from jaxgrasp.viz.grasps import gripper_lines

# Candidates kept for live re-ranking: more than the paper's 15, so that a large W_u can pull
# grasps from further down the scorer's list into the top ones.
DEFAULT_CANDIDATES = 50
DEFAULT_TOP = 5  # the paper executes the top 5 grasps
STD_COLORMAP = "viridis"  # readable on viser's white background, dark = certain
STD_CLIP_PERCENTILE = 99.0  # the colour bar's top: a few outliers do not wash out the rest
# A grasp whose TCP lies this far (m) outside the cloud's bounding box belongs to another
# cloud or frame.
MAX_GRASP_OFFSET_M = 0.2
STEM_M = 0.04  # length of the wireframe's stem behind the palm (the 2F-85's body), m


@dataclasses.dataclass(frozen=True)
class ViewerGrasps:
    """G candidate grasps for live re-ranking, in the completion's frame (meters).

    poses (G, 4, 4) T_frame_grasp (docs/contracts.md, the grasp frame); widths (G,) m;
    scores (G,) the scorer's raw S; contact_points (G, 8, 3); scorer: its name; w_u: the
    initial W_u.
    """

    poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    contact_points: np.ndarray
    scorer: str
    w_u: float

    def __len__(self) -> int:
        return int(self.scores.shape[0])


# ---------------------------------------------------------------------------- completions


def read_completion(path: str | os.PathLike) -> dict:
    """`check_completion` of a completion .npz; InputError for a missing or corrupt file."""
    from jaxgrasp.completion_io import load_completion

    return check_completion(load_completion(path), str(path))


def check_completion(data: dict, source: str = "completion") -> dict:
    """The arrays the viewer needs from a completion file's arrays (docs/contracts.md).

    Returns points (N, 3) float32, std (N,) float32 m, is_input (N,) bool, partial (M, 3)
    float32 (the file's, else the input points), samples (T, N, 3) float16 or None.
    InputError for a missing key, a wrong shape, NaN/Inf or a negative std.
    """
    missing = {"points", "std", "is_input"} - set(data)
    if missing:
        raise InputError(f"{source}: not a completion file, missing {sorted(missing)}")
    points = check_cloud(data["points"], f"{source}: points")
    n = len(points)
    std = _numeric(data["std"], f"{source}: std")
    if std.shape != (n,):
        raise InputError(f"{source}: std has shape {std.shape}, expected ({n},)")
    if not np.isfinite(std).all() or (std < 0).any():
        raise InputError(f"{source}: std must be finite and >= 0")
    is_input = np.asarray(data["is_input"])
    if is_input.shape != (n,):
        raise InputError(f"{source}: is_input has shape {is_input.shape}, expected ({n},)")
    is_input = is_input.astype(bool)
    if "partial" in data:
        partial = check_cloud(data["partial"], f"{source}: partial")
    else:
        partial = points[is_input]
    samples = None
    if "samples" in data:
        samples = _numeric(data["samples"], f"{source}: samples", np.float16)
        if samples.ndim != 3 or samples.shape[1:] != (n, 3) or len(samples) == 0:
            raise InputError(f"{source}: samples has shape {samples.shape}, expected (T, {n}, 3)")
        if not np.isfinite(samples).all():
            raise InputError(f"{source}: samples hold NaN or Inf")
    return {"points": points, "std": std.astype(np.float32), "is_input": is_input,
            "partial": partial, "samples": samples}  # fmt: skip


def _numeric(x, name: str, dtype=np.float32) -> np.ndarray:
    try:
        return np.asarray(x, dtype)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None


# ---------------------------------------------------------------------------- grasps


def grasps_from_result(result) -> ViewerGrasps:
    """The candidates of a `detect.GraspResult` (its raw scores S, not S')."""
    w = float(result.w_u) if result.w_u > 0 else default_w_u(result.scorer)
    return ViewerGrasps(
        poses=np.asarray(result.poses, np.float32),
        widths=np.asarray(result.widths, np.float32),
        scores=np.asarray(result.scores, np.float32),
        contact_points=np.asarray(result.contact_points, np.float32),
        scorer=str(result.scorer),
        w_u=w,
    )


def read_grasp_json(path: str | os.PathLike) -> ViewerGrasps:
    """The grasps of a Grasp JSON (`jaxgrasp grasp --json`): poses, widths, raw scores S and
    contact points, all in the input cloud's frame. InputError for a missing or bad file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        doc = json.loads(path.read_text())
        grasps = doc["grasps"]
        if not isinstance(grasps, list):
            raise TypeError("'grasps' is not a list")
        poses = np.array([g["pose"] for g in grasps], np.float32).reshape(-1, 4, 4)
        widths = np.array([g["width"] for g in grasps], np.float32)
        scores = np.array([g["score"] for g in grasps], np.float32)
        cps = np.array([g["contact_points"] for g in grasps], np.float32).reshape(-1, 8, 3)
        scorers = {str(g.get("scorer", "antipodal")) for g in grasps}
        w_us = [float(g["w_u"]) for g in grasps if float(g.get("w_u", 0.0)) > 0]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable grasp JSON ({e})") from None
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: not a grasp JSON (jaxgrasp grasp --json): {e!r}") from None
    if len(scorers) > 1:
        raise InputError(f"{path}: grasps of several scorers {sorted(scorers)}")
    scorer = scorers.pop() if scorers else "antipodal"
    w = w_us[0] if w_us else default_w_u(scorer)
    return check_viewer_grasps(ViewerGrasps(poses, widths, scores, cps, scorer, w), str(path))


def check_viewer_grasps(grasps: ViewerGrasps, source: str = "grasps") -> ViewerGrasps:
    """`grasps` with float32 arrays of consistent shapes; InputError otherwise."""
    g = len(grasps)
    if g == 0:
        return grasps
    poses = _numeric(grasps.poses, f"{source}: poses")
    widths = _numeric(grasps.widths, f"{source}: widths")
    if poses.shape != (g, 4, 4) or widths.shape != (g,):
        raise InputError(f"{source}: poses {poses.shape} and widths {widths.shape} do not "
                         f"match {g} scores; expected ({g}, 4, 4) and ({g},)")  # fmt: skip
    if not np.isfinite(poses).all() or not np.isfinite(widths).all():
        raise InputError(f"{source}: poses or widths hold NaN or Inf")
    try:
        scores, cps, _ = check_grasps(grasps.scores, grasps.contact_points)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
    w = check_nonnegative(grasps.w_u, f"{source}: w_u")
    return ViewerGrasps(poses, widths, np.asarray(scores), np.asarray(cps), grasps.scorer, w)


def check_grasps_near(grasps: ViewerGrasps, points: np.ndarray, source: str) -> None:
    """InputError when a grasp's TCP is over MAX_GRASP_OFFSET_M outside the cloud's box:
    the grasps were found on another cloud or in another frame."""
    if len(grasps) == 0:
        return
    lo, hi = points.min(0), points.max(0)
    tcp = grasps.poses[:, :3, 3]
    off = np.linalg.norm(np.maximum(lo - tcp, 0) + np.maximum(tcp - hi, 0), axis=1)
    if off.max() > MAX_GRASP_OFFSET_M:
        raise InputError(f"{source}: grasp {int(off.argmax())} is {off.max():.2f} m away from "
                         "the completion's points: not grasps of this cloud or frame")  # fmt: skip


def find_candidates(
    points: np.ndarray,
    std: np.ndarray,
    scorer: str = "antipodal",
    num: int = DEFAULT_CANDIDATES,
    w_u: float | None = None,
    seed: int = 0,
    support_plane=None,
    scorer_weights=None,
) -> ViewerGrasps:
    """The `num` best grasps of the cloud by the scorer's S (`detect.detect_grasps`;
    gpd/pointnet with their shipped weights unless `scorer_weights`, a file or a loaded
    model), in its frame."""
    from jaxgrasp.grasp.detect import DetectConfig, detect_grasps

    config = DetectConfig(scorer=scorer, num=num, w_u=w_u, support_plane=support_plane)
    result = detect_grasps(points, std, config, key=seed, scorer_model=scorer_weights)
    return grasps_from_result(result)


def rerank(grasps: ViewerGrasps, points, std, w_u: float) -> RescoreResult:
    """Algorithm 1 on the candidates (`rescore.rescore_arrays`, jitted, w_u traced so moving
    the slider never recompiles): S' = S - w_u * sum of std in each closing region, ranks
    and orders by S and S'. points (N, 3), std (N,) m, in the grasps' frame."""
    n, g = np.shape(points)[0], len(grasps)
    return rescore_arrays(
        jnp.asarray(grasps.scores), jnp.asarray(grasps.contact_points), jnp.asarray(points),
        jnp.asarray(std), jnp.float32(w_u), jnp.ones(n, bool), jnp.ones(g, bool),
    )  # fmt: skip


# ---------------------------------------------------------------------------- drawing


def std_range(std: np.ndarray) -> tuple[float, float]:
    """(min, top) of the colour scale in m: the smallest std and its STD_CLIP_PERCENTILE."""
    lo = float(std.min())
    return lo, max(float(np.percentile(std, STD_CLIP_PERCENTILE)), lo + 1e-9)


def colormap_rgb(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """(..., 3) uint8 colours of STD_COLORMAP for values scaled to [vmin, vmax] (clipped)."""
    from matplotlib import colormaps

    t = np.clip((np.asarray(values, np.float64) - vmin) / (vmax - vmin), 0.0, 1.0)
    return (colormaps[STD_COLORMAP](t)[..., :3] * 255).round().astype(np.uint8)


def colorbar_html(vmin: float, vmax: float, vmax_all: float) -> str:
    """An HTML colour bar of STD_COLORMAP labelled with its range in mm."""
    stops = colormap_rgb(np.linspace(vmin, vmax, 11), vmin, vmax)
    grad = ", ".join(f"rgb({r},{g},{b})" for r, g, b in stops)
    note = "" if vmax_all <= vmax * 1.0001 else f" (largest {vmax_all * 1e3:.2f})"
    return (
        '<div style="font-size:0.8em;padding:0 0.5em">per-point std, mm'
        f'<div style="height:14px;border-radius:3px;background:linear-gradient(to right, {grad})">'
        '</div><div style="display:flex;justify-content:space-between">'
        f"<span>{vmin * 1e3:.2f}</span><span>{vmax * 1e3:.2f}{note}</span></div></div>"
    )


def gripper_segments(pose: np.ndarray, contact_points: np.ndarray,
                     geom: HandGeometry = ROBOTIQ_2F85) -> np.ndarray:  # fmt: skip
    """(S, 2, 3) line segments of a 2F-85 wireframe in the pose's frame (m): each finger
    from the palm face to the tip (the contact points' faces extended back by the part of
    the finger before the pad), the pads, the palm and a STEM_M stem (`gripper_lines`)."""
    approach = np.asarray(pose[:3, 0], np.float32)
    cps = np.asarray(contact_points, np.float32)
    back = geom.hand_depth - geom.pad  # finger length between the palm face and the pad
    finger = cps.copy()
    for face in (slice(0, 4), slice(4, 8)):
        near = np.argsort(cps[face] @ approach)[:2]  # the two corners nearest the palm
        finger[face][near] -= back * approach
    lines = gripper_lines(pose, finger, STEM_M) + gripper_lines(pose, cps, 0.0)[:2]
    return np.concatenate([np.stack([ln[:-1], ln[1:]], axis=1) for ln in lines])


def camera_view(
    points: np.ndarray, partial: np.ndarray, up="+z", fov: float = np.pi / 3
) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) (3,) m of a camera that frames `points` (the cloud and what else
    should be in view), in their frame: 30 degrees above the horizontal, its azimuth 60
    degrees from the far side (away from the partial view), so the seen side and the
    completed, uncertain side both show. fov: vertical field of view, radians."""
    u = up_vector(up)
    lo, hi = points.min(0), points.max(0)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    far = centre - (partial.mean(0) if len(partial) else centre)
    far -= (far @ u) * u
    if np.linalg.norm(far) < 1e-6:
        far = np.roll(u, 1)  # any horizontal direction
    far /= np.linalg.norm(far)
    side = np.cross(u, far)
    horizontal = np.cos(np.pi / 3) * far + np.sin(np.pi / 3) * side
    direction = np.cos(np.pi / 6) * horizontal + np.sin(np.pi / 6) * u
    distance = radius / np.sin(fov / 2)
    return centre + distance * direction, centre
