"""Per-grasp outcomes: does a grasp's uncertainty predict whether it holds?

Table I executes only what each ranking already picked (five grasps, after the planner's
skip), a biased sample that cannot tell which uncertainty would help. Here every candidate
counts: for settled placements of each object (`sim.trial_loop`, the same protocol as the
trials), the view is completed once (MC dropout, T passes, samples kept), each scorer's
`top_n` best candidates by S are found on the MC mean cloud (`perception.perceive`, the table
as support plane, no W_u applied), and every one of them that the planner accepts is
executed (`sim.trials.execute_grasps`, MuJoCo's C engine or MJX). Per candidate the record
holds S, the robust score, every uncertainty variant U (the std estimators of
`ESTIMATORS` x the reductions of `grasp.rescore.REDUCTIONS`), the width, the points in the
closing region and how many of them were predicted (not seen), feasibility, and the outcome
and its cause. Beside the estimates, the truth: the settled object's own surface gives each
grasp's true completion error in its closing region (`TRUTH`: the distance of the completed
points there to the true surface, summed, averaged and at most, and the true surface there
that the completion misses), the ceiling of what any estimator of that error could tell;
and each view's CD-L1 and Spearman(std, error) per estimator. `grasp_calibration_report`
turns the records into AUCs, precisions and the decile figure.

Files in the output folder, per object: calib_<obj>.npz (its trials' records; resumable:
calib_<obj>.part.npz keeps the finished trials while it runs). A rerun of the same config
reuses them.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp.atomic import write_npz
from jaxgrasp.data.scene import TABLE_PLANE
from jaxgrasp.data.views import complete_cloud as surface_samples
from jaxgrasp.data.ycb import PAPER_OBJECTS
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.contact_box import crop_masks
from jaxgrasp.grasp.detect import DetectConfig
from jaxgrasp.grasp.rescore import REDUCTIONS, rescore_arrays
from jaxgrasp.grasp.scorers import get_scorer
from jaxgrasp.models.inference import point_std, surface_std
from jaxgrasp.models.metrics import spearman_std_error
from jaxgrasp.perception import PerceiveConfig, complete_cloud, perceive
from jaxgrasp.sim.config import check_impl
from jaxgrasp.sim.outcomes import CAUSES
from jaxgrasp.sim.perception import MIN_VIEW_POINTS
from jaxgrasp.sim.scene import scene_for
from jaxgrasp.sim.trial_loop import TrialStore, perceive_trials, stack_records
from jaxgrasp.sim.trials import execute_grasps, feasible_grasps

# The per-point std estimators compared (`models.complete`'s std_kinds): the paper's point
# std, the surface std and the test-time augmented surface std, all from one completion call.
ESTIMATORS = ("point", "surface", "tta")
VARIANTS = tuple(f"{e}/{r}" for e in ESTIMATORS for r in REDUCTIONS)
# The true completion error in a grasp's closing region: over the completed points there,
# the sum, mean and largest distance to the true surface (m); "missed": the true surface
# samples there farther than MISSED_M from every completed point (a count).
TRUTH = ("sum", "mean", "max", "missed")
MISSED_M = 0.005
TRUTH_SAMPLES = 8192
# Outcome codes of a candidate: an index into OUTCOMES.
OUTCOMES = ("success", *CAUSES, "not_executed")
NOT_EXECUTED = OUTCOMES.index("not_executed")


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """objects: YCB ids (default the paper's ten); placements per object; seed (placements
    and sensor noise; Table I used 0 and 1); top_n candidates per scorer and placement;
    scorers; num_mc dropout passes; impl: the simulation engine; checkpoint: the completion
    checkpoint (None: the shipped one)."""

    objects: tuple[str, ...] = tuple(PAPER_OBJECTS)
    placements: int = 10
    seed: int = 2
    top_n: int = 30
    scorers: tuple[str, ...] = ("gpd", "pointnet")
    num_mc: int = 60
    impl: str = "c"
    checkpoint: str | None = None

    def __post_init__(self):
        check_impl(self.impl)
        for s in self.scorers:
            get_scorer(s)
        if self.placements < 1 or self.top_n < 1 or not self.objects:
            raise InputError("the calibration needs objects, placements >= 1 and top_n >= 1")

    @property
    def tag(self) -> str:
        """What the stored records depend on."""
        return (f"calib v2 placements={self.placements} seed={self.seed} top_n={self.top_n} "
                f"scorers={','.join(self.scorers)} num_mc={self.num_mc}")  # fmt: skip


PRESETS = {"paper": CalibrationConfig(), "quick": CalibrationConfig(placements=3, top_n=30)}


def _fields(config: CalibrationConfig) -> dict:
    """{key: (shape, fill)} of one trial's record."""
    n = config.top_n
    per = {"poses": ((n, 4, 4), 0.0), "widths": ((n,), 0.0), "score": ((n,), -np.inf),
           "robust": ((n,), -np.inf), "valid": ((n,), False), "n_box": ((n,), 0),
           "n_pred": ((n,), 0)}  # fmt: skip
    per |= {f"u/{v}": ((n,), 0.0) for v in VARIANTS}
    per |= {f"e/{r}": ((n,), np.nan) for r in TRUTH}
    view = {"cd_l1": ((), np.nan), "seen_error": ((), np.nan)}
    view |= {f"spearman/{e}": ((), np.nan) for e in ESTIMATORS}
    return view | {f"{s}/{k}": v for s in config.scorers for k, v in per.items()}


def uncertainties(res, points, std_by_estimator: dict) -> dict:
    """{variant: (K,) U} of a GraspResult's K grasps on the cloud `points` (N, 3), for each
    std estimator's (N,) std and each reduction (`rescore_arrays`, w_u 0)."""
    k = len(res)
    cps, scores = np.asarray(res.contact_points), np.asarray(res.scores)
    ones, valid = np.ones(len(points), bool), np.ones(k, bool)
    out = {}
    for est, std in std_by_estimator.items():
        for r in REDUCTIONS:
            u = rescore_arrays(scores, cps, points, std, np.float32(0.0), ones, valid,
                               reduction=r).uncertainty  # fmt: skip
            out[f"{est}/{r}"] = np.asarray(u, np.float64)
    return out


def std_estimates(mc) -> dict:
    """{estimator: (N,) std} of one completion made with std_kind "tta" and its samples
    kept: the point std and the surface std from its T passes, the TTA std as returned."""
    seen = np.asarray(mc.is_input)
    point = np.asarray(point_std(mc.points, mc.samples))
    surface = np.asarray(surface_std(mc.points, mc.samples))
    return {"point": np.where(seen, 0.0, point), "surface": np.where(seen, 0.0, surface),
            "tta": np.asarray(mc.std)}  # fmt: skip


def truth_distances(points, truth) -> tuple[np.ndarray, np.ndarray]:
    """(err (N,), gap (M,)): each completed point's distance to the true surface samples, and
    each true sample's distance to the completed cloud (m)."""
    return cKDTree(truth).query(points)[0], cKDTree(points).query(truth)[0]


def truth_errors(contact_points, points, truth, err, gap) -> dict:
    """{f"e/{r}": (K,)} of K grasps (contact boxes (K, 8, 3)) on the completed cloud `points`
    (N, 3) against the true surface samples `truth` (M, 3), all in the world frame (`TRUTH`);
    err, gap: their `truth_distances`."""
    box = np.asarray(crop_masks(contact_points, points))
    n = np.maximum(box.sum(1), 1)
    true_box = np.asarray(crop_masks(contact_points, truth))
    return {"e/sum": box @ err, "e/mean": (box @ err) / n,
            "e/max": np.where(box, err, 0.0).max(1, initial=0.0),
            "e/missed": (true_box & (gap > MISSED_M)).sum(1).astype(np.float64)}  # fmt: skip


def perceive_candidates(cloud, T_cam, model, config: CalibrationConfig, seed: int,
                        weights: dict, truth=None) -> dict:  # fmt: skip
    """One view's record: each scorer's top_n candidates on the MC mean cloud and their S,
    robust score, U variants, widths, closing-region counts ({f"{scorer}/{field}"}); with
    `truth` (M, 3), the object's true surface in the world frame, the true errors too."""
    out = {}
    if len(cloud) < MIN_VIEW_POINTS:
        return out
    key = jax.random.key(seed)
    cfg = PerceiveConfig(num_samples=config.num_mc, keep_samples=True, std_kind="tta")
    mc = complete_cloud(cloud, model, key, cfg)
    points = np.asarray(mc.points)
    stds = std_estimates(mc)
    seen = np.asarray(mc.is_input)
    if truth is not None:
        err, gap = truth_distances(points, truth)
        out["cd_l1"] = np.float64(0.5 * (err.mean() + gap.mean()))
        out["seen_error"] = np.float64(err[seen].mean())  # the sensor's noise, a frame check
        for e, std in stds.items():
            out[f"spearman/{e}"] = np.float64(spearman_std_error(std[~seen], err[~seen]))
    n = config.top_n
    for scorer in config.scorers:
        detect = DetectConfig(scorer=scorer, num=n, w_u=0.0, support_plane=TABLE_PLANE)
        try:
            res = perceive(cloud, model, key, dataclasses.replace(cfg, detect=detect),
                           scorer_model=weights.get(scorer), completion=mc).grasps  # fmt: skip
        except InputError as e:  # a cloud the detector refuses: no candidate for this scorer
            print(f"  {scorer}: {e}", file=sys.stderr)
            continue
        k = len(res)
        rec = {f: np.full(shape, fill) for f, (shape, fill) in _fields(config).items()
               if f.startswith(f"{scorer}/")}  # fmt: skip
        p = f"{scorer}/"
        rec[p + "poses"][:k], rec[p + "widths"][:k] = res.poses, res.widths
        rec[p + "score"][:k], rec[p + "valid"][:k] = res.scores, True
        rec[p + "robust"][:k] = res.robust_score
        masks = np.asarray(crop_masks(res.contact_points, points))
        rec[p + "n_box"][:k], rec[p + "n_pred"][:k] = masks.sum(1), (masks & ~seen).sum(1)
        for v, u in uncertainties(res, points, stds).items():
            rec[p + f"u/{v}"][:k] = u
        if truth is not None and k:
            cps = np.asarray(res.contact_points)
            for f, e in truth_errors(cps, points, truth, err, gap).items():
                rec[p + f][:k] = e
        out.update(rec)
    return out


def execute_candidates(scene, data: dict, config: CalibrationConfig) -> dict:
    """{f"{scorer}/feasible": (B, N) bool, f"{scorer}/outcome": (B, N) int (OUTCOMES)}:
    every valid candidate the planner accepts, executed once."""
    B, N = config.placements, config.top_n
    out = {}
    for s in config.scorers:
        valid = data[f"{s}/valid"]
        poses = data[f"{s}/poses"].reshape(-1, 4, 4)
        ok, _ = feasible_grasps(scene, np.repeat(data["obj7"], N, axis=0), poses)
        feasible = ok.reshape(B, N) & valid
        outcome = np.full((B, N), NOT_EXECUTED, np.int64)
        b, i = np.nonzero(feasible)
        if len(b):
            ex = execute_grasps(scene, data["obj7"][b], data[f"{s}/poses"][b, i][:, None], None,
                                config.impl, settle_invalid=data["settle_invalid"][b])  # fmt: skip
            codes = [0 if ok_ else OUTCOMES.index(str(c)) for ok_, c in
                     zip(ex.outcomes.success, ex.outcomes.cause, strict=True)]  # fmt: skip
            outcome[b, i] = codes
        out[f"{s}/feasible"], out[f"{s}/outcome"] = feasible, outcome
    return out


def results_file(out: Path, name: str) -> Path:
    return out / f"calib_{name}.npz"


def stored(config: CalibrationConfig, out: Path, name: str) -> dict | None:
    """The records of object `name` in `out` for this config, or None."""
    f = results_file(out, name)
    if not f.is_file():
        return None
    with np.load(f, allow_pickle=False) as z:
        if str(z["tag"]) != config.tag:
            return None
        return {k: z[k] for k in z.files if k != "tag"}


def run_object(name: str, config: CalibrationConfig, model, weights: dict, out: Path,
               stop_after: int | None = None) -> dict:  # fmt: skip
    """One object's records: perception (resumable), then the executions; kept in `out`."""
    done = stored(config, out, name)
    if done is not None:
        return done
    scene = scene_for(name)
    part = out / f"calib_{name}.part.npz"
    surface = surface_samples(scene.obj.mesh, TRUTH_SAMPLES)

    def step(cloud, T_cam, seed, pose):
        truth = surface @ pose[:3, :3].T + pose[:3, 3]
        return perceive_candidates(cloud, T_cam, model, config, seed, weights, truth)

    seen = perceive_trials(scene, config.placements, config.seed, step, config.impl,
                           TrialStore(part, config.tag), stop_after, with_pose=True)  # fmt: skip
    data = {"obj7": seen.obj7, "settle_invalid": seen.settle_invalid, "n_points": seen.n_points}
    data |= stack_records(seen.records, _fields(config))
    data |= execute_candidates(scene, data, config)
    write_npz(results_file(out, name), tag=np.array(config.tag), **data)
    part.unlink(missing_ok=True)
    return data
