"""Grasp detection in one call: normals -> GPD candidates -> a scorer -> top K -> Algorithm 1.

`detect_grasps(points, std)` is the method's steps 4 and 5 (DESIGN.md section 1) on a
completed cloud: GPD's candidate search (`candidates.grasp_candidates`), one of three
scorers on the valid candidates, the `num` best by score S, then Algorithm 1
(`rescore.rescore_arrays`: S' = S - W_u * sum of the std of the points inside each grasp's
contact-point box) and the re-ranking by S'. Everything stays in the input frame (meters).

Scorers:
  antipodal  `antipodal.antipodal_quality_poses`, in [0, 1], no weights.
  gpd        GPD's 15-channel images (`gpd_image.grasp_images`) and its LeNet with GPD's
             trained conv weights ($JAXGRASP_GPD_ROOT) and dense weights trained here
             (`scorer_weights`, default DEFAULT_WEIGHTS["gpd"]); score logit[1] - logit[0].
             The image points are the whole cloud (GPD: those within 0.10 m of the sample;
             the image volume lies within that radius except at its far corners). The shadow
             channels come from `camera_position` (`gpd_image.gpd_shadow` of the whole cloud
             as one neighbourhood); without a camera they are empty.
  pointnet   PointNetGPD (`pointnet.pointnet_score`) on the points of the closing region at
             the hand's maximum opening (`gripper.closing_region`), weights `scorer_weights`
             (default DEFAULT_WEIGHTS["pointnet"]); candidates with fewer than
             MIN_REGION_POINTS points there are rejected as PointNetGPD does (counted in
             filters["pointnet_points"]).
A learned scorer without its weights file is an InputError naming the file: never random
weights. Shapes: the C candidate slots are fixed by the config; the valid ones are scored in
power-of-two buckets (few compiled shapes); the top `num` and Algorithm 1 run as one jitted
call of fixed shape `num` with a validity mask.
"""

from __future__ import annotations

import dataclasses
import os
from functools import partial
from pathlib import Path
from types import MappingProxyType

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from jaxgrasp.errors import InputError, check_cloud
from jaxgrasp.grasp.antipodal import antipodal_quality_poses
from jaxgrasp.grasp.candidates import (
    MIN_POINTS,
    CandidateConfig,
    estimate_cloud_normals,
    explain,
    grasp_candidates,
)
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry, contact_points
from jaxgrasp.grasp.rescore import (
    REDUCTIONS,
    check_nonnegative,
    check_points_std,
    default_w_u,
    rescore_arrays,
)
from jaxgrasp.grasp.robust import robust_score, support_quality

SCORERS = ("antipodal", "gpd", "pointnet")
DEFAULT_NUM = 15  # the paper: the 15 best grasps of GPD / PointNetGPD are rescored
POINTNET_FILTER = "pointnet_points"  # filters key: too few points for PointNetGPD
TABLE_FILTER = "table"  # filters key: the open hand would reach below the support plane
# The 2F-85's body behind the fingers' base (palm face to coupling, about 0.08 m on the
# Menagerie model's base and coupler): hands whose body would dip below the table are removed.
PALM_DEPTH = 0.08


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


def check_support_plane(plane) -> np.ndarray | None:
    """(a, b, c, d) of the plane a x + b y + c z + d = 0, (a, b, c) pointing to the object's
    side, in the cloud's frame and meters -> unit-normal float32 (4,)."""
    if plane is None:
        return None
    p = np.asarray(plane, np.float64).reshape(-1)
    if p.shape != (4,) or not np.isfinite(p).all() or np.linalg.norm(p[:3]) < 1e-9:
        raise InputError(f"support_plane: expected 4 finite numbers (a, b, c, d) with (a, b, c) "
                         f"not zero, got {np.asarray(plane).tolist()}")  # fmt: skip
    return (p / np.linalg.norm(p[:3])).astype(np.float32)


_CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
# Trained scorer weights shipped with the repository (issue 4, section 6).
DEFAULT_WEIGHTS = {
    "gpd": _CHECKPOINTS / "grasp_gpd" / "dense.npz",  # gpd_net.save_dense_weights
    "pointnet": _CHECKPOINTS / "grasp_pointnet" / "weights.npz",  # pointnet.save_weights
}
_MIN_BUCKET = 16  # smallest padded count of scored candidates / shadow points
_BUCKET_STEP = 1024  # above this, padded counts are multiples of it
# GPD grasp images per lax.map step by JAX backend (CandidateConfig.image_batch "auto"); a
# backend not listed images each chunk of `gpd_image.HAND_CHUNK` hands in one vmap. On a CPU
# wider steps gain nothing (a mug view: 1.7-1.9 s with 32, 1.9-2.8 s with 128 or 512); on a
# GPU each step is a loop of small kernels, so fewer, wider steps should launch fewer kernels
# for the same work (reasoned, not yet timed: bench/grasp.py --image-batch 32 compares). The
# images are the same bits at any batch.
GPD_IMAGE_BATCH = MappingProxyType({"cpu": 32})


@dataclasses.dataclass(frozen=True)
class GraspResult:
    """K <= num grasps of one cloud, best first by S' (index i has rank_after i).

    poses (K, 4, 4): T_frame_grasp in the input frame (DESIGN.md grasp frame). widths (K,)
    m. scores (K,) S of the scorer; scores_uncertainty (K,) S' = S - w_u * std_sum (or
    std_mean with reduction "mean"). rank_before / rank_after (K,) int: 0 = best by S / S'.
    contact_points (K, 8, 3) input frame, `gripper.contact_points` of each pose and width.
    n_cropped (K,) int, std_sum / std_mean (K,) m: the points in each contact-point box and
    their std (zeros without std). w_u: the weight used (0 when no uncertainty was applied).
    filters: candidates removed per filter; message: `candidates.explain`'s line.
    candidate_index (K,): slot in the candidate search. robust_* (K,): with MC samples, the
    robust score (`robust.support_quality` on each sample, mean - kappa * std over T), its
    mean and std, and its rank among the K; None without samples.
    """

    poses: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    scores_uncertainty: np.ndarray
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


# ---------------------------------------------------------------------------------- scorers


def load_scorer(scorer: str, weights=None):
    """The model of a learned scorer (None for "antipodal").

    weights: a weights file (gpd: `gpd_net.save_dense_weights`' npz of ip1/ip2, GPD's conv
    layers then come from $JAXGRASP_GPD_ROOT; pointnet: `pointnet.save_weights`' npz), an
    already loaded GPDLeNet / PointNetGPD, or None for DEFAULT_WEIGHTS[scorer]. InputError
    when the file is missing: a learned scorer never runs on random weights.
    """
    if scorer not in SCORERS:
        raise InputError(f"scorer: unknown {scorer!r}; expected one of {', '.join(SCORERS)}")
    if scorer == "antipodal":
        return None
    from jaxgrasp.grasp.gpd_net import GPDLeNet
    from jaxgrasp.grasp.pointnet import PointNetGPD

    cls = GPDLeNet if scorer == "gpd" else PointNetGPD
    if isinstance(weights, GPDLeNet | PointNetGPD):
        if not isinstance(weights, cls):
            raise InputError(f"scorer {scorer!r} needs a {cls.__name__}, got {type(weights)}")
        return weights
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS[scorer]
    if not path.is_file():
        what = "dense (ip1/ip2) weights" if scorer == "gpd" else "weights"
        raise InputError(
            f"{scorer} scorer: trained {what} file {path} not found; train them "
            "(train/train_grasp_scorer.py) or pass --scorer-weights PATH"
        )
    return _load_gpd(path) if scorer == "gpd" else _load_pointnet(path)


def _load_gpd(path: Path):
    from flax import nnx

    from jaxgrasp.grasp.gpd_net import GPDLeNet, load_dense_weights, load_gpd_conv_weights

    model = GPDLeNet(nnx.Rngs(0))
    load_gpd_conv_weights(model)  # GPD's conv1/conv2 (and its ip1 bias / ip2, replaced next)
    load_dense_weights(model, path)
    return model


def _load_pointnet(path: Path):
    from jaxgrasp.grasp.pointnet import load_weights

    return load_weights(path)


def bucket(n: int) -> int:
    """The padded size for n items: the next power of two, at least _MIN_BUCKET, and above
    _BUCKET_STEP the next multiple of it (few compiled sizes, at most a 2x excess)."""
    if n > _BUCKET_STEP:
        return _BUCKET_STEP * -(-n // _BUCKET_STEP)
    return max(_MIN_BUCKET, 1 << max(n - 1, 0).bit_length())


def candidate_bucket(n: int) -> int:
    """The padded count of scored candidates. On a CPU, where each padded candidate costs
    its full scoring time (a GPD image: ~1 ms), the quarter-octave size (at most 19% excess,
    a few compiled sizes per octave); elsewhere `bucket(n)`, which compiles fewer sizes,
    since a GPU's run time per candidate is small next to its compile time."""
    from jaxgrasp.grasp.gpd_image import quarter_octave

    if jax.default_backend() == "cpu":
        return quarter_octave(n, step=_MIN_BUCKET, minimum=_MIN_BUCKET)
    return bucket(n)


def _padded(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """idx padded (repeating its first entry) to `candidate_bucket`, and which slots are real."""
    size = candidate_bucket(len(idx))
    out = np.full(size, idx[0], np.int32)
    out[: len(idx)] = idx
    return out, np.arange(size) < len(idx)


def _gpd_shadow_points(points, camera, key) -> tuple[np.ndarray, np.ndarray]:
    """GPD's shadow of the whole cloud seen from `camera`, padded: (S, 3), (S,) mask."""
    from jaxgrasp.grasp.gpd_image import gpd_shadow

    if camera is None:
        return np.zeros((_MIN_BUCKET, 3), np.float32), np.zeros(_MIN_BUCKET, bool)
    seed = int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))
    shadow = gpd_shadow(points, np.asarray(camera)[None], seed=seed).astype(np.float32)
    size = bucket(len(shadow))
    out = np.zeros((size, 3), np.float32)
    out[: len(shadow)] = shadow
    return out, np.arange(size) < len(shadow)


def resolve_image_batch(setting) -> int | None:
    """CandidateConfig.image_batch resolved for the default backend."""
    return GPD_IMAGE_BATCH.get(jax.default_backend()) if setting == "auto" else setting


def _score_gpd(model, points, normals, mask, cands, idx, camera, key, image_batch):
    from jaxgrasp.grasp.gpd_image import hand_images
    from jaxgrasp.grasp.gpd_net import gpd_score

    shadow, shadow_mask = _gpd_shadow_points(np.asarray(points)[mask], camera, key)
    hands = (cands.rotations[idx], cands.samples[idx], cands.bottoms[idx], cands.centers[idx])
    images = hand_images(points, normals, mask, shadow, shadow_mask, *hands,
                         batch_size=resolve_image_batch(image_batch))  # fmt: skip
    return gpd_score(model, images)


def _score_pointnet(model, points, mask, poses, geom: HandGeometry, key):
    from jaxgrasp.grasp.gripper import closing_region
    from jaxgrasp.grasp.pointnet import MIN_REGION_POINTS, N_POINTS, crop_to_grippers
    from jaxgrasp.grasp.pointnet import pointnet_score as score

    region = closing_region(geom, geom.max_aperture)
    crops, masks = crop_to_grippers(points, poses, region, N_POINTS, key, point_mask=mask)
    enough = jnp.sum(masks, axis=1) >= MIN_REGION_POINTS
    return score(model, crops, enough), enough


def score_candidates(scorer, model, points, normals, cands, key, camera=None, mask=None,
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
    idx, slot = _padded(real)
    poses = cands.poses[idx]
    if scorer == "antipodal":
        s, good = antipodal_quality_poses(points, normals, mask, poses, slot, cands.geom), slot
    elif scorer == "gpd":
        s = _score_gpd(model, points, normals, mask, cands, idx, camera, key, image_batch)
        good = slot
    else:
        s, good = _score_pointnet(model, points, mask, poses, cands.geom, key)
    s, good = np.asarray(s, np.float32)[: len(real)], np.asarray(good, bool)[: len(real)]
    scores[real], ok[real] = np.where(good, s, -np.inf), good
    return scores, ok


# ------------------------------------------------------------------------ top K, Algorithm 1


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


def _robust(samples, cps, keep, kappa: float, point_mask):
    """Robust support score of the padded top grasps over the MC samples (T, N, 3)."""
    return robust_score(support_quality, samples, cps, point_mask, kappa=kappa, grasp_mask=keep)


def _pad_cloud(pts, std, samples):
    """The cloud padded to `bucket(N)` points (copies of its first point, masked out), so
    that clouds of nearby sizes share compiled shapes: (pts, std, samples, mask)."""
    n = len(pts)
    size = bucket(n)
    mask = np.arange(size) < n
    if size == n:
        return pts, std, samples, mask
    pad = lambda a, axis: np.concatenate(
        [a, np.repeat(np.take(a, [0], axis=axis), size - n, axis=axis)], axis=axis)  # fmt: skip
    pts = pad(np.asarray(pts, np.float32), 0)
    std = None if std is None else pad(std, 0)
    samples = None if samples is None else pad(np.asarray(samples), 1)
    return pts, std, samples, mask


# ------------------------------------------------------------------------- the public call


def _check_inputs(points, std, scorer, num, w_u, reduction, camera_position, samples):
    pts = check_cloud(points, "points", min_points=MIN_POINTS)
    if std is not None:
        std = np.asarray(check_points_std(pts, std)[1])
    if scorer not in SCORERS:
        raise InputError(f"scorer: unknown {scorer!r}; expected one of {', '.join(SCORERS)}")
    if not isinstance(num, int | np.integer) or isinstance(num, bool) or num < 1:
        raise InputError(f"num: expected a positive integer, got {num!r}")
    if reduction not in REDUCTIONS:
        raise InputError(f"reduction: expected one of {REDUCTIONS}, got {reduction!r}")
    w = check_nonnegative(default_w_u(scorer) if w_u is None else w_u, "w_u")
    cam = None
    if camera_position is not None:
        cam = np.asarray(camera_position, np.float32)
        if cam.shape != (3,) or not np.isfinite(cam).all():
            raise InputError(f"camera_position: expected 3 finite numbers, got {cam.tolist()}")
    if samples is not None and np.shape(samples)[1:] != pts.shape:
        raise InputError(f"samples: expected shape (T, {len(pts)}, 3), got {np.shape(samples)}")
    return pts, std, w, cam


def _empty_result(scorer, reduction, filters, message, cands) -> GraspResult:
    z = lambda *shape, dt=np.float32: np.zeros((0, *shape), dt)
    return GraspResult(
        poses=z(4, 4), widths=z(), scores=z(), scores_uncertainty=z(),
        rank_before=z(dt=np.int32), rank_after=z(dt=np.int32), contact_points=z(8, 3),
        n_cropped=z(dt=np.int32), std_sum=z(), std_mean=z(), w_u=0.0, scorer=scorer,
        reduction=reduction, filters=filters, message=message,
        candidate_index=z(dt=np.int32), num_candidates=int(cands.valid.shape[0]),
        num_valid=int(np.sum(np.asarray(cands.valid))),
    )  # fmt: skip


def _result(top_i, keep, cps, res, robust, cands, w, scorer, reduction, filters, message):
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
        rank_before=pick(res.rank_before, np.int32), rank_after=np.arange(k, dtype=np.int32),
        contact_points=pick(cps), n_cropped=pick(res.n_cropped, np.int32),
        std_sum=pick(res.std_sum), std_mean=pick(res.std_mean), w_u=w, scorer=scorer,
        reduction=reduction, filters=filters, message=message, candidate_index=top.astype(np.int32),
        num_candidates=int(cands.valid.shape[0]), num_valid=int(np.sum(np.asarray(cands.valid))),
        **rob,
    )  # fmt: skip


DETECTION_CONFIG = CandidateConfig(filter_antipodal=False)


def detect_grasps(
    points,
    std=None,
    scorer: str = "antipodal",
    num: int = DEFAULT_NUM,
    w_u: float | None = None,
    uncertainty: bool = True,
    reduction: str = "sum",
    samples=None,
    geom: HandGeometry = ROBOTIQ_2F85,
    candidate_config: CandidateConfig | None = None,
    key: PRNGKeyArray | None = None,
    seed: int = 0,
    scorer_weights: str | os.PathLike | object | None = None,
    camera_position=None,
    kappa: float = 1.0,
    support_plane=None,
) -> GraspResult:
    """The `num` best grasps of a cloud, rescored by its uncertainty (Algorithm 1).

    points (N, 3) m, any frame; std (N,) m per-point std (a completion's) or None.
    scorer: "antipodal" | "gpd" | "pointnet"; scorer_weights: its weights file or loaded
    model (see `load_scorer`). w_u: Algorithm 1's weight (None = `rescore.default_w_u`).
    uncertainty: apply S' = S - w_u * std_sum (needs std; otherwise S' = S, w_u = 0).
    reduction: "sum" (the paper) or "mean". samples (T, N, 3): MC samples for the robust
    score (kappa std). camera_position (3,): normals face it (else away from the centroid)
    and GPD's shadow uses it; leave it None for a completed (all-round) cloud, whose far
    side would get inward normals and fail the antipodal test. key (or seed): candidate
    sampling, PointNetGPD's resampling, GPD's shadow jitter. support_plane (a, b, c, d): the
    table, a x + b y + c z + d = 0 with (a, b, c) toward the object, in the cloud's frame
    (world frame of `jaxgrasp.data`: (0, 0, 1, 0)); hands whose open fingers or body would
    reach below it are removed (filter "table"). GPD has no such test and proposes grasps
    from under the table.
    Returns a GraspResult in the input frame; with no valid candidate it is empty and its
    `filters` / `message` say which filter removed them. InputError for bad input or a
    learned scorer without weights.
    """
    pts, std, w, cam = _check_inputs(
        points, std, scorer, num, w_u, reduction, camera_position, samples
    )
    model = load_scorer(scorer, scorer_weights)
    n_real = len(pts)
    pts, std, samples, mask = _pad_cloud(pts, std, samples)
    # Detection keeps hands that fail the antipodal test, as GPD's detector does (it only
    # labels with that test): on a single view most hands see one side of the object, and
    # the scorer, not a hard filter, decides.
    cfg = DETECTION_CONFIG if candidate_config is None else candidate_config
    key = jax.random.key(seed) if key is None else key
    k_cand, k_score = jax.random.split(key)
    normals = estimate_cloud_normals(pts, mask, cam, k=min(cfg.normals_k, n_real),
                                     radius=cfg.normals_radius)  # fmt: skip
    plane = check_support_plane(support_plane)
    cands = grasp_candidates(pts, normals, mask, viewpoint=cam, key=k_cand, config=cfg,
                             geom=geom)  # fmt: skip
    filters = {name: int(v) for name, v in cands.removed.items()}
    if plane is not None:
        above = np.asarray(_above_plane(cands.poses, jnp.asarray(hand_box_corners(geom)),
                                        jnp.asarray(plane)))  # fmt: skip
        valid = np.asarray(cands.valid)
        filters[TABLE_FILTER] = int(np.sum(valid & ~above))
        removed = {**cands.removed, TABLE_FILTER: jnp.int32(filters[TABLE_FILTER])}
        cands = dataclasses.replace(cands, valid=jnp.asarray(valid & above), removed=removed)
    scores, ok = score_candidates(scorer, model, pts, normals, cands, k_score, cam, mask,
                                  cfg.image_batch)  # fmt: skip
    if scorer == "pointnet":
        filters[POINTNET_FILTER] = int(np.sum(np.asarray(cands.valid) & ~ok))
    message = explain(cands)
    if not ok.any():
        return _empty_result(scorer, reduction, filters, message, cands)
    applied = w if (uncertainty and std is not None) else 0.0
    std_arr = np.zeros(len(pts), np.float32) if std is None else std
    top_i, keep, cps, res = _select_rescore(
        scores, ok, cands.poses, cands.widths, pts, std_arr, mask, jnp.float32(applied),
        num=min(num, len(scores)), geom=geom, reduction=reduction,
    )  # fmt: skip
    robust = None if samples is None else _robust(samples, cps, keep, kappa, mask)
    return _result(top_i, keep, cps, res, robust, cands, applied, scorer, reduction, filters,
                   message)  # fmt: skip
