"""Ours side by side with GPD's own program: per-stage times and the overlap of the candidates.

  JAXGRASP_GPD_ROOT=DIR python bench/vs_gpd.py --samples 30 500 --threads 1 2

DIR is GPD's shared reference folder; its reference_runs/ (see its README, "GPD's own runs")
holds 10 YCB clouds (single views and 8192-point full clouds), GPD's recorded stage times
(results.json) and every candidate GPD kept (grasps/*.npz), for 30 / 500 samples and 1 / 2
threads. We run on the same clouds with the same hand (hand_geometry_2f85.cfg, checked
against `gripper.GPD_2F85_REFERENCE`) and the same number of samples:

  preprocessing  GPD's voxelisation (`gpd_reference.gpd_voxelize`: 3 mm cells, each point snapped to
                 its cell's corner min + 3 mm * floor((p - min) / 3 mm)), each cell once. GPD keeps
                 most repeats (its std::set comparator, "differs in x, y or z", is not a strict weak
                 order, so a repeat is caught only next to its twin in the tree); they weigh in its
                 normals and frames but add no geometry. Not timed on either side.
  normals        `estimate_cloud_normals` (--normals: radius, GPD's 3 cm PCA; or knn, k
                 nearest neighbours) facing the run's camera; for the full clouds GPD's
                 camera is the object's centre and GPD then reverses all normals (its
                 `centered_at_origin`), so we do the same.
  candidates     `grasp_candidates` with GPD's search parameters, GPD's aperture filter and no
                 antipodal filter (as GPD's detector), `--samples` random samples.
  images         GPD's 15-channel images (`gpd_images.hand_images`) of the valid candidates,
                 padded as the detector does (`buckets.pad_indices`), plus the shadow points
                 (`gpd_shadow` from the camera; none for full clouds: the detector's rule for
                 all-round clouds). GPD: its descriptor extraction.
  classification `gpd_net.gpd_score` (the LeNet; shipped dense weights, GPD's convolutions).
  total          ours: the four stages; GPD: normals + its detect_grasps total.
Each stage is a compiled call ended by block_until_ready: compile = first call minus the
median of the next calls (up to --repeats, fewer once a stage has taken --stage-budget-s);
mean over objects. Each object runs in its own process bound to --threads N cores (GPD's
num_threads; GPD's classifier always uses 4 OpenMP threads), prints its line as it
finishes, and is cut off after --object-budget-s and left out of the tables. GPD's time: the
mean over the same objects of its runs with the same cloud, samples and threads. Target: every
stage at least as fast as GPD's, the total at least 2x faster. On a
shared CPU each stage first waits (up to --max-wait-s) until other jobs use at most --max-busy
of the CPUs; the shares seen are printed under the table.

The clouds, the hand file, GPD's candidates and the overlap metric are
`jaxgrasp.experiments.gpd_reference`'s; this script times and prints.

Overlap ("same grasp", `gpd_reference.found`): a candidate of one set is found in the other when
some candidate there has (1) its hand position within --pos-tol (1 cm) and (2) its approach
within --angle-tol (15 deg) and its closing axis within --angle-tol up to sign (a parallel
gripper is symmetric; the hand axis then follows). Position = GPD's `position` column for GPD,
the hand base: sample + R [bottom, center, 0], the palm face midway between the fingers at GPD's
finger placement; for ours `candidates.gpd_hand_frames`, the same point (our pose's TCP is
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

import jax
import numpy as np
from cpu_load import wait_for_quiet  # bench/cpu_load.py

from jaxgrasp.errors import InputError
from jaxgrasp.experiments.gpd_reference import (
    AXIS_TOL_DEG,
    HAND_KEYS,
    STAGES,
    OverlapConfig,
    camera_of,
    find_runs,
    gpd_time,
    mean_skip_nan,
    our_normals,
    overlap_means,
    overlap_one,
    radius_normals,
    read_hand,
    read_runs,
    reference_cloud,
    reference_dir,
    same_hand,
)
from jaxgrasp.grasp.buckets import pad_indices
from jaxgrasp.grasp.candidates import CandidateConfig, grasp_candidates
from jaxgrasp.grasp.gpd_net import gpd_score
from jaxgrasp.grasp.gripper import GPD_2F85_REFERENCE, ROBOTIQ_2F85, HandGeometry
from jaxgrasp.grasp.scorers import gpd_hand_images, load_scorer

TARGET_STAGE, TARGET_TOTAL, TARGET_FOUND = 1.0, 2.0, 0.80  # GPD / ours; found share


# ---------------------------------------------------------------------------------- timing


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
    idx = pad_indices(valid)[0]  # as the detector pads them
    hands = (cands.rotations[idx], cands.samples[idx], cands.bottoms[idx], cands.centers[idx])
    mask = np.ones(len(points), bool)
    shadow_from = None if full else camera  # GPD takes no shadow of a complete cloud
    out["images"], imgs = t(lambda: gpd_hand_images(points, normals, mask, shadow_from, key,
                                                    hands, "auto"))  # as the detector  # fmt: skip
    out["classification"] = t(lambda: gpd_score(model, imgs))[0]
    out["num_images"] = int(len(idx))
    return {**out, "busy": busy}


# ---------------------------------------------------------------------- worker and tables


def overlap_config(args) -> OverlapConfig:
    return OverlapConfig(geom=args.geom, pos_tol=args.pos_tol, angle_tol=args.angle_tol,
                         normals_k=args.normals_k, reference_normals=args.reference_normals,
                         seed=args.seed)  # fmt: skip


def worker(args) -> dict:
    """Everything measured in one process bound to args.threads cores."""
    cpus = sorted(os.sched_getaffinity(0))[: args.threads]
    os.sched_setaffinity(0, cpus)  # before JAX creates its CPU client and thread pools
    ref = reference_dir()
    runs = read_runs(ref)
    model = load_scorer("gpd")
    rows = []
    for obj in args.objects:
        for cloud in args.clouds:
            run = find_runs(runs, obj, cloud, args.samples[0])[0]
            points = reference_cloud(ref, run)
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
                                                 overlap_config(args))  # fmt: skip
                rows.append(row)
                print(f"  {obj} {cloud} {samples} samples, {args.threads} thread(s) done",
                      file=sys.stderr, flush=True)  # fmt: skip
    return {"threads": args.threads, "rows": rows, "device": jax.devices()[0].device_kind}


def _stage_s(stages: dict, stage: str, i: int) -> float:
    """Compile (i = 0) or run (i = 1) seconds of a stage; "total" sums the four."""
    return sum(stages[k][i] for k in STAGES) if stage == "total" else stages[stage][i]


def print_object(rows, runs, threads: int) -> None:
    """One line per row of an object as soon as it is done: ours and GPD's seconds per stage."""
    for r in rows:
        st = r["stages"]
        cells = []
        for stage in (*STAGES, "total"):
            ours = _stage_s(st, stage, 1)
            ref = gpd_time(runs, [r["object"]], r["cloud"], r["samples"], threads, stage)
            cells.append(f"{stage} {ours:.3f} / {ref:.3f} ({ref / ours if ours > 0 else 0:.1f}x)")
        print(f"  {r['object']} {r['cloud']} {r['samples']} samples, {threads} thread(s), ours / "
              f"GPD s: " + ", ".join(cells), flush=True)  # fmt: skip


def print_timing(results, runs, args) -> None:
    print(f"\nStage times, mean over the objects done (s); ratio = GPD / ours "
          f"(target: >= {TARGET_STAGE:g}x per stage, >= {TARGET_TOTAL:g}x in total)\n")  # fmt: skip
    print("| cloud | samples | threads | stage | ours run (s) | ours compile (s) | GPD (s) "
          "| GPD / ours | target met |\n|---|---:|---:|---|---:|---:|---:|---:|---|")  # fmt: skip
    for res in results:
        for cloud in args.clouds:
            for samples in args.samples:
                rows = [r["stages"] for r in res["rows"]
                        if r["cloud"] == cloud and r["samples"] == samples]  # fmt: skip
                for stage in (*STAGES, "total"):
                    run = mean_skip_nan([_stage_s(s, stage, 1) for s in rows])
                    comp = mean_skip_nan([_stage_s(s, stage, 0) for s in rows])
                    ref = gpd_time(runs, res["objects"], cloud, samples, res["threads"], stage)
                    ratio = ref / run if run > 0 else float("nan")
                    target = TARGET_TOTAL if stage == "total" else TARGET_STAGE
                    name = f"**{stage}**" if stage == "total" else stage
                    print(f"| {cloud} | {samples} | {res['threads']} | {name} | {run:.3f} "
                          f"| {comp:.2f} | {ref:.3f} | {ratio:.1f}x "
                          f"| {'yes' if ratio >= target else '**no**'} |")  # fmt: skip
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


def print_overlap(results, args) -> None:
    rows = next((r["rows"] for r in results if "overlap" in r["rows"][0]), None)
    if rows is None:
        return
    means = list(overlap_means(rows, args.clouds, args.samples))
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
    same = same_hand(hand, GPD_2F85_REFERENCE)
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
    p.add_argument("--object-budget-s", type=float, default=600.0,
                   help="each object runs in its own process, cut off after this long and left "
                   "out of the tables (default 600)")  # fmt: skip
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
    try:
        ref = reference_dir()
    except InputError as e:
        print(f"vs_gpd: {e}", file=sys.stderr)
        sys.exit(2)
    runs = read_runs(ref)
    args.objects = args.objects or sorted({r["object"] for r in runs})
    load = os.getloadavg()
    print(f"Ours vs GPD's own runs; {_cpu_model()}, {os.cpu_count()} CPUs, JAX {jax.__version__}, "
          f"{datetime.date.today().isoformat()}; load average before the run {load[0]:.2f} / "
          f"{load[1]:.2f} (1 / 5 min); objects: {', '.join(args.objects)}")  # fmt: skip
    geom = print_hand(ref)
    results = []
    for i, threads in enumerate(args.threads if args.timing else args.threads[-1:]):
        res = {"threads": threads, "rows": [], "objects": [], "device": "?"}
        for obj in args.objects:  # one process per object, so that a slow one is cut off
            w = {k: v for k, v in vars(args).items() if k != "worker"}
            w.update(objects=[obj], threads=threads, overlap=args.overlap and i == 0,
                     geom=dataclasses.asdict(geom))  # fmt: skip
            cmd = [sys.executable, __file__, "--worker", json.dumps(w)]
            try:
                out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=os.environ,
                                     timeout=args.object_budget_s)  # fmt: skip
            except subprocess.TimeoutExpired:
                print(f"  {obj}, {threads} thread(s): over the {args.object_budget_s:g} s budget, "
                      "left out of the tables", flush=True)  # fmt: skip
                continue
            if out.returncode:
                sys.exit(f"vs_gpd: {obj}, {threads} thread(s) failed (exit {out.returncode})")
            done = json.loads(out.stdout.strip().splitlines()[-1])
            res["rows"] += done["rows"]
            res["objects"].append(obj)
            res["device"] = done["device"]
            if args.timing:
                print_object(done["rows"], runs, threads)
        if res["rows"]:
            results.append(res)
    if not results:
        sys.exit("vs_gpd: no object finished within its budget")
    print(f"\nOurs on {results[0]['device']}; load average after {os.getloadavg()[0]:.2f}")
    if args.timing:
        print_timing(results, runs, args)
    print_overlap(results, args)


if __name__ == "__main__":
    main()
