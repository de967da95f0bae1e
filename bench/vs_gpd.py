"""Ours side by side with GPD's own program: per-stage times and the overlap of the candidates.

  JAXGRASP_GPD_ROOT=DIR python bench/vs_gpd.py --samples 30 500 --threads 1 2

DIR is GPD's shared reference folder; its reference_runs/ (see its README, "GPD's own runs")
holds 10 YCB clouds (single views and 8192-point full clouds), GPD's recorded stage times
(results.json) and every candidate GPD kept (grasps/*.npz), for 30 / 500 samples and 1 / 2
threads. We run on the same clouds with the same hand (hand_geometry_2f85.cfg, checked
against `gripper.GPD_2F85_REFERENCE`) and the same number of samples:

  preprocessing  GPD's voxelisation (3 mm cells, each point snapped to its cell's corner
                 min + 3 mm * floor((p - min) / 3 mm)), each cell once. GPD keeps most repeats
                 (its std::set comparator, "differs in x, y or z", is not a strict weak order,
                 so a repeat is caught only next to its twin in the tree); they weigh in its
                 normals and frames but add no geometry. Not timed on either side.
  normals        `estimate_cloud_normals` (--normals: radius, GPD's 3 cm PCA; or knn, k
                 nearest neighbours) facing the run's camera; for the full clouds GPD's
                 camera is the object's centre and GPD then reverses all normals (its
                 `centered_at_origin`), so we do the same.
  candidates     `grasp_candidates` with GPD's search parameters, GPD's aperture filter and no
                 antipodal filter (as GPD's detector), `--samples` random samples.
  images         GPD's 15-channel images (`gpd_image.hand_images`) of the valid candidates,
                 padded as the pipeline does (`pipeline.candidate_bucket`), plus the shadow points
                 (`gpd_shadow` from the camera; none for full clouds: the pipeline's rule for
                 all-round clouds). GPD: its descriptor extraction.
  classification `gpd_net.gpd_score` (the LeNet; shipped dense weights, GPD's convolutions).
  total          ours: the four stages; GPD: normals + its detect_grasps total.
Each stage is a compiled call ended by block_until_ready: compile = first call minus the
median of the next calls (up to --repeats, fewer once a stage has taken --stage-budget-s);
mean over objects. --threads N runs ours in a process bound to N cores (GPD's num_threads;
GPD's classifier always uses 4 OpenMP threads). GPD's time: the mean over the same objects of
its runs with the same cloud, samples and threads. Target: ours >= 5x faster per stage. On a
shared CPU each stage first waits (up to --max-wait-s) until other jobs use at most --max-busy
of the CPUs; the shares seen are printed under the table.

Overlap ("same grasp"): a candidate of one set is found in the other when some candidate
there has (1) its hand position within --pos-tol (1 cm) and (2) its approach within
--angle-tol (15 deg) and its closing axis within --angle-tol up to sign (a parallel gripper is
symmetric; the hand axis then follows). Position = GPD's `position` column for GPD, the hand
base: sample + R [bottom, center, 0], the palm face midway between the fingers at GPD's finger
placement; for ours `candidates.gpd_hand_frames`, the same point (our pose's TCP is
position + tcp_depth * approach + offset * closing; our re-centring along the closing axis is
left out, as GPD has none). GPD samples from the clock, so overlaps are statistical.
Table 1: ours with --samples random samples against each GPD run; "TCPs" compares tool centre
points instead (GPD's position + tcp_depth * approach; ours re-centred, as the library
outputs them); "dense": ours sampling every point; "GPD vs GPD": GPD's 1-thread run against
its 2-thread run (two independent draws: as much agreement as random samples allow).
Table 2: ours from GPD's own sample points (those with a GPD candidate), so only normals,
local frames and the hand search can differ; "own sample" matches each GPD candidate only
against our hands of its sample; those are then split by our local frame's curvature axis:
within 2 deg of GPD's (up to sign), then of GPD's sign or flipped (an eigenvector's sign is
arbitrary; a flipped axis mirrors the hand, and GPD's finger search is not mirror-symmetric).
Rows "ours" use our default normals (k = 16 nearest neighbours, what the trained scorers
saw); rows "3 cm" GPD's estimate (PCA over a 3 cm radius, GPD's normals_radius), computed by
`estimate_cloud_normals(radius=0.03)`, which --normals radius (the default) also times.
Target: >= 80 % of GPD's found.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from cpu_load import wait_for_quiet  # bench/cpu_load.py
from scipy.spatial import cKDTree

from jaxgrasp.grasp.candidates import (
    CandidateConfig,
    estimate_cloud_normals,
    gpd_hand_frames,
    grasp_candidates,
)
from jaxgrasp.grasp.gpd_image import gpd_shadow, hand_images
from jaxgrasp.grasp.gpd_net import GPD_ROOT_ENV, gpd_score
from jaxgrasp.grasp.gripper import GPD_2F85_REFERENCE, ROBOTIQ_2F85, HandGeometry
from jaxgrasp.grasp.pipeline import candidate_bucket, load_scorer

VOXEL_M = 0.003  # GPD's voxel_size (GraspDetector default, reference runs)
GPD_NORMALS_RADIUS_M = 0.03  # GPD's normals_radius (GraspDetector default)
IMAGE_BATCH = 32  # grasp images per lax.map step, as the pipeline
MIN_BUCKET = 16  # smallest padded image batch, as the pipeline
STAGES = ("normals", "candidates", "images", "classification")
GPD_KEYS = {"normals": "normals_s", "candidates": "candidate_generation_s",
            "images": "images_s", "classification": "classification_s"}  # fmt: skip
TARGET_SPEEDUP, TARGET_FOUND = 5.0, 0.80  # issue brief
AXIS_TOL_DEG = 2.0  # curvature axes this close (up to sign) count as the same axis
HAND_KEYS = ("finger_width", "hand_outer_diameter", "hand_depth", "hand_height", "init_bite")


# ------------------------------------------------------------------------------ GPD's data


def reference_dir() -> Path:
    root = os.environ.get(GPD_ROOT_ENV)
    ref = Path(root or "") / "reference_runs"
    if not root or not (ref / "results.json").is_file():
        sys.exit(f"vs_gpd: set {GPD_ROOT_ENV} to GPD's folder holding reference_runs/results.json")
    return ref


def read_pcd(path: Path) -> np.ndarray:
    """x y z of an ASCII .pcd file, (N, 3) float32."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("DATA ascii")) + 1
    return np.loadtxt(lines[start:], dtype=np.float32, usecols=(0, 1, 2), ndmin=2)


def gpd_voxelize(points: np.ndarray) -> np.ndarray:
    """GPD's Cloud::voxelizeCloud in float32: cell corners min + 3 mm * floor((p - min) / 3 mm),
    each cell once (first-seen order)."""
    lo, cell = points.min(axis=0), np.float32(VOXEL_M)
    snapped = (lo + cell * np.floor((points - lo) / cell)).astype(np.float32)
    _, first = np.unique(snapped, axis=0, return_index=True)
    return snapped[np.sort(first)]


def read_hand(path: Path) -> HandGeometry:
    """The HandGeometry of a GPD hand_geometry .cfg (max_aperture: GPD's default 0.085)."""
    cfg = {}
    for line in path.read_text().splitlines():
        key, eq, value = line.split("#")[0].partition("=")
        if eq:
            cfg[key.strip()] = float(value)
    return HandGeometry(**{k: cfg[k] for k in HAND_KEYS})


def gpd_candidates(ref: Path, run: dict):
    """GPD's candidates of a run: positions (n, 3), rotations (n, 3, 3) [approach, binormal,
    axis] and samples (n, 3)."""
    z = np.load(ref / run["all_grasps"])
    g, cols = z["grasps"], [str(c) for c in z["columns"]]
    col = lambda *names: g[:, [cols.index(n) for n in names]]
    rot = np.stack([col("ax", "ay", "az"), col("bx", "by", "bz"), col("hx", "hy", "hz")], -1)
    return col("px", "py", "pz"), rot, col("sx", "sy", "sz")


def find_runs(runs, obj, cloud, samples, threads=None):
    return [r for r in runs if r["object"] == obj and r["cloud"] == cloud
            and r["num_samples"] == samples and threads in (None, r["num_threads"])]  # fmt: skip


def camera_of(run: dict) -> np.ndarray:
    return np.array(run["cfg_overrides"]["camera_position"].split(), np.float32)


# ------------------------------------------------------------------------------------ ours


def timed(fn, repeats: int, budget_s: float):
    """((compile s, median run s), fn's result): first call minus the median of up to
    `repeats` more calls (at least one; no more once the stage has taken budget_s)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = spent = time.perf_counter() - t0
    runs = []
    while len(runs) < repeats and (not runs or spent < budget_s):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
        spent += runs[-1]
    run = statistics.median(runs)
    return (max(first - run, 0.0), run), out


def our_normals(points, camera, full: bool, k: int):
    """Normals facing GPD's camera; on full clouds reversed as GPD's centered_at_origin does."""
    n = estimate_cloud_normals(points, None, camera, k=k)
    return -n if full else n


def radius_normals(points, camera, full: bool, radius: float = GPD_NORMALS_RADIUS_M):
    """GPD's normals (PCL NormalEstimation: PCA over a radius, facing the camera) by our
    `estimate_cloud_normals(radius=...)`; on full clouds reversed as GPD's centered_at_origin."""
    n = estimate_cloud_normals(points, None, camera, radius=radius)
    return -n if full else n


def _padded(idx: np.ndarray) -> np.ndarray:
    size = candidate_bucket(len(idx))
    return np.concatenate([idx, np.full(size - len(idx), idx[0])]).astype(np.int32)


def time_stages(points, camera, full, samples, key, model, args) -> dict:
    """Our four stages on one cloud: {stage: (compile s, run s)}, candidate and image counts,
    and the CPU share other jobs used just before each stage ("busy")."""
    busy = []

    def t(fn):
        busy.append(wait_for_quiet(args.max_busy, args.max_wait_s))
        return timed(fn, args.repeats, args.stage_budget_s)

    out = {}
    if args.normals == "radius":
        out["normals"], normals = t(lambda: radius_normals(points, camera, full))
    else:
        out["normals"], normals = t(lambda: our_normals(points, camera, full, args.normals_k))
    config = CandidateConfig(num_samples=samples, filter_antipodal=False)
    cand = lambda: grasp_candidates(points, normals, key=key, config=config, geom=args.geom)
    out["candidates"], cands = t(cand)
    valid = np.flatnonzero(np.asarray(cands.valid))
    out["num_valid"] = int(len(valid))
    if len(valid) == 0:
        out["images"] = out["classification"] = (0.0, 0.0)
        return {**out, "busy": busy}
    idx = _padded(valid)
    hands = (cands.rotations[idx], cands.samples[idx], cands.bottoms[idx], cands.centers[idx])
    mask = np.ones(len(points), bool)

    def images():
        shadow = (np.zeros((0, 3), np.float32) if full
                  else gpd_shadow(points, camera[None], seed=0).astype(np.float32))  # fmt: skip
        shadow = np.concatenate([shadow, np.zeros((MIN_BUCKET, 3), np.float32)])
        shadow_mask = np.arange(len(shadow)) < len(shadow) - MIN_BUCKET
        return hand_images(points, normals, mask, shadow, shadow_mask, *hands,
                           batch_size=IMAGE_BATCH)  # fmt: skip

    out["images"], imgs = t(images)
    out["classification"] = t(lambda: gpd_score(model, imgs))[0]
    out["num_images"] = int(len(idx))
    return {**out, "busy": busy}


class Ours(NamedTuple):
    """Our valid candidates: GPD positions (n, 3), rotations (n, 3, 3), our TCPs (n, 3), their
    sample slots (n,), and the hand axis (minus the curvature axis) of every slot (S, 3)."""

    pos: np.ndarray
    rot: np.ndarray
    tcp: np.ndarray
    slot: np.ndarray
    axes: np.ndarray


def our_candidates(points, normals, key, geom, samples=None, sample_idx=None) -> Ours:
    """`samples` random samples, or the points `sample_idx`."""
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
    """(A,) bool: which candidates of a have a match in b ("same grasp", module docstring)."""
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


def _on_gpd_samples(g, points, n, key, args, share) -> dict:
    """Ours from the sample points of GPD's candidates g: overlap, and how each GPD candidate
    fares against our hands of its own sample, by our local frame's curvature axis (GPD's hand
    axis is minus that axis): close to GPD's (up to sign), then of the same sign or flipped."""
    dist, at = cKDTree(points).query(g[2])
    samples, slot = np.unique(at, return_inverse=True)
    mine = our_candidates(points, n, key, args.geom, sample_idx=samples.astype(np.int32))
    own = np.zeros(len(slot), bool)  # found among the hands of the same sample
    for i in range(len(samples)):
        a, b = slot == i, mine.slot == i
        own[a] = found(g[0][a], g[1][a], mine.pos[b], mine.rot[b], args.pos_tol, args.angle_tol)
    cos = np.sum(mine.axes[slot] * g[1][:, :, 2], axis=1)
    near = np.abs(cos) >= np.cos(np.radians(AXIS_TOL_DEG))
    return {
        "same_gpd_in_ours": share(g[:2], mine[:2]),
        "same_ours_in_gpd": share(mine[:2], g[:2]),
        "own_sample": _share(own),
        "axis_close": _share(near),
        "axis_same_sign": _share(cos[near] > 0),
        "found_same_sign": _share(own[near & (cos > 0)]),
        "found_flipped": _share(own[near & (cos < 0)]),
        "sample_gap_m": float(dist.max()),
    }


def overlap_one(ref, runs, obj, cloud, samples, points, camera, args) -> dict:
    """Overlap shares of one cloud and sample count, for our normals (and GPD's 3 cm ones)."""
    full = cloud == "full"
    share = lambda a, b: _share(found(*a, *b, args.pos_tol, args.angle_tol))
    gpd = [gpd_candidates(ref, r) for r in find_runs(runs, obj, cloud, samples)]
    key = jax.random.key(args.seed)
    out = {"gpd_vs_gpd": share(gpd[0][:2], gpd[-1][:2]),
           "gpd_vs_gpd_back": share(gpd[-1][:2], gpd[0][:2])}  # fmt: skip
    normals = {"ours": our_normals(points, camera, full, args.normals_k)}
    if args.reference_normals:
        normals["3 cm"] = radius_normals(points, camera, full)
    for name, n in normals.items():
        mine = our_candidates(points, n, key, args.geom, samples=samples)
        dense = our_candidates(points, n, key, args.geom, sample_idx=np.arange(len(points)))
        tcp = lambda g: (g[0] + args.geom.tcp_depth * g[1][:, :, 0], g[1])  # GPD's TCP
        out[name] = {
            "gpd_in_ours": statistics.mean(share(g[:2], mine[:2]) for g in gpd),
            "ours_in_gpd": statistics.mean(share(mine[:2], g[:2]) for g in gpd),
            "gpd_in_ours_tcp": statistics.mean(share(tcp(g), (mine.tcp, mine.rot)) for g in gpd),
            "dense_gpd_in_ours": share(gpd[0][:2], dense[:2]),
            "num_ours": len(mine[0]),
            "num_gpd": statistics.mean(len(g[0]) for g in gpd),
            **_on_gpd_samples(gpd[0], points, n, key, args, share),
        }
    return out


# ---------------------------------------------------------------------- worker and tables


def worker(args) -> dict:
    """Everything measured in one process bound to args.threads cores."""
    cpus = sorted(os.sched_getaffinity(0))[: args.threads]
    os.sched_setaffinity(0, cpus)  # before JAX creates its CPU client and thread pools
    ref = reference_dir()
    runs = json.loads((ref / "results.json").read_text())["runs"]
    model = load_scorer("gpd")
    rows = []
    for obj in args.objects:
        for cloud in args.clouds:
            run = find_runs(runs, obj, cloud, args.samples[0])[0]
            points = gpd_voxelize(read_pcd(ref / run["pcd"]))
            camera = camera_of(run)
            for samples in args.samples:
                key = jax.random.key(args.seed)
                row = {"object": obj, "cloud": cloud, "samples": samples, "points": len(points),
                       "load": os.getloadavg()[0]}  # fmt: skip
                if args.timing:
                    row["stages"] = time_stages(points, camera, cloud == "full", samples, key,
                                                model, args)  # fmt: skip
                if args.overlap:
                    row["overlap"] = overlap_one(ref, runs, obj, cloud, samples, points, camera,
                                                 args)  # fmt: skip
                rows.append(row)
                print(f"  {obj} {cloud} {samples} samples, {args.threads} thread(s) done",
                      file=sys.stderr, flush=True)  # fmt: skip
    return {"threads": args.threads, "rows": rows, "device": jax.devices()[0].device_kind}


def _mean(xs) -> float:
    xs = [x for x in xs if x == x]  # drop NaN (no candidates)
    return statistics.mean(xs) if xs else float("nan")


def gpd_time(runs, objects, cloud, samples, threads, stage) -> float:
    sel = [r for o in objects for r in find_runs(runs, o, cloud, samples, threads)]
    t = lambda r: (r["gpd_timings_s"]["normals_s"] + r["gpd_timings_s"]["detect_total_s"]
                   if stage == "total" else r["gpd_timings_s"][GPD_KEYS[stage]])  # fmt: skip
    return _mean([t(r) for r in sel])


def _stage_s(stages: dict, stage: str, i: int) -> float:
    """Compile (i = 0) or run (i = 1) seconds of a stage; "total" sums the four."""
    return sum(stages[k][i] for k in STAGES) if stage == "total" else stages[stage][i]


def print_timing(results, runs, args) -> None:
    print(f"\nStage times, mean over {len(args.objects)} objects (s); ratio = GPD / ours "
          f"(target >= {TARGET_SPEEDUP:.0f}x)\n")  # fmt: skip
    print("| cloud | samples | threads | stage | ours run (s) | ours compile (s) | GPD (s) "
          "| GPD / ours | >= 5x |\n|---|---:|---:|---|---:|---:|---:|---:|---|")  # fmt: skip
    for res in results:
        for cloud in args.clouds:
            for samples in args.samples:
                rows = [r["stages"] for r in res["rows"]
                        if r["cloud"] == cloud and r["samples"] == samples]  # fmt: skip
                for stage in (*STAGES, "total"):
                    run = _mean([_stage_s(s, stage, 1) for s in rows])
                    comp = _mean([_stage_s(s, stage, 0) for s in rows])
                    ref = gpd_time(runs, args.objects, cloud, samples, res["threads"], stage)
                    ratio = ref / run if run > 0 else float("nan")
                    name = f"**{stage}**" if stage == "total" else stage
                    print(f"| {cloud} | {samples} | {res['threads']} | {name} | {run:.3f} "
                          f"| {comp:.2f} | {ref:.3f} | {ratio:.1f}x "
                          f"| {'yes' if ratio >= TARGET_SPEEDUP else '**no**'} |")  # fmt: skip
    for res in results:
        stages = [r["stages"] for r in res["rows"]]
        busy = [b for s in stages for b in s["busy"]]
        loads = [r["load"] for r in res["rows"]]
        print(f"\n{res['threads']} thread(s): ours {sum(s['num_valid'] for s in stages)} valid "
              f"candidates, {sum(s.get('num_images', 0) for s in stages)} images (padded) over "
              f"all rows; CPUs busy with other jobs just before each stage: median "
              f"{statistics.median(busy):.0%}, max {max(busy):.0%} "
              f"({sum(b > args.max_busy for b in busy)} of {len(busy)} stages above "
              f"--max-busy); 1-min load average {min(loads):.2f}-{max(loads):.2f} at the rows' "
              f"starts.")  # fmt: skip


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.0f} %"


def _overlap_means(rows, clouds, samples_list):
    """(cloud, samples, normals, {key: mean over objects}, (GPD t1 vs t2, t2 vs t1))."""
    for cloud in clouds:
        for samples in samples_list:
            sel = [r["overlap"] for r in rows if r["cloud"] == cloud and r["samples"] == samples]
            gg = _mean([o["gpd_vs_gpd"] for o in sel]), _mean([o["gpd_vs_gpd_back"] for o in sel])
            for name in [k for k in ("ours", "3 cm") if k in sel[0]]:
                keys = sel[0][name]
                yield cloud, samples, name, {k: _mean([o[name][k] for o in sel]) for k in keys}, gg


def print_overlap(results, args) -> None:
    rows = next((r["rows"] for r in results if "overlap" in r["rows"][0]), None)
    if rows is None:
        return
    means = list(_overlap_means(rows, args.clouds, args.samples))
    print(f"\nCandidate overlap, mean over objects. Found = some candidate of the other set "
          f"within {args.pos_tol * 100:g} cm (hand base) and {args.angle_tol:g} deg (approach, "
          f"and closing axis up to sign). Target: >= {TARGET_FOUND:.0%} of GPD's found."
          "\n")  # fmt: skip
    print("| cloud | samples | our normals | ours cands | GPD cands | GPD found by ours "
          "| ours found by GPD | GPD found (TCPs) | dense: GPD found | GPD vs GPD | >= 80 % |\n"
          "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---|")  # fmt: skip
    for cloud, samples, name, m, gg in means:
        ok = "yes" if m["gpd_in_ours"] >= TARGET_FOUND else "**no**"
        print(f"| {cloud} | {samples} | {name} | {m['num_ours']:.0f} | {m['num_gpd']:.0f} "
              f"| {_pct(m['gpd_in_ours'])} | {_pct(m['ours_in_gpd'])} "
              f"| {_pct(m['gpd_in_ours_tcp'])} | {_pct(m['dense_gpd_in_ours'])} "
              f"| {_pct(gg[0])} / {_pct(gg[1])} | {ok} |")  # fmt: skip
    print(f"\nOurs from GPD's own sample points (those with a GPD candidate): the curvature "
          f"axis of our local frame against GPD's (within {AXIS_TOL_DEG:g} deg up to sign; "
          f"then its sign), and GPD's candidates found by sign.\n")  # fmt: skip
    print("| cloud | samples | our normals | GPD found by ours | ours found by GPD "
          "| found, own sample | axis within 2 deg | same sign | found: same sign | flipped |\n"
          "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")  # fmt: skip
    for cloud, samples, name, m, _ in means:
        cols = ("same_gpd_in_ours", "same_ours_in_gpd", "own_sample", "axis_close",
                "axis_same_sign", "found_same_sign", "found_flipped")  # fmt: skip
        print(f"| {cloud} | {samples} | {name} | " + " | ".join(_pct(m[c]) for c in cols) + " |")
    gap = max(r["overlap"]["ours"]["sample_gap_m"] for r in rows)
    print(f"\n(GPD's sample points lie on our voxelised clouds within {gap:.1e} m.)")
    if args.per_object:
        print("\n| object | cloud | samples | our normals | GPD found by ours | ours found by GPD "
              "| on GPD's samples | dense | GPD vs GPD |\n"
              "|---|---|---:|---|---:|---:|---:|---:|---:|")  # fmt: skip
        cols = ("gpd_in_ours", "ours_in_gpd", "same_gpd_in_ours", "dense_gpd_in_ours")
        for r in rows:
            for name in [k for k in ("ours", "3 cm") if k in r["overlap"]]:
                x = [_pct(r["overlap"][name][c]) for c in cols] + [_pct(r["overlap"]["gpd_vs_gpd"])]
                print(f"| {r['object']} | {r['cloud']} | {r['samples']} | {name} | "
                      + " | ".join(x) + " |")  # fmt: skip


def print_hand(ref: Path) -> HandGeometry:
    """Compare the runs' hand file with our presets; returns the hand to search with."""
    hand = read_hand(ref / "hand_geometry_2f85.cfg")
    print("\nHand: reference_runs/hand_geometry_2f85.cfg against our presets (m)\n")
    print("| parameter | GPD's cfg | GPD_2F85_REFERENCE | ROBOTIQ_2F85 |\n|---|---:|---:|---:|")
    for k in (*HAND_KEYS, "max_aperture"):
        print(f"| {k} | {getattr(hand, k):g} | {getattr(GPD_2F85_REFERENCE, k):g} "
              f"| {getattr(ROBOTIQ_2F85, k):.4g} |")  # fmt: skip
    same = all(getattr(hand, k) == getattr(GPD_2F85_REFERENCE, k) for k in HAND_KEYS)
    used = (
        "GPD_2F85_REFERENCE matches the cfg and is used; ROBOTIQ_2F85 (the real 2F-85's "
        "fingers) does not."
        if same
        else "No preset matches: the cfg's values are used."
    )  # noqa: E501 fmt: skip
    print(f"\n{used}")
    return GPD_2F85_REFERENCE if same else hand


def _cpu_model() -> str:
    try:
        info = Path("/proc/cpuinfo").read_text()
        return next(x.split(":", 1)[1].strip() for x in info.splitlines() if "model name" in x)
    except (OSError, StopIteration):
        return "unknown CPU"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", help="YCB ids (default: all 10 of the runs)")
    p.add_argument("--clouds", nargs="+", default=["partial", "full"], choices=["partial", "full"])
    p.add_argument("--samples", type=int, nargs="+", default=[30, 500], choices=[30, 500])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], choices=[1, 2])
    p.add_argument("--repeats", type=int, default=3, help="timed calls per stage after the first")
    p.add_argument("--stage-budget-s", type=float, default=20.0,
                   help="stop repeating a stage once it took this long (default 20)")  # fmt: skip
    p.add_argument("--max-busy", type=float, default=0.1,
                   help="before each stage wait until other jobs use at most this share of the "
                   "CPUs (default 0.1)")  # fmt: skip
    p.add_argument("--max-wait-s", type=float, default=900.0,
                   help="longest wait for that before timing anyway (default 900)")  # fmt: skip
    p.add_argument("--normals", default="radius", choices=["radius", "knn"],
                   help="timed normals: GPD's 3 cm PCA (default) or k neighbours")  # fmt: skip
    p.add_argument("--normals-k", type=int, default=CandidateConfig.normals_k,
                   help="neighbours of our normals (default: the library's)")  # fmt: skip
    p.add_argument("--pos-tol", type=float, default=0.01, help="position tolerance, m")
    p.add_argument("--angle-tol", type=float, default=15.0, help="angle tolerance, degrees")
    p.add_argument("--no-overlap", dest="overlap", action="store_false", help="times only")
    p.add_argument("--no-timing", dest="timing", action="store_false", help="overlap only")
    p.add_argument("--no-reference-normals", dest="reference_normals", action="store_false",
                   help="skip the overlap rows with GPD's 3 cm normals")  # fmt: skip
    p.add_argument("--per-object", action="store_true", help="also print overlap per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main() -> None:
    args = parse_args()
    if args.worker:
        w = argparse.Namespace(**json.loads(args.worker))
        w.geom = HandGeometry(**w.geom)
        print(json.dumps(worker(w)))
        return
    ref = reference_dir()
    runs = json.loads((ref / "results.json").read_text())["runs"]
    args.objects = args.objects or sorted({r["object"] for r in runs})
    load = os.getloadavg()
    print(f"Ours vs GPD's own runs; {_cpu_model()}, {os.cpu_count()} CPUs, JAX {jax.__version__}, "
          f"{datetime.date.today().isoformat()}; load average before the run {load[0]:.2f} / "
          f"{load[1]:.2f} (1 / 5 min); objects: {', '.join(args.objects)}")  # fmt: skip
    geom = print_hand(ref)
    results = []
    for i, threads in enumerate(args.threads if args.timing else args.threads[-1:]):
        w = {k: v for k, v in vars(args).items() if k != "worker"}
        w.update(threads=threads, overlap=args.overlap and i == 0,
                 geom=dataclasses.asdict(geom))  # fmt: skip
        cmd = [sys.executable, __file__, "--worker", json.dumps(w)]
        out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=os.environ)
        if out.returncode:
            sys.exit(f"vs_gpd: the {threads}-thread run failed (exit {out.returncode})")
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"\nOurs on {results[0]['device']}; load average after {os.getloadavg()[0]:.2f}")
    if args.timing:
        print_timing(results, runs, args)
    print_overlap(results, args)


if __name__ == "__main__":
    main()
