"""Grasp detection in one call: normals -> GPD candidates -> a scorer -> top K -> Algorithm 1.

`detect_grasps(points, std, DetectConfig(...))` is the method's steps 4 and 5 on a
(completed) cloud: GPD's candidate search (`candidates.search_candidates`), a scorer from
the registry (`scorers`) on the valid candidates, the `num` best by score S, then Algorithm
1 (`rescore.rescore_arrays`: S' = S - W_u * sum of the std of the points inside each
grasp's contact-point box) and the re-ranking by S'. Everything stays in the input frame
(meters). Inputs are checked here, once; the stages behind trust them.

Shapes: the C candidate slots are fixed by the config; the valid ones are scored in padded
buckets (`buckets`: few compiled shapes); the top `num` and Algorithm 1 run as one jitted
call of fixed shape `num` with a validity mask.
"""

from __future__ import annotations

import dataclasses
import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.buckets import pad_cloud, pad_indices
from jaxgrasp.grasp.candidates import (
    MIN_POINTS,
    CandidateConfig,
    estimate_cloud_normals,
    explain,
    search_candidates,
)
from jaxgrasp.grasp.checks import check_points_std, check_support_plane
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry, contact_points
from jaxgrasp.grasp.rescore import REDUCTIONS, rescore_arrays
from jaxgrasp.grasp.robust import robust_score, support_quality
from jaxgrasp.grasp.scorers import ScoreInputs, get_scorer, load_scorer, named_w_u
from jaxgrasp.validate import check_cloud, check_count, check_nonnegative, check_vector3

DEFAULT_NUM = 15  # the paper: the 15 best grasps of GPD / PointNetGPD are rescored
TABLE_FILTER = "table"  # filters key: the open hand would reach below the support plane
# The 2F-85's body behind the fingers' base (palm face to coupling, about 0.08 m on the
# Menagerie model's base and coupler): hands whose body would dip below the table are removed.
PALM_DEPTH = 0.08
# Detection keeps hands that fail the antipodal test, as GPD's detector does (it only labels
# with that test): on a single view most hands see one side of the object, and the scorer,
# not a hard filter, decides.
DETECTION_CANDIDATES = CandidateConfig(filter_antipodal=False)


@dataclasses.dataclass(frozen=True)
class DetectConfig:
    """How grasps are detected and rescored; the paper's values are the defaults.

    scorer: a registered scorer's name (`scorers.SCORERS`: "antipodal", "gpd", "pointnet").
    num: grasps kept by S and rescored (the paper: 15). w_u: Algorithm 1's weight, a number
    or a name: "paper" (the scorer's paper value, `scorers.default_w_u`; also None) or "rule"
    (the fitted rule's, `scorers.named_w_u`). uncertainty: apply S' = S - w_u * U (needs
    a std; otherwise S' = S, w_u 0). reduction: how the cropped points' std becomes the
    grasp's uncertainty U (`rescore.REDUCTIONS`; "sum": the paper's). kappa: std weight of
    the robust score over MC samples. geom: the hand. candidates: GPD's search parameters.
    scorer_weights: the learned scorer's weights file (None: the shipped ones).
    support_plane (a, b, c, d): the table, a x + b y + c z + d = 0 with (a, b, c) toward the
    object, in the cloud's frame (the world frame of `jaxgrasp.data`: (0, 0, 1, 0)); hands
    whose open fingers or body would reach below it are removed (filter "table"). GPD has no
    such test and proposes grasps from under the table. InputError for a bad value.
    """

    scorer: str = "antipodal"
    num: int = DEFAULT_NUM
    w_u: float | str | None = None
    uncertainty: bool = True
    reduction: str = "sum"
    kappa: float = 1.0
    geom: HandGeometry = ROBOTIQ_2F85
    candidates: CandidateConfig = DETECTION_CANDIDATES
    scorer_weights: str | os.PathLike | None = None
    support_plane: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        get_scorer(self.scorer)
        check_count(self.num, "num")
        if self.reduction not in REDUCTIONS:
            raise InputError(f"reduction: expected one of {REDUCTIONS}, got {self.reduction!r}")
        if isinstance(self.w_u, str):
            named_w_u(self.scorer, self.w_u)  # checks the name
        elif self.w_u is not None:
            object.__setattr__(self, "w_u", check_nonnegative(self.w_u, "w_u"))
        object.__setattr__(self, "kappa", check_nonnegative(self.kappa, "kappa"))
        object.__setattr__(self, "support_plane", check_support_plane(self.support_plane))

    @property
    def weight(self) -> float:
        """W_u as applied when a std is given: w_u, or the value it names (None: the
        scorer's paper value)."""
        if self.w_u is None or isinstance(self.w_u, str):
            return named_w_u(self.scorer, self.w_u or "paper")
        return self.w_u

    def applied_weight(self, has_std: bool) -> float:
        """W_u as applied to a cloud with (has_std) or without a std: `weight`, or 0 where
        there is no std or the uncertainty is off."""
        return self.weight if (self.uncertainty and has_std) else 0.0


@dataclasses.dataclass(frozen=True)
class GraspResult:
    """K <= num grasps of one cloud, best first by S' (index i has rank_after i).

    poses (K, 4, 4): T_frame_grasp in the input frame (docs/contracts.md, the grasp frame).
    widths (K,) m. scores (K,) S of the scorer; scores_uncertainty (K,) S' = S - w_u * U;
    uncertainty (K,) U (m) by the config's reduction (the paper's: std_sum). rank_before /
    rank_after (K,) int: 0 = best by S / S'. contact_points (K, 8, 3) input frame,
    `gripper.contact_points` of each pose and width. n_cropped (K,) int, std_sum / std_mean
    (K,) m: the points in each contact-point box and their std (zeros without std). w_u: the
    weight used (0 when no uncertainty was applied). filters: candidates removed per filter;
    message: `candidates.explain`'s line. candidate_index (K,): slot in the candidate
    search. robust_* (K,): with MC samples, the robust score (`robust.support_quality` on
    each sample, mean - kappa * std over T), its mean and std, and its rank among the K;
    None without samples.
    """

    poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    scores_uncertainty: np.ndarray
    uncertainty: np.ndarray
    rank_before: np.ndarray
    rank_after: np.ndarray
    contact_points: np.ndarray
    n_cropped: np.ndarray
    std_sum: np.ndarray
    std_mean: np.ndarray
    w_u: float
    scorer: str
    reduction: str
    filters: dict[str, int]
    message: str
    candidate_index: np.ndarray
    num_candidates: int
    num_valid: int
    robust_score: np.ndarray | None = None
    robust_mean: np.ndarray | None = None
    robust_std: np.ndarray | None = None
    robust_rank: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def hand_box_corners(geom: HandGeometry, palm_depth: float = PALM_DEPTH) -> np.ndarray:
    """(8, 3) corners, in the grasp frame, of a box around the open hand: from palm_depth
    behind the hand base to the fingertips along x, the open fingers' outer faces along y,
    +-hand_height along z."""
    x0, x1 = -geom.tcp_depth - palm_depth, geom.hand_depth - geom.tcp_depth
    y = geom.max_aperture / 2.0 + geom.finger_width
    return np.array([[x, sy * y, sz * geom.hand_height] for x in (x0, x1) for sy in (-1, 1)
                     for sz in (-1, 1)], np.float32)  # fmt: skip


@jax.jit
def _above_plane(poses, corners, plane):
    """(C,) True where every corner of the hand box of each pose lies on the plane's positive
    side (n . x + d >= 0, n unit)."""
    world = jnp.einsum("cij,kj->cki", poses[:, :3, :3], corners) + poses[:, None, :3, 3]
    return jnp.all(world @ plane[:3] + plane[3] >= 0.0, axis=-1)


def support_filter(cands, plane, geom: HandGeometry):
    """The candidates with those reaching below the support plane made invalid, counted in
    `removed` under TABLE_FILTER (traceable)."""
    corners = jnp.asarray(hand_box_corners(geom))
    above = _above_plane(cands.poses, corners, jnp.asarray(plane, jnp.float32))
    removed = {**cands.removed, TABLE_FILTER: jnp.sum(cands.valid & ~above, dtype=jnp.int32)}
    return dataclasses.replace(cands, valid=cands.valid & above, removed=removed)


def _on_support(cands, filters: dict, plane, geom: HandGeometry):
    """`support_filter`, its count put in `filters`."""
    cands = support_filter(cands, plane, geom)
    filters[TABLE_FILTER] = int(cands.removed[TABLE_FILTER])
    return cands


def score_candidates(scorer: str, model, points, normals, cands, key, camera=None, mask=None,
                     image_batch="auto"):  # fmt: skip
    """Scores (C,) float32 of every candidate slot and which are scored (C,) bool.

    Only valid candidates are scored (in one bucket of padded size); the others, and those
    a scorer rejects (pointnet: too few points), get -inf and False. mask (N,): False for
    padding points (None: all points are real). image_batch: see CandidateConfig.
    """
    mask = np.ones(points.shape[0], bool) if mask is None else np.asarray(mask, bool)
    valid = np.asarray(cands.valid)
    scores, ok = np.full(valid.shape, -np.inf, np.float32), np.zeros(valid.shape, bool)
    real = np.flatnonzero(valid)
    if len(real) == 0:
        return scores, ok
    idx, slot = pad_indices(real)
    inputs = ScoreInputs(points, normals, mask, cands, idx, slot, camera, key, image_batch)
    s, good = get_scorer(scorer).score(model, inputs)
    s, good = np.asarray(s, np.float32)[: len(real)], np.asarray(good, bool)[: len(real)]
    scores[real], ok[real] = np.where(good, s, -np.inf), good
    return scores, ok


@partial(jax.jit, static_argnames=("num", "geom", "reduction"))
def _select_rescore(scores, ok, poses, widths, points, std, point_mask, w_u, num, geom,
                    reduction):  # fmt: skip
    """The `num` best scored candidates (fixed shape, mask `keep`) and Algorithm 1 on them."""
    top_s, top_i = jax.lax.top_k(jnp.where(ok, scores, -jnp.inf), num)
    keep = ok[top_i]
    cps = contact_points(poses[top_i], widths[top_i], geom)
    s = jnp.where(keep, top_s, 0.0)
    res = rescore_arrays(s, cps, points, std, w_u, point_mask, keep, reduction=reduction)
    return top_i, keep, cps, res


def _empty_result(config: DetectConfig, filters, message, cands) -> GraspResult:
    z = lambda *shape, dt=np.float32: np.zeros((0, *shape), dt)
    return GraspResult(
        poses=z(4, 4), widths=z(), scores=z(), scores_uncertainty=z(), uncertainty=z(),
        rank_before=z(dt=np.int32), rank_after=z(dt=np.int32), contact_points=z(8, 3),
        n_cropped=z(dt=np.int32), std_sum=z(), std_mean=z(), w_u=0.0, scorer=config.scorer,
        reduction=config.reduction, filters=filters, message=message,
        candidate_index=z(dt=np.int32), num_candidates=int(cands.valid.shape[0]),
        num_valid=int(np.sum(np.asarray(cands.valid))),
    )  # fmt: skip


def _result(top_i, keep, cps, res, robust, cands, w, config, filters, message) -> GraspResult:
    k = int(np.sum(np.asarray(keep)))
    order = np.asarray(res.order_after)[:k]  # valid grasps first, best S' first
    pick = lambda a, dt=np.float32: np.asarray(a)[order].astype(dt)
    top = np.asarray(top_i)[order]
    rob = {}
    if robust is not None:
        rob = dict(
            robust_score=pick(robust.score), robust_mean=pick(robust.mean),
            robust_std=pick(robust.std),
            robust_rank=np.argsort(np.argsort(-pick(robust.score), kind="stable")).astype(np.int32),
        )  # fmt: skip
    return GraspResult(
        poses=np.asarray(cands.poses)[top], widths=np.asarray(cands.widths)[top],
        scores=pick(res.score), scores_uncertainty=pick(res.score_uncertainty),
        uncertainty=pick(res.uncertainty),
        rank_before=pick(res.rank_before, np.int32), rank_after=np.arange(k, dtype=np.int32),
        contact_points=pick(cps), n_cropped=pick(res.n_cropped, np.int32),
        std_sum=pick(res.std_sum), std_mean=pick(res.std_mean), w_u=w, scorer=config.scorer,
        reduction=config.reduction, filters=filters, message=message,
        candidate_index=top.astype(np.int32), num_candidates=int(cands.valid.shape[0]),
        num_valid=int(np.sum(np.asarray(cands.valid))), **rob,
    )  # fmt: skip


def as_key(key) -> PRNGKeyArray:
    """A PRNG key from a key or an int seed."""
    if isinstance(key, int | np.integer) and not isinstance(key, bool):
        return jax.random.key(int(key))
    return key


def _check_inputs(points, std, samples, camera_position):
    pts = check_cloud(points, "points", min_points=MIN_POINTS)
    if std is not None:
        std = np.asarray(check_points_std(pts, std)[1])
    cam = None if camera_position is None else check_vector3(camera_position, "camera_position")
    if samples is not None and np.shape(samples)[1:] != pts.shape:
        raise InputError(f"samples: expected shape (T, {len(pts)}, 3), got {np.shape(samples)}")
    return pts, std, cam


def detect_grasps(
    points,
    std=None,
    config: DetectConfig = DetectConfig(),
    *,
    key: PRNGKeyArray | int = 0,
    samples=None,
    camera_position=None,
    scorer_model=None,
) -> GraspResult:
    """The `config.num` best grasps of a cloud, rescored by its uncertainty (Algorithm 1).

    points (N, 3) m, any frame; std (N,) m per-point std (a completion's) or None.
    config: the scorer, W_u and the rest (`DetectConfig`, the paper's values by default).
    key: a PRNG key or an int seed (candidate sampling, PointNetGPD's resampling, GPD's
    shadow jitter). samples (T, N, 3): MC samples for the robust score. camera_position
    (3,): normals face it (else away from the centroid) and GPD's shadow uses it; leave it
    None for a completed (all-round) cloud, whose far side would get inward normals and fail
    the antipodal test. scorer_model: an already loaded scorer model (`scorers.load_scorer`;
    None loads config.scorer_weights or the shipped weights).
    Returns a GraspResult in the input frame; with no valid candidate it is empty and its
    `filters` / `message` say which filter removed them. InputError for bad input or a
    learned scorer without weights.
    """
    pts, std, cam = _check_inputs(points, std, samples, camera_position)
    scorer = get_scorer(config.scorer)
    model = load_scorer(config.scorer,
                        config.scorer_weights if scorer_model is None else scorer_model)
    n_real, cfg = len(pts), config.candidates
    pts, std, samples, mask = pad_cloud(pts, std, samples)
    k_cand, k_score = jax.random.split(as_key(key))
    normals = estimate_cloud_normals(pts, mask, cam, k=min(cfg.normals_k, n_real),
                                     radius=cfg.normals_radius)  # fmt: skip
    cands = search_candidates(pts, normals, mask, k_cand, None, cfg, config.geom)
    filters = {name: int(v) for name, v in cands.removed.items()}
    if config.support_plane is not None:
        cands = _on_support(cands, filters, config.support_plane, config.geom)
    scores, ok = score_candidates(config.scorer, model, pts, normals, cands, k_score, cam, mask,
                                  cfg.image_batch)  # fmt: skip
    if scorer.rejects is not None:
        filters[scorer.rejects] = int(np.sum(np.asarray(cands.valid) & ~ok))
    message = explain(cands)
    if not ok.any():
        return _empty_result(config, filters, message, cands)
    applied = config.applied_weight(std is not None)
    std_arr = np.zeros(len(pts), np.float32) if std is None else std
    top_i, keep, cps, res = _select_rescore(
        scores, ok, cands.poses, cands.widths, pts, std_arr, mask, jnp.float32(applied),
        num=min(config.num, len(scores)), geom=config.geom, reduction=config.reduction,
    )  # fmt: skip
    robust = None
    if samples is not None:
        robust = robust_score(support_quality, samples, cps, mask, kappa=config.kappa,
                              grasp_mask=keep)  # fmt: skip
    return _result(top_i, keep, cps, res, robust, cands, applied, config, filters, message)
