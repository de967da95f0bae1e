"""`jaxgrasp demo`: the pipeline on one object, printing what each stage gives.

Stages: object -> table scene -> wrist depth camera -> partial cloud (table removed, object
segmented) -> Monte Carlo dropout completion with the shipped checkpoint (T = 60 passes in
one call) -> how far partial and completion are from the true shape (Chamfer, F-score) and
where the network is unsure -> grasps rescored by the std (`jaxgrasp.perception.perceive`).
Writes `completion.npz` (the completion file of docs/contracts.md), `grasps.json`, and the
figures `partial_view.png`, `uncertainty.png` and `grasps.png`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import jax
import numpy as np

from jaxgrasp.atomic import write_npz
from jaxgrasp.errors import InputError

# F-score threshold of the completion literature (PoinTr reports F-score@1%; 1 cm on
# tabletop objects is the value the project's completion evaluation uses).
FSCORE_THRESHOLD_M = 0.01


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}

    def __call__(self, name: str, fn, *args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        jax.block_until_ready(out) if isinstance(out, jax.Array) else None
        self.times[name] = time.perf_counter() - t
        return out


def run_demo(
    object_name: str = "mug",
    out_dir: str | os.PathLike = "jaxgrasp_demo",
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    scorer: str = "antipodal",
) -> dict:
    """Run the pipeline on one object; print and return its figures."""
    from jaxgrasp.atomic import write_json
    from jaxgrasp.data.scene import TABLE_PLANE
    from jaxgrasp.data.shards import object_view
    from jaxgrasp.grasp.detect import DetectConfig
    from jaxgrasp.grasp.grasp_json import format_table, to_json
    from jaxgrasp.models.metrics import cloud_metrics
    from jaxgrasp.perception import PerceiveConfig, load_completion, perceive
    from jaxgrasp.viz.clouds import plot_partial_view
    from jaxgrasp.viz.grasps import plot_grasps

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    timer = _Timer()
    view = timer("partial view", object_view, object_name, seed)
    partial = np.asarray(view.partial_world, np.float32)
    gt = np.asarray(view.complete_world)
    cam = np.asarray(view.T_world_cam)[:3, 3]
    before = cloud_metrics(partial, gt, FSCORE_THRESHOLD_M)
    figures = {
        "object": object_name,
        "partial points": len(partial),
        "CD-L1 [mm], partial vs truth": before.cd_l1 * 1e3,
        "F-score@1cm, partial": before.fscore,
    }
    out.mkdir(parents=True, exist_ok=True)
    plot_partial_view(partial, gt, cam, out / "partial_view.png", title=object_name)
    written = [out / "partial_view.png"]
    model, info, message = timer("load checkpoint", load_completion, checkpoint)
    config = PerceiveConfig(detect=DetectConfig(scorer=scorer, support_plane=TABLE_PLANE))
    if model is None:
        print(f"{message}; e.g. one trained with train/train_completion.py")
    # the camera orients the normals and GPD's shadow of an uncompleted cloud
    cam_or_none = cam if model is None else None
    run = lambda: perceive(partial, model, seed, config, camera_position=cam_or_none)
    timer("perception, first call (compiles)", run)
    seen = run()
    for stage, seconds in seen.seconds.items():
        timer.times[f"{stage}, compiled"] = seconds
    if model is not None:
        figures.update(_completion_figures(seen, gt, cam, seed, config.num_samples, out,
                                           object_name, info))
        written += [out / "completion.npz", out / "uncertainty.png"]
    grasps = seen.grasps
    write_json(out / "grasps.json", to_json(grasps))
    plot_grasps(seen.points, seen.std, grasps, out / "grasps.png",
                title=f"{object_name}: top-5 grasps")  # fmt: skip
    written += [out / "grasps.json", out / "grasps.png"]
    _print_table(figures, timer.times)
    print(format_table(grasps, 5))
    print("wrote " + ", ".join(map(str, written)))
    return figures


def _completion_figures(seen, gt, cam, seed, passes, out: Path, name: str, info: dict) -> dict:
    from jaxgrasp.completion_io import completion_arrays
    from jaxgrasp.models.metrics import cloud_metrics, far_side_ratio
    from jaxgrasp.viz.clouds import plot_uncertainty

    points, std = seen.points, seen.std
    is_input = np.asarray(seen.completion.is_input)
    near, far = far_side_ratio(points, std, is_input, cam)
    after = cloud_metrics(points, gt, FSCORE_THRESHOLD_M)
    write_npz(out / "completion.npz",
              **completion_arrays(seen.completion, seed, passes, info))
    plot_uncertainty(points, std, is_input, cam, out / "uncertainty.png",
                     title=f"{name}: completion coloured by MC dropout std")  # fmt: skip
    return {
        "checkpoint": f"{info['name']} ({info['preset']})",
        "completed points": len(points),
        "CD-L1 [mm], completion vs truth": after.cd_l1 * 1e3,
        "F-score@1cm, completion": after.fscore,
        "std [mm], camera side": near * 1e3,
        "std [mm], far side": far * 1e3,
    }


def _print_table(result: dict, times: dict[str, float]) -> None:
    width = max(len(k) for k in [*result, *times]) + 2
    print("result")
    for k, v in result.items():
        print(f"  {k:<{width}} {v:.4g}" if isinstance(v, float) else f"  {k:<{width}} {v}")
    print("time per stage")
    for k, v in times.items():
        print(f"  {k:<{width}} {v * 1e3:8.1f} ms")
