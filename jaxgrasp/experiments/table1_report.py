"""Table I's summary and its files: markdown in the paper's layout beside its real-robot
numbers, CSV, the bar chart, and paired differences against "+ completion".

Precision@1: the share of trials whose first grasp succeeds; Precision@5: successes over
5 x trials. 95% intervals: Wilson per object; for the mean over objects a bootstrap that
resamples trials within each object; for a method against the same scorer on one
deterministic completion, a paired bootstrap over the same trials (`stats`).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
from collections import Counter
from pathlib import Path

import numpy as np

from jaxgrasp.atomic import atomic_path, write_json
from jaxgrasp.data.ycb import PAPER_OBJECTS
from jaxgrasp.errors import InputError
from jaxgrasp.experiments.stats import bootstrap_mean, paired_bootstrap, wilson
from jaxgrasp.experiments.table1 import PAPER_RANK5, Table1Config, methods

SCORER_LABEL = {"gpd": "GPD", "pointnet": "PointNetGPD"}
CAUSE_ORDER = ("unreachable", "collision_on_approach", "empty_close", "dropped", "no_grasp",
               "invalid")  # fmt: skip


def _per_trial(done: dict[str, dict], name: str) -> dict[str, np.ndarray]:
    """{object: (B, rank) bool} successes of method `name`."""
    return {o: np.asarray(d["methods"][name]["success"], bool) for o, d in done.items()}


def summarise(done: dict[str, dict], ms: list[dict]) -> dict:
    """Per method: per object P@1 / P@5 (counts, Wilson), the mean with bootstrap, causes;
    done: {object: its outcomes (`table1.run_object`)}."""
    out = {}
    for m in ms:
        objs, p1s, p5s, causes = {}, [], [], Counter()
        for name, s in _per_trial(done, m["name"]).items():
            B, rank = s.shape
            k1, k5 = int(s[:, 0].sum()), int(s.sum())
            objs[name] = {"p1": k1 / B, "p1_ci": wilson(k1, B), "p5": k5 / (rank * B),
                          "p5_ci": wilson(k5, rank * B)}  # fmt: skip
            p1s.append(s[:, 0].astype(float))
            p5s.append(s.mean(axis=1))
            causes.update(done[name]["methods"][m["name"]]["causes"])
        out[m["name"]] = {
            "p1": float(np.mean([v.mean() for v in p1s])), "p1_ci": bootstrap_mean(p1s),
            "p5": float(np.mean([v.mean() for v in p5s])), "p5_ci": bootstrap_mean(p5s, seed=1),
            "objects": objs, "causes": dict(sorted(causes.items())), **m,
        }  # fmt: skip
    return out


def paired_differences(done: dict[str, dict], ms: list[dict]) -> dict[str, dict]:
    """P@5 and P@1 of each main method minus its scorer's "+ completion", paired over the
    same trials: {method: {"p5": (diff, lo, hi), "p1": (...), "against": name}}."""
    out = {}
    for m in ms:
        base = f"{m['scorer']}+completion"
        if not m["main"] or m["name"] == base:
            continue
        a, b = _per_trial(done, m["name"]), _per_trial(done, base)
        names = list(a)
        out[m["name"]] = {
            "against": base,
            "p5": paired_bootstrap([a[n].mean(1) for n in names], [b[n].mean(1) for n in names]),
            "p1": paired_bootstrap([a[n][:, 0] for n in names], [b[n][:, 0] for n in names],
                                   seed=1),
        }  # fmt: skip
    return out


def label(m: dict) -> str:
    """The method's row label in the paper's words."""
    base = SCORER_LABEL[m["scorer"]]
    if m["rank"] == "score":
        return base if m["source"] == "partial" else f"{base} + completion"
    if m["rank"] == "point" and m["main"]:
        return f"{base} + ours (W_u={m['w_u']:g})"
    if m["rank"] == "robust":
        return f"{base} + robust (kappa=1)"
    return f"{base} + {m['rank']} std, W_u={m['w_u']:g}"


def _pct(v, ci) -> str:
    return f"{100 * v:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def markdown(summary: dict, names: list[str], trials: int, header: str,
             paired: dict | None = None) -> str:  # fmt: skip
    """Table I (P@5 per object, means with intervals, the paper's rank-5), the failure
    causes, the W_u sweep and, when given, the paired differences against completion."""
    main = [s for s in summary.values() if s["main"]]
    lines = [
        header,
        "",
        f"Precision@5 (%) per object, {trials} trials x 5 grasps each; mean with 95% "
        "bootstrap interval; P@1 the first grasp of each trial.",
        "",
        "| method | " + " | ".join(PAPER_OBJECTS.get(n, n) for n in names)
        + " | P@5 mean [95% CI] | P@1 mean [95% CI] | paper rank-5 (real robot) |",
        "|---|" + "---:|" * (len(names) + 3),
    ]  # fmt: skip
    for s in main:
        cells = [f"{100 * s['objects'][n]['p5']:.0f}" for n in names]
        paper = PAPER_RANK5.get(s["name"])
        lines.append(
            f"| {label(s)} | " + " | ".join(cells) + f" | {_pct(s['p5'], s['p5_ci'])}"
            + f" | {_pct(s['p1'], s['p1_ci'])} | {'' if paper is None else f'{paper}%'} |"
        )  # fmt: skip
    lines += ["", "Failure causes (grasps, all objects):", "",
              "| method | " + " | ".join(CAUSE_ORDER) + " |",
              "|---|" + "---:|" * len(CAUSE_ORDER)]  # fmt: skip
    for s in main:
        counts = " | ".join(str(s["causes"].get(c, 0)) for c in CAUSE_ORDER)
        lines.append(f"| {label(s)} | {counts} |")
    lines += ["", "W_u sweep (same 15 candidates of the MC mean cloud, re-ranked):", "",
              "| scorer | std | W_u | P@5 mean [95% CI] | P@1 mean |", "|---|---|---:|---:|---:|"]
    for s in summary.values():
        if s["rank"] in ("point", "surface") and not s["main"]:
            lines.append(f"| {SCORER_LABEL[s['scorer']]} | {s['rank']} | {s['w_u']:g} | "
                         f"{_pct(s['p5'], s['p5_ci'])} | {100 * s['p1']:.1f} |")  # fmt: skip
    if paired:
        lines += ["", "Against the same scorer on one deterministic completion, paired over the "
                  "same trials (percentage points, 95% paired bootstrap interval):", "",
                  "| method | P@5 difference [95% CI] | P@1 difference [95% CI] |",
                  "|---|---:|---:|"]  # fmt: skip
        for name, d in paired.items():
            row = [f"{100 * v[0]:+.1f} [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]"
                   for v in (d["p5"], d["p1"])]  # fmt: skip
            lines.append(f"| {label(summary[name])} | {row[0]} | {row[1]} |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, summary: dict, names: list[str], main: bool) -> None:
    """One row per method (main or sweep) and object, plus the mean: P@1, P@5, intervals."""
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
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def bar_chart(path: Path, summary: dict) -> None:
    """P@5 with its interval per main method beside the paper's real-robot rank-5."""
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
    names = [label(s).replace(" + ", "\n+ ").replace(" (", "\n(") for s in main]
    ax.set_xticks(x, names, fontsize=6.5)
    ax.set_ylabel("grasp success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)


def write_report(out: Path, done: dict[str, dict], ms: list[dict], trials: int,
                 header: str) -> tuple[dict, str]:  # fmt: skip
    """table1.md, table1.csv, sweep.csv and table1.png in `out` from the objects' outcomes;
    returns (summary, markdown)."""
    names = list(done)
    summary = summarise(done, ms)
    md = markdown(summary, names, trials, header, paired_differences(done, ms))
    with atomic_path(out / "table1.md") as tmp:
        tmp.write_text(md)
    write_csv(out / "table1.csv", summary, names, main=True)
    write_csv(out / "sweep.csv", summary, names, main=False)
    bar_chart(out / "table1.png", summary)
    return summary, md


def write_run(out: Path, done: dict[str, dict], config: Table1Config, completion: str,
              seconds: float) -> str:  # fmt: skip
    """The report of a finished run (`write_report`, with a header naming the run, the
    device and the date) and run.json (config, versions, times, summary); the markdown."""
    import jax
    import mujoco

    device = jax.devices()[0].device_kind
    header = (f"Table I in simulation: {len(done)} objects, {config.trials} trials each, seed "
              f"{config.seed}, impl {config.impl}, {device}, "
              f"{datetime.date.today().isoformat()}; {completion}.")  # fmt: skip
    summary, md = write_report(out, done, methods(config.scorers), config.trials, header)
    write_json(out / "run.json", {
        "config": dataclasses.asdict(config), "completion": completion, "device": device,
        "jax": jax.__version__, "mujoco": mujoco.__version__, "seconds_total": seconds,
        "seconds": {n: d["seconds"] for n, d in done.items()},
        "summary": {k: {kk: vv for kk, vv in v.items() if kk != "objects"}
                    for k, v in summary.items()}})  # fmt: skip
    return md


def rebuild(out: Path, config: Table1Config) -> str:
    """The report (`write_report`) of the objects of `config` whose outcomes `out` holds, from
    those files alone (no simulation, no model); run.json is left as the run wrote it."""
    import json

    from jaxgrasp.experiments.table1 import is_done, outcomes_file

    names = [n for n in config.objects if is_done(config, out, n)]
    if not names:
        raise InputError(f"{out}: no outcomes of this configuration ({config.tag}) to report")
    done = {n: json.loads(outcomes_file(out, n).read_text()) for n in names}
    devices = sorted({d for o in done.values() for d in o.get("perception_devices", [])})
    header = (f"Table I in simulation: {len(done)} objects, {config.trials} trials each, seed "
              f"{config.seed}, impl {config.impl}, perception on {', '.join(devices) or 'cpu'};"
              f" rebuilt from the stored outcomes on {datetime.date.today().isoformat()}.")
    return write_report(out, done, methods(config.scorers), config.trials, header)[1]
