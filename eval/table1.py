"""The paper's Table I in simulation (`jaxgrasp.experiments.table1`: the protocol).

  python eval/table1.py --trials 10 --seed 0 --impl c --out runs/table1
  python eval/table1.py --trials 100 --seed 1 --impl jax --out runs/table1_100   # GPU machine
  python eval/table1.py --preset full --out runs/table1_100                      # the same

Outputs in --out: perception_<obj>.npz and outcomes_<obj>.json (a rerun with the same
arguments reuses them; an object's finished trials are kept in perception_<obj>.part.npz
while it runs, so an interrupted object resumes at the trial it stopped in), table1.md (the
paper's layout beside its real-robot numbers, and paired differences against completion),
table1.csv, sweep.csv, table1.png, run.json. Each object runs in a child process, which
perceives at most --trials-per-process trials before a fresh one continues (compiled shapes
pile up in one process).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from jaxgrasp.errors import InputError
from jaxgrasp.experiments import table1 as T1
from jaxgrasp.experiments.processes import EXIT_RESUME, run_children, without_option
from jaxgrasp.experiments.table1_report import rebuild, write_run
from jaxgrasp.perception import load_models
from jaxgrasp.sim.trial_loop import PerceptionPaused


def parse(argv) -> tuple[argparse.Namespace, T1.Table1Config]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=sorted(T1.PRESETS), default="paper")
    p.add_argument("--trials", type=int, help="default: the preset's (paper 10, full 100)")
    p.add_argument("--seed", type=int, help="default: the preset's (paper 0, full 1)")
    p.add_argument("--impl", choices=["c", "jax", "warp"], help="simulation engine (default c)")
    p.add_argument("--objects", nargs="+", help="YCB ids (default: the paper's ten)")
    p.add_argument("--scorers", nargs="+", choices=sorted(T1.SWEEP))
    p.add_argument("--checkpoint", help="completion checkpoint (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("runs/table1"))
    p.add_argument("--same-process", action="store_true", help="every object in this process")
    p.add_argument("--trials-per-process", type=int, default=20, metavar="K",
                   help="a child perceives at most K trials (0: no limit)")  # fmt: skip
    p.add_argument("--report-only", action="store_true",
                   help="rebuild the tables from the outcomes in --out, nothing else")  # fmt: skip
    p.add_argument("--cache-only", action="store_true", help=argparse.SUPPRESS)  # a child's run
    a = p.parse_args(argv)
    given = {k: getattr(a, k) for k in ("trials", "seed", "impl", "checkpoint")}
    given |= {k: tuple(getattr(a, k)) for k in ("objects", "scorers") if getattr(a, k)}
    return a, dataclasses.replace(T1.PRESETS[a.preset],
                                  **{k: v for k, v in given.items() if v is not None})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    try:
        a, config = parse(argv)
        if a.report_only:
            print(rebuild(a.out, config))
            return 0
        from jaxgrasp.compile_cache import enable_compile_cache

        enable_compile_cache()  # each object's child and each resumed run load what one compiled
        if len(config.objects) > 1 and not a.same_process:  # one child process per object
            rest = without_option(argv, "--objects")
            child = lambda n: [sys.executable, __file__, *rest, "--objects", n, "--cache-only"]
            if rc := run_children(config.objects, lambda n: T1.is_done(config, a.out, n), child):
                return rc
        model, weights, msg = load_models(config.checkpoint, config.scorers)
        stop = (a.trials_per_process or None) if a.cache_only else None
        done = T1.run_objects(config, a.out, model, weights, stop, lambda s: print(s, flush=True))
    except InputError as e:
        print(f"table1: error: {e}", file=sys.stderr)
        return 2
    except PerceptionPaused as e:
        print(f"{e}; continuing in a fresh process", flush=True)
        return EXIT_RESUME
    if not a.cache_only:
        print(write_run(a.out, done, config, msg, time.perf_counter() - t0))
        print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
