"""The per-grasp outcome evaluation: its statistics on hand-made records whose answers are
known, and one real placement of the box end to end (tiny network, C engine)."""

import numpy as np
import pytest

from jaxgrasp.experiments import grasp_calibration as GC
from jaxgrasp.experiments import grasp_calibration_report as R
from jaxgrasp.grasp.rescore import REDUCTIONS


def test_auc_counts_ties_half_and_needs_both_classes():
    rng = np.random.default_rng(0)
    score = rng.integers(0, 5, 200).astype(float)  # many ties
    success = rng.random(200) < 0.4
    pos, neg = score[success], score[~success]
    brute = np.mean((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None]))
    assert R.auc(score, success) == pytest.approx(brute)
    assert R.auc(-score, success) == pytest.approx(1 - brute)
    assert np.isnan(R.auc(score, np.ones(200, bool)))


def test_logistic_fit_recovers_a_known_model():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, 2))
    p = 1 / (1 + np.exp(-(0.3 + 1.5 * x[:, 0] - 0.8 * x[:, 1])))
    w = R.logistic_fit(x, (rng.random(4000) < p).astype(float))
    np.testing.assert_allclose(w, [0.3, 1.5, -0.8], atol=0.15)


def _records(rng, placements=6, n=8):
    """Records of one object where the point std's sum decides the outcome: grasps with
    U above 0.5 fail; S is noise."""
    d = {"obj7": np.zeros((placements, 7)), "settle_invalid": np.zeros(placements, bool)}
    u = rng.random((placements, n))
    s = "gpd/"
    d[s + "score"] = rng.normal(size=(placements, n))
    d[s + "robust"] = rng.normal(size=(placements, n))
    for v in GC.VARIANTS:
        d[s + f"u/{v}"] = u if v == "point/sum" else rng.random((placements, n))
    d[s + "feasible"] = np.ones((placements, n), bool)
    d[s + "feasible"][:, -1] = False  # the planner refused one candidate per placement
    outcome = np.where(u > 0.5, GC.OUTCOMES.index("dropped"), 0)
    outcome[:, -1] = GC.NOT_EXECUTED
    outcome[0, 0] = GC.OUTCOMES.index("invalid")  # an unstable simulation: left out
    d[s + "outcome"] = outcome
    return d


def test_summary_finds_the_uncertainty_that_decides():
    rng = np.random.default_rng(2)
    done = {"a": _records(rng), "b": _records(rng)}
    out = R.summarise(done, ["gpd"])["gpd"]
    assert out["invalid"] == 2 and out["grasps"] == 2 * (6 * 7 - 1)
    rows = out["rows"]
    assert rows["-U point/sum"]["auc"] == 1.0 and rows["-U point/sum"]["auc_within"] == 1.0
    assert abs(rows["S"]["auc"] - 0.5) < 0.25
    # ranking by -U puts the holding grasps first: every placement's first grasp holds
    assert rows["-U point/sum"]["p1"] == 1.0 and rows["-U point/sum"]["p5_vs_S"][1] > 0
    # the logistic model on (S, U), fitted on the other object, ranks as U does
    assert rows["logistic point/sum"]["auc"] > 0.95
    assert set(out["per_object"]["S"]) == {"a", "b"}
    md = R.markdown(R.summarise(done, ["gpd"]), "header")
    assert "| -U point/sum | 1.000" in md and "AUC per object (gpd)" in md


def test_error_table_separates_tracking_the_error_from_predicting_failure():
    """E decides nothing (outcomes by U point/sum); the tta U is E plus noise: it tracks E
    (high Spearman), and neither E nor it lowers the odds given S, while U point/sum does."""
    rng = np.random.default_rng(5)
    done = {}
    for name in "abc":
        d = _records(rng, placements=20, n=10)
        e = rng.random((20, 10))
        for r in GC.TRUTH:
            d[f"gpd/e/{r}"] = e
        for r in REDUCTIONS:
            d[f"gpd/u/tta/{r}"] = e + 0.05 * rng.random((20, 10))
        done[name] = d
    table = R.error_table(R.summarise(done, ["gpd"]))
    rows = {line.split("|")[2].strip(): line.split("|")[3:7] for line in table.splitlines()[2:]}
    assert float(rows["U tta"][0]) > 0.95 and float(rows["E (the truth)"][0]) == 1.0
    b_e, lo, hi = (float(x) for x in rows["E (the truth)"][2].replace("[", "").replace(
        "]", "").replace(",", "").split())  # fmt: skip
    assert lo < 0 < hi and abs(b_e) < 0.5
    b_u = float(rows["U point"][3].split()[0])
    assert b_u < -2  # the sum of the point std decides: a large negative coefficient


def test_one_placement_of_the_box_end_to_end(tiny_checkpoint, menagerie_root, tmp_path):
    from jaxgrasp.perception import load_models

    config = GC.CalibrationConfig(objects=("box",), placements=1, top_n=4,
                                  scorers=("antipodal",), num_mc=2)  # fmt: skip
    model, weights, _ = load_models(tiny_checkpoint, config.scorers)
    d = GC.run_object("box", config, model, weights, tmp_path)
    assert GC.results_file(tmp_path, "box").is_file()
    assert not list(tmp_path.glob("*.part.npz"))
    k = "antipodal/"
    assert d[k + "poses"].shape == (1, 4, 4, 4) and d[k + "outcome"].shape == (1, 4)
    ran = d[k + "feasible"] & d[k + "valid"]
    assert np.all((d[k + "outcome"] == GC.NOT_EXECUTED) == ~ran)
    valid = d[k + "valid"][0]
    for v in GC.VARIANTS:  # every U is >= 0 and 0 for padding
        assert np.all(d[k + f"u/{v}"] >= 0) and np.all(d[k + f"u/{v}"][0][~valid] == 0)
    assert np.all(d[k + "n_pred"] <= d[k + "n_box"])
    for r in GC.TRUTH:  # the true errors: >= 0 where a grasp is, NaN for padding
        e = d[k + f"e/{r}"][0]
        assert np.all(e[valid] >= 0) and np.all(np.isnan(e[~valid]))
    assert d["seen_error"][0] < 0.004 and d["cd_l1"][0] > d["seen_error"][0]
    for e in GC.ESTIMATORS:
        assert -1 <= d[f"spearman/{e}"][0] <= 1
    again = GC.run_object("box", config, None, {}, tmp_path)  # stored: nothing runs again
    np.testing.assert_array_equal(again[k + "outcome"], d[k + "outcome"])


def test_fitted_w_u_is_the_models_exchange_rate():
    """Success drawn from logit 2 S - 3 U within placements: the fitted W_u is about 3 / 2,
    and 0 when U does not lower the odds."""
    rng = np.random.default_rng(3)
    placements, n = 300, 12
    s, u = rng.normal(size=(placements, n)), rng.normal(size=(placements, n))
    base = rng.normal(size=(placements, 1))  # placements easy or hard as a whole
    hold = rng.random((placements, n)) < 1 / (1 + np.exp(-(2 * s - 3 * u + base)))
    d = {"gpd/score": s, "gpd/robust": s, "gpd/feasible": np.ones((placements, n), bool),
         "gpd/outcome": np.where(hold, 0, GC.OUTCOMES.index("dropped"))}  # fmt: skip
    for v in GC.VARIANTS:
        d[f"gpd/u/{v}"] = u if v == "point/sum" else -u
    fit = R.fit_w_u({"x": d}, "gpd")
    assert fit["w_u"] == pytest.approx(1.5, rel=0.2) and fit["grasps"] == placements * n
    assert R.fit_w_u({"x": d}, "gpd", "surface/sum")["w_u"] == 0.0


def test_truth_errors_measure_the_completion_inside_the_closing_region():
    """A flat true surface; the completion moves the part of it around one grasp's box by
    3 mm and drops a strip there: the errors are 3 mm inside that box, 0 in another box."""
    g = np.linspace(-0.05, 0.05, 41)
    truth = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    truth = np.concatenate([truth, np.zeros((len(truth), 1))], axis=1)
    corners = np.array([[x, y, z] for x in (-0.01, 0.01) for y in (-0.01, 0.01)
                        for z in (-0.01, 0.01)])  # fmt: skip
    boxes = np.stack([corners + [0.03, 0.0, 0.0], corners - [0.03, 0.0, 0.0]])
    left = np.abs(truth[:, 0] - 0.03) <= 0.01
    points = truth.copy()
    points[(truth[:, 0] > 0.005) & (np.abs(truth[:, 1]) <= 0.02), 2] += 0.003
    strip = left & (np.abs(truth[:, 1]) < 0.004)
    points = points[~strip]
    e = GC.truth_errors(boxes, points, truth, *GC.truth_distances(points, truth))
    assert e["e/mean"][0] == pytest.approx(0.003, abs=2e-4) and e["e/mean"][1] < 1e-9
    assert e["e/max"][0] == pytest.approx(0.003, abs=1e-6) and e["e/sum"][1] < 1e-9
    assert e["e/missed"][0] > 0 and e["e/missed"][1] == 0
