"""The paper's Table I in simulation: six methods on the paper's ten objects, rank-5 grasps.

Every trial of an object is one scene (a random planar pose and yaw, settled), seen once by
the wrist camera at the initial pose (docs/sim_protocol.md). All methods grasp the same
scenes, so their differences are paired, not drawn from different placements. Per trial and
scorer (gpd, W_u = 1e5; pointnet, W_u = 0.1: the paper's values) the pipeline runs on three
clouds:

  partial      the segmented partial view                          -> "GPD" / "PointNetGPD"
  completion   one deterministic pass of the shipped network        -> "+ completion"
  mc           the MC mean of 60 dropout passes and its std         -> "+ ours" (Algorithm 1,
               S' = S - W_u * std_sum), "+ robust" (mean - std of the support quality over
               the 60 passes), and the W_u sweep (the same 15 candidates re-ranked)

Each gives its 15 best candidates (`perception.perceive`, the table as support plane); a
method ranks them by its score and, as a real system asking a motion planner for each grasp
in turn, skips those the arm cannot take (`trials.feasible_grasps`), then executes the first
five. A trial with fewer than five feasible grasps counts the missing ones as failures
("no_grasp"). Grasps chosen by several methods are simulated once.

Pure pieces: `Table1Config` (presets "paper" and "full"), `perceive_trial` (one view ->
every source x scorer's candidates), `methods` / `select` (the rankings), `execute_methods`
(the executions and outcomes); `run_object` ties them together with its result files
(resumable); `processes.run_children` runs each object in a fresh process. The summary,
tables and chart are `table1_report`'s.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections import Counter
from pathlib import Path

import jax
import numpy as np

from jaxgrasp.atomic import atomic_path, write_npz
from jaxgrasp.data.scene import TABLE_PLANE
from jaxgrasp.data.ycb import PAPER_OBJECTS
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.contact_box import crop_masks
from jaxgrasp.grasp.detect import DetectConfig
from jaxgrasp.grasp.scorers import default_w_u, get_scorer
from jaxgrasp.models.inference import surface_std
from jaxgrasp.perception import PerceiveConfig, complete_cloud, perceive
from jaxgrasp.sim.config import check_impl
from jaxgrasp.sim.perception import MIN_VIEW_POINTS
from jaxgrasp.sim.scene import scene_for
from jaxgrasp.sim.trial_loop import (
    DEVICE_FIELD,
    TrialStore,
    perceive_trials,
    stack_records,
)
from jaxgrasp.sim.trials import execute_grasps, feasible_grasps

# The paper's real-robot rank-5 success rates (%), Table I, mean over its objects.
PAPER_RANK5 = {
    "gpd": 35, "gpd+completion": 51, "gpd+ours": 58,
    "pointnet": 18, "pointnet+completion": 32, "pointnet+ours": 49,
}  # fmt: skip
SWEEP = {"gpd": (0.0, 1e3, 1e4, 1e5, 1e6), "pointnet": (0.0, 0.01, 0.1, 1.0)}
SOURCES = ("partial", "completion", "mc")


@dataclasses.dataclass(frozen=True)
class Table1Config:
    """One Table I run. objects: YCB ids (default the paper's ten); trials per object; seed
    of the placements and sensor noise; impl: the simulation engine ("c", "jax", "warp");
    scorers; checkpoint: the completion checkpoint (None: the shipped one); num_candidates
    per method and trial (the paper: 15), rank: grasps executed per trial (5), num_mc:
    dropout passes (60)."""

    objects: tuple[str, ...] = tuple(PAPER_OBJECTS)
    trials: int = 10
    seed: int = 0
    impl: str = "c"
    scorers: tuple[str, ...] = ("gpd", "pointnet")
    checkpoint: str | None = None
    num_candidates: int = 15
    rank: int = 5
    num_mc: int = 60

    def __post_init__(self):
        check_impl(self.impl)
        for s in self.scorers:
            if s not in SWEEP:
                raise InputError(f"scorers: Table I has a W_u sweep for {sorted(SWEEP)}, not {s!r}")
            get_scorer(s)
        if self.trials < 1 or not self.objects:
            raise InputError("Table I needs at least one object and one trial")

    @property
    def tag(self) -> str:
        """What a stored perception or outcome depends on: result files of another tag are
        not reused."""
        return f"v2 trials={self.trials} seed={self.seed} scorers={','.join(self.scorers)}"

    def detect(self, scorer: str) -> DetectConfig:
        """Every source's detection: the scorer's num_candidates best by S (no W_u applied:
        the methods rank them), the table as support plane."""
        return DetectConfig(scorer=scorer, num=self.num_candidates, w_u=0.0,
                            support_plane=TABLE_PLANE)  # fmt: skip


# The paper's protocol, 10 trials per object (the CPU reference), and the full 100.
PRESETS = {"paper": Table1Config(trials=10), "full": Table1Config(trials=100, seed=1)}


# ----------------------------------------------------------------------------- perception


def _candidates(res, num: int, robust: bool) -> dict:
    """A GraspResult's candidates as fixed-size arrays (padding: valid False)."""
    k = len(res)
    out = {
        "poses": np.tile(np.eye(4), (num, 1, 1)), "widths": np.zeros(num),
        "score": np.full(num, -np.inf), "std_sum": np.zeros(num), "valid": np.zeros(num, bool),
        "contact_points": np.zeros((num, 8, 3)), "robust": np.full(num, -np.inf),
    }  # fmt: skip
    out["poses"][:k], out["widths"][:k] = res.poses[:k], res.widths[:k]
    out["score"][:k], out["std_sum"][:k] = res.scores[:k], res.std_sum[:k]
    out["valid"][:k], out["contact_points"][:k] = True, res.contact_points[:k]
    if robust and res.robust_score is not None:
        out["robust"][:k] = res.robust_score[:k]
    return out


def perceive_trial(cloud, T_cam, model, config: Table1Config, seed: int, weights: dict) -> dict:
    """Every source x scorer's candidates for one view: {f"{scorer}/{source}/{field}"}."""
    out = {}
    if len(cloud) < MIN_VIEW_POINTS:
        return out
    key = jax.random.key(seed)
    det_cfg = PerceiveConfig(num_samples=1, dropout=False)
    mc_cfg = PerceiveConfig(num_samples=config.num_mc, keep_samples=True)
    det, mc = complete_cloud(cloud, model, key, det_cfg), complete_cloud(cloud, model, key, mc_cfg)
    surf = np.asarray(surface_std(mc.points, mc.samples))
    sources = {"partial": (None, None), "completion": (det_cfg, det), "mc": (mc_cfg, mc)}
    for scorer in config.scorers:
        for source, (cfg, done) in sources.items():
            cfg = dataclasses.replace(cfg or PerceiveConfig(), detect=config.detect(scorer))
            try:
                res = perceive(cloud, None if done is None else model, key, cfg,
                               camera_position=T_cam[:3, 3] if done is None else None,
                               scorer_model=weights.get(scorer), completion=done).grasps
            except InputError as e:  # a cloud the detector refuses: no grasp for this source
                print(f"  {scorer}/{source}: {e}", file=sys.stderr)
                continue
            c = _candidates(res, config.num_candidates, source == "mc")
            if source == "mc":
                masks = np.asarray(crop_masks(c["contact_points"], np.asarray(mc.points)))
                c["std_sum_surface"] = np.where(c["valid"], masks @ surf, 0.0)
            for field, v in c.items():
                out[f"{scorer}/{source}/{field}"] = v
    return out


def perception_fields(config: Table1Config) -> dict:
    """{key: (shape, fill)} of the stored per-trial candidates (padding for missing ones)."""
    k = config.num_candidates
    per = {"poses": ((k, 4, 4), 0.0), "widths": ((k,), 0.0), "score": ((k,), -np.inf),
           "std_sum": ((k,), 0.0), "valid": ((k,), False), "robust": ((k,), -np.inf),
           "std_sum_surface": ((k,), 0.0)}  # fmt: skip
    return {f"{s}/{src}/{f}": v for s in config.scorers for src in SOURCES for f, v in per.items()}


def perceive_object(name: str, config: Table1Config, model, weights: dict,
                    store: TrialStore | None = None, stop_after: int | None = None):  # fmt: skip
    """(scene, data) of one object's trials: the settled scenes, views and every method's
    candidates (`sim.trial_loop.perceive_trials`, resumable through `store`)."""
    scene = scene_for(name)
    step = lambda cloud, T_cam, seed: perceive_trial(cloud, T_cam, model, config, seed, weights)
    seen = perceive_trials(scene, config.trials, config.seed, step, config.impl, store, stop_after)
    devices = sorted({str(r.get(DEVICE_FIELD, "unrecorded")) for r in seen.records})
    data = {"obj7": seen.obj7, "settle_invalid": seen.settle_invalid,
            "n_points": seen.n_points, "devices": np.array(devices)}  # fmt: skip
    data.update(stack_records(seen.records, perception_fields(config)))
    return scene, data


# ----------------------------------------------------------------------------- methods


def methods(scorers) -> list[dict]:
    """Every ranked method: name, scorer, source, how it ranks, and whether Table I shows it."""
    out = []
    for s in scorers:
        w = default_w_u(s)
        out += [
            dict(name=s, scorer=s, source="partial", rank="score", w_u=0.0, main=True),
            dict(name=f"{s}+completion", scorer=s, source="completion", rank="score", w_u=0.0,
                 main=True),
            dict(name=f"{s}+ours", scorer=s, source="mc", rank="point", w_u=w, main=True),
            dict(name=f"{s}+robust", scorer=s, source="mc", rank="robust", w_u=0.0, main=True),
        ]  # fmt: skip
        for x in SWEEP[s]:
            out.append(dict(name=f"{s}+ours@{x:g}", scorer=s, source="mc", rank="point",
                            w_u=x, main=False))  # fmt: skip
            out.append(dict(name=f"{s}+surface@{x:g}", scorer=s, source="mc", rank="surface",
                            w_u=x, main=False))  # fmt: skip
    return out


def ranking_score(data: dict, m: dict) -> np.ndarray:
    """(B, K) the method's score of each candidate (-inf for padding)."""
    p = f"{m['scorer']}/{m['source']}/"
    valid = data[p + "valid"]
    if m["rank"] == "score":
        s = data[p + "score"]
    elif m["rank"] == "robust":
        s = data[p + "robust"]
    else:
        std = data[p + ("std_sum" if m["rank"] == "point" else "std_sum_surface")]
        s = data[p + "score"] - m["w_u"] * std
    return np.where(valid, s, -np.inf)


def select(data: dict, feasible: dict, m: dict, rank: int = 5) -> np.ndarray:
    """(B, rank) candidate indices the method executes (-1: none left)."""
    s = ranking_score(data, m)
    ok = feasible[f"{m['scorer']}/{m['source']}"] & np.isfinite(s)
    order = np.argsort(-np.where(ok, s, -np.inf), axis=1, kind="stable")
    picked = np.full((len(s), rank), -1)
    for b in range(len(s)):
        good = [int(i) for i in order[b] if ok[b, i]][:rank]
        picked[b, : len(good)] = good
    return picked


# ----------------------------------------------------------------------------- executions


def feasibility(scene, data: dict, config: Table1Config) -> dict:
    """{"scorer/source": (B, K) bool}: the candidates the motion planner accepts."""
    B, K = config.trials, config.num_candidates
    out = {}
    for s in config.scorers:
        for src in SOURCES:
            p = f"{s}/{src}/"
            poses = data[p + "poses"].reshape(-1, 4, 4)
            ok, _ = feasible_grasps(scene, np.repeat(data["obj7"], K, axis=0), poses)
            out[f"{s}/{src}"] = ok.reshape(B, K) & data[p + "valid"]
    return out


def execute_methods(scene, data: dict, feasible: dict, ms: list[dict], config: Table1Config):
    """({method: {"success": (B, rank) 0/1 list, "causes": {cause: count}}}, simulated grasp
    count): every method's picks, each distinct grasp executed once."""
    picks = {m["name"]: select(data, feasible, m, config.rank) for m in ms}
    keys = sorted({(b, m["scorer"], m["source"], int(i)) for m in ms for b, row in
                   enumerate(picks[m["name"]]) for i in row if i >= 0})  # fmt: skip
    results = {}
    if keys:
        rows = np.array([k[0] for k in keys])
        grasps = np.stack([data[f"{s}/{src}/poses"][b, i] for b, s, src, i in keys])
        ex = execute_grasps(scene, data["obj7"][rows], grasps[:, None], None, config.impl,
                            settle_invalid=data["settle_invalid"][rows])  # fmt: skip
        for j, k in enumerate(keys):
            results[k] = (bool(ex.outcomes.success[j]), ex.outcomes.cause[j])
    per_method = {}
    for m in ms:
        succ = np.zeros((config.trials, config.rank), bool)
        causes = Counter()
        for b in range(config.trials):
            for r, i in enumerate(picks[m["name"]][b]):
                if i < 0:
                    causes["no_grasp"] += 1
                    continue
                ok, cause = results[(b, m["scorer"], m["source"], int(i))]
                succ[b, r] = ok
                if not ok:
                    causes[cause] += 1
        per_method[m["name"]] = {"success": succ.astype(int).tolist(), "causes": dict(causes)}
    return per_method, len(keys)


# ----------------------------------------------------------------------------- the run


def outcomes_file(out: Path, name: str) -> Path:
    return out / f"outcomes_{name}.json"


def is_done(config: Table1Config, out: Path, name: str) -> bool:
    """Whether `out` holds this config's outcomes of object `name`."""
    f = outcomes_file(out, name)
    if not f.is_file():
        return False
    done = json.loads(f.read_text())
    return done.get("tag") == config.tag and done.get("impl") == config.impl


def _stored_perception(path: Path, tag: str) -> dict | None:
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["tag"]) != tag:
            return None
        return {k: z[k] for k in z.files if k != "tag"}


def run_object(name: str, config: Table1Config, model, weights: dict, out: Path,
               ms: list[dict], stop_after: int | None = None) -> dict:  # fmt: skip
    """One object's perception (kept in perception_<name>.npz; while it runs, the finished
    trials in perception_<name>.part.npz) and executions (outcomes_<name>.json); a rerun
    with the same config reuses both. stop_after: see `sim.trial_loop.perceive_trials`."""
    times = {}
    t = time.perf_counter()
    pfile = out / f"perception_{name}.npz"
    data = _stored_perception(pfile, config.tag)
    if data is None:
        part = out / f"perception_{name}.part.npz"
        scene, data = perceive_object(name, config, model, weights,
                                      TrialStore(part, config.tag), stop_after)  # fmt: skip
        write_npz(pfile, tag=np.array(config.tag), **data)
        part.unlink(missing_ok=True)
    else:
        scene = scene_for(name)
    times["perception"] = time.perf_counter() - t
    if is_done(config, out, name):
        return json.loads(outcomes_file(out, name).read_text())
    t = time.perf_counter()
    feasible = feasibility(scene, data, config)
    times["feasibility"] = time.perf_counter() - t
    t = time.perf_counter()
    per_method, simulated = execute_methods(scene, data, feasible, ms, config)
    times["execution"] = time.perf_counter() - t
    done = {
        "tag": config.tag, "impl": config.impl, "object": name, "trials": config.trials,
        "seed": config.seed, "perception_devices": data.get("devices", np.array([])).tolist(),
        "trial_seeds": [[config.seed, b] for b in range(config.trials)],
        "n_points": data["n_points"].tolist(),
        "settle_invalid": int(np.sum(data["settle_invalid"])), "simulated_grasps": simulated,
        "feasible_share": {k: float(v[data[k + "/valid"]].mean()) if data[k + "/valid"].any()
                           else 0.0 for k, v in feasible.items()},
        "methods": per_method, "seconds": times,
    }  # fmt: skip
    with atomic_path(outcomes_file(out, name)) as tmp:
        tmp.write_text(json.dumps(done, indent=1))
    return done


def run_objects(config: Table1Config, out: Path, model, weights: dict,
                stop_after: int | None = None, progress=print) -> dict[str, dict]:  # fmt: skip
    """`run_object` for each object in turn ({object: outcomes}), a line per object to
    `progress`. PerceptionPaused (see `run_object`) ends the run early."""
    out.mkdir(parents=True, exist_ok=True)
    ms, done = methods(config.scorers), {}
    for name in config.objects:
        t = time.perf_counter()
        done[name] = d = run_object(name, config, model, weights, out, ms, stop_after)
        line = ", ".join(f"{m['name']} {100 * np.mean(d['methods'][m['name']]['success']):.0f}%"
                         for m in ms if m["main"])  # fmt: skip
        progress(f"{name}: {time.perf_counter() - t:.0f} s, {d['simulated_grasps']} grasps "
                 f"simulated; P@5 {line}")  # fmt: skip
    return done
