"""GPD's own recorded runs, and how far our candidates agree with GPD's (bench/vs_gpd.py).

GPD's shared folder (`$JAXGRASP_GPD_ROOT`, see `reference_dir`) holds reference_runs/: 10 YCB
clouds as ASCII .pcd (single views, and 8192-point full clouds), the hand file
hand_geometry_2f85.cfg, results.json (one entry per run: object, cloud, samples, threads,
camera, GPD's stage times) and every candidate GPD kept (grasps/*.npz). Everything here is
in meters, in the cloud's frame.

Overlap ("same grasp", `found`): a candidate of one set is found in the other when some
candidate there has (1) its hand position within `pos_tol` and (2) its approach within
`angle_tol` and its closing axis within `angle_tol` up to sign (a parallel gripper is
symmetric; the hand axis then follows). Position = GPD's `position` column for GPD, the hand
base: sample + R [bottom, center, 0]; for ours `candidates.gpd_hand_frames`, the same point.
Rotations are (3, 3) with columns [approach, closing (GPD's binormal), hand axis].
"""

from __future__ import annotations

import json
import os
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp.data.cloud_io import read_cloud
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.candidates import (
    CandidateConfig,
    estimate_cloud_normals,
    gpd_hand_frames,
    grasp_candidates,
)
from jaxgrasp.grasp.gpd_net import GPD_ROOT_ENV
from jaxgrasp.grasp.gripper import GPD_2F85_REFERENCE, HandGeometry

VOXEL_M = 0.003  # GPD's voxel_size (GraspDetector default, reference runs)
GPD_NORMALS_RADIUS_M = 0.03  # GPD's normals_radius (GraspDetector default)
AXIS_TOL_DEG = 2.0  # curvature axes this close (up to sign) count as the same axis
HAND_KEYS = ("finger_width", "hand_outer_diameter", "hand_depth", "hand_height", "init_bite")
STAGES = ("normals", "candidates", "images", "classification")
# results.json's keys of GPD's stage times (s)
GPD_KEYS = {"normals": "normals_s", "candidates": "candidate_generation_s",
            "images": "images_s", "classification": "classification_s"}  # fmt: skip


# ------------------------------------------------------------------------------ GPD's data


def reference_dir(root: str | os.PathLike | None = None) -> Path:
    """GPD's reference_runs/ folder under `root` (default: $JAXGRASP_GPD_ROOT); InputError
    when it holds no results.json."""
    root = root or os.environ.get(GPD_ROOT_ENV)
    ref = Path(root or "") / "reference_runs"
    if not root or not (ref / "results.json").is_file():
        raise InputError(f"set {GPD_ROOT_ENV} to GPD's folder holding reference_runs/results.json")
    return ref


def read_runs(ref: Path) -> list[dict]:
    """The runs recorded in ref/results.json (one dict per GPD run)."""
    return json.loads((ref / "results.json").read_text())["runs"]


def snap_to_voxels(points: np.ndarray) -> np.ndarray:
    """Every point (N, 3) m snapped to its voxel's corner min + 3 mm * floor((p - min) / 3 mm),
    float32, repeats kept (N, 3): GPD's snapping before its set drops repeats."""
    lo, cell = points.min(axis=0), np.float32(VOXEL_M)
    return (lo + cell * np.floor((points - lo) / cell)).astype(np.float32)


def gpd_voxelize(points: np.ndarray) -> np.ndarray:
    """GPD's Cloud::voxelizeCloud in float32: (N, 3) m -> (M, 3) float32 cell corners
    min + 3 mm * floor((p - min) / 3 mm), each cell once (first-seen order).

    GPD keeps most repeats (its std::set comparator is not a strict weak order); they add no
    geometry, so here each cell is kept once."""
    snapped = snap_to_voxels(points)
    _, first = np.unique(snapped, axis=0, return_index=True)
    return snapped[np.sort(first)]


def reference_cloud(ref: Path, run: dict) -> np.ndarray:
    """A run's cloud as GPD sees it after preprocessing: (M, 3) float32, voxelised."""
    return gpd_voxelize(read_cloud(ref / run["pcd"]))


def read_hand(path: Path) -> HandGeometry:
    """The HandGeometry of a GPD hand_geometry .cfg (key = value lines, # comments; lengths
    in m; max_aperture: GPD's default 0.085)."""
    cfg = {}
    for line in Path(path).read_text().splitlines():
        key, eq, value = line.split("#")[0].partition("=")
        if eq:
            cfg[key.strip()] = float(value)
    return HandGeometry(**{k: cfg[k] for k in HAND_KEYS})


def same_hand(hand: HandGeometry, preset: HandGeometry = GPD_2F85_REFERENCE) -> bool:
    """Whether `hand` has the preset's GPD hand parameters (HAND_KEYS)."""
    return all(getattr(hand, k) == getattr(preset, k) for k in HAND_KEYS)


def gpd_candidates(ref: Path, run: dict):
    """GPD's candidates of a run: positions (n, 3), rotations (n, 3, 3) [approach, binormal,
    axis] and samples (n, 3), m."""
    z = np.load(ref / run["all_grasps"])
    g, cols = z["grasps"], [str(c) for c in z["columns"]]
    col = lambda *names: g[:, [cols.index(n) for n in names]]
    rot = np.stack([col("ax", "ay", "az"), col("bx", "by", "bz"), col("hx", "hy", "hz")], -1)
    return col("px", "py", "pz"), rot, col("sx", "sy", "sz")


def find_runs(runs, obj, cloud, samples, threads=None) -> list[dict]:
    """The runs of one object, cloud ("partial" / "full") and sample count (and threads)."""
    return [r for r in runs if r["object"] == obj and r["cloud"] == cloud
            and r["num_samples"] == samples and threads in (None, r["num_threads"])]  # fmt: skip


def camera_of(run: dict) -> np.ndarray:
    """The (3,) float32 camera position of a run (m, the cloud's frame)."""
    return np.array(run["cfg_overrides"]["camera_position"].split(), np.float32)


def mean_skip_nan(xs) -> float:
    """The mean of xs without its NaNs (a row with no candidates); NaN when none is left."""
    xs = [x for x in xs if x == x]
    return statistics.mean(xs) if xs else float("nan")


def gpd_time(runs, objects, cloud, samples, threads, stage) -> float:
    """GPD's recorded seconds of a stage (STAGES or "total": normals + detect_grasps), mean
    over its runs of `objects` with that cloud, sample count and thread count."""
    sel = [r for o in objects for r in find_runs(runs, o, cloud, samples, threads)]
    t = lambda r: (r["gpd_timings_s"]["normals_s"] + r["gpd_timings_s"]["detect_total_s"]
                   if stage == "total" else r["gpd_timings_s"][GPD_KEYS[stage]])  # fmt: skip
    return mean_skip_nan([t(r) for r in sel])


# ------------------------------------------------------------------------------------ ours


def our_normals(points, camera, full: bool, k: int):
    """(N, 3) normals of k neighbours facing GPD's camera; on full clouds reversed, as GPD's
    centered_at_origin does (its camera is then the object's centre)."""
    n = estimate_cloud_normals(points, None, camera, k=k)
    return -n if full else n


def radius_normals(points, camera, full: bool, radius: float = GPD_NORMALS_RADIUS_M):
    """GPD's normals (PCL NormalEstimation: PCA over a radius in m, facing the camera) by our
    `estimate_cloud_normals(radius=...)`; on full clouds reversed as GPD's centered_at_origin."""
    n = estimate_cloud_normals(points, None, camera, radius=radius)
    return -n if full else n


class Ours(NamedTuple):
    """Our valid candidates: GPD positions (n, 3), rotations (n, 3, 3), our TCPs (n, 3), their
    sample slots (n,), and the hand axis (minus the curvature axis) of every slot (S, 3)."""

    pos: np.ndarray
    rot: np.ndarray
    tcp: np.ndarray
    slot: np.ndarray
    axes: np.ndarray


def our_candidates(points, normals, key, geom, samples=None, sample_idx=None) -> Ours:
    """Our candidates with GPD's search (no antipodal filter): `samples` random samples, or
    the points `sample_idx` (S,)."""
    n = samples if sample_idx is None else len(sample_idx)
    config = CandidateConfig(num_samples=n, filter_antipodal=False)
    c = grasp_candidates(points, normals, key=key, sample_idx=sample_idx, config=config, geom=geom)
    v = np.asarray(c.valid)
    pos, rot = (np.asarray(a) for a in gpd_hand_frames(c))
    slot = np.repeat(np.arange(n), config.num_orientations)
    return Ours(pos[v], rot[v], np.asarray(c.poses)[v][:, :3, 3], slot[v],
                rot[:: config.num_orientations, :, 2])  # fmt: skip


# --------------------------------------------------------------------------------- overlap


def found(pos_a, rot_a, pos_b, rot_b, pos_tol: float, angle_tol: float) -> np.ndarray:
    """(A,) bool: which candidates of a (positions (A, 3) m, rotations (A, 3, 3)) have a
    match in b within pos_tol (m) and angle_tol (deg) ("same grasp", module docstring)."""
    hit = np.zeros(len(pos_a), bool)
    if len(pos_a) == 0 or len(pos_b) == 0:
        return hit
    c = np.cos(np.radians(angle_tol))
    for i, near in enumerate(cKDTree(pos_b).query_ball_point(pos_a, pos_tol)):
        if near:
            r = rot_b[near]
            same = (r[:, :, 0] @ rot_a[i][:, 0] >= c) & (np.abs(r[:, :, 1] @ rot_a[i][:, 1]) >= c)
            hit[i] = same.any()
    return hit


def _share(mask: np.ndarray) -> float:
    return float(mask.mean()) if len(mask) else float("nan")


@dataclass(frozen=True)
class OverlapConfig:
    """How the overlap is measured: our hand, the tolerances of `found` (m, deg), the
    neighbours of our normals, whether GPD's 3 cm normals get rows too, the sampling seed."""

    geom: HandGeometry = GPD_2F85_REFERENCE
    pos_tol: float = 0.01
    angle_tol: float = 15.0
    normals_k: int = CandidateConfig.normals_k
    reference_normals: bool = True
    seed: int = 0

    def share(self, a, b) -> float:
        """The share of a's candidates (positions, rotations) found in b's; NaN for none."""
        return _share(found(*a, *b, self.pos_tol, self.angle_tol))


def _on_gpd_samples(g, points, n, key, cfg: OverlapConfig) -> dict:
    """Ours from the sample points of GPD's candidates g: overlap, and how each GPD candidate
    fares against our hands of its own sample, by our local frame's curvature axis (GPD's hand
    axis is minus that axis): close to GPD's (up to sign), then of the same sign or flipped."""
    dist, at = cKDTree(points).query(g[2])
    samples, slot = np.unique(at, return_inverse=True)
    mine = our_candidates(points, n, key, cfg.geom, sample_idx=samples.astype(np.int32))
    own = np.zeros(len(slot), bool)  # found among the hands of the same sample
    for i in range(len(samples)):
        a, b = slot == i, mine.slot == i
        own[a] = found(g[0][a], g[1][a], mine.pos[b], mine.rot[b], cfg.pos_tol, cfg.angle_tol)
    cos = np.sum(mine.axes[slot] * g[1][:, :, 2], axis=1)
    near = np.abs(cos) >= np.cos(np.radians(AXIS_TOL_DEG))
    return {
        "same_gpd_in_ours": cfg.share(g[:2], mine[:2]),
        "same_ours_in_gpd": cfg.share(mine[:2], g[:2]),
        "own_sample": _share(own),
        "axis_close": _share(near),
        "axis_same_sign": _share(cos[near] > 0),
        "found_same_sign": _share(own[near & (cos > 0)]),
        "found_flipped": _share(own[near & (cos < 0)]),
        "sample_gap_m": float(dist.max()),
    }


def _overlap_normals(gpd, points, n, key, samples, cfg: OverlapConfig) -> dict:
    """The overlap shares of our candidates from normals n against GPD's runs `gpd`."""
    share = cfg.share
    mine = our_candidates(points, n, key, cfg.geom, samples=samples)
    dense = our_candidates(points, n, key, cfg.geom, sample_idx=np.arange(len(points)))
    tcp = lambda g: (g[0] + cfg.geom.tcp_depth * g[1][:, :, 0], g[1])  # GPD's TCP
    return {
        "gpd_in_ours": statistics.mean(share(g[:2], mine[:2]) for g in gpd),
        "ours_in_gpd": statistics.mean(share(mine[:2], g[:2]) for g in gpd),
        "gpd_in_ours_tcp": statistics.mean(share(tcp(g), (mine.tcp, mine.rot)) for g in gpd),
        "dense_gpd_in_ours": share(gpd[0][:2], dense[:2]),
        "num_ours": len(mine[0]),
        "num_gpd": statistics.mean(len(g[0]) for g in gpd),
        **_on_gpd_samples(gpd[0], points, n, key, cfg),
    }


def overlap_one(ref, runs, obj, cloud, samples, points, camera, cfg: OverlapConfig) -> dict:
    """Overlap shares of one cloud (points (N, 3), camera (3,)) and sample count against
    GPD's runs: GPD's first run against its last ("gpd_vs_gpd", both ways), and per normals
    ("ours", and "3 cm" with cfg.reference_normals) the shares of `_overlap_normals`."""
    full = cloud == "full"
    gpd = [gpd_candidates(ref, r) for r in find_runs(runs, obj, cloud, samples)]
    key = jax.random.key(cfg.seed)
    out = {"gpd_vs_gpd": cfg.share(gpd[0][:2], gpd[-1][:2]),
           "gpd_vs_gpd_back": cfg.share(gpd[-1][:2], gpd[0][:2])}  # fmt: skip
    normals = {"ours": our_normals(points, camera, full, cfg.normals_k)}
    if cfg.reference_normals:
        normals["3 cm"] = radius_normals(points, camera, full)
    for name, n in normals.items():
        out[name] = _overlap_normals(gpd, points, n, key, samples, cfg)
    return out


def overlap_means(rows, clouds, samples_list):
    """Per (cloud, samples, normals) over the rows (dicts with "cloud", "samples" and an
    `overlap_one` "overlap"): (cloud, samples, normals, {key: mean over objects},
    (GPD t1 vs t2, t2 vs t1))."""
    for cloud in clouds:
        for samples in samples_list:
            sel = [r["overlap"] for r in rows if r["cloud"] == cloud and r["samples"] == samples]
            gg = (mean_skip_nan([o["gpd_vs_gpd"] for o in sel]),
                  mean_skip_nan([o["gpd_vs_gpd_back"] for o in sel]))  # fmt: skip
            for name in [k for k in ("ours", "3 cm") if k in sel[0]]:
                keys = sel[0][name]
                means = {k: mean_skip_nan([o[name][k] for o in sel]) for k in keys}
                yield cloud, samples, name, means, gg
