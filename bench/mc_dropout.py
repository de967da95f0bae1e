"""Monte Carlo dropout: T passes in one vmapped call against T sequential jitted passes.

  python bench/mc_dropout.py --presets paper small --dtypes float32 bfloat16 --passes 60

Each (preset, dtype) runs in its own process so that its peak device memory is its own, and
prints its row as it finishes; a row that takes longer than --row-budget-s (compile included)
is cut off and printed as such, so one slow configuration never hides the rest (the default
table, 4 rows, then ends within 5 minutes).
--breakdown also times the encoder (FPS, grouping, DGCNN: once per cloud) and the vmapped
decoder passes alone, each in its own jitted call. --profile prints a device profile of the
vmapped call (bench/devprof.py: its kernels by name, microseconds per call) after the table.
Prints a markdown table: compile time apart, the median of --repeats timed calls
(block_until_ready), the ratio sequential / vmapped, and the peak memory.
Random weights: the arithmetic is the same as a trained network's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial

from rows import run_row  # bench/rows.py


def _one(preset: str, dtype: str, passes: int, repeats: int, breakdown: bool = False,
         profile: bool = False, compare_fps: bool = False) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from jaxgrasp.models import apply, count_params, encode_apply, get_config, init_model, mc_decode

    cfg = get_config(preset, dtype=dtype)
    graphdef, params = nnx.split(init_model(cfg, seed=0))
    rng = np.random.default_rng(0)
    d = rng.normal(size=(cfg.num_input, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 0] = np.abs(d[:, 0])  # a half sphere: what a single view sees
    pts = jnp.asarray(d, jnp.float32)
    keys = jax.random.split(jax.random.key(1), passes)

    @partial(jax.jit, static_argnames="graphdef")
    def vmapped(graphdef, params, pts, keys):
        state = encode_apply(graphdef, params, pts)
        _, dense = mc_decode(graphdef, params, state, keys)
        return dense.mean(0), jnp.sqrt(((dense - dense.mean(0)) ** 2).sum(-1).mean(0))

    single = jax.jit(lambda p, x, k: apply(graphdef, p, x, k, False)[1])

    def sequential():
        outs = [single(params, pts, keys[t]) for t in range(passes)]
        return jax.block_until_ready(outs)

    def timed(fn, n):
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    t = time.perf_counter()
    jax.block_until_ready(vmapped(graphdef, params, pts, keys))
    compile_v = time.perf_counter() - t
    print(f"{preset} {dtype}: vmapped compile {compile_v:.1f} s", file=sys.stderr, flush=True)
    t = time.perf_counter()
    jax.block_until_ready(single(params, pts, keys[0]))
    compile_s = time.perf_counter() - t
    run_v = timed(lambda: vmapped(graphdef, params, pts, keys), repeats)
    parts = {}
    if profile:  # first, so that a row cut off later still printed it (stderr)
        from devprof import device_profile  # bench/devprof.py, beside this script

        parts["profile"] = device_profile(lambda: vmapped(graphdef, params, pts, keys), 3)
        print(parts["profile"], file=sys.stderr, flush=True)
    run_s = timed(sequential, max(3, repeats // 5))
    print(f"{preset} {dtype}: vmapped {run_v * 1e3:.2f} ms, sequential {run_s * 1e3:.1f} ms",
          file=sys.stderr, flush=True)  # fmt: skip
    # the user-facing call on a raw camera-sized view in meters: FPS to num_input,
    # normalisation and its inverse, the std, all in the one jitted call
    from jaxgrasp.models.inference import complete

    raw = np.concatenate([d] * 10)[:20000] * 0.05 + np.array([0.4, 0.1, 0.05])
    raw = raw + rng.normal(scale=1e-3, size=raw.shape)
    t = time.perf_counter()
    jax.block_until_ready(complete((graphdef, params), raw, 0, passes).std)
    compile_c = time.perf_counter() - t
    run_c = timed(lambda: complete((graphdef, params), raw, 0, passes).std, repeats)
    if breakdown:  # the vmapped call's two halves, each jitted alone
        enc = jax.jit(lambda p, x: encode_apply(graphdef, p, x))
        dec = jax.jit(lambda p, s, k: mc_decode(graphdef, p, s, k)[1])
        state = enc(params, pts)
        jax.block_until_ready(dec(params, state, keys))  # compile both first
        parts["encode_ms"] = timed(lambda: enc(params, pts), repeats) * 1e3
        parts["decode_ms"] = timed(lambda: dec(params, state, keys), repeats) * 1e3
    if compare_fps:  # the same call and FPS alone, traced with the XLA scan instead
        from jaxgrasp.ops.fps import KERNEL_MAX_POINTS, farthest_point_sample, fps_kernel

        with fps_kernel(False):
            scan_v = jax.jit(vmapped.__wrapped__, static_argnames="graphdef")
            jax.block_until_ready(scan_v(graphdef, params, pts, keys))
        parts["vmapped_scan_fps_ms"] = timed(lambda: scan_v(graphdef, params, pts, keys),
                                             repeats) * 1e3  # fmt: skip
        mask = jnp.ones(pts.shape[0], bool)
        n1 = cfg.group_sizes[0]
        # FPS alone, each way: the choice is made when the jitted call is traced (its first
        # call, inside the block)
        ways = {"scan": False}
        if jax.default_backend() == "gpu" and pts.shape[0] <= KERNEL_MAX_POINTS:
            ways["kernel"] = True
        for name, kernel in ways.items():
            fn = partial(jax.jit(farthest_point_sample, static_argnums=1), pts, n1, mask)
            with fps_kernel(kernel):
                jax.block_until_ready(fn())
            parts[f"fps_{name}_ms"] = timed(fn, repeats) * 1e3
    stats = jax.devices()[0].memory_stats() or {}
    return {
        **parts,
        "preset": preset,
        "dtype": dtype,
        "params_M": count_params(cfg) / 1e6,
        "passes": passes,
        "compile_vmapped_s": compile_v,
        "compile_single_s": compile_s,
        "vmapped_ms": run_v * 1e3,
        "sequential_ms": run_s * 1e3,
        "complete_ms": run_c * 1e3,
        "compile_complete_s": compile_c,
        "peak_MiB": stats.get("peak_bytes_in_use", 0) / 2**20,
        "device": jax.devices()[0].device_kind,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["paper", "small"])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--passes", type=int, default=60)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--breakdown", action="store_true",
                   help="also time the encoder and the vmapped decoder passes alone")  # fmt: skip
    p.add_argument("--profile", action="store_true",
                   help="print a device profile of each vmapped call after the table")  # fmt: skip
    p.add_argument("--compare-fps", action="store_true",
                   help="also time the vmapped call with FPS as the XLA scan instead of "
                        "the GPU's Pallas kernel, and FPS to the first proxies alone both "
                        "ways")  # fmt: skip
    p.add_argument("--row-budget-s", type=float, default=75.0,
                   help="cut a row off after this long, compile included (default 75)")  # fmt: skip
    p.add_argument("--one", nargs=2, metavar=("PRESET", "DTYPE"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(_one(a.one[0], a.one[1], a.passes, a.repeats, a.breakdown,
                              a.profile, a.compare_fps)))  # fmt: skip
        return
    print(f"{a.passes} passes, median of {a.repeats} calls")
    print("| preset | dtype | device | params (M) | compile (s) | vmapped (ms) | sequential (ms) "
          "| sequential / vmapped | complete() 20k pts (ms) | peak memory (MiB) |")  # fmt: skip
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|", flush=True)
    failed, profiles = 0, []
    for preset in a.presets:
        for dtype in a.dtypes:
            cmd = [sys.executable, __file__, "--one", preset, dtype, "--passes", str(a.passes),
                   "--repeats", str(a.repeats)]  # fmt: skip
            cmd += ["--breakdown"] * a.breakdown + ["--profile"] * a.profile
            cmd += ["--compare-fps"] * a.compare_fps
            r = run_row(cmd, a.row_budget_s, f"{preset} | {dtype}")
            if r is None:
                failed += 1
                continue
            print(f"| {r['preset']} | {r['dtype']} | {r['device']} | {r['params_M']:.2f} "
                  f"| {r['compile_vmapped_s']:.1f} | {r['vmapped_ms']:.2f} "
                  f"| {r['sequential_ms']:.1f} | {r['sequential_ms'] / r['vmapped_ms']:.1f}x "
                  f"| {r['complete_ms']:.2f} | {r['peak_MiB']:.0f} |", flush=True)  # fmt: skip
            if "encode_ms" in r:
                print(f"|   breakdown: encoder {r['encode_ms']:.2f} ms, {a.passes} decoder passes "
                      f"{r['decode_ms']:.2f} ms |", flush=True)  # fmt: skip
            if "vmapped_scan_fps_ms" in r:
                fps = ", ".join(f"{k[4:-3]} {v:.2f} ms" for k, v in r.items()
                                if k.startswith("fps_"))  # fmt: skip
                print(f"|   FPS as the XLA scan: vmapped {r['vmapped_scan_fps_ms']:.2f} ms "
                      f"(default: {r['vmapped_ms']:.2f} ms); FPS alone: {fps} |",
                      flush=True)  # fmt: skip
            if "profile" in r:
                profiles.append(f"\n#### profile: {preset} {dtype}, {a.passes} vmapped passes\n\n"
                                + r["profile"])  # fmt: skip
    for text in profiles:
        print(text)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
