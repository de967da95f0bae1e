"""The output of grasp detection: the Grasp JSON (docs/contracts.md) and a text table.

The Grasp JSON, in plain Python numbers, best first:

    {"grasps": [{"pose": 4x4, "width", "score", "score_uncertainty", "rank_before",
                 "rank_after", "contact_points": 8x3, "n_cropped", "std_sum", "w_u",
                 "scorer"}, ...],
     "filters": {filter: candidates removed}}

Poses and contact points are in the input cloud's frame, lengths in meters; grasps are
listed by rank_after (0 = best by S'); rank_before is the rank by the scorer's S.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.atomic import write_json
from jaxgrasp.grasp.detect import GraspResult

GRASP_FIELDS = (
    "pose",
    "width",
    "score",
    "score_uncertainty",
    "rank_before",
    "rank_after",
    "contact_points",
    "n_cropped",
    "std_sum",
    "w_u",
    "scorer",
)


def _floats(a) -> list:
    """A nested list of Python floats (json.dumps-able, no numpy scalars)."""
    return np.asarray(a, np.float64).tolist()


def grasp_dict(result: GraspResult, i: int) -> dict:
    """Grasp i of `result` as a dict with exactly GRASP_FIELDS."""
    return {
        "pose": _floats(result.poses[i]),
        "width": float(result.widths[i]),
        "score": float(result.scores[i]),
        "score_uncertainty": float(result.scores_uncertainty[i]),
        "rank_before": int(result.rank_before[i]),
        "rank_after": int(result.rank_after[i]),
        "contact_points": _floats(result.contact_points[i]),
        "n_cropped": int(result.n_cropped[i]),
        "std_sum": float(result.std_sum[i]),
        "w_u": float(result.w_u),
        "scorer": str(result.scorer),
    }


def to_json(result: GraspResult) -> dict:
    """The Grasp JSON of a GraspResult: {"grasps": [...], "filters": {...}}."""
    order = np.argsort(np.asarray(result.rank_after), kind="stable")
    return {
        "grasps": [grasp_dict(result, int(i)) for i in order],
        "filters": {str(k): int(v) for k, v in result.filters.items()},
    }


def write_grasp_json(path: str | os.PathLike, result: GraspResult) -> Path:
    """Write `to_json(result)` to `path` atomically (temporary file, then rename)."""
    return write_json(path, to_json(result))


def format_table(result: GraspResult, top: int = 5) -> str:
    """The `top` best grasps (by S') as a text table: rank, rank by S, S, S', width, TCP."""
    lines = [
        f"scorer {result.scorer}, w_u {result.w_u:g}, {len(result)} grasp(s) rescored; "
        f"{result.message}",
        f"{'rank':>4} {'by S':>4} {'score S':>11} {'S prime':>11} {'width m':>8} "
        f"{'n_crop':>6} {'std_sum m':>10}  position x y z (m)",
    ]
    order = np.argsort(np.asarray(result.rank_after), kind="stable")[: max(int(top), 0)]
    for i in order:
        x, y, z = np.asarray(result.poses[i])[:3, 3]
        lines.append(
            f"{int(result.rank_after[i]):>4} {int(result.rank_before[i]):>4} "
            f"{float(result.scores[i]):>11.5g} {float(result.scores_uncertainty[i]):>11.5g} "
            f"{float(result.widths[i]):>8.4f} {int(result.n_cropped[i]):>6} "
            f"{float(result.std_sum[i]):>10.4g}  {x:+.4f} {y:+.4f} {z:+.4f}"
        )
    if len(result) == 0:
        lines.append("no grasp found")
    return "\n".join(lines)
