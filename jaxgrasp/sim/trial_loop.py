"""The trial loop, once: reset (placement, settling), the wrist camera's view, a perception
step of the caller's, and, for whole trials, the planner's pick and the execution.

`perceive_trials(scene, trials, seed, perceive_step, impl)` runs the first half for every
trial: `perceive_step(cloud, T_world_cam, seed) -> {field: fixed-shape array}` is what the
robot does with its view (the pipeline's top grasps for `run_trials`; every method's
candidates for Table I). With a `TrialStore`, the settled scenes and each finished trial are
saved as they come (atomically), and a rerun with the same tag continues at the first
unfinished trial: a run cut short loses at most one trial. Each trial draws only from its own
generator (`trials.trial_rng`), so a resumed run gives the uninterrupted one's result.
`run_trials(name, trials, seed, ...)` is the whole protocol of `jaxgrasp sim`.
"""

from __future__ import annotations

import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from jaxgrasp.atomic import atomic_path
from jaxgrasp.errors import InputError
from jaxgrasp.perception import load_completion
from jaxgrasp.sim.arm import GraspPlan
from jaxgrasp.sim.config import check_impl
from jaxgrasp.sim.outcomes import Outcomes
from jaxgrasp.sim.perception import grasp_config, grasps_of_view, partial_view
from jaxgrasp.sim.scene import Scene, scene_for
from jaxgrasp.sim.trials import (
    execute_grasps,
    feasible_grasps,
    object_pose,
    random_placement,
    settle,
    trial_rng,
)

# Per trial: the JAX device that ran its perception (floating point differs between devices).
DEVICE_FIELD = "device"
# Ranked candidates the planner skip looks through per trial (the pipeline's default top K).
PLANNER_CANDIDATES = 15


class PerceptionPaused(Exception):
    """`perceive_trials` stopped after `stop_after` new trials, all of them saved."""


@dataclass(frozen=True)
class TrialStore:
    """A resume file of `perceive_trials` (.npz): the settled scenes and every finished
    trial's fields (trial i's under "i:<field>"), valid for runs of the same `tag` only."""

    path: Path
    tag: str

    def save(self, obj7, settle_invalid, records: list[dict], n_points) -> None:
        arrays = {f"{i}:{k}": v for i, r in enumerate(records) for k, v in r.items()}
        with atomic_path(self.path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, tag=np.array(self.tag), obj7=obj7,
                                settle_invalid=settle_invalid,
                                n_points=np.array(n_points, np.int64),
                                done=np.array(len(records)), **arrays)  # fmt: skip

    def load(self):
        """(obj7, settle_invalid, records, n_points) saved under this tag, or None (no file,
        another run's tag, or a file that cannot be read: perception starts over)."""
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as z:
                if str(z["tag"]) != self.tag:
                    return None
                done = int(z["done"])
                records = [{} for _ in range(done)]
                for key in z.files:
                    i, sep, field = key.partition(":")
                    if sep and i.isdigit() and int(i) < done:
                        records[int(i)][field] = z[key]
                n_points = [int(n) for n in z["n_points"]]
                return z["obj7"], z["settle_invalid"], records, n_points
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            print(f"  {self.path.name}: unreadable ({e}); perception starts over",
                  file=sys.stderr)  # fmt: skip
            return None


@dataclass(frozen=True)
class PerceivedTrials:
    """B trials of one object up to the perception: settled free-joint qpos obj7 (B, 7),
    settle_invalid (B,), the object poses (B, 4, 4), n_points (B,) seen, each trial's
    perception record, and seconds per stage."""

    scene: Scene
    obj7: np.ndarray
    settle_invalid: np.ndarray
    object_pose: np.ndarray
    n_points: np.ndarray
    records: list[dict]
    seconds: dict[str, float]


def perceive_trials(scene: Scene, trials: int, seed: int, perceive_step, impl: str = "c",
                    store: TrialStore | None = None,
                    stop_after: int | None = None,
                    with_pose: bool = False) -> PerceivedTrials:  # fmt: skip
    """Reset, view and perceive `trials` trials of `scene`'s object (module docstring).

    with_pose: the step is called with a fourth argument, the settled object's world pose
    (4, 4), for evaluations that grade a perception against the truth.

    With a store and `stop_after`, at most that many trials are perceived in this call; if
    some are left, PerceptionPaused is raised once they are saved, so that a fresh process
    can continue (the compiled variants of the grasp stage pile up in one long process).
    """
    timer = {}
    t = time.perf_counter()
    rngs = [trial_rng(seed, i) for i in range(trials)]
    placed = np.stack([random_placement(scene, r) for r in rngs])
    saved = None if store is None else store.load()
    if saved is None:
        obj7, settle_bad = settle(scene, placed, impl)
        records, n_points = [], []
    else:
        obj7, settle_bad, records, n_points = saved
    timer["settle"] = time.perf_counter() - t
    t = time.perf_counter()
    poses = object_pose(obj7)
    first = len(records)
    for i in range(first, trials):
        if store is not None and stop_after is not None and i - first >= stop_after:
            store.save(obj7, settle_bad, records, n_points)
            raise PerceptionPaused(f"{scene.obj.name}: {i} of {trials} trials perceived")
        cloud, T_cam = partial_view(scene, poses[i], rngs[i])
        n_points.append(len(cloud))
        args = (cloud, T_cam, int(rngs[i].integers(2**31)))
        rec = perceive_step(*args, poses[i]) if with_pose else perceive_step(*args)
        records.append(dict(rec))
        records[-1][DEVICE_FIELD] = np.array(jax.devices()[0].device_kind)
        if store is not None and i + 1 < trials:
            store.save(obj7, settle_bad, records, n_points)
    timer["perception"] = time.perf_counter() - t
    return PerceivedTrials(scene, obj7, settle_bad, poses, np.array(n_points, np.int64),
                           records, timer)  # fmt: skip


def stack_records(records: list[dict], fields: dict[str, tuple[tuple, object]]) -> dict:
    """{field: (B, *shape) array} of per-trial records; a record without a field (nothing
    perceived) gets `fill` there. fields: {name: (shape, fill)}."""
    return {k: np.stack([r.get(k, np.full(shape, fill)) for r in records])
            for k, (shape, fill) in fields.items()}  # fmt: skip


@dataclass(frozen=True)
class TrialsResult:
    """B trials x G grasps of one object. outcomes / plan: flattened (B * G,) rows, trial-major.
    object_pose (B, 4, 4): the settled object; grasp_poses (B, G, 4, 4), widths, scores, valid
    (B, G) from the perception; n_points (B,) seen; settle_invalid (B,); completion: what the
    pipeline completed with (or why not); seconds per stage."""

    name: str
    seed: int
    impl: str
    scorer: str
    object_pose: np.ndarray
    grasp_poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    valid: np.ndarray
    n_points: np.ndarray
    settle_invalid: np.ndarray
    messages: list[str]
    completion: str
    outcomes: Outcomes
    plan: GraspPlan
    seconds: dict[str, float]


def planner_pick(ok: np.ndarray, valid: np.ndarray, g: int) -> np.ndarray:
    """(B, g) indices into the ranked candidates: the first g feasible ones, then (when too
    few are) the best remaining valid ones, so every executed slot keeps its real cause."""
    out = np.zeros((len(ok), g), np.int64)
    for b in range(len(ok)):
        order = [i for i in range(ok.shape[1]) if ok[b, i] and valid[b, i]]
        order += [i for i in range(ok.shape[1]) if valid[b, i] and not ok[b, i]]
        order += [i for i in range(ok.shape[1]) if not valid[b, i]]
        out[b] = order[:g]
    return out


def run_trials(name: str, trials: int, seed: int = 0, scorer: str = "antipodal",
               impl: str = "c", checkpoint=None, completion=True, config=None,
               scorer_weights=None, planner_skip: bool = True) -> TrialsResult:  # fmt: skip
    """Run `trials` trials of object `name`: reset, view, the pipeline's top grasps, execute.

    checkpoint: a completion checkpoint folder (None: the shipped one if any); completion=False
    grasps the partial cloud even when a checkpoint exists. planner_skip: as a real system
    asking its motion planner for each ranked grasp, execute the first grasps_per_trial of
    the pipeline's top 15 that `feasible_grasps` accepts (too few: the best others follow,
    and fail with their cause); False executes the top grasps as ranked. The same arguments
    give the same result (every draw comes from `trial_rng(seed, trial)`).
    """
    check_impl(impl)
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise InputError(f"trials must be a positive integer, got {trials!r}")
    t = time.perf_counter()
    scene = scene_for(name) if config is None else scene_for(name, config)
    model, _, completion_msg = (load_completion(checkpoint) if completion
                                else (None, None, "completion off"))  # fmt: skip
    perception = grasp_config(scorer, scorer_weights=scorer_weights)
    G = scene.config.grasps_per_trial
    num = max(G, PLANNER_CANDIDATES) if planner_skip else G
    timer = {"scene": time.perf_counter() - t}
    views = []

    def step(cloud, T_cam, trial_seed):
        views.append(grasps_of_view(cloud, T_cam, num, perception, model, seed=trial_seed))
        v = views[-1]
        return {"poses": v.poses, "widths": v.widths, "scores": v.scores, "valid": v.valid}

    seen = perceive_trials(scene, trials, seed, step, impl)
    timer.update(seen.seconds)
    fields = {"poses": ((num, 4, 4), 0.0), "widths": ((num,), 0.0), "scores": ((num,), 0.0),
              "valid": ((num,), False)}  # fmt: skip
    got = stack_records(seen.records, fields)
    valid, grasps, widths, scores = got["valid"], got["poses"], got["widths"], got["scores"]
    pick = np.tile(np.arange(G), (trials, 1))
    if planner_skip:
        t = time.perf_counter()
        ok, _ = feasible_grasps(scene, np.repeat(seen.obj7, num, axis=0), grasps.reshape(-1, 4, 4))
        pick = planner_pick(ok.reshape(trials, num), valid, G)
        timer["planner"] = time.perf_counter() - t
    take = lambda a: np.take_along_axis(a, pick.reshape(pick.shape + (1,) * (a.ndim - 2)), 1)
    valid, grasps, widths, scores = take(valid), take(grasps), take(widths), take(scores)
    ex = execute_grasps(scene, seen.obj7, grasps, valid, impl, settle_invalid=seen.settle_invalid)
    timer.update(ex.seconds)
    return TrialsResult(
        name=name, seed=int(seed), impl=impl, scorer=scorer, object_pose=seen.object_pose,
        grasp_poses=grasps, widths=widths, scores=scores, valid=valid, n_points=seen.n_points,
        settle_invalid=seen.settle_invalid, messages=[v.message for v in views],
        completion=completion_msg, outcomes=ex.outcomes, plan=ex.plan, seconds=timer,
    )  # fmt: skip
