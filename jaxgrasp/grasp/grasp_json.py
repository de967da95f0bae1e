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


def scene_to_json(results, indices, num_points, support_plane, up) -> dict:
    """The Grasp JSON of a scene: {"objects": [{"object": index (0 = the largest), "points":
    its points, "grasps": [...], "filters": {...}}, ...], "support_plane": (4,), "up": (3,)},
    all in the input's frame."""
    objects = [{"object": int(i), "points": int(n), **to_json(r)}
               for r, i, n in zip(results, indices, num_points, strict=True)]  # fmt: skip
    return {"objects": objects, "support_plane": _floats(support_plane), "up": _floats(up)}


# What to try when a filter removed most candidates (`candidates.FILTERS`, detect's "table",
# PointNetGPD's "pointnet_points").
_HINTS = {
    "aperture": "the object is wider than the gripper opens (85 mm) where it was sampled: "
                "check the units, or try more --candidate-samples for rims and handles",
    "collision": "the fingers hit points wherever they go: remove the table and clutter "
                 "(--scene) or outliers",
    "table": "the hands would reach below the support plane: check that its normal points "
             "toward the object",
    "enclosure": "no points between the fingers: the cloud is sparse; pass more points or "
                 "complete it (--complete)",
    "antipodal": "no antipodal contacts on the cloud: complete it (--complete) or use "
                 "--scorer pointnet",
    "pointnet_points": "too few points in the closing region for PointNetGPD: complete the "
                       "cloud (--complete) or use --scorer antipodal",
    "sample": "the cloud has fewer points than the candidate samples",
}  # fmt: skip


def no_grasp_hint(result: GraspResult) -> str:
    """One line for an empty result: the filter that removed most candidates, and what to
    try."""
    if not result.filters or max(result.filters.values()) == 0:
        return f"no grasp found: {result.message}"
    name = max(result.filters, key=result.filters.get)
    hint = _HINTS.get(name, "")
    return (f"no grasp found: {result.message}; most were removed by {name} "
            f"({result.filters[name]}){': ' + hint if hint else ''}")  # fmt: skip
