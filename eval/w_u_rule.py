"""Fit the rule that puts U on the scale of S (W_u per scorer) on the per-grasp records of
objects kept apart from the evaluation (YCB train and val objects, never Table I's).

  python eval/w_u_rule.py --records results/grasp_calibration_fit --placements 5

For each scorer and U variant: a logistic model of success on (S, U), centred within each
placement and standardised (`grasp_calibration_report.fit_w_u`); W_u = the exchange rate of
its coefficients. Prints a table and writes w_u_rule.json into --records.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from jaxgrasp.atomic import write_json
from jaxgrasp.experiments import grasp_calibration as GC
from jaxgrasp.experiments import grasp_calibration_report as R


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--records", type=Path, required=True, help="folder of calib_<obj>.npz")
    p.add_argument("--objects", nargs="+", help="default: every object with records")
    p.add_argument("--placements", type=int, default=GC.CalibrationConfig.placements)
    p.add_argument("--seed", type=int, default=GC.CalibrationConfig.seed)
    p.add_argument("--top-n", type=int, default=GC.CalibrationConfig.top_n)
    a = p.parse_args(argv)
    names = a.objects or sorted(f.stem[len("calib_"):] for f in a.records.glob("calib_*.npz")
                                if not f.stem.endswith(".part"))  # fmt: skip
    config = dataclasses.replace(GC.CalibrationConfig(), objects=tuple(names),
                                 placements=a.placements, seed=a.seed, top_n=a.top_n)
    done = {n: d for n in names if (d := GC.stored(config, a.records, n)) is not None}
    if not done:
        print(f"w_u_rule: error: no records of {config.tag} in {a.records}", file=sys.stderr)
        return 2
    fits = [R.fit_w_u(done, s, v) for s in config.scorers for v in R.LOGISTIC_VARIANTS]
    print(f"{len(done)} objects: {', '.join(done)}\n")
    print("| scorer | U | W_u | b_S per sd | b_U per sd | grasps | placements |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for f in fits:
        w = "rank by -U" if f["w_u"] is None else f"{f['w_u']:.4g}"
        print(f"| {f['scorer']} | {f['variant']} | {w} | {f['b_s']:+.3f} | {f['b_u']:+.3f} | "
              f"{f['grasps']} | {f['placements']} |")  # fmt: skip
    write_json(a.records / "w_u_rule.json", {"config": config.tag, "fits": fits})
    return 0


if __name__ == "__main__":
    sys.exit(main())
