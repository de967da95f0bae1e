"""The paper's Table I in simulation: six methods on the paper's ten objects, rank-5 grasps.

  python eval/table1.py --trials 10 --seed 0 --impl c --out runs/table1
  python eval/table1.py --trials 100 --seed 1 --impl jax --out runs/table1_100   # GPU machine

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

Each gives its 15 best candidates (`detect_grasps`, the table as support plane); a method
ranks them by its score and, as a real system asking a motion planner for each grasp in
turn, skips those the arm cannot take (`trials.feasible_grasps`: IK for the pre-grasp, grasp
and lift, and no contact at the pre-grasp), then executes the first five. A trial with fewer
than five feasible grasps counts the missing ones as failures ("no_grasp"). Grasps chosen by
several methods are simulated once.

Precision@1: the share of trials whose first grasp succeeds; Precision@5: successes over
5 x trials. 95% intervals: Wilson per object; for the mean over objects a bootstrap that
resamples trials within each object (2000 draws). Outputs in --out: perception_<obj>.npz and
outcomes_<obj>.json (a rerun with the same arguments reuses them: resumable; each object
runs in a child process unless --same-process; while an object's perception runs, its
finished trials are kept in perception_<obj>.part.npz, so an interrupted object resumes at
the trial it stopped in; a child perceives at most --trials-per-process trials, then a fresh
one continues from that file, since compiled shapes pile up in one process), table1.md (the
paper's layout, beside its real-robot numbers), table1.csv, sweep.csv, table1.png, run.json
(arguments, seeds, versions, times).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import subprocess
import sys
import time
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np

# The paper's objects (real robot) and their YCB stand-ins (the YCB README's table).
PAPER_OBJECTS = {
    "Pringles": "001_chips_can",
    "Drill box*": "003_cracker_box",
    "Mustard": "006_mustard_bottle",
    "Mug": "025_mug",
    "Cleanser": "021_bleach_cleanser",
    "Clamps": "052_extra_large_clamp",
    "Drill": "035_power_drill",
    "Jell-o": "009_gelatin_box",
    "Baseball": "055_baseball",
    "Pitcher": "019_pitcher_base",
}
# The paper's real-robot rank-5 success rates (%), Table I, mean over its objects.
PAPER_RANK5 = {
    "gpd": 35, "gpd+completion": 51, "gpd+ours": 58,
    "pointnet": 18, "pointnet+completion": 32, "pointnet+ours": 49,
}  # fmt: skip
SCORER_LABEL = {"gpd": "GPD", "pointnet": "PointNetGPD"}
SWEEP = {"gpd": (0.0, 1e3, 1e4, 1e5, 1e6), "pointnet": (0.0, 0.01, 0.1, 1.0)}
SOURCES = ("partial", "completion", "mc")
NUM_CANDIDATES = 15
RANK = 5
NUM_MC = 60
DEVICE_FIELD = "device"  # per trial: the JAX device that ran its perception


# ----------------------------------------------------------------------------- perception


def _candidates(res, num: int, robust: bool) -> dict:
    """The GraspResult's candidates as fixed-size arrays (padding: valid False)."""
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


def perceive_trial(cloud, T_cam, model, scorers, seed: int, weights: dict) -> dict:
    """Every source x scorer's 15 candidates for one view: {f"{scorer}/{source}/{field}"}."""
    import jax

    from jaxgrasp.errors import InputError
    from jaxgrasp.grasp.pipeline import detect_grasps
    from jaxgrasp.grasp.rescore import crop_masks
    from jaxgrasp.models import complete
    from jaxgrasp.models.inference import surface_std
    from jaxgrasp.sim.perception import MIN_VIEW_POINTS, TABLE_PLANE

    out = {}
    if len(cloud) < MIN_VIEW_POINTS:
        return out
    key = jax.random.key(seed)
    det = complete(model, cloud, key, num_samples=1, dropout=False)
    mc = complete(model, cloud, key, num_samples=NUM_MC, dropout=True, return_samples=True)
    mc_pts, mc_std = np.asarray(mc.points), np.asarray(mc.std)
    surf = np.asarray(surface_std(mc.points, mc.samples))
    clouds = {
        "partial": (cloud, None, T_cam[:3, 3], None),
        "completion": (np.asarray(det.points), None, None, None),
        "mc": (mc_pts, mc_std, None, mc.samples),
    }
    for scorer in scorers:
        for source, (pts, std, cam, samples) in clouds.items():
            try:
                res = detect_grasps(pts, std, scorer=scorer, num=NUM_CANDIDATES, w_u=0.0,
                                    seed=seed, camera_position=cam, samples=samples,
                                    scorer_weights=weights.get(scorer),
                                    support_plane=TABLE_PLANE)  # fmt: skip
            except InputError as e:  # a cloud the detector refuses: no grasp for this source
                print(f"  {scorer}/{source}: {e}", file=sys.stderr)
                continue
            c = _candidates(res, NUM_CANDIDATES, samples is not None)
            if source == "mc":
                masks = np.asarray(crop_masks(c["contact_points"], pts))
                c["std_sum_surface"] = np.where(c["valid"], masks @ surf, 0.0)
            for field, v in c.items():
                out[f"{scorer}/{source}/{field}"] = v
    return out


class PerceptionPaused(Exception):
    """perceive_object stopped after `stop_after` new trials, all of them saved to `part`."""


# A child's exit status when it stopped its object's perception to be started afresh.
EXIT_RESUME = 75


def perceive_object(
    name, trials, seed, scorers, model, weights, impl, part: Path | None = None, tag: str = "",
    stop_after: int | None = None,
):
    """Scenes (placed, settled), views and candidates of one object's trials.

    With `part`, the settled scenes and every finished trial's candidates are saved there
    (atomically, after each trial, under `tag`), and a rerun with the same tag continues
    from the first unfinished trial: a run cut short (a time limit, a machine taken back)
    loses at most one trial's perception. Each trial draws only from its own generator
    (`trials.trial_rng(seed, i)`), so the resumed result is the uninterrupted one.
    With `part` and `stop_after`, at most that many trials are perceived in this call;
    if some are left, PerceptionPaused is raised once they are saved, so that a fresh
    process can continue: the compiled variants of the grasp stage (cloud, candidate and
    volume sizes) pile up in one process, and after a few dozen views XLA runs out of
    memory compiling the next one.
    """
    import jax

    from jaxgrasp.sim.perception import partial_view
    from jaxgrasp.sim.scene import scene_for
    from jaxgrasp.sim.trials import object_pose, random_placement, settle, trial_rng

    scene = scene_for(name)
    rngs = [trial_rng(seed, i) for i in range(trials)]
    placed = np.stack([random_placement(scene, r) for r in rngs])
    saved = _load_part(part, tag)
    if saved is None:
        obj7, settle_bad = settle(scene, placed, impl)
        per_trial, n_points = [], []
    else:
        obj7, settle_bad, per_trial, n_points = saved
    poses = object_pose(obj7)
    first = len(per_trial)
    for i in range(first, trials):
        if part is not None and stop_after is not None and i - first >= stop_after:
            _save_part(part, tag, obj7, settle_bad, per_trial, n_points)
            raise PerceptionPaused(f"{name}: {i} of {trials} trials perceived")
        cloud, T_cam = partial_view(scene, poses[i], rngs[i])
        n_points.append(len(cloud))
        per_trial.append(perceive_trial(cloud, T_cam, model, scorers,
                                        int(rngs[i].integers(2**31)), weights))  # fmt: skip
        # Perception's floating point differs slightly between devices: say where it ran.
        per_trial[-1][DEVICE_FIELD] = np.array(jax.devices()[0].device_kind)
        if part is not None and i + 1 < trials:
            _save_part(part, tag, obj7, settle_bad, per_trial, n_points)
    data = {"obj7": obj7, "settle_invalid": settle_bad, "n_points": np.array(n_points),
            "devices": np.array(sorted({str(t.get(DEVICE_FIELD, "unrecorded"))
                                        for t in per_trial}))}  # fmt: skip
    for scorer in scorers:
        for source in SOURCES:
            for field, shape, fill in (
                ("poses", (NUM_CANDIDATES, 4, 4), 0.0), ("widths", (NUM_CANDIDATES,), 0.0),
                ("score", (NUM_CANDIDATES,), -np.inf), ("std_sum", (NUM_CANDIDATES,), 0.0),
                ("valid", (NUM_CANDIDATES,), False), ("robust", (NUM_CANDIDATES,), -np.inf),
                ("std_sum_surface", (NUM_CANDIDATES,), 0.0),
            ):  # fmt: skip
                k = f"{scorer}/{source}/{field}"
                rows = [t.get(k, np.full(shape, fill)) for t in per_trial]
                data[k] = np.stack(rows)
    return scene, data


def _save_part(part: Path, tag: str, obj7, settle_bad, per_trial: list[dict], n_points) -> None:
    """The finished trials of an object so far (trial i's fields under "i:<field>")."""
    arrays = {f"{i}:{k}": v for i, t in enumerate(per_trial) for k, v in t.items()}
    _atomic_npz(part, tag=np.array(tag), obj7=obj7, settle_invalid=settle_bad,
                n_points=np.array(n_points, np.int64), done=np.array(len(per_trial)),
                **arrays)  # fmt: skip


def _load_part(part: Path | None, tag: str):
    """(obj7, settle_invalid, per_trial, n_points) saved by `_save_part` under `tag`, or None
    (no file, another run's tag, or a file that cannot be read: perception starts over)."""
    if part is None or not part.is_file():
        return None
    try:
        with np.load(part, allow_pickle=False) as z:
            if str(z["tag"]) != tag:
                return None
            done = int(z["done"])
            per_trial = [{} for _ in range(done)]
            for key in z.files:
                i, sep, field = key.partition(":")
                if sep and i.isdigit() and int(i) < done:
                    per_trial[int(i)][field] = z[key]
            return z["obj7"], z["settle_invalid"], per_trial, [int(n) for n in z["n_points"]]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        print(f"  {part.name}: unreadable ({e}); perception starts over", file=sys.stderr)
        return None


# ----------------------------------------------------------------------------- methods


def methods(scorers) -> list[dict]:
    """Every ranked method: name, scorer, source, how it ranks, and whether Table I shows it."""
    from jaxgrasp.grasp.rescore import default_w_u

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
    """(B, 15) the method's score of each candidate (-inf for padding)."""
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


def select(data: dict, feasible: dict, m: dict) -> np.ndarray:
    """(B, RANK) candidate indices the method executes (-1: none left)."""
    s = ranking_score(data, m)
    ok = feasible[f"{m['scorer']}/{m['source']}"] & np.isfinite(s)
    order = np.argsort(-np.where(ok, s, -np.inf), axis=1, kind="stable")
    picked = np.full((len(s), RANK), -1)
    for b in range(len(s)):
        good = [int(i) for i in order[b] if ok[b, i]][:RANK]
        picked[b, : len(good)] = good
    return picked


# ----------------------------------------------------------------------------- statistics


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def bootstrap_mean(per_object: list[np.ndarray], draws: int = 2000, seed: int = 0):
    """95% interval of the mean over objects of per-trial values, trials resampled within
    each object."""
    rng = np.random.default_rng(seed)
    means = np.zeros(draws)
    for d in range(draws):
        means[d] = np.mean([v[rng.integers(0, len(v), len(v))].mean() for v in per_object])
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


# ----------------------------------------------------------------------------- the run


def run_object(name, args, model, weights, out_dir: Path, ms: list[dict]) -> dict:
    from jaxgrasp.sim.trials import execute_grasps, feasible_grasps

    tag = _tag(args)
    pfile, ofile = out_dir / f"perception_{name}.npz", out_dir / f"outcomes_{name}.json"
    times = {}
    t = time.perf_counter()
    data = None
    if pfile.is_file():
        z = np.load(pfile, allow_pickle=False)
        if str(z["tag"]) == tag:
            data = {k: z[k] for k in z.files if k != "tag"}
    if data is None:
        part = out_dir / f"perception_{name}.part.npz"
        stop_after = args.trials_per_process if args.cache_only else None
        scene, data = perceive_object(name, args.trials, args.seed, args.scorers, model,
                                      weights, args.impl, part=part, tag=tag,
                                      stop_after=stop_after or None)  # fmt: skip
        _atomic_npz(pfile, tag=np.array(tag), **data)
        part.unlink(missing_ok=True)
    else:
        from jaxgrasp.sim.scene import scene_for

        scene = scene_for(name)
    times["perception"] = time.perf_counter() - t
    if _cached(args, name):
        return json.loads(ofile.read_text())
    B = args.trials
    t = time.perf_counter()
    feasible = {}
    for s in args.scorers:
        for src in SOURCES:
            p = f"{s}/{src}/"
            poses = data[p + "poses"].reshape(-1, 4, 4)
            ok, _ = feasible_grasps(scene, np.repeat(data["obj7"], NUM_CANDIDATES, axis=0), poses)
            feasible[f"{s}/{src}"] = ok.reshape(B, NUM_CANDIDATES) & data[p + "valid"]
    times["feasibility"] = time.perf_counter() - t
    picks = {m["name"]: select(data, feasible, m) for m in ms}
    keys = sorted({(b, m["scorer"], m["source"], int(i)) for m in ms for b, row in
                   enumerate(picks[m["name"]]) for i in row if i >= 0})  # fmt: skip
    t = time.perf_counter()
    results = {}
    if keys:
        rows = np.array([k[0] for k in keys])
        grasps = np.stack([data[f"{s}/{src}/poses"][b, i] for b, s, src, i in keys])
        ex = execute_grasps(scene, data["obj7"][rows], grasps[:, None], None, args.impl,
                            settle_invalid=data["settle_invalid"][rows])  # fmt: skip
        for j, k in enumerate(keys):
            results[k] = (bool(ex.outcomes.success[j]), ex.outcomes.cause[j])
    times["execution"] = time.perf_counter() - t
    per_method = {}
    for m in ms:
        succ = np.zeros((B, RANK), bool)
        causes = Counter()
        for b in range(B):
            for r, i in enumerate(picks[m["name"]][b]):
                if i < 0:
                    causes["no_grasp"] += 1
                    continue
                ok, cause = results[(b, m["scorer"], m["source"], int(i))]
                succ[b, r] = ok
                if not ok:
                    causes[cause] += 1
        per_method[m["name"]] = {"success": succ.astype(int).tolist(), "causes": dict(causes)}
    done = {
        "tag": tag, "impl": args.impl, "object": name, "trials": B, "seed": args.seed,
        "perception_devices": data.get("devices", np.array([])).tolist(),
        "trial_seeds": [[args.seed, b] for b in range(B)], "n_points": data["n_points"].tolist(),
        "settle_invalid": int(np.sum(data["settle_invalid"])), "simulated_grasps": len(keys),
        "feasible_share": {k: float(v[data[k + "/valid"]].mean()) if data[k + "/valid"].any()
                           else 0.0 for k, v in feasible.items()},
        "methods": per_method, "seconds": times,
    }  # fmt: skip
    _atomic_text(ofile, json.dumps(done, indent=1))
    return done


def _without_objects(argv: list[str]) -> list[str]:
    """argv less its --objects option and values."""
    if "--objects" not in argv:
        return list(argv)
    i = j = argv.index("--objects")
    j += 1
    while j < len(argv) and not argv[j].startswith("--"):
        j += 1
    return argv[:i] + argv[j:]


def _tag(args) -> str:
    return f"v2 trials={args.trials} seed={args.seed} scorers={','.join(args.scorers)}"


def _cached(args, name: str) -> bool:
    f = args.out / f"outcomes_{name}.json"
    if not f.is_file():
        return False
    done = json.loads(f.read_text())
    return done.get("tag") == _tag(args) and done.get("impl") == args.impl


def _atomic_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- reporting


def summarise(done: dict[str, dict], ms: list[dict]) -> dict:
    """Per method: per object P@1 / P@5 (counts, Wilson), the mean with bootstrap, causes."""
    out = {}
    for m in ms:
        objs, p1s, p5s, causes = {}, [], [], Counter()
        for name, d in done.items():
            s = np.asarray(d["methods"][m["name"]]["success"], bool)
            B = len(s)
            k1, k5 = int(s[:, 0].sum()), int(s.sum())
            objs[name] = {"p1": k1 / B, "p1_ci": wilson(k1, B), "p5": k5 / (RANK * B),
                          "p5_ci": wilson(k5, RANK * B)}  # fmt: skip
            p1s.append(s[:, 0].astype(float))
            p5s.append(s.mean(axis=1))
            causes.update(d["methods"][m["name"]]["causes"])
        out[m["name"]] = {
            "p1": float(np.mean([v.mean() for v in p1s])), "p1_ci": bootstrap_mean(p1s),
            "p5": float(np.mean([v.mean() for v in p5s])), "p5_ci": bootstrap_mean(p5s, seed=1),
            "objects": objs, "causes": dict(sorted(causes.items())), **m,
        }  # fmt: skip
    return out


def _label(m: dict) -> str:
    base = SCORER_LABEL[m["scorer"]]
    return {"partial": base, "completion": f"{base} + completion"}.get(
        m["source"] if m["rank"] == "score" else "",
        f"{base} + ours (W_u={m['w_u']:g})"
        if m["rank"] == "point" and m["main"]
        else f"{base} + robust (kappa=1)"
        if m["rank"] == "robust"
        else f"{base} + {m['rank']} std, W_u={m['w_u']:g}",
    )


def markdown(summary: dict, names: list[str], trials: int, header: str) -> str:
    main = [s for s in summary.values() if s["main"]]
    short = {v: k for k, v in PAPER_OBJECTS.items()}
    lines = [
        header,
        "",
        f"Precision@5 (%) per object, {trials} trials x 5 grasps each; mean with 95% "
        "bootstrap interval; P@1 the first grasp of each trial.",
        "",
        "| method | " + " | ".join(short.get(n, n) for n in names)
        + " | P@5 mean [95% CI] | P@1 mean [95% CI] | paper rank-5 (real robot) |",
        "|---|" + "---:|" * (len(names) + 3),
    ]  # fmt: skip
    pct = lambda v, ci: f"{100 * v:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    for s in main:
        cells = [f"{100 * s['objects'][n]['p5']:.0f}" for n in names]
        paper = PAPER_RANK5.get(s["name"])
        lines.append(
            f"| {_label(s)} | " + " | ".join(cells) + f" | {pct(s['p5'], s['p5_ci'])}"
            + f" | {pct(s['p1'], s['p1_ci'])} | {'' if paper is None else f'{paper}%'} |"
        )  # fmt: skip
    lines += [
        "",
        "Failure causes (grasps, all objects):",
        "",
        "| method | " + " | ".join(CAUSE_ORDER) + " |",
        "|---|" + "---:|" * len(CAUSE_ORDER),
    ]
    for s in main:
        counts = " | ".join(str(s["causes"].get(c, 0)) for c in CAUSE_ORDER)
        lines.append(f"| {_label(s)} | {counts} |")
    lines += [
        "",
        "W_u sweep (same 15 candidates of the MC mean cloud, re-ranked):",
        "",
        "| scorer | std | W_u | P@5 mean [95% CI] | P@1 mean |",
        "|---|---|---:|---:|---:|",
    ]
    for s in summary.values():
        if s["main"] and s["rank"] != "point":
            continue
        if s["rank"] in ("point", "surface") and not s["main"]:
            lines.append(f"| {SCORER_LABEL[s['scorer']]} | {s['rank']} | {s['w_u']:g} | "
                         f"{100 * s['p5']:.1f} [{100 * s['p5_ci'][0]:.1f}, "
                         f"{100 * s['p5_ci'][1]:.1f}] | {100 * s['p1']:.1f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


CAUSE_ORDER = ("unreachable", "collision_on_approach", "empty_close", "dropped", "no_grasp",
               "invalid")  # fmt: skip


def write_csv(path: Path, summary: dict, names: list[str], main: bool) -> None:
    rows = [["method", "scorer", "source", "rank", "w_u", "object", "p1", "p1_lo", "p1_hi",
             "p5", "p5_lo", "p5_hi"]]  # fmt: skip
    for s in summary.values():
        if s["main"] != main:
            continue
        for n in [*names, "mean"]:
            o = s["objects"][n] if n != "mean" else s
            rows.append([s["name"], s["scorer"], s["source"], s["rank"], s["w_u"], n,
                         round(o["p1"], 4), *np.round(o["p1_ci"], 4), round(o["p5"], 4),
                         *np.round(o["p5_ci"], 4)])  # fmt: skip
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    os.replace(tmp, path)


def bar_chart(path: Path, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = [s for s in summary.values() if s["main"]]
    fig, ax = plt.subplots(figsize=(9, 4.0))
    x = np.arange(len(main))
    p5 = np.array([s["p5"] for s in main]) * 100
    err = np.array([[s["p5"] - s["p5_ci"][0], s["p5_ci"][1] - s["p5"]] for s in main]).T * 100
    ax.bar(x - 0.2, p5, 0.4, yerr=err, capsize=3, label="simulation (P@5, 95% CI)",
           color="tab:blue")  # fmt: skip
    paper = [PAPER_RANK5.get(s["name"], np.nan) for s in main]
    ax.bar(x + 0.2, paper, 0.4, label="paper, real robot (rank-5)", color="tab:gray")
    names = [_label(s).replace(" + ", "\n+ ").replace(" (", "\n(") for s in main]
    ax.set_xticks(x, names, fontsize=6.5)
    ax.set_ylabel("grasp success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    os.replace(tmp, path)


def run_children(args, argv: list[str], run=subprocess.run) -> int:
    """Each object not yet cached in args.out by a child process of its own (`run`: how a
    child is started), started again while it stops to continue afresh (EXIT_RESUME);
    0, or the first failing child's status."""
    for name in args.objects:
        while not _cached(args, name):
            rc = run([sys.executable, __file__, *argv, "--objects", name, "--cache-only"])
            rc = rc.returncode
            if rc not in (0, EXIT_RESUME):
                return rc
            if rc == 0 and not _cached(args, name):
                print(f"{name}: its child process wrote no outcomes", file=sys.stderr)
                return 1
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--impl", default="c", choices=["c", "jax", "warp"])
    p.add_argument("--objects", nargs="+", default=list(PAPER_OBJECTS.values()))
    p.add_argument("--scorers", nargs="+", default=["gpd", "pointnet"],
                   choices=["gpd", "pointnet", "antipodal"])  # fmt: skip
    p.add_argument("--checkpoint", default=None, help="completion checkpoint (default: shipped)")
    p.add_argument("--out", type=Path, default=Path("runs/table1"))
    p.add_argument("--same-process", action="store_true",
                   help="run every object in this process (default: each in a child process: "
                   "a long run's compiled shapes otherwise pile up in memory)")  # fmt: skip
    p.add_argument("--trials-per-process", type=int, default=20, metavar="K",
                   help="a child perceives at most K trials, then a fresh child continues "
                   "from the saved ones (0: no limit)")  # fmt: skip
    p.add_argument("--cache-only", action="store_true", help=argparse.SUPPRESS)  # a child's run
    args = p.parse_args()
    from jaxgrasp.compile_cache import enable_compile_cache

    enable_compile_cache()  # each object's child and each resumed run load what one compiled
    t0 = time.perf_counter()
    if len(args.objects) > 1 and not args.same_process:
        # One child per object still to do (its results are cached in --out), then the
        # summary from the cache here; the children write no summary of their own.
        rc = run_children(args, _without_objects(sys.argv[1:]))
        if rc:
            return rc

    from jaxgrasp.grasp.pipeline import load_scorer
    from jaxgrasp.sim.perception import load_completion

    args.out.mkdir(parents=True, exist_ok=True)
    model, msg = load_completion(args.checkpoint)
    if model is None:
        print(msg, file=sys.stderr)
        return 2
    weights = {s: load_scorer(s) for s in args.scorers}
    ms = methods(args.scorers)
    done = {}
    for name in args.objects:
        t = time.perf_counter()
        try:
            done[name] = run_object(name, args, model, weights, args.out, ms)
        except PerceptionPaused as e:
            print(f"{e}; continuing in a fresh process", flush=True)
            return EXIT_RESUME
        d = done[name]
        line = ", ".join(f"{m['name']} {100 * np.mean(d['methods'][m['name']]['success']):.0f}%"
                         for m in ms if m["main"])  # fmt: skip
        print(f"{name}: {time.perf_counter() - t:.0f} s, {d['simulated_grasps']} grasps "
              f"simulated; P@5 {line}", flush=True)  # fmt: skip
    total = time.perf_counter() - t0
    if args.cache_only:
        return 0
    summary = summarise(done, ms)
    import jax
    import mujoco

    header = (f"Table I in simulation: {len(args.objects)} objects, {args.trials} trials each, "
              f"seed {args.seed}, impl {args.impl}, {jax.devices()[0].device_kind}, "
              f"{datetime.date.today().isoformat()}; {msg}.")  # fmt: skip
    md = markdown(summary, args.objects, args.trials, header)
    _atomic_text(args.out / "table1.md", md)
    write_csv(args.out / "table1.csv", summary, args.objects, main=True)
    write_csv(args.out / "sweep.csv", summary, args.objects, main=False)
    bar_chart(args.out / "table1.png", summary)
    run = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
           "completion": msg, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "mujoco": mujoco.__version__, "seconds_total": total,
           "seconds": {n: d["seconds"] for n, d in done.items()},
           "summary": {k: {kk: vv for kk, vv in v.items() if kk != "objects"}
                       for k, v in summary.items()}}  # fmt: skip
    _atomic_text(args.out / "run.json", json.dumps(run, indent=1))
    print(md)
    print(f"total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
