"""Completion on held-out objects: baselines, the network, MC dropout calibration.

  python eval/completion.py --checkpoint checkpoints/completion_small --views 4 --out eval_out

For each test-split YCB object (JAXGRASP_YCB_ROOT; or --objects), --views partial views are
drawn (seeded) and completed four ways: (a) the partial alone, (b) mirror symmetry about
the best vertical plane, (c) the deterministic network (one pass, dropout off), (d) the MC
mean (T passes). Prints a markdown table (CD-L1 x1e3 [m], CD-L2 x1e3 [m^2], F-score@1cm)
and the calibration of the MC std (Spearman with the distance to the true surface, AUSE,
std in mm on the near and far side), for the paper's per-point std and for the surface std
(`complete(..., std_kind="surface")`), and writes it with per-view rows to --out.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def evaluate_view(model, view, key, num_samples: int, intr) -> dict:
    from scipy.spatial import cKDTree

    from jaxgrasp.models import complete
    from jaxgrasp.models import metrics as M

    gt = np.asarray(view.complete_world, np.float64)
    partial = np.asarray(view.partial_world, np.float64)
    det = complete(model, partial, key, num_samples=1, dropout=False)
    mc = complete(model, partial, key, num_samples=num_samples, dropout=True, return_samples=True)
    mirror = M.mirror_completion(partial, np.asarray(view.T_world_cam), intr.K)
    row = {}
    for name, cloud in (
        ("partial", partial),
        ("mirror", mirror),
        ("network", np.asarray(det.points)),
        ("mc_mean", np.asarray(mc.points)),
    ):
        m = M.cloud_metrics(cloud, gt)  # fmt: skip
        row[name] = {"cd_l1": m.cd_l1, "cd_l2": m.cd_l2, "fscore": m.fscore}
    pts, is_input = np.asarray(mc.points), np.asarray(mc.is_input)
    err = cKDTree(gt).query(pts, workers=-1)[0]
    pred = ~is_input
    surface = np.where(is_input, 0.0, np.asarray(_surface_std(mc.points, mc.samples)))
    for name, std in (("calibration", np.asarray(mc.std)), ("calibration_surface", surface)):
        near, far = M.far_side_ratio(pts, std, is_input, np.asarray(view.T_world_cam)[:3, 3])
        row[name] = {
            "spearman": M.spearman_std_error(std[pred], err[pred]),
            "ause": M.ause(std[pred], err[pred]),
            "std_mean_mm": float(std[pred].mean() * 1e3),
            "std_near_mm": near * 1e3,
            "std_far_mm": far * 1e3,
        }
    return row


def _surface_std(points, samples):
    from jaxgrasp.models.inference import surface_std

    return surface_std(points, samples)


def _mean(rows, *path):
    vals = [r for r in rows]
    for p in path:
        vals = [v[p] for v in vals]
    return float(np.mean(vals))


def table(rows: list[dict]) -> str:
    lines = ["| method | CD-L1 x1e3 | CD-L2 x1e3 | F-score@1cm |", "|---|---:|---:|---:|"]
    labels = {
        "partial": "(a) partial only",
        "mirror": "(b) mirror symmetry",
        "network": "(c) network, deterministic",
        "mc_mean": "(d) network, MC mean",
    }
    for key, label in labels.items():
        l1, l2 = _mean(rows, key, "cd_l1") * 1e3, _mean(rows, key, "cd_l2") * 1e3
        lines.append(f"| {label} | {l1:.2f} | {l2:.4f} | {_mean(rows, key, 'fscore'):.3f} |")
    c = lambda k: _mean(rows, "calibration", k)
    s = lambda k: _mean(rows, "calibration_surface", k)
    lines += ["", "| calibration (MC std, predicted points) | point std (paper) | surface std |",
              "|---|---:|---:|",
              f"| Spearman(std, distance to surface) | {c('spearman'):.3f} | {s('spearman'):.3f} |",
              f"| AUSE (lower is better) | {c('ause'):.3f} | {s('ause'):.3f} |",
              f"| mean std (mm) | {c('std_mean_mm'):.2f} | {s('std_mean_mm'):.2f} |",
              f"| mean std, camera side (mm) | {c('std_near_mm'):.2f} | {s('std_near_mm'):.2f} |",
              f"| mean std, far side (mm) | {c('std_far_mm'):.2f} | {s('std_far_mm'):.2f} |",
              ]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    import jax

    from jaxgrasp.data.camera import CameraIntrinsics
    from jaxgrasp.data.objects import load_object, resolve_object_list
    from jaxgrasp.data.shards import DatasetConfig, draw_view
    from jaxgrasp.errors import InputError
    from jaxgrasp.models import default_checkpoint_dir, load_checkpoint

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="default: the shipped completion_small")
    p.add_argument("--objects", default="ycb:test")
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--samples", type=int, default=60)
    p.add_argument("--dropout", type=float, default=None, help="MC dropout rate override")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--out", default=None, help="folder for results.json and table.md")
    a = p.parse_args(argv)
    try:
        ckpt = Path(a.checkpoint) if a.checkpoint else default_checkpoint_dir()
        model, cfg, _ = load_checkpoint(ckpt)
        if a.dropout is not None:
            model = _with_dropout(model, a.dropout)
        names = resolve_object_list(a.objects)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    intr, rows, t0 = CameraIntrinsics(), [], time.perf_counter()
    dcfg = DatasetConfig(seed=a.seed)
    for name in names:
        mesh = load_object(name)
        for v in range(a.views):
            view = draw_view(name, mesh, v, dcfg)
            if view is None:
                continue
            key = jax.random.fold_in(jax.random.key(a.seed), len(rows))
            row = evaluate_view(model, view, key, a.samples, intr)
            rows.append({"object": name, "view": v, **row})
    text = table(rows)
    print(f"{len(rows)} views of {len(names)} objects, checkpoint {ckpt}, "
          f"T = {a.samples}, {time.perf_counter() - t0:.0f} s\n\n{text}")  # fmt: skip
    if a.out:
        from jaxgrasp.atomic import atomic_path, write_json

        out = Path(a.out)
        write_json(out / "results.json", {"checkpoint": str(ckpt), "rows": rows,
                                          "config": vars(a)})  # fmt: skip
        with atomic_path(out / "table.md") as tmp:
            tmp.write_text(text + "\n")
    return 0


def _with_dropout(model, rate: float):
    """The same weights with another dropout rate (dropout layers carry no parameters)."""
    from flax import nnx

    from jaxgrasp.models import CompletionNet

    graphdef, state = nnx.split(model)
    cfg = model.cfg.replace(dropout=rate)
    fresh = nnx.eval_shape(lambda: CompletionNet(cfg, rngs=nnx.Rngs(0)))
    return nnx.merge(nnx.graphdef(fresh), state)


if __name__ == "__main__":
    sys.exit(main())
