"""Trial results as JSON and as a table (what `jaxgrasp sim` prints). Meters, world frame."""

from __future__ import annotations

from collections import Counter

import numpy as np

from jaxgrasp.sim.trial_loop import TrialsResult


def _round(x, nd: int = 5):
    return np.round(np.asarray(x, np.float64), nd).tolist()


def summary(result: TrialsResult) -> dict:
    """Counts over the grasps that were given (no_grasp padding left out)."""
    o = result.outcomes
    given = result.valid.ravel() | np.array([c == "invalid" for c in o.cause])
    causes = Counter(c for c, g in zip(o.cause, given, strict=True) if g and c is not None)
    n = int(given.sum())
    ok = int(o.success[given].sum())
    first = o.success.reshape(result.valid.shape)[:, 0]
    return {
        "grasps": n,
        "successes": ok,
        "success_rate": ok / n if n else 0.0,
        "top1_success_rate": float(first.mean()) if len(first) else 0.0,
        "causes": dict(sorted(causes.items())),
        "no_grasp": int((~result.valid).sum()),
    }


def to_json(result: TrialsResult) -> dict:
    """The result as plain JSON types: per trial, per grasp (rank order) success and cause."""
    o, p = result.outcomes, result.plan
    B, G = result.valid.shape
    trials = []
    for b in range(B):
        grasps = []
        for g in range(G):
            i = b * G + g
            grasps.append({
                "rank": g,
                "success": bool(o.success[i]),
                "cause": o.cause[i],
                "pose": _round(result.grasp_poses[b, g]),
                "width": round(float(result.widths[b, g]), 5),
                "score": round(float(result.scores[b, g]), 6),
                "reachable": bool(p.reachable[i]),
                "ik_error_m": round(float(p.error_pos[i]), 6),
                "approach_push_m": round(float(o.approach_push[i]), 5),
                "pads_after_close": [bool(x) for x in o.pads_closed[i]],
                "pads_at_end": [bool(x) for x in o.pads_end[i]],
                "lift_m": round(float(o.lift[i]), 5),
                "slip_m": round(float(o.slip[i]), 5),
            })  # fmt: skip
        trials.append({
            "trial": b,
            "object_pose": _round(result.object_pose[b]),
            "n_points": int(result.n_points[b]),
            "message": result.messages[b],
            "grasps": grasps,
        })  # fmt: skip
    return {
        "object": result.name,
        "seed": result.seed,
        "impl": result.impl,
        "scorer": result.scorer,
        "completion": result.completion,
        "summary": summary(result),
        "trials": trials,
        "seconds": {k: round(v, 3) for k, v in result.seconds.items()},
    }


def format_table(result: TrialsResult) -> str:
    """One line per trial and grasp, then the summary."""
    o = result.outcomes
    B, G = result.valid.shape
    lines = [f"{'trial':>5} {'grasp':>5} {'success':>7}  {'cause':<22} {'score':>9} "
             f"{'lift m':>7} {'slip m':>7}"]  # fmt: skip
    for b in range(B):
        for g in range(G):
            i = b * G + g
            cause = o.cause[i] or "-"
            lines.append(
                f"{b:>5} {g:>5} {str(bool(o.success[i])):>7}  {cause:<22} "
                f"{result.scores[b, g]:>9.4g} {o.lift[i]:>7.3f} {o.slip[i]:>7.3f}"
            )
        if result.messages[b]:
            lines.append(f"      trial {b}: {result.messages[b]}")
    s = summary(result)
    causes = ", ".join(f"{k} {v}" for k, v in s["causes"].items()) or "none"
    lines.append(
        f"{result.name}: {s['successes']}/{s['grasps']} grasps held "
        f"({100 * s['success_rate']:.0f}%), top-1 {100 * s['top1_success_rate']:.0f}%; "
        f"failures: {causes}"
    )
    return "\n".join(lines)
