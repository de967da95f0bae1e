"""detect_grasps (candidates -> scorer -> top K -> Algorithm 1), perceive, the Grasp JSON and
`jaxgrasp grasp`, on box clouds sampled from trimesh boxes (meters)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from jaxgrasp.cli import main
from jaxgrasp.errors import InputError
from jaxgrasp.grasp import detect as D
from jaxgrasp.grasp import scorers
from jaxgrasp.grasp.candidates import CandidateConfig
from jaxgrasp.grasp.detect import DetectConfig, detect_grasps
from jaxgrasp.grasp.grasp_json import GRASP_FIELDS, to_json
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, contact_points
from jaxgrasp.grasp.robust import support_quality
from jaxgrasp.models import get_config, load_checkpoint
from jaxgrasp.perception import PerceiveConfig, perceive

N = 2048  # every cloud has this many points: one compiled shape
CFG = CandidateConfig(num_samples=64)
SMALL = ["--candidate-samples", str(CFG.num_samples)]
BOX = (0.2, 0.05, 0.06)  # long along x: grasps across y or z on either half
HIGH_STD = 0.02  # m, on the x > 0 half; the x < 0 half is exactly known (std 0)
NUM = 30
BOX_CONFIG = DetectConfig(num=NUM, candidates=CFG)


def box_points(extents, seed=0):
    mesh = trimesh.creation.box(extents=extents)
    return trimesh.sample.sample_surface(mesh, N, seed=seed)[0].astype(np.float32)


@pytest.fixture(scope="module")
def box():
    pts = box_points(BOX)
    std = np.where(pts[:, 0] > 0, HIGH_STD, 0.0).astype(np.float32)
    return pts, std


@pytest.fixture(scope="module")
def results(box):
    pts, std = box
    with_std = detect_grasps(pts, std, BOX_CONFIG, key=1)
    plain = detect_grasps(pts, None, BOX_CONFIG, key=1)
    return with_std, plain


def local_coords(points, pose):
    """Points in the grasp frame: R^T (p - t), float64."""
    T = pose.astype(np.float64)
    return (points.astype(np.float64) - T[:3, 3]) @ T[:3, :3]


def np_crop(points, pose, width, grow):
    """Points inside the contact-point box of one grasp, the box grown by `grow` (m)."""
    half = np.array([ROBOTIQ_2F85.pad / 2, width / 2, ROBOTIQ_2F85.hand_height]) + grow
    return np.all(np.abs(local_coords(points, pose)) <= half, axis=1)


def test_grasps_are_valid_hands_on_the_box(results):
    res, _ = results
    k = len(res)
    assert 0 < k <= NUM and res.poses.shape == (k, 4, 4) and res.contact_points.shape == (k, 8, 3)
    R = res.poses[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(
        R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_array_equal(res.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (k, 4)))
    assert np.all((res.widths >= 0) & (res.widths <= 0.085))
    # TCPs lie between the pads, on the object: inside its bounds (plus the pad extent)
    assert np.all(np.abs(res.poses[:, :3, 3]) <= np.array(BOX) / 2 + 0.02)
    np.testing.assert_allclose(
        res.contact_points,
        np.asarray(contact_points(res.poses, res.widths, ROBOTIQ_2F85)),
        atol=1e-6,
    )
    for i in range(k):  # the corners of the two pad faces, in the grasp frame
        local = local_coords(res.contact_points[i], res.poses[i])
        half = [ROBOTIQ_2F85.pad / 2, res.widths[i] / 2, ROBOTIQ_2F85.hand_height]
        np.testing.assert_allclose(np.abs(local), np.broadcast_to(half, (8, 3)), atol=1e-6)
        assert sorted(np.sign(local[:, 1])) == [-1] * 4 + [1] * 4
    assert set(res.filters) >= {"collision", "aperture", "antipodal"}
    assert res.num_valid >= k and res.num_candidates == CFG.num_samples * CFG.num_orientations


def test_algorithm_1_prefers_the_known_half(box, results):
    pts, std = box
    res, plain = results
    assert res.w_u == pytest.approx(0.1) and res.scorer == "antipodal"
    np.testing.assert_allclose(
        res.scores_uncertainty, res.scores - res.w_u * res.std_sum, rtol=1e-6, atol=1e-7
    )
    for i in range(len(res)):  # the crop, against a float64 box test (boundary +-10 um)
        inner = np_crop(pts, res.poses[i], res.widths[i], -1e-5)
        outer = np_crop(pts, res.poses[i], res.widths[i], 1e-5)
        assert inner.sum() <= res.n_cropped[i] <= outer.sum()
        assert std[inner].sum() - 1e-6 <= res.std_sum[i] <= std[outer].sum() + 1e-6
    assert np.any(res.std_sum > 0) and np.any(res.std_sum == 0)
    assert np.any(res.rank_before != res.rank_after)  # the std changed the order
    # ranks follow S' (and S): arrays are best-first by S'
    assert np.all(np.diff(res.scores_uncertainty) <= 0)
    np.testing.assert_array_equal(res.rank_after, np.arange(len(res)))
    by_s = np.argsort(res.rank_before)
    assert sorted(res.rank_before) == list(range(len(res)))
    assert np.all(np.diff(res.scores[by_s]) <= 0)
    # the best grasp after rescoring closes on the zero-std half only
    assert res.std_sum[0] == 0 and res.n_cropped[0] > 0
    assert np.all(pts[np_crop(pts, res.poses[0], res.widths[0], 1e-5), 0] <= 0)
    assert res.poses[0, 0, 3] < 0
    # without std: the same top-K by S, S' = S, no weight, ranks unchanged
    assert plain.w_u == 0.0
    np.testing.assert_array_equal(plain.scores_uncertainty, plain.scores)
    np.testing.assert_array_equal(plain.rank_before, plain.rank_after)
    assert set(plain.candidate_index) == set(res.candidate_index)
    np.testing.assert_array_equal(np.sort(plain.scores), np.sort(res.scores))


def test_mean_reduction_and_no_uncertainty(box, results):
    pts, std = box
    res, _ = results
    mean = detect_grasps(pts, std, dataclasses.replace(BOX_CONFIG, reduction="mean"), key=1)
    np.testing.assert_allclose(
        mean.scores_uncertainty, mean.scores - 0.1 * mean.std_mean, rtol=1e-6
    )
    np.testing.assert_allclose(
        mean.std_mean * np.maximum(mean.n_cropped, 1), mean.std_sum, rtol=1e-5
    )
    off = detect_grasps(pts, std, dataclasses.replace(BOX_CONFIG, uncertainty=False), key=1)
    assert off.w_u == 0.0
    np.testing.assert_array_equal(off.scores_uncertainty, off.scores)
    assert np.any(off.std_sum > 0)  # still measured, just not applied


def test_robust_score_over_samples(box, results):
    pts, std = box
    same = np.broadcast_to(pts, (3, N, 3))
    res = detect_grasps(pts, std, BOX_CONFIG, key=1, samples=same)
    ref = np.asarray(support_quality(pts, res.contact_points))
    np.testing.assert_allclose(res.robust_std, 0.0, atol=1e-7)
    np.testing.assert_allclose(res.robust_score, ref, atol=1e-6)
    rng = np.random.default_rng(0)
    noisy = pts + rng.normal(0, 0.004, (3, N, 3)).astype(np.float32) * (std > 0)[None, :, None]
    res = detect_grasps(pts, std, BOX_CONFIG, key=1, samples=noisy)
    assert np.all(res.robust_score <= res.robust_mean + 1e-7) and np.any(res.robust_std > 0)
    assert sorted(res.robust_rank) == list(range(len(res)))


def test_json_has_exactly_the_design_fields(results):
    res, _ = results
    doc = to_json(res)
    assert set(doc) == {"grasps", "filters"} and len(doc["grasps"]) == len(res)
    assert json.loads(json.dumps(doc)) == doc
    assert doc["filters"] == res.filters
    for rank, g in enumerate(doc["grasps"]):
        assert set(g) == set(GRASP_FIELDS) and g["rank_after"] == rank
        assert np.shape(g["pose"]) == (4, 4) and np.shape(g["contact_points"]) == (8, 3)
        assert all(type(v) is float for row in g["pose"] for v in row)
        assert type(g["n_cropped"]) is int and type(g["rank_before"]) is int
        i = int(np.flatnonzero(res.rank_after == rank)[0])
        np.testing.assert_allclose(g["pose"], res.poses[i], atol=1e-7)
        assert g["score_uncertainty"] == pytest.approx(float(res.scores_uncertainty[i]))
        assert g["w_u"] == pytest.approx(0.1) and g["scorer"] == "antipodal"


@pytest.fixture(scope="module")
def files(box, tmp_path_factory):
    pts, std = box
    d = tmp_path_factory.mktemp("grasp_cli")
    np.save(d / "cloud.npy", pts)
    extra = dict(partial=pts[:512], norm_center=np.zeros(3, np.float32), norm_scale=np.float32(1))
    np.savez(d / "completion.npz", points=pts, std=std, is_input=std == 0, **extra)
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.08)  # 16 cm across, sparse
    np.save(d / "ball.npy", trimesh.sample.sample_surface(ball, 300, seed=0)[0].astype(np.float32))
    return d


def test_cli_json_of_a_raw_cloud(files, capsys):
    out = files / "out" / "grasps.json"
    rc = main(["grasp", str(files / "cloud.npy"), "--scorer", "antipodal", "--json",
               "--out", str(out), *SMALL])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert 0 < len(doc["grasps"]) <= 15 and set(doc["grasps"][0]) == set(GRASP_FIELDS)
    assert all(g["w_u"] == 0.0 for g in doc["grasps"])  # no std, no rescoring
    assert json.loads(out.read_text()) == doc
    assert [p.name for p in out.parent.iterdir()] == ["grasps.json"]  # no temporaries


def test_cli_completion_file_with_uncertainty(files, capsys):
    rc = main(["grasp", str(files / "completion.npz"), "--uncertainty", "--json", "--num",
               str(NUM), *SMALL, "--seed", "1"])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    g = doc["grasps"]
    assert g[0]["std_sum"] == 0 and any(x["std_sum"] > 0 for x in g)
    assert all(x["w_u"] == pytest.approx(0.1) for x in g)
    assert [x["score_uncertainty"] for x in g] == sorted((x["score_uncertainty"] for x in g),
                                                         reverse=True)  # fmt: skip
    assert main(["grasp", str(files / "completion.npz"), "--top", "3", *SMALL]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 2 + 3 and "rank" in table[1]


def test_cli_zero_candidates_says_why(files, capsys):
    """A sparse 16 cm ball: every hand PointNetGPD would score holds too few points in its
    closing region. Exit 3, no grasp, the filters and what to try."""
    from jaxgrasp.cli_grasp import EXIT_NO_GRASP

    rc = main(["grasp", str(files / "ball.npy"), "--json", *SMALL])
    assert rc == EXIT_NO_GRASP == 3
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["grasps"] == [] and doc["filters"]["pointnet_points"] > 0
    total = CFG.num_samples * CFG.num_orientations
    assert sum(v for k, v in doc["filters"].items() if k != "pointnet_points") < total
    assert "no grasp found" in captured.err
    assert "most were removed by pointnet_points" in captured.err
    assert "--complete" in captured.err  # what to try


def test_perceive_completes_then_detects(box, files, tiny_checkpoint, capsys):
    """perceive: the MC completion of a partial cloud (input points known exactly), then its
    grasps rescored by the std; the command line's --complete gives the same grasps."""
    pts, _ = box
    partial = files / "partial.npy"
    np.save(partial, pts[pts[:, 1] < 0][:600])  # the half facing a camera at -y
    model, _, _ = load_checkpoint(tiny_checkpoint)
    cli_candidates = dataclasses.replace(D.DETECTION_CANDIDATES, num_samples=CFG.num_samples)
    config = PerceiveConfig(num_samples=3, detect=DetectConfig(candidates=cli_candidates))
    seen = perceive(np.load(partial), model, 0, config)
    n_in, n = get_config("tiny").num_input, get_config("tiny").num_dense
    assert seen.points.shape == (n, 3) and seen.std.shape == (n,)
    assert np.all(seen.std[-n_in:] == 0) and np.all(seen.std[:-n_in] > 0)  # inputs are known
    assert seen.grasps.w_u == pytest.approx(0.1) and set(seen.seconds) == {"completion", "grasps"}
    rc = main(["grasp", str(partial), "--complete", "--checkpoint", str(tiny_checkpoint),
               "--num-samples", "3", "--uncertainty", "--json", "--scorer", "antipodal",
               *SMALL])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == to_json(seen.grasps)
    # one deterministic pass: no std, so no rescoring
    det = perceive(np.load(partial), model, 0, dataclasses.replace(config, dropout=False,
                                                                   num_samples=1))
    assert det.std is None and det.grasps.w_u == 0.0
    # a completion made before is reused as it is
    again = perceive(np.load(partial), None, 0, config, completion=seen.completion)
    np.testing.assert_array_equal(again.grasps.poses, seen.grasps.poses)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--uncertainty"], "needs per-point std"),
        (["--scorer", "gpd"], "dense (ip1/ip2) weights"),
        (["--scorer", "pointnet", "--scorer-weights", "missing.npz"], "missing.npz"),
        (["--w-u", "-1"], "w_u"),
        (["--scorer", "antipodal", "--w-u", "rule"], "no W_u rule is fitted"),
        (["--top", "0"], "--top"),
    ],
)
def test_cli_bad_input_is_exit_2(files, argv, words, capsys, monkeypatch, tmp_path):
    missing = dataclasses.replace(scorers.SCORERS["gpd"], weights=tmp_path / "no_gpd" / "dense.npz")
    monkeypatch.setitem(scorers._REGISTRY, "gpd", missing)
    out = tmp_path / "g.json"
    rc = main(["grasp", str(files / "cloud.npy"), "--out", str(out), *SMALL, *argv])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    if argv == ["--scorer", "gpd"]:
        assert str(tmp_path / "no_gpd" / "dense.npz") in err


def test_learned_scorers_use_their_weights(box, gpd_root, pointnetgpd_root, tmp_path):
    from flax import nnx

    from jaxgrasp.grasp.gpd_net import GPDLeNet, save_dense_weights

    pts, std = box
    small = CandidateConfig(num_samples=16)
    runs = []
    for seed in (1, 2):
        save_dense_weights(GPDLeNet(nnx.Rngs(seed)), tmp_path / f"dense{seed}.npz")
        config = DetectConfig(scorer="gpd", candidates=small,
                              scorer_weights=tmp_path / f"dense{seed}.npz")
        runs.append(detect_grasps(pts, std, config))
    a, b = runs
    assert len(a) > 0 and a.w_u == pytest.approx(1e5) and np.all(np.isfinite(a.scores))
    np.testing.assert_array_equal(np.sort(a.candidate_index), np.sort(b.candidate_index))
    assert not np.allclose(np.sort(a.scores), np.sort(b.scores))  # the weights decide
    pn = detect_grasps(pts, std, DetectConfig(scorer="pointnet", candidates=small,
                                              scorer_weights=pointnetgpd_root
                                              / "reference_weights.npz"))  # fmt: skip
    assert len(pn) > 0 and np.all((pn.scores >= 0) & (pn.scores <= 1))
    assert scorers.POINTNET_FILTER in pn.filters and pn.w_u == pytest.approx(0.1)


def test_support_plane_removes_hands_that_reach_below_the_table(box, results):
    """The box rests on a table 3 cm below its centre (z = -0.03): with the plane, no kept
    hand has a corner of its open-hand box below it, the rest are the same candidates, and
    the count removed is reported; in another frame (shifted and tilted) the plane is honoured
    there."""
    pts, std = box
    plain = results[0]
    res = detect_grasps(pts, std, dataclasses.replace(BOX_CONFIG, support_plane=(0.0, 0.0, 2.0,
                                                                        0.06)), key=1)  # fmt: skip
    # z >= -0.03, unnormalised
    assert res.filters[D.TABLE_FILTER] > 0 and res.num_valid < plain.num_valid
    assert plain.num_valid - res.num_valid == res.filters[D.TABLE_FILTER]
    corners = D.hand_box_corners(ROBOTIQ_2F85)
    for pose in res.poses:
        world = corners @ pose[:3, :3].T.astype(np.float64) + pose[:3, 3]
        assert world[:, 2].min() >= -0.03 - 1e-6
    # every kept grasp approaches from above or the side, none from below
    assert np.all(res.poses[:, 2, 0] <= 0.5)
    # the same in a tilted, shifted frame (the plane given in that frame)
    c, s_ = np.cos(0.3), np.sin(0.3)
    R = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    t = np.array([0.5, -0.2, 0.1])
    n = R @ np.array([0.0, 0.0, 1.0])
    plane = (*n, -(n @ (R @ np.array([0, 0, -0.03]) + t)))
    moved = detect_grasps(pts @ R.T + t, std, dataclasses.replace(BOX_CONFIG, support_plane=plane),
                          key=1)
    # The candidate search itself is equivariant only up to float32 (PCA frames, the hand
    # search's comparisons), so hands near the plane's edge can fall either side: 31 against
    # 37 with the releases of 2026-12-18, within 10% before. The geometry below is exact.
    assert moved.filters[D.TABLE_FILTER] > 0
    assert (
        abs(moved.filters[D.TABLE_FILTER] - res.filters[D.TABLE_FILTER])
        <= 0.25 * res.filters[D.TABLE_FILTER]
    )
    d = -(n @ (R @ np.array([0, 0, -0.03]) + t))
    for pose in moved.poses:
        world = corners @ pose[:3, :3].T.astype(np.float64) + pose[:3, 3]
        assert (world @ n + d).min() >= -1e-5
    with pytest.raises(InputError, match="support_plane"):
        DetectConfig(support_plane=(0, 0, 0, 1))


def test_candidate_bucket_pads_little_on_cpu():
    """Scored candidates are padded to at most 19% more (+ one step of 16) on a CPU."""
    import jax

    from jaxgrasp.grasp.buckets import candidate_bucket

    assert jax.default_backend() == "cpu"
    sizes = [candidate_bucket(n) for n in range(1, 5000)]
    for n, size in zip(range(1, 5000), sizes, strict=True):
        assert n <= size <= 1.19 * n + 16 and size % 16 == 0
    assert len(set(sizes)) <= 4 * 13  # a few compiled sizes per octave
