"""Input and output of `jaxgrasp grasp`: the cloud to grasp, the Grasp JSON, the table.

The input is a completion file (DESIGN.md "Completion file": points + std) or a raw cloud
(`data.cloud_io.read_cloud`), which may be completed first. The Grasp JSON of DESIGN.md,
in plain Python numbers, best first:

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
from jaxgrasp.errors import InputError, check_cloud
from jaxgrasp.grasp.candidates import MIN_POINTS
from jaxgrasp.grasp.pipeline import GraspResult

_COMPLETION_KEYS = {"points", "std", "is_input"}
MC_PASSES = 60  # the paper's T = 60 dropout passes for --complete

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
    """The DESIGN.md Grasp JSON of a GraspResult: {"grasps": [...], "filters": {...}}."""
    order = np.argsort(np.asarray(result.rank_after), kind="stable")
    return {
        "grasps": [grasp_dict(result, int(i)) for i in order],
        "filters": {str(k): int(v) for k, v in result.filters.items()},
    }


def write_grasp_json(path: str | os.PathLike, result: GraspResult) -> Path:
    """Write `to_json(result)` to `path` atomically (temporary file, then rename)."""
    return write_json(path, to_json(result))


def _is_completion(path: Path) -> bool:
    """Whether `path` is an .npz holding a completion's points, std and is_input."""
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return _COMPLETION_KEYS <= set(z.files)
    except Exception:  # unreadable: read_cloud reports it with the reason
        return False


def _complete(cloud: np.ndarray, checkpoint, seed: int, num_passes: int, up=None):
    """MC dropout completion of a raw cloud: (points (D, 3), std (D,)) in its frame."""
    import jax

    from jaxgrasp.models import complete, default_checkpoint_dir, load_checkpoint

    model, _, _ = load_checkpoint(Path(checkpoint) if checkpoint else default_checkpoint_dir())
    result = complete(model, cloud, jax.random.key(seed), num_samples=num_passes, up=up)
    return np.asarray(result.points, np.float32), np.asarray(result.std, np.float32)


def read_grasp_input(
    path: str | os.PathLike,
    complete: bool = False,
    checkpoint: str | os.PathLike | None = None,
    seed: int = 0,
    num_passes: int = MC_PASSES,
    up=None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (N, 3), std (N,) or None) of a completion file or a raw cloud file, meters.

    A completion .npz gives its MC mean points and per-point std. A raw cloud (.ply, .pcd,
    .npy, .npz) is completed first when `complete` (the checkpoint folder, default the
    shipped one; `num_passes` MC dropout passes; `up`: the up direction in the cloud's frame,
    see `models.complete`), else returned with std None (unknown).
    InputError for a missing or malformed file, or `complete` on a completion file.
    """
    from jaxgrasp.completion_io import load_completion
    from jaxgrasp.data.cloud_io import read_cloud

    path = Path(path)
    if _is_completion(path):
        if complete:
            raise InputError(f"{path}: already a completion file (points + std); drop --complete")
        data = load_completion(path)
        points = check_cloud(data["points"], f"{path}: points", min_points=MIN_POINTS)
        std = np.asarray(data["std"], np.float32)
        if std.shape != (len(points),):
            raise InputError(f"{path}: std has shape {std.shape}, expected ({len(points)},)")
        return points, std
    if not complete:
        return read_cloud(path, min_points=MIN_POINTS), None
    if not isinstance(num_passes, int) or num_passes < 1:
        raise InputError(f"MC passes: expected a positive integer, got {num_passes!r}")
    from jaxgrasp.models.inference import MIN_POINTS as MIN_PARTIAL

    return _complete(read_cloud(path, min_points=MIN_PARTIAL), checkpoint, seed, num_passes, up)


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
