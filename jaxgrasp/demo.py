"""`jaxgrasp demo`: the pipeline on one object, printing what each stage gives.

Stages: object -> table scene -> wrist depth camera -> partial cloud (table removed, object
segmented) -> Monte Carlo dropout completion with the shipped checkpoint (T = 60 passes in
one call) -> how far partial and completion are from the true shape (Chamfer, F-score) and
where the network is unsure. Writes `completion.npz` (the DESIGN.md completion file),
`partial_view.png` and `uncertainty.png`.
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


def _load(checkpoint):
    """(model, info) of the given or the shipped checkpoint; None when none is shipped."""
    from jaxgrasp.models import default_checkpoint_dir, load_checkpoint

    if checkpoint is None:
        shipped = default_checkpoint_dir(must_exist=False)
        if not (shipped / "config.json").is_file():
            return None
        checkpoint = shipped
    model, _, info = load_checkpoint(Path(checkpoint))
    return model, info


def _complete(model, partial: np.ndarray, seed: int):
    from jaxgrasp.models import complete

    return jax.block_until_ready(complete(model, partial, jax.random.key(seed), num_samples=60))


def run_demo(
    object_name: str = "mug",
    out_dir: str | os.PathLike = "jaxgrasp_demo",
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    scorer: str = "antipodal",
) -> dict:
    """Run the pipeline on one object; print and return its figures."""
    from jaxgrasp.atomic import write_json
    from jaxgrasp.data.shards import object_view
    from jaxgrasp.grasp.grasp_json import format_table, to_json
    from jaxgrasp.models.metrics import cloud_metrics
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
    loaded = timer("load checkpoint", _load, checkpoint)
    cloud, std = partial, None
    if loaded is None:
        print(
            "no completion checkpoint is shipped with this version: completion skipped, "
            "grasps are found on the partial view (pass --checkpoint DIR, e.g. one trained "
            "with train/train_completion.py)"
        )
    else:
        stage, (cloud, std) = _completion_stage(
            loaded, partial, gt, cam, seed, out, timer, object_name
        )
        figures.update(stage)
        written += [out / "completion.npz", out / "uncertainty.png"]
    grasps = _grasp_stage(cloud, std, None if std is not None else cam, scorer, seed, timer)
    write_json(out / "grasps.json", to_json(grasps))
    plot_grasps(cloud, std, grasps, out / "grasps.png", title=f"{object_name}: top-5 grasps")
    written += [out / "grasps.json", out / "grasps.png"]
    _print_table(figures, timer.times)
    print(format_table(grasps, 5))
    print("wrote " + ", ".join(map(str, written)))
    return figures


def _grasp_stage(cloud, std, camera_position, scorer: str, seed: int, timer):
    from jaxgrasp.grasp.pipeline import detect_grasps

    def run():
        # the demo's frame is jaxgrasp.data's world frame: the table top is z = 0
        return detect_grasps(cloud, std, scorer=scorer, seed=seed, camera_position=camera_position,
                             support_plane=(0.0, 0.0, 1.0, 0.0))  # fmt: skip

    timer("grasps: candidates + scoring + Algorithm 1, first call", run)
    return timer("grasps: candidates + scoring + Algorithm 1, compiled", run)


def _completion_stage(loaded, partial, gt, cam, seed, out: Path, timer, name: str) -> dict:
    from jaxgrasp.completion_io import completion_arrays
    from jaxgrasp.models.metrics import cloud_metrics, far_side_ratio
    from jaxgrasp.viz.clouds import plot_uncertainty

    model, info = loaded
    result = timer("MC completion, T=60, first call", _complete, model, partial, seed)
    timer("MC completion, T=60, compiled", _complete, model, partial, seed)
    points, std = np.asarray(result.points), np.asarray(result.std)
    is_input = np.asarray(result.is_input)
    near, far = far_side_ratio(points, std, is_input, cam)
    after = cloud_metrics(points, gt, FSCORE_THRESHOLD_M)
    write_npz(out / "completion.npz", **completion_arrays(result, seed, 60, info))
    plot_uncertainty(points, std, is_input, cam, out / "uncertainty.png",
                     title=f"{name}: completion coloured by MC dropout std")  # fmt: skip
    return {
        "checkpoint": f"{info['name']} ({info['preset']})",
        "completed points": len(points),
        "CD-L1 [mm], completion vs truth": after.cd_l1 * 1e3,
        "F-score@1cm, completion": after.fscore,
        "std [mm], camera side": near * 1e3,
        "std [mm], far side": far * 1e3,
    }, (points, std)


def _print_table(result: dict, times: dict[str, float]) -> None:
    width = max(len(k) for k in [*result, *times]) + 2
    print("result")
    for k, v in result.items():
        print(f"  {k:<{width}} {v:.4g}" if isinstance(v, float) else f"  {k:<{width}} {v}")
    print("time per stage")
    for k, v in times.items():
        print(f"  {k:<{width}} {v * 1e3:8.1f} ms")
