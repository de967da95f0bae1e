"""Table I (jaxgrasp.experiments): ranking, planner skip, statistics and the resumable trial
loop, on hand-made candidate sets."""

import dataclasses

import jax
import numpy as np
import pytest

from jaxgrasp.experiments import processes, stats, table1, table1_report
from jaxgrasp.sim import trial_loop

K = table1.Table1Config().num_candidates


def _data(score, std_sum, valid, robust=None):
    p = "gpd/mc/"
    return {
        p + "score": np.asarray(score, float)[None],
        p + "std_sum": np.asarray(std_sum, float)[None],
        p + "std_sum_surface": np.zeros((1, K)),
        p + "valid": np.asarray(valid, bool)[None],
        p + "robust": (np.zeros(K) if robust is None else np.asarray(robust, float))[None],
    }


def test_algorithm1_ranking_and_planner_skip():
    score = np.linspace(1.0, 0.0, K)  # candidate 0 best by S
    std_sum = np.zeros(K)
    std_sum[0] = 1.0  # ... but it sits on uncertain points
    valid = np.ones(K, bool)
    valid[-1] = False  # padding
    data = _data(score, std_sum, valid)
    feasible = {"gpd/mc": np.ones((1, K), bool)}
    by_s = dict(name="s", scorer="gpd", source="mc", rank="point", w_u=0.0, main=False)
    ours = dict(by_s, w_u=10.0)
    assert table1.select(data, feasible, by_s)[0].tolist() == [0, 1, 2, 3, 4]
    # S' = S - 10 * std_sum sends candidate 0 to the last valid place: it is not in the top 5.
    assert table1.select(data, feasible, ours)[0].tolist() == [1, 2, 3, 4, 5]
    # The planner skips what the arm cannot take; the next ranked ones fill in.
    feasible["gpd/mc"][0, [1, 3]] = False
    assert table1.select(data, feasible, ours)[0].tolist() == [2, 4, 5, 6, 7]
    # Fewer than five feasible: the rest are -1 (counted as no_grasp failures).
    feasible["gpd/mc"][0, 4:] = False
    assert table1.select(data, feasible, ours)[0].tolist() == [2, 0, -1, -1, -1]


def test_robust_ranking_uses_the_robust_score():
    robust = np.arange(K, dtype=float)  # the last is best
    data = _data(np.zeros(K), np.zeros(K), np.ones(K, bool), robust)
    m = dict(name="r", scorer="gpd", source="mc", rank="robust", w_u=0.0, main=True)
    picked = table1.select(data, {"gpd/mc": np.ones((1, K), bool)}, m)[0]
    assert picked.tolist() == [K - 1, K - 2, K - 3, K - 4, K - 5]


def test_wilson_interval():
    lo, hi = stats.wilson(5, 10)
    assert lo < 0.5 < hi and lo == pytest.approx(1 - hi)
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(10, 10)[1] == 1.0
    assert stats.wilson(0, 0) == (0.0, 1.0)


def test_paired_bootstrap_sees_a_shared_spread_cancel():
    """Two methods that differ by one success in 50 trials, on trials whose outcomes vary a
    lot: the paired interval is tight around +2%; an unpaired reading would straddle 0."""
    rng = np.random.default_rng(0)
    a = [rng.integers(0, 2, 50).astype(float) for _ in range(2)]
    b = [x.copy() for x in a]
    b[0][np.flatnonzero(a[0] == 1)[0]] = 0.0  # method b misses one grasp that a took
    mean, lo, hi = stats.paired_bootstrap(a, b)
    assert mean == pytest.approx(0.01) and 0.0 <= lo <= mean <= hi <= 0.03
    same = stats.paired_bootstrap(a, a)
    assert same == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="same trials"):
        stats.paired_bootstrap(a, [x[:-1] for x in a])


def test_summary_precisions_and_bootstrap():
    # object a: 2 trials, first grasps succeed, 6 of 10 grasps; object b: nothing succeeds.
    a = [[1, 1, 1, 0, 0], [1, 0, 1, 0, 0]]
    b = [[0] * 5, [0] * 5]
    m = dict(name="gpd", scorer="gpd", source="partial", rank="score", w_u=0.0, main=True)
    done = {
        "a": {"methods": {"gpd": {"success": a, "causes": {"dropped": 4}}}},
        "b": {"methods": {"gpd": {"success": b, "causes": {"empty_close": 10}}}},
    }
    s = table1_report.summarise(done, [m])["gpd"]
    assert s["objects"]["a"]["p1"] == 1.0 and s["objects"]["a"]["p5"] == 0.5
    assert s["objects"]["b"]["p5"] == 0.0
    assert s["p1"] == 0.5 and s["p5"] == 0.25
    lo, hi = s["p5_ci"]
    assert 0.2 <= lo <= 0.25 <= hi <= 0.3
    assert s["causes"] == {"dropped": 4, "empty_close": 10}


def test_child_argv_drops_the_object_list():
    argv = ["--trials", "10", "--objects", "025_mug", "055_baseball", "--out", "x"]
    assert processes.without_option(argv, "--objects") == ["--trials", "10", "--out", "x"]
    assert processes.without_option(["--seed", "1"], "--objects") == ["--seed", "1"]


def test_children_are_restarted_until_the_object_is_done(tmp_path):
    """A child that stops to continue afresh is started again; one that fails stops the run;
    one that exits 0 without outcomes is an error, not a loop."""
    import json
    import subprocess

    config = table1.Table1Config(objects=("box", "mug"), trials=3, scorers=("gpd",))
    started, script = [], {}

    def run(cmd):
        name = cmd[-1]
        started.append(name)
        rc = script[name].pop(0)
        if rc == 0:
            done = {"tag": config.tag, "impl": config.impl}
            table1.outcomes_file(tmp_path, name).write_text(json.dumps(done))
        return subprocess.CompletedProcess(cmd, rc if rc != "empty" else 0)

    child = lambda name: ["child", "--objects", name]
    done = lambda name: table1.is_done(config, tmp_path, name)
    go = lambda: processes.run_children(config.objects, done, child, run)
    resume = processes.EXIT_RESUME
    script.update(box=[resume, resume, 0], mug=[0])
    assert go() == 0
    assert started == ["box", "box", "box", "mug"]
    started.clear()
    assert go() == 0 and started == []  # all done
    for f in tmp_path.glob("outcomes_*.json"):
        f.unlink()
    script.update(box=[resume, 2], mug=[0])
    assert go() == 2 and started == ["box", "box"]
    script.update(box=["empty"])
    assert go() == 1


def test_perception_resumes_at_the_trial_it_stopped_in(tmp_path, monkeypatch):
    """An object's perception cut short after two trials continues at the third, and gives
    what an uninterrupted run gives (each trial draws from its own generator)."""
    calls = []

    def fake_trial(cloud, T_cam, model, config, seed, weights):
        calls.append(seed)
        if len(calls) == 3 and fail["now"]:
            raise KeyboardInterrupt  # the run is stopped inside the third trial
        return {
            "gpd/partial/score": np.full(K, float(len(cloud))) + seed % 97,
            "gpd/partial/valid": np.ones(K, bool),
        }

    monkeypatch.setattr(table1, "perceive_trial", fake_trial)
    config = table1.Table1Config(objects=("box",), trials=4, seed=3, scorers=("gpd",))
    part = tmp_path / "perception_box.part.npz"
    store = lambda tag="t": trial_loop.TrialStore(part, tag)
    run = lambda **kw: table1.perceive_object("box", config, None, {}, **kw)[1]
    fail = {"now": True}
    with pytest.raises(KeyboardInterrupt):
        run(store=store())
    assert part.is_file() and int(np.load(part)["done"]) == 2
    first_seeds = list(calls[:2])
    calls.clear()
    fail["now"] = False
    resumed = run(store=store())
    assert len(calls) == 2  # trials 2 and 3 only
    calls.clear()
    whole = run()
    assert calls[:2] == first_seeds and len(calls) == 4
    whole_seeds = list(calls)
    assert resumed.keys() == whole.keys()
    for k in whole:
        np.testing.assert_array_equal(resumed[k], whole[k], err_msg=k)
    # A run told to stop after a trial saves it and says so; one fresh call per trial ends
    # where the uninterrupted run does.
    part.unlink()
    calls.clear()
    for n in range(1, 4):
        with pytest.raises(trial_loop.PerceptionPaused, match=f"{n} of 4"):
            run(store=store(), stop_after=1)
        assert int(np.load(part)["done"]) == n
    paused = run(store=store(), stop_after=1)
    assert calls == whole_seeds
    for k in whole:
        np.testing.assert_array_equal(paused[k], whole[k], err_msg=k)
    # Each trial records the device of its perception, kept through the resume.
    assert resumed["devices"].tolist() == [jax.devices()[0].device_kind]
    # Another run's tag (other trials, seed or scorers) does not reuse the file.
    calls.clear()
    run(store=store("other"))
    assert len(calls) == 4
    # A cut-off file (a disk filled up mid-write elsewhere) starts the object over.
    store().save(np.zeros((4, 7)), np.zeros(4, bool), [], [])
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    calls.clear()
    run(store=store())
    assert len(calls) == 4


def test_presets_and_tag():
    """The presets are the paper's protocol at 10 and 100 trials; the tag names what stored
    results depend on, so another run's files are never reused."""
    paper, full = table1.PRESETS["paper"], table1.PRESETS["full"]
    assert len(paper.objects) == 10 and paper.trials == 10 and full.trials == 100
    assert paper.tag == "v2 trials=10 seed=0 scorers=gpd,pointnet"
    assert dataclasses.replace(paper, seed=1).tag != paper.tag
    with pytest.raises(table1.InputError, match="W_u sweep"):
        table1.Table1Config(scorers=("antipodal",))
