"""Per-grasp outcomes: does the uncertainty predict which grasps hold? (docs/calibration.md)

  python eval/grasp_calibration.py --out results/grasp_calibration            # 10 x 10 placements
  python eval/grasp_calibration.py --preset quick --objects 025_mug --out runs/calib

Every candidate the planner accepts among each scorer's top N (by S, on the MC mean cloud)
is executed (`jaxgrasp.experiments.grasp_calibration`); the report
(`grasp_calibration_report`) gives ROC AUCs for success of S, -U (each estimator and
reduction), S' at the paper's W_u, the robust score and a leave-one-object-out logistic
model, P@1 / P@5 after re-ranking by each, and success by U decile. Outputs in --out:
calib_<obj>.npz (resumable), calibration.md, calibration.csv, calibration.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
from pathlib import Path

from jaxgrasp.atomic import atomic_path
from jaxgrasp.errors import InputError
from jaxgrasp.experiments import grasp_calibration as GC
from jaxgrasp.experiments import grasp_calibration_report as R
from jaxgrasp.experiments.processes import EXIT_RESUME, run_children, without_option
from jaxgrasp.perception import load_models
from jaxgrasp.sim.trial_loop import PerceptionPaused


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=sorted(GC.PRESETS), default="paper")
    p.add_argument("--objects", nargs="+", help="YCB ids (default: the paper's ten)")
    for name in ("placements", "seed", "top_n", "num_mc"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, dest=name)
    p.add_argument("--scorers", nargs="+")
    p.add_argument("--impl", choices=["c", "jax", "warp"])
    p.add_argument("--checkpoint", help="completion checkpoint (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("runs/grasp_calibration"))
    p.add_argument("--trials-per-process", type=int, default=10, metavar="K")
    p.add_argument("--same-process", action="store_true")
    p.add_argument("--report-only", action="store_true", help="the report of what --out holds")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    given = {k: getattr(a, k) for k in ("placements", "seed", "top_n", "num_mc", "impl",
                                         "checkpoint")}  # fmt: skip
    given |= {k: tuple(getattr(a, k)) for k in ("objects", "scorers") if getattr(a, k)}
    return a, dataclasses.replace(GC.PRESETS[a.preset],
                                  **{k: v for k, v in given.items() if v is not None})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        a, config = parse(argv)
        a.out.mkdir(parents=True, exist_ok=True)
        if not a.report_only:
            if len(config.objects) > 1 and not a.same_process:
                rest = without_option(argv, "--objects")
                child = lambda n: [sys.executable, __file__, *rest, "--objects", n, "--child"]
                is_done = lambda n: GC.stored(config, a.out, n) is not None
                if rc := run_children(config.objects, is_done, child):
                    return rc
            else:
                model, weights, _ = load_models(config.checkpoint, config.scorers)
                stop = a.trials_per_process if a.child else None
                for name in config.objects:
                    GC.run_object(name, config, model, weights, a.out, stop)
                    print(f"{name}: done", flush=True)
                if a.child:
                    return 0
        done = {n: d for n in config.objects if (d := GC.stored(config, a.out, n)) is not None}
        if not done:
            raise InputError(f"{a.out}: no records of this configuration to report")
    except InputError as e:
        print(f"grasp_calibration: error: {e}", file=sys.stderr)
        return 2
    except PerceptionPaused as e:
        print(f"{e}; continuing in a fresh process", flush=True)
        return EXIT_RESUME
    summary = R.summarise(done, config.scorers)
    header = (f"Per-grasp outcomes: {len(done)} objects x {config.placements} placements, seed "
              f"{config.seed}, top {config.top_n} per scorer, T = {config.num_mc}, impl "
              f"{config.impl}; report of {datetime.date.today().isoformat()}.")  # fmt: skip
    md = R.markdown(summary, header)
    if views := R.view_table(done):
        md += "\nThe completion per view (predicted points; mean over views):\n\n" + views
        md += ("\nThe estimates against the true error E, grasp by grasp:\n\n"
               + R.error_table(summary))  # fmt: skip
    with atomic_path(a.out / "calibration.md") as tmp:
        tmp.write_text(md)
    R.write_csv(a.out / "calibration.csv", summary)
    R.decile_figure(a.out / "calibration.png", summary)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
