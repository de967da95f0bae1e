"""Time the grasp stage (normals, GPD candidates, scorers, Algorithm 1) and Algorithm 1 alone.

  python bench/grasp.py --points 8192 --samples 500 --grasps 15 1000 --repeats 10

The cloud is an evenly sampled built-in object (`--object`, in meters, as a completion gives
it: no camera, so the GPD images have no shadow channels) with a synthetic per-point std
(`jaxgrasp.experiments.synthetic`).
Rows:
  whole stage   `detect.detect_grasps` with the gpd and the pointnet scorer (trained weights
                as shipped; gpd also needs $JAXGRASP_GPD_ROOT for GPD's conv layers): normals,
                candidates, scoring, top 15 and Algorithm 1, host transfers included.
  its parts     normals (`estimate_cloud_normals`), candidates (`grasp_candidates`) and
                scoring (`score_candidates`: GPD images + LeNet, or closing-region crops +
                PointNetGPD, on all valid candidates). The whole stage is timed first, from
                cold: the first scorer's compile time includes normals and candidates, the
                parts' compile times are what was left to compile.
  Algorithm 1   `rescore.rescore` (the public call: input checks, then the jitted masked
                reduction) and `rescore.rescore_arrays` (the jitted reduction alone) for each
                --grasps count against the whole cloud.
  --profile     after the table, a device profile (bench/devprof.py: kernels by name, time
                per call) of each scorer's scoring call, and the GPD image parts timed apart
                (volume counts, point channels in each per-pixel order, LeNet; the cloud
                has no camera, so no shadow channels).
  --image-batch N...  the gpd whole stage again with N grasp images per lax.map step (0: a
                whole chunk in one vmap; CandidateConfig.image_batch) instead of the
                backend's default (`scorers.GPD_IMAGE_BATCH`: CPU 16, else a whole chunk).
Compile time = first call minus the median of the next --repeats calls (trace + XLA compile of
every shape the call meets); run time = that median, each call ended by block_until_ready.
On a shared CPU each row first waits (up to --max-wait-s) until other jobs use at most
--max-busy of the CPUs; the largest share seen is printed.
Each group of rows (a scorer's whole stage and scoring; normals and candidates; each image
batch; Algorithm 1; the profiles) runs in its own process and prints its rows as they
finish; a group still running after --row-budget-s (compile included) is cut off and says
so, so that one slow configuration never hides the rest.
Targets (issue brief): whole stage < 50 ms on an H100, Algorithm 1 for 15 grasps < 1 ms; "met"
is left blank where the target is for another device.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import statistics
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from cpu_load import cpu_busy, wait_for_quiet  # bench/cpu_load.py
from devprof import device_profile  # bench/devprof.py
from rows import stream_rows  # bench/rows.py

from jaxgrasp.errors import InputError
from jaxgrasp.experiments.synthetic import cloud_with_std, random_grasps
from jaxgrasp.grasp.candidates import estimate_cloud_normals, grasp_candidates
from jaxgrasp.grasp.detect import (
    DEFAULT_NUM,
    DETECTION_CANDIDATES,
    DetectConfig,
    detect_grasps,
    score_candidates,
)
from jaxgrasp.grasp.rescore import rescore, rescore_arrays
from jaxgrasp.grasp.scorers import default_w_u, load_scorer, resolve_image_batch

TARGET_STAGE_MS, TARGET_STAGE_DEVICE = 50.0, "H100"  # whole grasp stage, issue brief
TARGET_RESCORE_MS = 1.0  # Algorithm 1 for 15 grasps, any device, issue brief
TARGET_RESCORE_GRASPS = 15


def _block(x):
    return jax.block_until_ready(x)


@dataclasses.dataclass
class Timer:
    """timer(fn) -> ((compile s, median run s), fn's result): first call minus the median of
    `repeats` more calls, each ended by block_until_ready; first waits for a quiet CPU (`busy`
    keeps the share other jobs used then)."""

    repeats: int
    max_busy: float
    max_wait_s: float
    busy: list = dataclasses.field(default_factory=list)

    def __call__(self, fn) -> tuple[float, float]:
        self.busy.append(wait_for_quiet(self.max_busy, self.max_wait_s))
        t0 = time.perf_counter()
        out = _block(fn())
        first = time.perf_counter() - t0
        runs = []
        for _ in range(self.repeats):
            t0 = time.perf_counter()
            out = _block(fn())
            runs.append(time.perf_counter() - t0)
        run = statistics.median(runs)
        return (max(first - run, 0.0), run), out


def whole_rows(points, std, scorer, config, timer, seed):
    """Rows (name, G, compile s, run s, note) of one scorer: its whole stage, timed first
    from cold (so its compile includes normals and candidates), then its scoring call alone
    on the same candidates."""
    try:
        model = load_scorer(scorer)
    except InputError as e:
        return [(f"{scorer}: skipped", None, float("nan"), float("nan"), str(e))]
    whole = partial(detect_grasps, points, std, DetectConfig(scorer=scorer, candidates=config),
                    key=seed, scorer_model=model)  # fmt: skip
    times, result = timer(whole)
    note = f"{result.num_valid} valid candidates scored, top {len(result)} rescored"
    rows = [(f"**whole stage ({scorer})**", DEFAULT_NUM, *times, note)]
    normals, cands, k_score = stage_inputs(points, config, seed)
    score = partial(score_candidates, scorer, model, points, normals, cands, k_score)
    rows.append((f"scoring ({scorer})", result.num_valid, *timer(score)[0],
                 "all valid candidates"))  # fmt: skip
    return rows


def stage_inputs(points, config, seed):
    """Normals, candidates and the scoring key, as `detect_grasps` makes them."""
    k_cand, k_score = jax.random.split(jax.random.key(seed))  # as detect_grasps splits seed
    normals = estimate_cloud_normals(points, k=config.normals_k)
    return normals, grasp_candidates(points, normals, key=k_cand, config=config), k_score


def parts_rows(points, config, timer, seed):
    """Rows of normals and candidates, each timed alone."""
    k_cand = jax.random.split(jax.random.key(seed))[0]
    times, normals = timer(partial(estimate_cloud_normals, points, k=config.normals_k))
    rows = [("normals", None, *times, f"k = {config.normals_k}")]
    times, _ = timer(partial(grasp_candidates, points, normals, key=k_cand, config=config))
    rows.append(("candidates", None, *times, f"{config.num_samples} samples"))
    return rows


def image_batch_rows(points, std, batches, config, timer, seed):
    """The gpd whole stage with each number of grasp images per lax.map step (0: a chunk)."""
    default = resolve_image_batch(config.image_batch)
    try:
        model = load_scorer("gpd")
    except InputError as e:
        return [("gpd image batches: skipped", None, float("nan"), float("nan"), str(e))]
    rows = []
    for b in batches:
        cfg = dataclasses.replace(config, image_batch=b or None)
        whole = partial(detect_grasps, points, std, DetectConfig(scorer="gpd", candidates=cfg),
                        key=seed, scorer_model=model)  # fmt: skip
        times, _ = timer(whole)
        label = "a whole chunk" if not b else f"{b} per step"
        rows.append((f"whole stage (gpd), images {label}", DEFAULT_NUM, *times,
                     f"default here: {default or 'a whole chunk'}"))  # fmt: skip
    return rows


def gpd_parts_rows(points, normals, cands, model, timer, seed):
    """The GPD scoring call's parts, each jitted call timed alone on the same hands."""
    from jaxgrasp.grasp import gpd_images as gi
    from jaxgrasp.grasp.buckets import pad_indices
    from jaxgrasp.grasp.gpd_image import DEFAULT_GEOMETRY, geometry_dtype
    from jaxgrasp.grasp.gpd_net import gpd_score
    from jaxgrasp.grasp.gpd_pixels import ORDERS
    from jaxgrasp.grasp.scorers import gpd_shadow_points

    idx, _ = pad_indices(np.flatnonzero(np.asarray(cands.valid)))
    hands = tuple(jnp.asarray(h)[idx] for h in (cands.rotations, cands.samples, cands.bottoms,
                                               cands.centers))  # fmt: skip
    mask = jnp.ones(points.shape[0], bool)
    sh, shm = (jnp.asarray(x) for x in gpd_shadow_points(points, None, jax.random.key(seed)))
    g = int(hands[0].shape[0])
    counts = partial(gi.volume_counts, points, mask, sh, shm, *hands,
                     batch_size=min(g, gi.HAND_CHUNK))  # as hand_images counts a chunk
    (c_t, n_pts), rows = timer(lambda: counts()[0]), []
    rows.append(("gpd parts: volume counts", g, *c_t, "one host sync"))
    n_pts = np.asarray(n_pts)
    real = geometry_dtype(points, hands[0])
    batch = min(gi.HAND_CHUNK, g)
    for order in ORDERS:
        def point_ch(h, n, order=order):
            return gi.point_channel_images(points, normals, mask, *h, DEFAULT_GEOMETRY, batch, n,
                                           order, real)  # fmt: skip
        run = partial(gi.by_volume_chunks, point_ch, n_pts, hands, gi.HAND_CHUNK, points.shape[0])
        rows.append((f"gpd parts: point channels, order {order}", g, *timer(run)[0],
                     f"{-(-g // gi.HAND_CHUNK)} chunks, largest volume {n_pts.max()} points"))
    images = gi.hand_images(points, normals, mask, sh, shm, *hands, batch_size=None)
    rows.append(("gpd parts: LeNet on the images", g,
                 *timer(lambda: gpd_score(model, images))[0], "15 x 60 x 60 each"))  # fmt: skip
    return rows


def profile_text(points, normals, cands, models, seed, repeats: int = 3) -> str:
    """Device profiles of each scorer's scoring call (`score_candidates`)."""
    k_score = jax.random.split(jax.random.key(seed))[1]
    out = []
    for scorer, model in models.items():
        call = partial(score_candidates, scorer, model, points, normals, cands, k_score)
        out += [f"\n#### profile: scoring ({scorer})\n", device_profile(call, repeats)]
    return "\n".join(out)


def rescore_rows(points, std, grasp_counts, timer, seed):
    """Rows for Algorithm 1 alone: the public `rescore` and the jitted `rescore_arrays`."""
    rows, w_u = [], default_w_u("gpd")
    point_mask = jnp.ones(points.shape[0], bool)
    for g in grasp_counts:
        scores, cps = random_grasps(points, g, seed)
        checked = partial(rescore, scores, cps, points, std, w_u)
        core = partial(
            rescore_arrays, scores, cps, points, std, jnp.float32(w_u), point_mask,
            jnp.ones(g, bool),
        )  # fmt: skip
        rows.append(("Algorithm 1 `rescore`", g, *timer(checked)[0], "with input checks"))
        rows.append(("Algorithm 1 `rescore_arrays`", g, *timer(core)[0], "jitted core"))
    return rows


def _target(name: str, g, run_s: float, device_kind: str) -> tuple[str, str]:
    if name.startswith("**whole"):
        met = "" if TARGET_STAGE_DEVICE not in device_kind else _yes(run_s * 1e3 < TARGET_STAGE_MS)
        return f"< {TARGET_STAGE_MS:.0f} ms ({TARGET_STAGE_DEVICE})", met
    if name.startswith("Algorithm 1") and g == TARGET_RESCORE_GRASPS:
        return f"< {TARGET_RESCORE_MS:.0f} ms", _yes(run_s * 1e3 < TARGET_RESCORE_MS)
    return "", ""


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


def groups(a) -> list[str]:
    """The row groups of a run, each measured in its own process."""
    out = [f"whole:{scorer}" for scorer in a.scorers] + ["parts"]
    out += [f"batch:{b}" for b in a.image_batch] + ["rescore"]
    return out + (["profile"] if a.profile else [])


def run_group(group: str, a) -> None:
    """Measure one group and print each row as a JSON line as soon as it is timed."""
    points, std = (jnp.asarray(x) for x in cloud_with_std(a.object, a.points, a.seed))
    config = dataclasses.replace(DETECTION_CANDIDATES, num_samples=a.samples)
    dev = jax.devices()[0]
    # Other jobs on a shared CPU skew CPU timings; on an accelerator only measure them.
    timer = Timer(a.repeats, a.max_busy, a.max_wait_s if dev.platform == "cpu" else 0.0)

    def emit(rows=(), text=None):
        for row in rows:
            print(json.dumps({"row": row, "device": dev.device_kind, "platform": dev.platform,
                              "busy": max(timer.busy, default=0.0)}), flush=True)  # fmt: skip
        if text:
            print(json.dumps({"text": text}), flush=True)

    kind, _, arg = group.partition(":")
    if kind == "whole":
        emit(whole_rows(points, std, arg, config, timer, a.seed))
    elif kind == "parts":
        emit(parts_rows(points, config, timer, a.seed))
    elif kind == "batch":
        emit(image_batch_rows(points, std, [int(arg)], config, timer, a.seed))
    elif kind == "rescore":
        for g in a.grasps:
            emit(rescore_rows(points, std, [g], timer, a.seed))
    elif kind == "profile":
        normals, cands, _ = stage_inputs(points, config, a.seed)
        models = {}
        for scorer in a.scorers:
            try:
                models[scorer] = load_scorer(scorer)
            except InputError:
                continue
        if "gpd" in models:
            emit(gpd_parts_rows(points, normals, cands, models["gpd"], timer, a.seed))
        emit(text=profile_text(points, normals, cands, models, a.seed))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="mug", help="built-in object to sample (default mug)")
    p.add_argument("--points", type=int, default=8192, help="cloud size (default 8192)")
    p.add_argument("--samples", type=int, default=DETECTION_CANDIDATES.num_samples,
                   help="candidate samples (default: detection's, GPD's 500)")  # fmt: skip
    p.add_argument("--grasps", type=int, nargs="+", default=[15, 1000],
                   help="grasp counts for Algorithm 1 alone (default 15 1000)")  # fmt: skip
    p.add_argument("--scorers", nargs="+", default=["gpd", "pointnet"],
                   choices=["antipodal", "gpd", "pointnet"])  # fmt: skip
    p.add_argument("--repeats", type=int, default=10, help="timed calls after the first")
    p.add_argument("--max-busy", type=float, default=0.1,
                   help="before each row wait until other jobs use at most this share of the "
                   "CPUs")  # fmt: skip
    p.add_argument("--max-wait-s", type=float, default=120.0,
                   help="longest wait for that before timing anyway, on a CPU (default 120)")
    p.add_argument("--image-batch", type=int, nargs="*", default=[],
                   help="the gpd stage again with these image batches (0: a chunk)")  # fmt: skip
    p.add_argument("--profile", action="store_true",
                   help="device profiles of the scoring calls and GPD's image parts")  # fmt: skip
    p.add_argument("--row-budget-s", type=float, default=120.0,
                   help="cut a group of rows off after this long, compile included "
                   "(default 120)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--group", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.repeats < 1 or a.points < 16 or a.samples < 1 or min(a.grasps) < 1:
        p.error("--repeats, --samples and --grasps must be >= 1, --points >= 16")
    if a.group:
        run_group(a.group, a)
        return
    argv = [x for x in sys.argv[1:]]
    load = os.getloadavg()
    print(f"grasp stage on `{a.object}`, {a.points} points; JAX {jax.__version__}; "
          f"{datetime.date.today().isoformat()}; median of {a.repeats} calls; {os.cpu_count()} "
          f"CPUs, load average before {load[0]:.2f} / {load[1]:.2f} (1 / 5 min); each group of "
          f"rows in its own process, cut off after {a.row_budget_s:g} s\n")  # fmt: skip
    print("| what | device | grasps | compile (s) | run (ms) | target | met | note |")
    print("|---|---|---:|---:|---:|---|---|---|", flush=True)
    texts, busy, failed = [], [], 0
    for group in groups(a):
        cmd = [sys.executable, __file__, *argv, "--group", group]
        for msg in stream_rows(cmd, a.row_budget_s):
            if msg is None or "failed" in msg:
                why = (f"cut off after {a.row_budget_s:g} s (--row-budget-s)" if msg is None
                       else f"failed (exit {msg['failed']})")  # fmt: skip
                print(f"| {group}: {why} | | | | | | | |", flush=True)
                failed += 1
            elif "text" in msg:
                texts.append(msg["text"])
            else:
                name, g, comp, run, note = msg["row"]
                busy.append(msg["busy"])
                target, met = _target(name, g, run, msg["device"])
                print(f"| {name} | {msg['device']} | {'' if g is None else g} | {comp:.2f} "
                      f"| {run * 1e3:.3f} | {target} | {met} | {note} |", flush=True)  # fmt: skip
    print(f"\nCPUs busy with other jobs before each row: max {max(busy, default=0.0):.0%}, "
          f"after the run {cpu_busy():.0%}")  # fmt: skip
    for text in texts:
        print(text)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
