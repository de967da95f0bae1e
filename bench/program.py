"""From a raw view to ranked grasps: `perceive`'s stages against `GraspProgram`'s one call.

  python bench/program.py --object 003_cracker_box --scorers antipodal pointnet gpd --repeats 5

The view is a built-in object's partial view in the world frame (`data.shards.object_view`,
the YCB mesh from $JAXGRASP_YCB_ROOT; the cracker box's seed-0 view has 24 878 points), the
network the shipped checkpoint (or --checkpoint; --preset gives random weights of a preset:
the arithmetic of a trained network), T = --passes MC dropout passes, the scorer's shipped
weights (gpd also needs $JAXGRASP_GPD_ROOT). Both paths get the same view, key and config:
  staged    `perception.perceive`: complete, then `detect_grasps` (normals, candidates,
            scoring, top 15, Algorithm 1), each stage sized by what the one before found
  program   `grasp_program.GraspProgram` with view_points the view's size rounded up to
            1024: one jitted call of fixed shapes, then the host copy of its output
and the row says whether they gave the same grasps (candidate slots in the same order) and
what the program's sizes truncated (0 everywhere: the same result by construction).
--profile prints a device profile of each program call after the table (bench/devprof.py).
Compile time = first call minus the median of the next --repeats calls; run time = that
median, each call ended with its results on the host.
Each scorer's row runs in its own process and prints as it finishes; a row still running
after --row-budget-s (compile included) is cut off and says so.
Target (issue brief): the whole call under 60 ms on an H100 for a 20k-point raw view; "met" is
left blank on other devices.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from rows import run_row  # bench/rows.py

TARGET_MS, TARGET_DEVICE = 60.0, "H100"


def _one(scorer: str, a) -> dict:
    import jax
    import numpy as np

    from jaxgrasp.data.shards import object_view
    from jaxgrasp.grasp.detect import DetectConfig
    from jaxgrasp.grasp_program import GraspProgram, ProgramConfig
    from jaxgrasp.perception import PerceiveConfig, load_completion, perceive

    if a.preset:
        from jaxgrasp.models import get_config, init_model

        model, name = init_model(get_config(a.preset), seed=0), f"{a.preset} (random weights)"
    else:
        model, info, _ = load_completion(a.checkpoint)
        name = f"{info['name']} ({info['preset']})"
    view = np.asarray(object_view(a.object, a.seed).partial_world, np.float32)
    pc = PerceiveConfig(detect=DetectConfig(scorer=scorer), num_samples=a.passes)
    size = -(-len(view) // 1024) * 1024
    program = GraspProgram(model, ProgramConfig(pc, view_points=size))
    padded, mask = program.pad_view(view, a.seed)

    def staged():
        return perceive(view, model, a.seed, pc).grasps

    def fused():
        return jax.device_get(program.run(padded, mask, a.seed))

    def timed(fn):
        t = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t
        ts = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        run = float(np.median(ts))
        return out, first - run, run

    g_staged, c_staged, r_staged = timed(staged)
    print(f"{scorer}: staged {r_staged * 1e3:.1f} ms", file=sys.stderr, flush=True)
    out, c_prog, r_prog = timed(fused)
    k = int(np.sum(out.keep))
    same = k == len(g_staged) and np.array_equal(np.asarray(out.candidate_index)[:k],
                                                 g_staged.candidate_index)  # fmt: skip
    return {
        "scorer": scorer, "device": jax.devices()[0].device_kind, "model": name,
        "points": len(view), "passes": a.passes, "compile_staged_s": c_staged,
        "staged_ms": r_staged * 1e3, "compile_program_s": c_prog, "program_ms": r_prog * 1e3,
        "same": bool(same), "grasps": k,
        "truncated": {n: int(v) for n, v in out.truncated.items()},
        **({"profile": _profile(fused)} if a.profile else {}),
    }  # fmt: skip


def _profile(fn) -> str:
    from devprof import device_profile  # bench/devprof.py, beside this script

    return device_profile(fn, 3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="003_cracker_box")
    p.add_argument("--seed", type=int, default=0, help="view, dropout and detection seed")
    p.add_argument("--scorers", nargs="+", default=["antipodal", "pointnet", "gpd"])
    p.add_argument("--passes", type=int, default=60)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--checkpoint", default=None, help="completion checkpoint (default: shipped)")
    p.add_argument("--preset", default=None, help="random weights of this preset instead")
    p.add_argument("--row-budget-s", type=float, default=240.0,
                   help="cut a row off after this long, compile included")  # fmt: skip
    p.add_argument("--profile", action="store_true",
                   help="print a device profile of each program call after the table")  # fmt: skip
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(_one(a.one, a)))
        return
    print(f"{a.object} view (seed {a.seed}), {a.passes} MC passes, median of {a.repeats} calls")
    print("| scorer | device | network | view points | staged compile (s) | staged (ms) "
          "| program compile (s) | program (ms) | staged / program | same grasps "
          "| truncated | < 60 ms (H100) |")  # fmt: skip
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---|---|---|", flush=True)
    failed, profiles = 0, []
    for scorer in a.scorers:
        cmd = [sys.executable, __file__, "--one", scorer, "--object", a.object, "--seed",
               str(a.seed), "--passes", str(a.passes), "--repeats", str(a.repeats)]  # fmt: skip
        cmd += ["--checkpoint", a.checkpoint] * bool(a.checkpoint)
        cmd += ["--preset", a.preset] * bool(a.preset) + ["--profile"] * a.profile
        r = run_row(cmd, a.row_budget_s, scorer)
        if r is None:
            failed += 1
            continue
        cut = ", ".join(f"{n} {v}" for n, v in r["truncated"].items() if v) or "none"
        met = ""
        if TARGET_DEVICE in r["device"]:
            met = "yes" if r["program_ms"] < TARGET_MS else "no"
        print(f"| {r['scorer']} | {r['device']} | {r['model']} | {r['points']} "
              f"| {r['compile_staged_s']:.1f} | {r['staged_ms']:.1f} "
              f"| {r['compile_program_s']:.1f} "
              f"| {r['program_ms']:.1f} | {r['staged_ms'] / r['program_ms']:.2f}x "
              f"| {'yes' if r['same'] else 'no'} ({r['grasps']}) | {cut} | {met} |",
              flush=True)  # fmt: skip
        if "profile" in r:
            profiles.append(f"\n#### profile: program ({scorer})\n\n{r['profile']}")
    for text in profiles:
        print(text)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
