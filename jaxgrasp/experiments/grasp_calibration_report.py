"""Which score predicts a grasp's success: AUCs, precisions after re-ranking, deciles.

From the per-grasp records of `grasp_calibration` (every candidate the planner accepted,
executed once), per scorer, for each ranking score (higher = expected to hold):

  S                  the scorer's own score
  -U <variant>       minus an uncertainty (estimator/reduction, `grasp_calibration.VARIANTS`)
  S' paper           S - W_u * U with the paper's W_u and the paper's U (point std, sum)
  robust             the robust score over the MC samples
  -E <truth>         minus the true completion error in the closing region
                     (`grasp_calibration.TRUTH`): no estimator can know it, so its AUC is the
                     most that an uncertainty of the completion could reach
  logistic <variant> a logistic model of success on (S, U), fitted on the other objects
                     (leave one object out), its predicted probability

  AUC        ROC AUC for success over all executed grasps of the objects (pooled), with a
             95% interval from resampling placements within each object; the mean of the
             objects' own AUCs (the pooled one mixes in how the objects differ: their base
             rates and score scales); and the mean AUC within a placement (placements whose
             grasps both hold and fail), which is what a re-ranking can use
  P@1, P@5   per placement, the first 1 / 5 executed candidates by the score (missing ones
             count as failures, as in Table I), mean over placements and objects; the
             difference from ranking by S with a paired bootstrap interval

Grasps whose simulation went unstable ("invalid") are left out and counted.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

from jaxgrasp.atomic import atomic_path
from jaxgrasp.experiments.grasp_calibration import (
    ESTIMATORS,
    NOT_EXECUTED,
    OUTCOMES,
    TRUTH,
    VARIANTS,
)
from jaxgrasp.experiments.stats import BOOTSTRAP_DRAWS, paired_bootstrap
from jaxgrasp.grasp.scorers import default_w_u

INVALID = OUTCOMES.index("invalid")
PAPER_VARIANT = "point/sum"  # the paper's U: the per-point std summed over the closing region
LOGISTIC_VARIANTS = ("point/sum", "surface/sum", "tta/sum", "point/pads", "surface/pads")


def auc(score: np.ndarray, success: np.ndarray) -> float:
    """ROC AUC of `score` for `success` (ties count half); NaN without both classes."""
    score, success = np.asarray(score, float), np.asarray(success, bool)
    n1, n0 = int(success.sum()), int((~success).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(score)  # average ranks of ties
    return float((ranks[success].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _standardise(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return (x - ref.mean(0)) / np.maximum(ref.std(0), 1e-12)


def logistic_fit(x: np.ndarray, y: np.ndarray, ridge: float = 1e-3, iters: int = 50):
    """Weights (d + 1,) of a logistic regression of y (0/1) on x (n, d) (intercept first),
    by Newton's method with a small ridge (so separable data stays finite)."""
    X = np.concatenate([np.ones((len(x), 1)), x], axis=1)
    w = np.zeros(X.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(X @ w)))
        grad = X.T @ (p - y) + ridge * w
        hess = (X * (p * (1 - p))[:, None]).T @ X + ridge * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return w


def _present(done: dict[str, dict], scorer: str, names) -> list[str]:
    return [k for k in names if all(f"{scorer}/{k}" in d for d in done.values())]


def grasp_table(done: dict[str, dict], scorer: str) -> dict[str, np.ndarray]:
    """The executed, valid grasps of one scorer over all objects, as flat arrays: object,
    trial, slot (rank by S), success, S, robust, every U variant ("u/<variant>") and the
    true errors ("e/<truth>") the records hold."""
    cols = {k: [] for k in ("object", "trial", "slot", "success", "score", "robust")}
    fields = _present(done, scorer, [*(f"u/{v}" for v in VARIANTS), *(f"e/{r}" for r in TRUTH)])
    cols |= {k: [] for k in fields}
    for name, d in done.items():
        outcome = d[f"{scorer}/outcome"]
        ok = d[f"{scorer}/feasible"] & (outcome != NOT_EXECUTED) & (outcome != INVALID)
        b, i = np.nonzero(ok)
        cols["object"].append(np.full(len(b), name))
        cols["trial"].append(b)
        cols["slot"].append(i)
        cols["success"].append(outcome[b, i] == 0)
        for k in ("score", "robust", *fields):
            cols[k].append(d[f"{scorer}/{k}"][b, i])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}


def ranking_scores(t: dict, scorer: str) -> dict[str, np.ndarray]:
    """{name: score per grasp} of every ranking compared (module docstring)."""
    out = {"S": t["score"]}
    out |= {f"-U {v}": -t[f"u/{v}"] for v in VARIANTS if f"u/{v}" in t}
    out["S' paper"] = t["score"] - default_w_u(scorer) * t[f"u/{PAPER_VARIANT}"]
    out["robust"] = t["robust"]
    out |= {f"-E {r}": -t[f"e/{r}"] for r in TRUTH if f"e/{r}" in t}
    for v in LOGISTIC_VARIANTS:
        if f"u/{v}" not in t:
            continue
        prob = np.full(len(t["score"]), np.nan)
        feats = np.stack([t["score"], t[f"u/{v}"]], axis=1)
        for name in np.unique(t["object"]):
            held = t["object"] == name
            if (~held).sum() < 10 or len(np.unique(t["success"][~held])) < 2:
                continue
            x_fit = _standardise(feats[~held], feats[~held])
            w = logistic_fit(x_fit, t["success"][~held].astype(float))
            x = _standardise(feats[held], feats[~held])
            prob[held] = 1.0 / (1.0 + np.exp(-(w[0] + x @ w[1:])))
        out[f"logistic {v}"] = prob
    return out


def _groups(t: dict) -> list[np.ndarray]:
    """Row indices of each (object, trial) placement."""
    keys = np.char.add(t["object"].astype(str), np.char.mod("#%d", t["trial"]))
    return [np.flatnonzero(keys == k) for k in np.unique(keys)]


def within_auc(score, success, groups) -> float:
    """Mean AUC within placements that have both outcomes."""
    vals = [auc(score[g], success[g]) for g in groups]
    vals = [v for v in vals if v == v]
    return float(np.mean(vals)) if vals else float("nan")


def precision_at(score, success, groups, k: int) -> np.ndarray:
    """Per placement: the share of successes among its first k grasps by score (missing
    ones count as failures)."""
    out = np.zeros(len(groups))
    for j, g in enumerate(groups):
        order = g[np.argsort(-np.nan_to_num(score[g], nan=-np.inf), kind="stable")][:k]
        out[j] = success[order].sum() / k
    return out


def _by_object(t: dict, groups, values: np.ndarray) -> list[np.ndarray]:
    names = np.array([t["object"][g[0]] for g in groups])
    return [values[names == n] for n in np.unique(names)]


def pooled_auc_interval(score, success, t, draws: int = BOOTSTRAP_DRAWS // 4, seed: int = 0):
    """95% interval of the pooled AUC, placements resampled within each object."""
    groups = _groups(t)
    names = np.array([t["object"][g[0]] for g in groups])
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(draws):
        rows = []
        for n in np.unique(names):
            own = np.flatnonzero(names == n)
            for j in rng.choice(own, len(own)):
                rows.append(groups[j])
        rows = np.concatenate(rows)
        vals.append(auc(score[rows], success[rows]))
    vals = np.array([v for v in vals if v == v])
    return float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def summarise(done: dict[str, dict], scorers) -> dict:
    """{scorer: {"grasps", "success_rate", "invalid", "rows": {score name: metrics},
    "per_object": {score name: {object: AUC}}}}."""
    out = {}
    for s in scorers:
        t = grasp_table(done, s)
        groups = _groups(t)
        succ = t["success"].astype(bool)
        base1 = precision_at(t["score"], succ, groups, 1)
        base5 = precision_at(t["score"], succ, groups, 5)
        rows, per_object = {}, {}
        for name, score in ranking_scores(t, s).items():
            ok = np.isfinite(score)
            if not ok.any():  # a logistic model with no other object to fit on
                continue
            sub = {k: v[ok] for k, v in t.items()}
            p1 = precision_at(score, succ, groups, 1)
            p5 = precision_at(score, succ, groups, 5)
            rows[name] = {
                "auc": auc(score[ok], succ[ok]),
                "auc_ci": pooled_auc_interval(score[ok], succ[ok], sub),
                "auc_within": within_auc(score, succ, groups),
                "p1": float(np.mean([v.mean() for v in _by_object(t, groups, p1)])),
                "p5": float(np.mean([v.mean() for v in _by_object(t, groups, p5)])),
                "p5_vs_S": paired_bootstrap(_by_object(t, groups, p5),
                                            _by_object(t, groups, base5)),
                "p1_vs_S": paired_bootstrap(_by_object(t, groups, p1),
                                            _by_object(t, groups, base1), seed=1),
            }  # fmt: skip
            per_object[name] = {n: auc(score[(t["object"] == n) & ok],
                                       succ[(t["object"] == n) & ok])
                                for n in done}  # fmt: skip
            vals = [v for v in per_object[name].values() if v == v]
            rows[name]["auc_objects"] = float(np.mean(vals)) if vals else float("nan")
        invalid = sum(int((d[f"{s}/outcome"] == INVALID).sum()) for d in done.values())
        out[s] = {"grasps": int(len(succ)), "success_rate": float(succ.mean()) if len(succ)
                  else float("nan"), "invalid": invalid, "placements": len(groups),
                  "rows": rows, "per_object": per_object, "table": t}  # fmt: skip
    return out


def _f(x, fmt="{:.3f}") -> str:
    return "-" if x != x else fmt.format(x)


def markdown(summary: dict, header: str) -> str:
    """The AUC / precision table per scorer, then the per-object AUCs of the main scores."""
    lines = [header, ""]
    for s, d in summary.items():
        lines += [f"### {s}: {d['grasps']} executed grasps over {d['placements']} placements, "
                  f"success {100 * d['success_rate']:.1f}%, {d['invalid']} unstable left out",
                  "", "| ranking by | AUC pooled [95% CI] | AUC mean of objects | AUC within a "
                  "placement | P@1 | P@5 | P@5 - P@5 by S [95% CI] | P@1 - P@1 by S [95% CI] |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for name, r in d["rows"].items():
            diff = lambda v: f"{100 * v[0]:+.1f} [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]"
            lines.append(f"| {name} | {_f(r['auc'])} [{_f(r['auc_ci'][0])}, "
                         f"{_f(r['auc_ci'][1])}] | {_f(r['auc_objects'])} | "
                         f"{_f(r['auc_within'])} | "
                         f"{100 * r['p1']:.1f} | {100 * r['p5']:.1f} | {diff(r['p5_vs_S'])} | "
                         f"{diff(r['p1_vs_S'])} |")  # fmt: skip
        names = list(next(iter(d["per_object"].values())))
        main = [m for m in ("S", f"-U {PAPER_VARIANT}", "-U surface/sum", "-U tta/sum",
                            "-U point/pads", "S' paper", "robust", "-E mean", "-E missed")
                if m in d["per_object"]]  # fmt: skip
        lines += ["", f"AUC per object ({s}):", "",
                  "| ranking by | " + " | ".join(names) + " |",
                  "|---|" + "---:|" * len(names)]  # fmt: skip
        for name in main:
            row = d["per_object"][name]
            lines.append(f"| {name} | " + " | ".join(_f(row[n], "{:.2f}") for n in names) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def view_table(done: dict[str, dict]) -> str:
    """Per object, over its views: the MC mean's CD-L1 and Spearman(std, error) of the
    predicted points for each estimator (records with the truth only)."""
    keys = ["cd_l1", *(f"spearman/{e}" for e in ESTIMATORS)]
    have = {n: d for n, d in done.items() if all(k in d for k in keys)}
    if not have:
        return ""
    lines = ["| object | views | CD-L1 (mm) | " + " | ".join(f"Spearman, {e}" for e in
             ESTIMATORS) + " |", "|---|---:|---:|" + "---:|" * len(ESTIMATORS)]  # fmt: skip
    cols = {k: [] for k in keys}
    for n, d in have.items():
        ok = np.isfinite(d["cd_l1"])
        vals = [np.nanmean(d[k][ok]) if ok.any() else np.nan for k in keys]
        for k, v in zip(keys, vals, strict=True):
            cols[k].append(v)
        lines.append(f"| {n} | {int(ok.sum())} | {_f(1e3 * vals[0], '{:.2f}')} | "
                     + " | ".join(_f(v) for v in vals[1:]) + " |")  # fmt: skip
    means = [np.nanmean(cols[k]) for k in keys]
    lines.append(f"| mean of objects | | {_f(1e3 * means[0], '{:.2f}')} | "
                 + " | ".join(_f(v) for v in means[1:]) + " |")  # fmt: skip
    return "\n".join(lines) + "\n"


def write_csv(path: Path, summary: dict) -> None:
    rows = [["scorer", "ranking", "auc", "auc_lo", "auc_hi", "auc_objects", "auc_within",
             "p1", "p5", "p5_minus_S", "p5_minus_S_lo", "p5_minus_S_hi"]]  # fmt: skip
    for s, d in summary.items():
        for name, r in d["rows"].items():
            rows.append([s, name, round(r["auc"], 4), *np.round(r["auc_ci"], 4),
                         round(r["auc_objects"], 4), round(r["auc_within"], 4),
                         round(r["p1"], 4), round(r["p5"], 4), *np.round(r["p5_vs_S"], 4)])
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def decile_figure(path: Path, summary: dict, variants=(PAPER_VARIANT, "surface/sum", "tta/sum"),
                  truth: str = "sum") -> None:  # fmt: skip
    """Success rate by decile of U, per scorer: one line per variant the records hold, one for
    the true error E (`truth`'s reduction) where they hold it, the overall rate dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(summary), figsize=(5 * len(summary), 3.6), squeeze=False)
    for ax, (s, d) in zip(axes[0], summary.items(), strict=True):
        t, succ = d["table"], d["table"]["success"].astype(bool)
        lines = [(f"u/{v}", f"U: {v}", "o-") for v in variants]
        lines.append((f"e/{truth}", f"E: the true error, {truth}", "s--"))
        for col, label, style in lines:
            if col not in t:
                continue
            u = t[col]
            edges = np.quantile(u, np.linspace(0, 1, 11))
            idx = np.clip(np.searchsorted(edges, u, side="right") - 1, 0, 9)
            rate = [succ[idx == k].mean() if (idx == k).any() else np.nan for k in range(10)]
            ax.plot(np.arange(1, 11), 100 * np.array(rate), style, label=label)
        ax.axhline(100 * succ.mean(), ls="--", c="k", lw=0.8, label="all grasps")
        ax.set(xlabel="decile of U or E (1 = most certain, least error)", ylabel="success (%)",
               title=f"{s}: {len(succ)} grasps")  # fmt: skip
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)


def _centred(x: np.ndarray, groups) -> np.ndarray:
    """x (n, d) less its mean within each placement: what a re-ranking inside a placement
    sees (placements that are easy or hard as a whole drop out)."""
    out = x.astype(float).copy()
    for g in groups:
        out[g] -= out[g].mean(0)
    return out


def _within_fit(t: dict, column: str, groups) -> tuple[float, float, np.ndarray]:
    """(b_S, b_X, sd): a logistic model of success on (S, X = t[column]), both centred within
    each placement and standardised; its coefficients per standard deviation, and the sds."""
    x = _centred(np.stack([t["score"], t[column]], axis=1), groups)
    sd = np.maximum(x.std(0), 1e-12)
    w = logistic_fit(x / sd, t["success"].astype(float))
    return float(w[1]), float(w[2]), sd


def _b_interval(t: dict, column: str, groups, draws: int = 200, seed: int = 0):
    """(b_X, lo, hi): `_within_fit`'s b_X and its 95% interval, placements resampled."""
    b = _within_fit(t, column, groups)[1]
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(draws):
        pick = [groups[j] for j in rng.integers(len(groups), size=len(groups))]
        rows = np.concatenate(pick)
        sub = {k: t[k][rows] for k in ("score", "success", column)}
        starts = np.cumsum([0] + [len(g) for g in pick])
        vals.append(_within_fit(sub, column, [np.arange(a, z) for a, z in
                                              zip(starts[:-1], starts[1:], strict=True)])[1])
    return b, float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def error_table(summary: dict) -> str:
    """Does each estimate track the true error, and does the true error predict failure?
    Per scorer: the Spearman correlation over executed grasps of U (each estimator, mean and
    sum over the closing region) with the true error E of the same reduction; and, for U and
    for E, the coefficient per sd of a within-placement logistic model of success on (S, X),
    with a 95% interval over resampled placements: below zero where X lowers the odds of a
    grasp that S rates the same."""
    from scipy.stats import spearmanr

    lines = ["| scorer | X | Spearman(X, E mean) | Spearman(X, E sum) | b_X per sd, given S "
             "(mean) [95% CI] | b_X per sd, given S (sum) [95% CI] |",
             "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for s, d in summary.items():
        t = d["table"]
        if "e/mean" not in t or not len(t["score"]):
            continue
        groups = _groups(t)
        rows = [(f"U {e}", f"u/{e}/mean", f"u/{e}/sum") for e in ESTIMATORS
                if f"u/{e}/mean" in t]  # fmt: skip
        rows.append(("E (the truth)", "e/mean", "e/sum"))
        for name, mean_col, sum_col in rows:
            rho_m = spearmanr(t[mean_col], t["e/mean"])[0]
            rho_s = spearmanr(t[sum_col], t["e/sum"])[0]
            b = [_b_interval(t, c, groups) for c in (mean_col, sum_col)]
            cell = lambda v: f"{v[0]:+.3f} [{v[1]:+.3f}, {v[2]:+.3f}]"
            lines.append(f"| {s} | {name} | {_f(rho_m)} | {_f(rho_s)} | {cell(b[0])} | "
                         f"{cell(b[1])} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def fit_w_u(done: dict[str, dict], scorer: str, variant: str = PAPER_VARIANT) -> dict:
    """The W_u that puts U on the scale of S for one scorer: a logistic model of success on
    (S, U), both centred within each placement and standardised, fitted on `done` (never the
    evaluation objects); S - W_u * U then orders grasps as the model's logit does:
    W_u = -(b_U / sd_U) / (b_S / sd_S); 0 when U does not lower the odds (b_U >= 0), None
    when S does not raise them but U lowers them (rank by -U alone). Returns {"w_u", "b_s",
    "b_u" (per standard deviation), "sd_s", "sd_u", "grasps", "placements", "objects"}."""
    t = grasp_table(done, scorer)
    groups = _groups(t)
    b_s, b_u, sd = _within_fit(t, f"u/{variant}", groups)
    w_u = 0.0 if b_u >= 0 else (-(b_u / sd[1]) / (b_s / sd[0]) if b_s > 0 else None)
    return {"w_u": w_u, "b_s": b_s, "b_u": b_u, "sd_s": float(sd[0]),
            "sd_u": float(sd[1]), "grasps": int(len(t["score"])), "placements": len(groups),
            "objects": sorted(done), "variant": variant, "scorer": scorer}  # fmt: skip
