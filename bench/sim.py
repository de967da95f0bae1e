"""Grasp-trial throughput: env-steps per second and trials per minute, MJX against MuJoCo's C.

  python bench/sim.py --objects 025_mug 003_cracker_box --worlds 1024 4096 --impl jax
  python bench/sim.py --objects box --worlds 64 --impl c            # a CPU, no YCB data

Each world is one grasp execution of a real trial (docs/sim_protocol.md): the object at a
random settled pose on the table (`trials.random_placement`, then `trials.settle`, one
settle per --placements, tiled), a top grasp over its centre of mass (approach straight
down, closing across the object's narrower side, TCP 2.5 cm below the top), planned by the
batched IK, then the first --steps steps of its phase controls (pregrasp, approach, close,
lift, hold: 2600 steps in all) through `engines.rollout`. Contacts are those of the real
scene: arm capsules, the 2F-85's boxes and pads, the table and every hull of the object.

  compile   first call minus the next (impl jax: trace + XLA compile of the vmapped scan)
  run       median of --repeats calls after the first, ended by the copy back to the host
  steps/s   worlds x steps / run;  trials/min: a trial is 5 grasps of 2600 steps, so
            60 x worlds / 5 / (run x 2600 / steps)

--linesearch early mjx times MJX's solver both with its line search stopped once every
world has converged (the default, `engines.early_exit_linesearch`: the same states) and
with MJX's own fixed-length scan of ls_iterations steps, on the same worlds.
--caps off 8:32 times MJX without and with its contact caps (`PhysicsConfig.
mjx_max_geom_pairs` : `mjx_max_contact_points`, 8:32 by default) on the same worlds (impl
jax only; without --caps, the default caps).
--hulls batched per-mesh times MJX with the object's hulls collided in one call per
function (the default, `PhysicsConfig.mjx_batch_hulls`) and in MJX's own one call per hull,
on the same worlds.
--sweep times the simulation half of Table I instead (eval/table1.py's execution stage):
for each object, --sweep-trials settled placements x --sweep-grasps grasps each (6 methods x
5 ranks = 30 by default; here antipodal candidates on the object's mesh that the planner
accepts, as Table I executes only those: `sim_sweep.sweep_grasps`), executed by
`trials.execute_grasps` (IK, 2600 steps, outcome classification) with every --impl given,
one after the other on the same grasps. The sweep's time is each impl's execution, compile
included, which is what a fresh sweep costs (MJX compiles every object's rollout ahead,
XLA's compiles on parallel threads: --sweep-precompile ahead, or off to compile each at its
first call); the setup (scene, settling, candidates and
their feasibility: the perception stage's share of Table I) is printed apart, and
--sweep-setup FILE keeps it for the next run. With several --impl, each grasp's outcome is
compared with the first impl's. Target
(issue brief): the whole sweep (10 objects x 10 trials x 30 grasps) under 3 minutes on one
H100, compile included.

--compile times only that MJX compile, side by side in one run: each of the --objects with
MJX's per-mesh collision groups and with its hulls batched (`PhysicsConfig.
mjx_batch_hulls`, `sim.hull_batch`), then all of them batched on parallel threads.

The worlds, placements and grasps are built by `jaxgrasp.experiments.sim_sweep`; this script
times and prints.

--c-worlds also times impl "c" (mujoco.rollout on every CPU thread) on the same grasps in
the same run, so the ratio is measured side by side. Target (issue brief): >= 300 k
env-steps/s at 4096 worlds with a YCB object on an H100.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import os
import statistics
import time
from collections import Counter

import numpy as np

from jaxgrasp.experiments.sim_sweep import make_worlds, one_program_jobs, sweep_setup

STEPS_PER_GRASP = 2600
GRASPS_PER_TRIAL = 5
# --sweep --impl jax-one: MJX with every object in one program (`trials.execute_many`).
ONE_PROGRAM = "jax-one"


# ------------------------------------------------------------------------------- --sweep


def _setups(objects, trials: int, per: int, seed: int, cache: str | None) -> list[tuple]:
    """(name, scene, SweepSetup, setup wall s) per object; the wall time includes the scene."""
    from jaxgrasp.sim.scene import scene_for

    setups = []
    for name in objects:
        t = time.perf_counter()
        scene = scene_for(name)
        setup = sweep_setup(scene, name, trials, per, seed, cache)
        wall = time.perf_counter() - t
        cached = "" if setup.seconds else " (the scene; placements and grasps read from the file)"
        print(f"  {name}: setup {wall:.1f} s{cached}", flush=True)
        setups.append((name, scene, setup, wall))
    return setups


def _precompile(setups, impls, rows: int) -> dict[str, float]:
    """Wall seconds of compiling every object's rollout ahead, per MJX impl (0: none)."""
    from jaxgrasp.sim.trials import precompile_executions

    t_pre = {impl: 0.0 for impl in impls}
    for impl in impls:
        if impl not in ("c", ONE_PROGRAM):
            t_pre[impl] = precompile_executions([(s[1], rows) for s in setups], impl)
            print(f"  {impl}: compiled the {len(setups)} objects' rollouts ahead in "
                  f"{t_pre[impl]:.1f} s (traced in turn, compiled on parallel threads)",
                  flush=True)  # fmt: skip
    return t_pre


def _one_program(setups) -> tuple[dict, float]:
    """Every object in one MJX program (one compile, one batch): executions by name, and
    the wall seconds of padding, compile and rollout."""
    from jaxgrasp.sim.trials import execute_many

    t = time.perf_counter()
    jobs, hulls = one_program_jobs([s[:3] for s in setups])
    t_pad = time.perf_counter() - t
    shared = dict(zip([s[0] for s in setups], execute_many(jobs), strict=True))
    wall = time.perf_counter() - t
    print(f"  {ONE_PROGRAM}: all {len(setups)} objects padded to {hulls} hulls ({t_pad:.1f} s) "
          f"and executed in one program: {wall:.1f} s, compile included", flush=True)  # fmt: skip
    return shared, wall


def _run_impl(impl, setups, per_trial: int, first: str, first_of: dict, agree: list | None):
    """One impl's executions of every object's grasps: (table rows, wall seconds). The first
    impl (`first`, agree None) fills first_of (outcome per grasp); the others count in
    agree [same outcome, grasps] their agreement with it."""
    from jaxgrasp.sim.trials import execute_grasps

    rows, total, shared = [], 0.0, None
    if impl == ONE_PROGRAM:
        shared, total = _one_program(setups)
    for name, scene, s, setup in setups:
        t = time.perf_counter()
        if shared is not None:
            ex, wall = shared[name], float("nan")
        else:
            ex = execute_grasps(scene, s.obj7, s.grasps, None, impl, settle_invalid=s.bad)
            wall = time.perf_counter() - t
            total += wall
        o = ex.outcomes
        roll = ex.seconds.get("rollout", float("nan"))
        rows.append((name, len(scene.obj.hulls), impl, per_trial, s.feasible, setup, wall,
                     roll, float(o.success.mean())))  # fmt: skip
        causes = dict(Counter(o.cause[~o.success].astype(str).tolist()))
        same = ""
        if agree is None:
            first_of[name] = o.cause.astype(str)
        else:
            hits = int((o.cause.astype(str) == first_of[name]).sum())
            agree[0] += hits
            agree[1] += first_of[name].size
            same = f", same outcome as {first}: {hits}/{first_of[name].size}"
        print(f"  {name} {impl}: execution {wall:.1f} s (nan: one program), "
              f"success {o.success.mean():.0%}, failures {causes}{same}", flush=True)  # fmt: skip
    return rows, total


def sweep(objects, trials: int, per: int, impls, seed: int, cache: str | None = None,
          precompile: bool = True) -> None:  # fmt: skip
    """Wall time of the Table I execution stage per object and impl, compile included.

    impl "c" skips the grasps that the plan refuses (unreachable, or touching at the
    pre-grasp) and "jax" pads them with a still arm (fixed shapes), as in eval/table1.py.
    With several impls, each grasp's outcome is compared with the first impl's. Every
    object's setup comes first; then, with `precompile`, each MJX impl compiles all the
    objects' rollouts at once (`trials.precompile_executions`: traced in turn, compiled on
    parallel threads) and that wall time is part of the impl's sweep; without it, each
    object compiles at its first rollout. impl "jax-one" is MJX with every object's hulls
    padded to the largest count and all 10 x `trials` x `per` grasps in one program and one
    batch (`trials.execute_many`): one trace and compile, timed with the rollout."""
    setups = _setups(objects, trials, per, seed, cache)
    t_pre = _precompile(setups, impls, trials * per) if precompile else {i: 0.0 for i in impls}
    t_all, rows, first_of = dict(t_pre), [], {}
    agree = {impl: [0, 0] for impl in impls[1:]}  # same outcome as impls[0], grasps
    for impl in impls:  # impl by impl: a GPU sweep's wall time is not shared with the CPU's
        got, wall = _run_impl(impl, setups, trials * per, impls[0], first_of, agree.get(impl))
        rows += got
        t_all[impl] += wall
    _print_sweep(rows, objects, trials, per, sum(s[3] for s in setups), t_all, t_pre, agree,
                 impls[0])  # fmt: skip


def _print_sweep(rows, objects, trials, per, t_setup, t_all, t_pre, agree, first) -> None:
    import jax
    import mujoco

    dev = jax.devices()[0].device_kind
    print(f"\nTable I execution sweep: {len(objects)} objects x {trials} trials x {per} grasps "
          f"of {STEPS_PER_GRASP} steps; jax on {dev}, c on {os.cpu_count()} CPU threads; "
          f"MuJoCo {mujoco.__version__}, JAX {jax.__version__}; "
          f"{datetime.date.today().isoformat()}\n")  # fmt: skip
    print("| object | hulls | impl | grasps | feasible candidates | setup (s) | execution (s) "
          "| of which rollout (s) | success |")  # fmt: skip
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for name, hulls, impl, n, feas, setup, wall, roll, succ in rows:
        wall = "one program" if np.isnan(wall) else f"{wall:.1f}"
        print(f"| {name} | {hulls} | {impl} | {n} | {feas:.0%} | {setup:.1f} | {wall} "
              f"| {roll:.1f} | {succ:.0%} |")  # fmt: skip
    print(f"\nsetup (scenes, settling, candidates and their feasibility; not timed as the "
          f"sweep): {t_setup:.0f} s")  # fmt: skip
    for impl, total in t_all.items():
        pre = f" (of which {t_pre[impl]:.0f} s compiling ahead)" if t_pre[impl] else ""
        print(f"whole sweep, impl {impl}: {total:.0f} s ({total / 60:.1f} min){pre}: IK, "
              f"compile, rollouts and outcomes of every grasp")  # fmt: skip
    if len(t_all) == 2:
        (i1, a), (i2, b) = t_all.items()
        print(f"impl {i2} took {b / a:.2f}x the wall time of impl {i1}")
    for impl, (hits, n) in agree.items():
        print(f"impl {impl} gave impl {first}'s outcome (success or failure cause) on "
              f"{hits} of {n} grasps ({hits / max(n, 1):.1%})")  # fmt: skip


# ----------------------------------------------------------------------------- --compile


def _timed(fn, *args):
    """(fn(*args), its wall seconds)."""
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def _compile_table(objects, rows: int, impl: str, configs) -> list[list]:
    """Per object: [name, hulls, per-mesh trace s, compile s, batched trace s, compile s]."""
    import jax

    from jaxgrasp.sim import engines
    from jaxgrasp.sim.phases import schedule
    from jaxgrasp.sim.scene import scene_for

    table = []
    for name in objects:
        row = [name, None]
        for batch in (False, True):
            scene = scene_for(name, configs[batch])
            row[1] = len(scene.obj.hulls)
            trace = engines.rollout_tracer(scene, schedule(scene).record, impl)
            low, traced = _timed(trace, rows)
            row += [traced, _timed(low.compile)[1]]
            jax.clear_caches()
            engines.clear_rollout_cache()
        table.append(row)
        print(f"  {name}: per-mesh {row[2]:.1f} + {row[3]:.1f} s, batched {row[4]:.1f} + "
              f"{row[5]:.1f} s (trace + compile)", flush=True)  # fmt: skip
    return table


def compile_ahead(objects, rows: int, impl: str) -> None:
    """The MJX compile of the sweep's execution rollouts (rows worlds x 2600 steps per
    object), side by side in one run: each object traced (`engines.rollout_tracer`) and
    compiled alone with MJX's per-mesh collision groups and with its hulls batched
    (`PhysicsConfig.mjx_batch_hulls`); then, batched, every object traced in turn and all
    compiled together on threads (`engines.precompile`'s way). JAX's in-memory caches are
    cleared between, and its persistent cache is off, so each compile is XLA's own."""
    from concurrent.futures import ThreadPoolExecutor

    import jax
    import mujoco

    from jaxgrasp.sim import engines
    from jaxgrasp.sim.config import SimConfig
    from jaxgrasp.sim.phases import schedule
    from jaxgrasp.sim.scene import scene_for

    jax.config.update("jax_enable_compilation_cache", False)
    base = SimConfig()
    configs = {batch: dataclasses.replace(base, physics=dataclasses.replace(
        base.physics, mjx_batch_hulls=batch)) for batch in (False, True)}  # fmt: skip
    table = _compile_table(objects, rows, impl, configs)
    lows = []
    for name in objects:
        scene = scene_for(name, configs[True])
        trace = engines.rollout_tracer(scene, schedule(scene).record, impl)
        lows.append(_timed(trace, rows))
    threads = min(len(objects), os.cpu_count() or 1)

    def compile_all():
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(lambda low: low.compile(), [low for low, _ in lows]))

    threaded = _timed(compile_all)[1]
    print(f"\nMJX execution rollouts ({rows} worlds x {STEPS_PER_GRASP} steps), impl {impl} on "
          f"{jax.devices()[0].device_kind}, {os.cpu_count()} CPU threads; MuJoCo "
          f"{mujoco.__version__}, JAX {jax.__version__}; {datetime.date.today().isoformat()}\n")
    print("| object | hulls | per-mesh trace (s) | per-mesh compile (s) | batched trace (s) "
          "| batched compile (s) | per-mesh / batched |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, hulls, t1, c1, t2, c2 in table:
        print(f"| {name} | {hulls} | {t1:.1f} | {c1:.1f} | {t2:.1f} | {c2:.1f} "
              f"| {(t1 + c1) / (t2 + c2):.2f}x |")  # fmt: skip
    tot = [sum(r[k] for r in table) for k in range(2, 6)]
    print(f"\nall objects, trace + compile one after another: per-mesh {tot[0] + tot[1]:.1f} s, "
          f"batched {tot[2] + tot[3]:.1f} s ({(tot[0] + tot[1]) / (tot[2] + tot[3]):.2f}x); "
          f"batched, traced in turn ({sum(x for _, x in lows):.1f} s) and compiled on "
          f"{threads} threads: {threaded:.1f} s of compile against {tot[3]:.1f} s one after "
          f"another ({tot[3] / threaded:.2f}x)")  # fmt: skip


# ------------------------------------------------------------------------------ worlds


def _caps(text: str) -> tuple[int, int]:
    """--caps value: "off" (-1:-1) or PAIRS:POINTS (MJX's max_geom_pairs and
    max_contact_points)."""
    if text == "off":
        return -1, -1
    try:
        pairs, points = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected off or PAIRS:POINTS, got {text!r}") from None
    if pairs < 1 or points < 1:
        raise argparse.ArgumentTypeError(f"caps must be >= 1, got {text!r}")
    return pairs, points


def caps_label(caps: tuple[int, int]) -> str:
    return "no caps" if caps == (-1, -1) else f"caps {caps[0]}:{caps[1]}"


def time_rollout(scene, qpos0, ctrl, steps: int, impl: str, repeats: int,
                 linesearch: str = "early"):  # fmt: skip
    from jaxgrasp.sim import engines

    c = np.ascontiguousarray(ctrl[:, :steps])
    qvel = np.zeros((len(qpos0), scene.model.nv))
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        out = engines.rollout(scene, qpos0, qvel, c, [steps], impl, linesearch)
        times.append(time.perf_counter() - t)
    run = statistics.median(times[1:]) if repeats else times[0]
    return max(times[0] - run, 0.0), run, float(out.invalid.mean())


def bench_worlds(a, default_caps) -> tuple[list[tuple], dict]:
    """Time every (object, worlds, caps, hulls, line search) of the arguments: table rows
    (object, hulls, impl label, worlds, compile s, run s, invalid share, reachable share)
    and impl jax's run seconds by (object, worlds, line search, caps, hulls)."""
    from jaxgrasp.sim.config import with_mjx_caps
    from jaxgrasp.sim.scene import scene_for

    rows, jax_runs = [], {}
    for name in a.objects:
        scene = scene_for(name)
        hulls = len(scene.obj.hulls)
        qpos0, ctrl, _, reach = make_worlds(scene, max(a.worlds + [a.c_worlds]), a.placements,
                                            a.seed)  # fmt: skip
        for n, caps, hm in itertools.product(a.worlds, a.caps, a.hulls):
            same = caps == default_caps and hm == "batched"
            capped = scene if same else scene_for(name, with_mjx_caps(*caps, hm == "batched"))
            for ls in a.linesearch if a.impl == "jax" else ["early"]:
                comp, run, bad = time_rollout(capped, qpos0[:n], ctrl[:n], a.steps, a.impl,
                                              a.repeats, ls)  # fmt: skip
                impl = f"jax ({ls} ls)" if a.impl == "jax" else a.impl
                if a.impl == "jax":
                    impl += f", {caps_label(caps)}, {hm} hulls"
                    jax_runs[name, n, ls, caps, hm] = run
                rows.append((name, hulls, impl, n, comp, run, bad, reach))
                print(f"  {name} {impl} {n}: compile {comp:.1f} s, run {run:.2f} s",
                      flush=True)  # fmt: skip
        if a.c_worlds:
            comp, run, bad = time_rollout(scene, qpos0[: a.c_worlds], ctrl[: a.c_worlds],
                                          a.steps, "c", a.repeats)  # fmt: skip
            rows.append((name, hulls, "c", a.c_worlds, comp, run, bad, reach))
            print(f"  {name} c {a.c_worlds}: run {run:.2f} s", flush=True)
    return rows, jax_runs


def _print_ratios(jax_runs) -> None:
    """impl jax's run-time ratios of the variants timed side by side."""
    for (name, n, ls, caps, hm), run in jax_runs.items():
        if ls == "mjx" and (name, n, "early", caps, hm) in jax_runs:
            early = jax_runs[name, n, "early", caps, hm]
            print(f"\n{name}, {n} worlds, {caps_label(caps)}, {hm} hulls: MJX's own line "
                  f"search / early exit = {run / early:.2f}x run time")  # fmt: skip
        if caps != (-1, -1) and (name, n, ls, (-1, -1), hm) in jax_runs:
            print(f"\n{name}, {n} worlds, {ls} ls, {hm} hulls: no caps / {caps_label(caps)} = "
                  f"{jax_runs[name, n, ls, (-1, -1), hm] / run:.2f}x run time")  # fmt: skip
        if hm == "batched" and (name, n, ls, caps, "per-mesh") in jax_runs:
            print(f"\n{name}, {n} worlds, {ls} ls, {caps_label(caps)}: per-mesh / batched "
                  f"hulls = {jax_runs[name, n, ls, caps, 'per-mesh'] / run:.2f}x run time")


def print_worlds(rows, jax_runs, a) -> None:
    import jax
    import mujoco

    where = jax.devices()[0].device_kind if a.impl != "c" else "CPU"
    print(f"\ngrasp executions, {a.steps} steps each (dt 0.002 s); {where}; impl c on "
          f"{os.cpu_count()} CPU threads; MuJoCo {mujoco.__version__}, JAX {jax.__version__}; "
          f"{datetime.date.today().isoformat()}\n")  # fmt: skip
    print("| object | hulls | impl | worlds | compile (s) | run (s) | env-steps/s "
          "| trials/min | invalid | ratio to c |")  # fmt: skip
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    c_rate = {r[0]: r[3] * a.steps / r[5] for r in rows if r[2] == "c"}
    for name, hulls, impl, n, comp, run, bad, _ in rows:
        rate = n * a.steps / run
        tpm = 60 * n / GRASPS_PER_TRIAL / (run * STEPS_PER_GRASP / a.steps)
        ratio = f"{rate / c_rate[name]:.1f}x" if name in c_rate and impl != "c" else ""
        print(f"| {name} | {hulls} | {impl} | {n} | {comp:.1f} | {run:.2f} | {rate:,.0f} "
              f"| {tpm:,.0f} | {bad:.1%} | {ratio} |")  # fmt: skip
    _print_ratios(jax_runs)
    reach = {r[0]: r[7] for r in rows}
    print("\nreachable top grasps (IK): " + ", ".join(f"{k} {v:.0%}" for k, v in reach.items()))


# ------------------------------------------------------------------------------- command


def _add_sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sweep", action="store_true",
                   help="time Table I's execution stage (see above); --impl takes several "
                        "values here, and --objects defaults to the paper's 10")  # fmt: skip
    p.add_argument("--sweep-trials", type=int, default=10)
    p.add_argument("--sweep-grasps", type=int, default=30, help="grasps per trial")
    p.add_argument("--sweep-setup", default=None, metavar="NPZ",
                   help="--sweep: keep each object's settled placements and grasps in this "
                        "file and reuse them (the setup is computed once, e.g. on a CPU, and "
                        "the execution timed elsewhere on the same grasps)")  # fmt: skip
    p.add_argument("--sweep-precompile", choices=["ahead", "off"], default="ahead",
                   help="--sweep, MJX: compile every object's rollout ahead on parallel "
                        "threads (ahead) or each at its first call (off)")  # fmt: skip
    p.add_argument("--compile", action="store_true",
                   help="time only the MJX compile of the sweep's execution rollouts, per-mesh "
                        "and batched hulls, then all batched on threads, side by side "
                        "(--objects, default the paper's 10; --sweep-trials x --sweep-grasps "
                        "worlds)")  # fmt: skip


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", nargs="+", default=None,
                   help="default: 025_mug 003_cracker_box; with --sweep, the paper's 10")
    p.add_argument("--worlds", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--impl", nargs="+", default=["jax"], choices=["jax", "warp", "c", ONE_PROGRAM],
                   help="engines; with --sweep also jax-one: MJX with all the objects' hulls "
                        "padded to one count and every grasp in one program and batch")  # fmt: skip
    p.add_argument("--steps", type=int, default=STEPS_PER_GRASP,
                   help="steps of each grasp's controls to time (default: all 2600)")  # fmt: skip
    p.add_argument("--c-worlds", type=int, default=0,
                   help="also time impl c on this many of the same worlds (0: skip)")  # fmt: skip
    p.add_argument("--linesearch", nargs="+", default=["early"], choices=["early", "mjx"],
                   help="impl jax: MJX's line search stopped when converged (early) and/or "
                        "its fixed-length scan (mjx), timed side by side")  # fmt: skip
    p.add_argument("--caps", nargs="+", default=[None], type=_caps,
                   help="impl jax: MJX contact caps PAIRS:POINTS, or off; several are timed "
                        "side by side on the same worlds (default: PhysicsConfig's, "
                        "8:32)")  # fmt: skip
    p.add_argument("--hulls", nargs="+", default=["batched"], choices=["batched", "per-mesh"],
                   help="impl jax: the object's hulls collided in one call per function "
                        "(batched, PhysicsConfig.mjx_batch_hulls) and/or in MJX's one call "
                        "per hull, timed side by side on the same worlds")  # fmt: skip
    p.add_argument("--placements", type=int, default=64, help="settled poses, tiled")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    _add_sweep_args(p)
    return p


def _check_worlds_args(p: argparse.ArgumentParser, a) -> tuple[int, int]:
    """Check the step-rate benchmark's arguments (in place: one impl, caps resolved);
    returns PhysicsConfig's default caps."""
    from jaxgrasp.sim.config import PhysicsConfig

    if ONE_PROGRAM in a.impl:
        p.error(f"--impl {ONE_PROGRAM}: only with --sweep")
    a.objects = a.objects or ["025_mug", "003_cracker_box"]
    if len(a.impl) != 1:
        p.error("--impl takes several values only with --sweep")
    a.impl = a.impl[0]
    if a.impl != "jax" and a.caps != [None]:
        p.error("--caps applies to impl jax only")
    if a.impl != "jax" and a.hulls != ["batched"]:
        p.error("--hulls applies to impl jax only")
    physics = PhysicsConfig()
    default_caps = (physics.mjx_max_geom_pairs, physics.mjx_max_contact_points)
    a.caps = [default_caps if c is None else c for c in a.caps]
    if not 1 <= a.steps <= STEPS_PER_GRASP:
        p.error(f"--steps must be in 1..{STEPS_PER_GRASP}")
    return default_caps


def main() -> None:
    p = parser()
    a = p.parse_args()
    if a.compile or a.sweep:
        from jaxgrasp.data.ycb import PAPER_OBJECTS

        objects = a.objects or list(PAPER_OBJECTS)
    if a.compile:
        if a.impl == ["c"] or len(a.impl) != 1:
            p.error("--compile: one MJX impl (jax or warp)")
        compile_ahead(objects, a.sweep_trials * a.sweep_grasps, a.impl[0])
        return
    if a.sweep:
        if a.caps != [None] or a.hulls != ["batched"]:
            p.error("--caps, --hulls: the sweep runs MJX with PhysicsConfig's defaults")
        if len(set(a.impl)) != len(a.impl):
            p.error("--impl: each impl once")
        sweep(objects, a.sweep_trials, a.sweep_grasps, a.impl, a.seed, a.sweep_setup,
              a.sweep_precompile == "ahead")  # fmt: skip
        return
    default_caps = _check_worlds_args(p, a)
    rows, jax_runs = bench_worlds(a, default_caps)
    print_worlds(rows, jax_runs, a)


if __name__ == "__main__":
    main()
