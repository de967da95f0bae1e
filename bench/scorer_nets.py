"""The scorers' networks alone, by how they multiply in float32 (`ops.split_precision`).

  python bench/scorer_nets.py --images 2048 --grasps 1586 --repeats 10

GPD's LeNet on --images random 15-channel uint8 images (its convolutions by `conv` mode) and
PointNetGPD on --grasps random crops of 500 points (its layers by `matmul` mode), the shipped
weights of each (gpd also needs $JAXGRASP_GPD_ROOT for GPD's conv layers). Each row: compile
time apart, the median of --repeats jitted calls (block_until_ready), and the largest score
difference from the float32 mode on the same inputs (GPD: relative to the largest score;
PointNetGPD: absolute, its scores lie in [0, 1]). Rows print as they finish; once the run
has taken --budget-s, the rows left are printed as skipped.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.grasp import pointnet as pn
from jaxgrasp.grasp.gpd_net import gpd_score
from jaxgrasp.grasp.scorers import get_scorer
from jaxgrasp.ops.split_precision import MODES


def _timed(fn, repeats: int) -> tuple[np.ndarray, float, float]:
    t = time.perf_counter()
    out = np.asarray(jax.block_until_ready(fn()))
    first = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    run = float(np.median(ts))
    return out, first - run, run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=2048)
    p.add_argument("--grasps", type=int, default=1586)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--budget-s", type=float, default=240.0)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    dev = jax.devices()[0].device_kind
    print("| network | mode | device | batch | compile (s) | run (ms) | largest difference |")
    print("|---|---|---|---:|---:|---:|---:|", flush=True)
    start = time.monotonic()
    gpd = get_scorer("gpd").load(get_scorer("gpd").weights)
    images = jnp.asarray(rng.integers(0, 256, (a.images, 60, 60, 15)), jnp.uint8)
    pnet = get_scorer("pointnet").load(get_scorer("pointnet").weights)
    crops = jnp.asarray(rng.normal(size=(a.grasps, pn.N_POINTS, 3)) * 0.02, jnp.float32)
    nets = {
        "GPD LeNet": (lambda m: setattr(gpd, "conv_mode", m), lambda: gpd_score(gpd, images),
                      a.images, True),
        "PointNetGPD": (lambda m: pn.set_matmul(pnet, m), lambda: pn.pointnet_score(pnet, crops),
                        a.grasps, False),
    }  # fmt: skip
    for name, (set_mode, call, batch, relative) in nets.items():
        ref = None
        for mode in ["float32"] + [m for m in a.modes if m != "float32"]:
            if time.monotonic() - start > a.budget_s:
                print(f"| {name} | {mode} | skipped: the run's budget is spent | | | | |")
                continue
            set_mode(mode)
            out, comp, run = _timed(call, a.repeats)
            if ref is None:
                ref = out
            diff = np.abs(out - ref).max() / (np.abs(ref).max() if relative else 1.0)
            print(f"| {name} | {mode} | {dev} | {batch} | {comp:.1f} | {run * 1e3:.2f} "
                  f"| {diff:.2e} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
