"""Time jaxgrasp.ops (Chamfer, self-kNN, FPS) against scipy/numpy in the same run.

Usage: python bench/ops.py --sizes 2048 8192 16384 --repeats 5

For each size n: CD-l1 between two random n-point clouds (scipy: two cKDTree builds + two
queries), self-kNN with k = 16 (scipy: build + query), FPS to min(2048, n/4) points (numpy:
the greedy loop vectorised over points). Our compile time (trace + XLA compile) is reported
apart from the steady-state run time; run times are medians over --repeats after one warm
call, each ended by block_until_ready. Prints a markdown table; ratio = reference / ours
(> 1: ours is faster).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp import ops

# Self-kNN neighbourhood as used for normals and DGCNN grouping (see jaxgrasp.ops.normals).
KNN_K = 16
# FPS target: 2048 proxies for an n-point input (the network's 2048 points in), at most n/4.
FPS_MAX = 2048


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _ours(fn, args, repeats: int) -> tuple[float, float]:
    """(compile seconds, median run seconds) of jax.jit(fn) on args."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    return compile_s, _median_time(lambda: compiled(*args), repeats)


def _scipy_chamfer_l1(a, b):
    d1, _ = cKDTree(b).query(a, 1, workers=-1)
    d2, _ = cKDTree(a).query(b, 1, workers=-1)
    return 0.5 * (d1.mean() + d2.mean())


def _scipy_knn(p, k):
    return cKDTree(p).query(p, k, workers=-1)


def _numpy_fps(points, n):
    dmin = np.full(len(points), np.inf, dtype=points.dtype)
    idx = np.zeros(n, dtype=np.int64)
    for i in range(1, n):
        diff = points - points[idx[i - 1]]
        np.minimum(dmin, np.einsum("ij,ij->i", diff, diff), out=dmin)
        idx[i] = np.argmax(dmin)
    return idx


def bench_size(n: int, repeats: int, rng: np.random.Generator) -> list[tuple]:
    a = rng.uniform(-0.1, 0.1, (n, 3)).astype(np.float32)
    b = (a + rng.normal(0, 0.003, (n, 3))).astype(np.float32)
    n_fps = min(FPS_MAX, n // 4)
    cases = [
        (
            "chamfer_l1",
            lambda x, y: ops.chamfer_l1(x, y),
            (a, b),
            lambda: _scipy_chamfer_l1(a, b),
            "cKDTree x2",
        ),
        (
            f"knn self k={KNN_K}",
            lambda x: ops.knn(x, x, KNN_K),
            (a,),
            lambda: _scipy_knn(a, KNN_K),
            "cKDTree",
        ),
        (
            f"fps to {n_fps}",
            lambda x: ops.farthest_point_sample(x, n_fps),
            (a,),
            lambda: _numpy_fps(a, n_fps),
            "numpy loop",
        ),
    ]
    rows = []
    for name, ours_fn, args, ref_fn, ref_name in cases:
        compile_s, run_s = _ours(ours_fn, args, repeats)
        ref_fn()
        ref_s = _median_time(ref_fn, repeats)
        rows.append((name, n, compile_s, run_s, ref_name, ref_s, ref_s / run_s))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 8192, 16384])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    device = jax.devices()[0]
    print(f"JAX {jax.__version__} on {device.platform}: {device.device_kind}\n")
    print("| op | n | ours compile (s) | ours run (ms) | reference | ref run (ms) | ref / ours |")
    print("|---|---:|---:|---:|---|---:|---:|")
    for n in args.sizes:
        for name, size, comp, run, ref_name, ref, ratio in bench_size(n, args.repeats, rng):
            print(
                f"| {name} | {size} | {comp:.2f} | {run * 1e3:.1f} | {ref_name} "
                f"| {ref * 1e3:.1f} | {ratio:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
