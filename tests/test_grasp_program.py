"""GraspProgram: a raw view to ranked grasps in one jitted call gives what `perceive` gives
(tiny network with random weights, a box's half seen from -y, meters)."""

from __future__ import annotations

import dataclasses
import logging

import jax
import numpy as np
import pytest
import trimesh

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.buckets import candidate_bucket
from jaxgrasp.grasp.detect import DETECTION_CANDIDATES, DetectConfig
from jaxgrasp.grasp_program import TRUNCATIONS, GraspProgram, ProgramConfig
from jaxgrasp.models import load_checkpoint
from jaxgrasp.perception import PerceiveConfig, perceive

CANDIDATES = dataclasses.replace(DETECTION_CANDIDATES, num_samples=48)
VIEW = 1024  # the programs' padded view size
TABLE = (0.0, 0.0, 1.0, 0.03)  # z = -0.03: the box's bottom face


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_checkpoint(tiny_checkpoint)[0]


@pytest.fixture(scope="module")
def view():
    mesh = trimesh.creation.box(extents=(0.2, 0.05, 0.06))
    pts = trimesh.sample.sample_surface(mesh, 2400, seed=0)[0].astype(np.float32)
    return pts[pts[:, 1] < 0][:700]  # the half a camera at -y sees


def config(scorer="antipodal", **detect):
    det = DetectConfig(scorer=scorer, candidates=CANDIDATES, **detect)
    return PerceiveConfig(detect=det, num_samples=3, keep_samples=True)


def assert_same(staged, fused):
    """Every field of the two Perceived: completion and grasps."""
    np.testing.assert_allclose(fused.points, staged.points, atol=1e-6)
    np.testing.assert_allclose(fused.std, staged.std, atol=1e-6)
    a, b = staged.grasps, fused.grasps
    assert len(a) > 0 and len(b) == len(a)
    np.testing.assert_array_equal(b.candidate_index, a.candidate_index)
    for field in (
        "poses",
        "widths",
        "scores",
        "scores_uncertainty",
        "uncertainty",
        "contact_points",
        "std_sum",
        "std_mean",
        "robust_score",
        "robust_std",
    ):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=1e-5, atol=1e-6,
                                   err_msg=field)  # fmt: skip
    for field in ("rank_before", "rank_after", "n_cropped", "robust_rank"):
        np.testing.assert_array_equal(getattr(b, field), getattr(a, field), err_msg=field)
    assert (b.filters, b.message, b.num_valid, b.num_candidates, b.w_u, b.scorer) == (
        a.filters, a.message, a.num_valid, a.num_candidates, a.w_u, a.scorer)  # fmt: skip


def test_program_gives_what_perceive_gives(model, view):
    """Antipodal scorer, a table plane, the robust score over the kept samples: the same
    completion and the same grasps, ranks, scores and filter counts; nothing truncated."""
    cfg = config(support_plane=TABLE)
    staged = perceive(view, model, 5, cfg)
    program = GraspProgram(model, ProgramConfig(cfg, view_points=VIEW))
    fused = program(view, 5)
    assert_same(staged, fused)
    assert staged.grasps.filters["table"] > 0 and set(fused.seconds) == {"program"}
    out = program.run(*program.pad_view(view), 5)
    assert out.keep.shape == (cfg.detect.num,) and out.poses.shape == (cfg.detect.num, 4, 4)
    assert {n: int(v) for n, v in out.truncated.items()} == dict.fromkeys(TRUNCATIONS, 0)


def test_program_in_another_frame_with_up(model, view):
    """A view given in a rotated frame with its up direction: the result is in that frame,
    and matches perceive's with the same up."""
    R = trimesh.transformations.rotation_matrix(2.0, [1.0, 0.3, 0.2])[:3, :3].astype(np.float32)
    rotated, up = view @ R.T, R[:, 2]  # the world's z in the rotated frame
    cfg = config()
    staged = perceive(rotated, model, 2, cfg, up=up)
    fused = GraspProgram(model, ProgramConfig(cfg, view_points=VIEW))(rotated, 2, up=up)
    np.testing.assert_allclose(fused.completion.partial, staged.completion.partial, atol=1e-5)
    np.testing.assert_allclose(fused.points, staged.points, atol=1e-4)
    assert len(fused.grasps) > 0
    # the grasps lie on the rotated cloud: their centres are within the hand of its points
    centres = fused.grasps.poses[:, :3, 3]
    d = np.linalg.norm(centres[:, None] - fused.points[None], axis=-1).min(axis=1)
    assert np.all(d < 0.05)


def test_learned_scorers_in_the_program(model, view, gpd_root, pointnetgpd_root, tmp_path):
    """pointnet (its resampling keys follow the scored slots: the program is given as many
    slots as perceive padded to) and gpd (images from each volume's points, no shadow on a
    completed cloud) give perceive's grasps."""
    from flax import nnx

    from jaxgrasp.grasp.gpd_net import GPDLeNet, save_dense_weights

    weights = pointnetgpd_root / "reference_weights.npz"
    cfg = config("pointnet", scorer_weights=weights)
    staged = perceive(view, model, 1, cfg)
    slots = candidate_bucket(staged.grasps.num_valid)
    fused = GraspProgram(model, ProgramConfig(cfg, view_points=VIEW, max_candidates=slots))(
        view, 1)  # fmt: skip
    assert_same(staged, fused)
    save_dense_weights(GPDLeNet(nnx.Rngs(3)), tmp_path / "dense.npz")
    cfg = config("gpd", scorer_weights=tmp_path / "dense.npz")
    assert_same(
        perceive(view, model, 1, cfg),
        GraspProgram(model, ProgramConfig(cfg, view_points=VIEW))(view, 1),
    )


def test_truncation_is_counted_and_logged(model, view, caplog):
    """Sizes too small for the cloud: each truncation is counted and logged, and only
    max_candidates candidates are scored."""
    cfg = ProgramConfig(config(), view_points=VIEW, max_neighbors=8, max_candidates=4)
    program = GraspProgram(model, cfg)
    with caplog.at_level(logging.WARNING, logger="jaxgrasp.grasp_program"):
        seen = program(view, 0)
    out = program.run(*program.pad_view(view), 0)
    assert int(out.truncated["neighbors"]) > 0
    assert int(out.truncated["candidates"]) == int(out.num_valid) - 4 > 0
    assert int(out.num_scored) <= 4 and len(seen.grasps) <= 4
    assert "truncated by neighbors" in caplog.text and "truncated by candidates" in caplog.text


def test_program_vmaps_over_views(model, view):
    """One compiled program over a batch of views: each view gets its own call's result, up
    to float rounding: the batched products round differently, by about 1e-6 m, and on this
    random network's clustered completion a 1e-7 m change of the view already moves 7% of
    the candidates across a filter's threshold."""
    program = GraspProgram(model, ProgramConfig(config(), view_points=VIEW))
    views = [view, view[::-1] * 1.1 + np.float32([0.02, 0.0, 0.01])]
    padded = [program.pad_view(v) for v in views]
    keys = jax.random.split(jax.random.key(0), 2)
    batch = jax.vmap(program.run)(np.stack([p[0] for p in padded]),
                                  np.stack([p[1] for p in padded]), keys)  # fmt: skip
    assert batch.poses.shape == (2, config().detect.num, 4, 4)
    for i, (v, m) in enumerate(padded):
        one = program.run(v, m, keys[i])
        np.testing.assert_allclose(np.asarray(batch.completion.points[i]),
                                   np.asarray(one.completion.points), atol=1e-5)  # fmt: skip
        assert abs(int(batch.num_valid[i]) - int(one.num_valid)) <= 0.1 * int(one.num_valid)
        shared = np.intersect1d(np.asarray(batch.candidate_index[i]),
                                np.asarray(one.candidate_index))  # fmt: skip
        assert len(shared) >= 8
        np.testing.assert_allclose(np.asarray(batch.scores_uncertainty[i]), np.asarray(
            batch.scores[i] - batch.w_u[i] * batch.uncertainty[i]), atol=1e-6)  # fmt: skip
    assert not np.allclose(np.asarray(batch.poses[0]), np.asarray(batch.poses[1]))


def test_bad_input(model, view, caplog):
    with pytest.raises(InputError, match="view_points"):
        ProgramConfig(view_points=10)
    with pytest.raises(InputError, match="max_neighbors"):
        ProgramConfig(max_neighbors=0)
    with pytest.raises(InputError, match="CompletionNet"):
        GraspProgram("model")
    program = GraspProgram(model, ProgramConfig(config(), view_points=512))
    bad = view.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        program(bad)
    with caplog.at_level(logging.WARNING, logger="jaxgrasp.grasp_program"):
        padded, mask = program.pad_view(view)
    assert padded.shape == (512, 3) and mask.all() and "resampled uniformly" in caplog.text
