"""Held-out evaluation and reporting of the learned grasp scorers.

`evaluate_pointnet` / `evaluate_gpd`: accuracy and confusion against the labels (all
candidates, each cloud kind, those passing GPD's antipodal filter), score quantiles, and the
W_u check (`w_u_check`: the uncertainty penalty against the score gaps between neighbouring
ranks). `save_scorer` writes the weights, metrics.json and model_card.md (`model_card`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from jaxgrasp.grasp.gpd_net import GPDLeNet
from jaxgrasp.grasp.pointnet import MIN_REGION_POINTS, PointNetGPD
from jaxgrasp.scorer_training.grasp_set import data_summary
from jaxgrasp.scorer_training.train import gpd_dense_scores, pointnet_probs

# ---------------------------------------------------------------------------------- evaluation


def confusion(pred, labels, num_classes: int) -> np.ndarray:
    """(num_classes, num_classes) counts, rows = label, columns = prediction."""
    m = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(m, (np.asarray(labels, int), np.asarray(pred, int)), 1)
    return m


def quantiles(x, qs=(0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    return {f"q{round(q * 100):02d}": float(np.quantile(x, q)) for q in qs} if len(x) else {}


def w_u_check(scores, groups, n_box, w_u: float, top: int = 15, std=(0.001, 0.005)) -> dict:
    """Does W_u * sum(std) compare with the score gaps between neighbouring ranks?

    Per cloud (group): its `top` best scores, the gaps between consecutive ranks; the median
    gap over all clouds, against the penalty W_u * n * std for n = the median number of
    points in the contact-point box of those grasps and std in the paper's 1-5 mm range.
    """
    gaps, counts = [], []
    for g in np.unique(groups):
        sel = np.flatnonzero(groups == g)
        order = sel[np.argsort(-scores[sel], kind="stable")][:top]
        if len(order) >= 2:
            gaps.append(-np.diff(scores[order]))
        counts.append(n_box[order])
    gaps, counts = np.concatenate(gaps), np.concatenate(counts)
    n = float(np.median(counts))
    penalty = [w_u * n * s for s in std]
    median_gap = float(np.median(gaps))
    equal = [median_gap / (n * sd) if n > 0 else float("inf") for sd in std]
    return dict(
        median_gap=median_gap,
        mean_gap=float(np.mean(gaps)),
        median_points=n,
        w_u=w_u,
        w_u_equal_gap=equal,
        std_m=list(std),
        penalty=penalty,
        penalty_over_gap=[p / median_gap if median_gap > 0 else float("inf") for p in penalty],
    )


def _accuracy(pred, labels, num_classes: int) -> dict:
    m = confusion(pred, labels, num_classes)
    recall = [float(m[c, c] / m[c].sum()) for c in range(num_classes) if m[c].sum()]
    total = max(int(m.sum()), 1)
    return dict(
        n=int(m.sum()),
        accuracy=float(np.trace(m) / total),
        balanced_accuracy=float(np.mean(recall)) if recall else 0.0,
        confusion=m.tolist(),
    )


def _report(scores, pred, labels, data, num_classes: int, w_u: float) -> dict:
    """Held-out accuracy (all candidates, each cloud kind, GPD's antipodal filter passed),
    score quantiles and the W_u check on the complete clouds."""
    out = dict(all=_accuracy(pred, labels, num_classes), score_quantiles=quantiles(scores))
    for kind in ("partial", "complete"):
        sel = data["cloud"] == kind
        if sel.any():
            out[kind] = _accuracy(pred[sel], labels[sel], num_classes)
            out[kind]["score_quantiles"] = quantiles(scores[sel])
    filt = data["antipodal_cloud"]
    if filt.any():
        out["antipodal_filtered"] = _accuracy(pred[filt], labels[filt], num_classes)
    done = data["cloud"] == "complete"
    if done.any():
        out["w_u_check"] = w_u_check(scores[done], data["group"][done], data["n_box"][done], w_u)
    return out


def evaluate_pointnet(model: PointNetGPD, data: dict, w_u: float = 0.1) -> dict:
    """Held-out metrics of PointNetGPD against its labels. Grasps with fewer than 50 points in
    the closing region score 0 (as upstream's inference) and are left out of the accuracy."""
    ok = data["n_region"] >= MIN_REGION_POINTS
    probs = np.zeros((len(ok), 3), np.float32)
    probs[ok] = pointnet_probs(model, data["crops"][ok])
    sub = {k: v[ok] for k, v in data.items() if len(v) == len(ok)}
    out = _report(probs[ok, 2], probs[ok].argmax(1), data["pointnet_class"][ok], sub, 3, w_u)
    out["dropped_few_points"] = int((~ok).sum())
    return out


def evaluate_gpd(model: GPDLeNet, data: dict, w_u: float = 1e5) -> dict:
    """Held-out metrics of GPD's classifier (score > 0 = positive) against GPD's labels."""
    scores = gpd_dense_scores(model, data["features"])
    return _report(scores, (scores > 0).astype(int), data["gpd"].astype(int), data, 2, w_u)


def save_scorer(
    scorer: str,
    model,
    out_dir,
    metrics: dict,
    losses,
    train_cfg,
    info,
    timer,
    train_metrics: dict | None = None,
):
    """Weights (`pointnet.save_weights` / `gpd_net.save_dense_weights`), metrics.json and
    model_card.md in out_dir."""
    from jaxgrasp.atomic import atomic_path, write_json
    from jaxgrasp.grasp import gpd_net, pointnet

    out = Path(out_dir)
    if scorer == "pointnet":
        weights = pointnet.save_weights(model, out / "weights.npz")
    else:
        weights = gpd_net.save_dense_weights(model, out / "dense.npz")
    record = dict(
        scorer=scorer,
        weights=weights.name,
        train_config=dataclasses.asdict(train_cfg),
        data_config=dataclasses.asdict(info["data"]),
        test_views=info["test_views"],
        train_data=data_summary(info["train"]),
        test_data=data_summary(info["test"]),
        loss_first_50=float(np.mean(losses[:50])),
        loss_last_50=float(np.mean(losses[-50:])),
        held_out=metrics,
        train_fit=None if train_metrics is None else train_metrics["all"],
        seconds=timer.seconds,
    )
    write_json(out / "metrics.json", record)
    with atomic_path(out / "model_card.md") as tmp:
        tmp.write_text(model_card(record))


_CARD_TEXT = {
    "pointnet": dict(
        title="PointNetGPD grasp scorer (`pointnet`), trained here",
        load="`jaxgrasp.grasp.pointnet.load_weights(path)` (torch state_dict names and layouts)",
        rule="PointNetGPD's (Liang et al. 2019; generate-dataset-canny.py, main_1v_mc.py): the "
        "two contacts where the closing fingers meet the full mesh on the grasp axis; level = "
        "the smallest mu of {2.0, 1.6, 1.2, 0.8, 0.5, 0.45, 0.4} at which they are force "
        "closure (Nguyen's test), s = level + 0.01 x Ferrari-Canny L1 (forces only, 8 cone "
        "edges) at that mu; class 0 (bad) s >= 1.2, class 2 (good) s <= 0.5, else class 1. "
        "Not force closure at 2.0, contacts missing, or a finger inside the object: class 0 "
        "(upstream stores no such grasps). Score = P(class 2).",
        classes=("bad", "middle", "good"),
        notes=(
            "Trained from scratch here (upstream's pretrained model is not available); far "
            "fewer samples and steps than upstream's 200 epochs.",
            "On partial clouds most bad labels come from a finger entering the unseen part of "
            "the object, which the crop of visible points cannot show; complete clouds are the "
            "pipeline's input and score much better.",
            "Grasps with fewer than 50 points in the crop score 0 and are left out of the "
            "accuracy (as upstream drops them).",
            "Input crop (data config pointnet_region): 'closing' is the hand's closing region "
            "at its maximum opening (`gripper.closing_region`: 37.5 x 85 x 22 mm for the "
            "2F-85), what `pipeline.detect_grasps` crops; upstream's training box is 42.5 x 85 "
            "x 42.5 mm ('pointnetgpd'). The score is only valid for the crop it was trained on.",
        ),
    ),
    "gpd": dict(
        title="GPD grasp classifier (`gpd`): dense layers trained here on GPD's conv features",
        load="`jaxgrasp.grasp.gpd_net.load_gpd_conv_weights(model, gpd_root)` (GPD's own "
        "conv1/conv2, not shipped), then `load_dense_weights(model, path)`",
        rule="GPD's (ten Pas et al. 2017; Antipodal::evaluateGrasp): positive when the fingers, "
        "closed onto the full mesh (rays over the pads, 3 mm apart), meet at least 6 points "
        "per side within 3 mm of the first contact whose normals lie within 20 degrees "
        "(GPD's friction_coeff, mu = tan 20 deg = 0.36) of the closing direction, in the "
        "overlap of both sides; a finger starting inside the object is negative. Score = "
        "logit[1] - logit[0]. conv1/conv2 frozen (GPD's trained filters; the data here is "
        "small and the features are computed once), ip1/ip2 trained from a xavier init.",
        classes=("negative", "positive"),
        notes=(
            "GPD's trained ip1 weights were not available; these dense layers are this "
            "project's, so the scores are not GPD's: logit differences of order 10, where the "
            "paper's GPD scores run to hundreds or thousands.",
            "Training ran on standardised features; the standardisation is folded into ip1, "
            "so the file takes GPD's raw ip1 inputs (images as raw 0..255 pixels).",
            "Shadow channel: partial clouds get GPD's shadow seen from the view's camera (one "
            "per cloud; GPD makes one per sample from its neighbourhood); complete clouds get "
            "none unless complete_shadow (data config), as `pipeline.detect_grasps` scores a "
            "completed cloud without camera_position. Everything else in the image is GPD's.",
        ),
    ),
}


def _table(m, names) -> list[str]:
    head = "| label \\ predicted | " + " | ".join(names) + " |"
    rows = [head, "|---" * (len(names) + 1) + "|"]
    return rows + [
        f"| {n} | " + " | ".join(map(str, r)) + " |" for n, r in zip(names, m, strict=True)
    ]


def model_card(record: dict) -> str:
    """A markdown model card from `save_scorer`'s record (metrics.json holds all of it)."""
    text, held = _CARD_TEXT[record["scorer"]], record["held_out"]
    tr, te = record["train_data"], record["test_data"]
    n_ycb = sum(not o.startswith("proc_") for o in tr["objects"])
    lines = [
        f"# {text['title']}",
        "",
        f"Weights: `{record['weights']}`; load with {text['load']}.",
        "",
        "## Data",
        "",
        f"- Train: {len(tr['objects'])} objects ({n_ycb} YCB train-split, "
        f"{len(tr['objects']) - n_ycb} procedural), {record['data_config']['views_per_object']}"
        f" views each, clouds {tr['clouds']}, {tr['grasps']} candidates; GPD positive "
        f"{tr['gpd_positive']}, PointNetGPD classes {tr['pointnet_classes']}, finger in the "
        f"object {tr['collides']}.",
        f"- Held out: YCB test split {te['objects']}, {record['test_views']} views each, "
        f"clouds {te['clouds']}, {te['grasps']} candidates; GPD positive "
        f"{te['gpd_positive']}, PointNetGPD classes {te['pointnet_classes']}.",
        "",
        "## Labels",
        "",
        text["rule"],
        "",
        "## Training",
        "",
        f"Config: `{json.dumps(record['train_config'])}`; data: "
        f"`{json.dumps(record['data_config'])}`. Loss (class-balanced batches) "
        f"{record['loss_first_50']:.3f} over the first 50 steps, {record['loss_last_50']:.3f}"
        f" over the last 50. Seconds (wall / CPU): `{json.dumps(record['seconds'])}`.",
        "",
        *(
            [
                f"Training fit ({record['train_fit']['n']} training grasps): accuracy "
                f"{record['train_fit']['accuracy']:.3f}, balanced accuracy "
                f"{record['train_fit']['balanced_accuracy']:.3f}.",
                "",
            ]
            if record.get("train_fit")
            else []
        ),
        "## Held-out accuracy (test objects, against the labels)",
        "",
    ]
    for key in ("all", "partial", "complete", "antipodal_filtered"):
        if key in held:
            h = held[key]
            lines += [
                f"**{key}** (n = {h['n']}): accuracy {h['accuracy']:.3f}, balanced "
                f"accuracy {h['balanced_accuracy']:.3f}",
                "",
            ]
            lines += _table(h["confusion"], text["classes"]) + [""]
    q = held["score_quantiles"]
    lines += [
        "## Scores on test objects",
        "",
        "| " + " | ".join(q) + " |",
        "|---" * len(q) + "|",
        "| " + " | ".join(f"{v:.4g}" for v in q.values()) + " |",
        "",
    ]
    w = held.get("w_u_check")
    if w:
        lines += [
            "## W_u check (complete clouds of the test objects)",
            "",
            f"Median gap between consecutive top-15 scores {w['median_gap']:.4g} (mean "
            f"{w['mean_gap']:.4g}); median points in the contact-point box "
            f"{w['median_points']:.0f}; W_u = {w['w_u']:g} times that many points of std "
            f"{w['std_m'][0] * 1e3:g}-{w['std_m'][1] * 1e3:g} mm gives a penalty of "
            f"{w['penalty'][0]:.4g}-{w['penalty'][1]:.4g}, "
            f"{w['penalty_over_gap'][0]:.3g}-{w['penalty_over_gap'][1]:.3g} times the gap. "
            f"The penalty equals the median gap at W_u = {w['w_u_equal_gap'][1]:.3g} (5 mm) to "
            f"{w['w_u_equal_gap'][0]:.3g} (1 mm). The ranks here are among at most "
            f"{record['data_config']['max_grasps']} candidates per cloud; the pipeline ranks "
            "hundreds, whose neighbouring scores lie closer, so the mismatch there is larger.",
            "",
        ]
    return "\n".join(lines + ["## Notes", ""] + [f"- {n}" for n in text["notes"]] + [""])
