"""Completion on held-out objects: two baselines, the network, and the MC std's calibration.

Each partial view is completed four ways: (a) the partial alone, (b) mirror symmetry about
the best vertical plane, (c) the deterministic network (one pass, dropout off), (d) the MC
mean (T passes). Per view: CD-L1 (m), CD-L2 (m^2), F-score@1cm of each, and for the MC
std of the predicted points (the paper's per-point std, the surface std and the TTA std of
`models.complete(..., std_kind=...)`): Spearman with the distance to the true surface,
AUSE, and the mean std on the camera side and the far side (mm).
"""

from __future__ import annotations

import jax
import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp.models import CompletionNet, complete
from jaxgrasp.models import metrics as M
from jaxgrasp.models.inference import surface_std

METHODS = {
    "partial": "(a) partial only",
    "mirror": "(b) mirror symmetry",
    "network": "(c) network, deterministic",
    "mc_mean": "(d) network, MC mean",
}


# The std estimators compared (`models.inference.STD_KINDS`) and their table columns.
ESTIMATOR_COLUMNS = {"calibration": "point std (paper)", "calibration_surface": "surface std",
                     "calibration_tta": "TTA std"}  # fmt: skip
CALIBRATION_ROWS = (
    ("spearman", "Spearman(std, distance to surface)", "{:.3f}"),
    ("ause", "AUSE (lower is better)", "{:.3f}"),
    ("std_mean_mm", "mean std (mm)", "{:.2f}"),
    ("std_near_mm", "mean std, camera side (mm)", "{:.2f}"),
    ("std_far_mm", "mean std, far side (mm)", "{:.2f}"),
)


def evaluate_view(model, view, key, num_samples: int, intr) -> dict:
    """One view's row: {method: {cd_l1, cd_l2, fscore}, "calibration": {...},
    "calibration_surface": {...}} (see the module docstring)."""
    gt = np.asarray(view.complete_world, np.float64)
    partial = np.asarray(view.partial_world, np.float64)
    det = complete(model, partial, key, num_samples=1, dropout=False)
    mc = complete(model, partial, key, num_samples=num_samples, dropout=True, return_samples=True)
    mirror = M.mirror_completion(partial, np.asarray(view.T_world_cam), intr.K)
    row = {}
    clouds = {"partial": partial, "mirror": mirror, "network": np.asarray(det.points),
              "mc_mean": np.asarray(mc.points)}  # fmt: skip
    for name, cloud in clouds.items():
        m = M.cloud_metrics(cloud, gt)
        row[name] = {"cd_l1": m.cd_l1, "cd_l2": m.cd_l2, "fscore": m.fscore}
    pts, is_input = np.asarray(mc.points), np.asarray(mc.is_input)
    err = cKDTree(gt).query(pts, workers=-1)[0]
    pred = ~is_input
    surface = np.where(is_input, 0.0, np.asarray(surface_std(mc.points, mc.samples)))
    tta = complete(model, partial, key, num_samples=num_samples, std_kind="tta")
    stds = {"calibration": np.asarray(mc.std), "calibration_surface": surface,
            "calibration_tta": np.asarray(tta.std)}  # fmt: skip
    for name, std in stds.items():
        near, far = M.far_side_ratio(pts, std, is_input, np.asarray(view.T_world_cam)[:3, 3])
        row[name] = {
            "spearman": M.spearman_std_error(std[pred], err[pred]),
            "ause": M.ause(std[pred], err[pred]),
            "std_mean_mm": float(std[pred].mean() * 1e3),
            "std_near_mm": near * 1e3,
            "std_far_mm": far * 1e3,
        }
    return row


def evaluate(model, names, views: int, num_samples: int, seed: int, progress=None) -> list:
    """Rows of `views` seeded dataset views of each object (`data.shards.draw_view`); a view
    that cannot be drawn is skipped. Each view's dropout key folds its row index into seed."""
    from jaxgrasp.data.camera import CameraIntrinsics
    from jaxgrasp.data.objects import load_object
    from jaxgrasp.data.shards import DatasetConfig, draw_view

    intr, rows, dcfg = CameraIntrinsics(), [], DatasetConfig(seed=seed)
    for name in names:
        mesh = load_object(name)
        for v in range(views):
            view = draw_view(name, mesh, v, dcfg)
            if view is None:
                continue
            key = jax.random.fold_in(jax.random.key(seed), len(rows))
            rows.append({"object": name, "view": v,
                         **evaluate_view(model, view, key, num_samples, intr)})  # fmt: skip
            if progress is not None:
                progress(f"{name} view {v}")
    return rows


def _mean(rows, *path) -> float:
    vals = list(rows)
    for p in path:
        vals = [v[p] for v in vals]
    return float(np.mean(vals))


def table(rows: list[dict]) -> str:
    """The markdown tables: the four methods, then the calibration of both stds."""
    lines = ["| method | CD-L1 x1e3 | CD-L2 x1e3 | F-score@1cm |", "|---|---:|---:|---:|"]
    for key, label in METHODS.items():
        l1, l2 = _mean(rows, key, "cd_l1") * 1e3, _mean(rows, key, "cd_l2") * 1e3
        lines.append(f"| {label} | {l1:.2f} | {l2:.4f} | {_mean(rows, key, 'fscore'):.3f} |")
    kinds = [k for k in ESTIMATOR_COLUMNS if all(k in r for r in rows)]
    lines += ["", "| calibration (MC std, predicted points) | "
              + " | ".join(ESTIMATOR_COLUMNS[k] for k in kinds) + " |",
              "|---|" + "---:|" * len(kinds)]  # fmt: skip
    for key, label, fmt in CALIBRATION_ROWS:
        lines.append(f"| {label} | " + " | ".join(fmt.format(_mean(rows, k, key))
                                                  for k in kinds) + " |")  # fmt: skip
    return "\n".join(lines)


def with_dropout(model: CompletionNet, rate: float) -> CompletionNet:
    """The same weights with another dropout rate (dropout layers carry no parameters)."""
    from flax import nnx

    _, state = nnx.split(model)
    cfg = model.cfg.replace(dropout=rate)
    fresh = nnx.eval_shape(lambda: CompletionNet(cfg, rngs=nnx.Rngs(0)))
    return nnx.merge(nnx.graphdef(fresh), state)
