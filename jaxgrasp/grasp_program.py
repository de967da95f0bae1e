"""From a raw view to ranked grasps in one jitted program: complete -> detect -> Algorithm 1.

`perceive` runs its stages as separate calls and sizes each from what the one before found
(the largest hand-search neighbourhood, the valid candidates, the points in each GPD image
volume): a host sync and, for a new size, a compile at each. `GraspProgram` fixes every size
when it is built and puts validity masks where `perceive` compacts, so one compiled program
takes a padded view to the ranked grasps with no host sync in between:

  view (V, 3) + mask   the raw view, padded to V points
  complete             FPS to the network's input, the encoder once, the T dropout passes as
                       one vmap, the std (`models.inference`)
  normals, candidates  on the completed cloud, each sample's hand search over at most
                       `max_neighbors` points (`candidates.generate_candidates`)
  score                the first `max_candidates` valid candidates, by the scorer's traced
                       function (`scorers.Scorer.score_traced`)
  top num, Algorithm 1 S' = S - W_u * U and the ranking by S' (`rescore.rescore_arrays`)

With sizes that hold everything (`ProgramOutput.truncated` all 0) the program gives what
`perceive` gives for the same cloud, key and config: the same grasps, ranks and scores (up to
float rounding where XLA fuses differently). A size that truncates is counted, never hidden:
`truncated["neighbors"]` samples whose neighbourhood held more points than max_neighbors,
`truncated["candidates"]` valid candidates past max_candidates (not scored), and
`truncated["image_points"]` (gpd) hands whose image volume held more than max_image_points.
The program has fixed shapes throughout, so it can be vmapped over views of one size.
Everything comes back in the frame of the view, meters.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.buckets import pad_cloud
from jaxgrasp.grasp.candidates import (
    MIN_POINTS,
    estimate_cloud_normals,
    generate_candidates,
    removal_message,
)
from jaxgrasp.grasp.detect import GraspResult, _select_rescore, as_key, support_filter
from jaxgrasp.grasp.robust import RobustResult, robust_score, support_quality
from jaxgrasp.grasp.scorers import ScoreInputs, get_scorer, load_scorer
from jaxgrasp.models import CompletionResult
from jaxgrasp.models.inference import (
    STD_ALIASES,
    _complete,
    _key_seed,
    _rotated_back,
    up_rotation,
)
from jaxgrasp.models.pointr import CompletionNet
from jaxgrasp.perception import PerceiveConfig, Perceived
from jaxgrasp.validate import check_cloud, check_count

logger = logging.getLogger(__name__)

__all__ = ["GraspProgram", "ProgramConfig", "ProgramOutput", "TRUNCATIONS"]

TRUNCATIONS = ("neighbors", "candidates", "image_points")
_HIGHEST = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class ProgramConfig:
    """The perception and the fixed sizes of one program.

    perceive: what is computed (`PerceiveConfig`: passes, std kind, scorer, W_u, num, ...).
    view_points V: the padded size of the raw view (a larger view is subsampled uniformly to
    V, logged). max_neighbors: points each sample's hand search sees (None: the whole
    completed cloud). max_candidates: candidate slots scored (None: all C = num_samples *
    num_orientations). max_image_points: gpd's points per image volume (None: the whole
    cloud per hand). The defaults hold what the shipped network's completions of YCB views
    need (8 192 points; the mug, banana, baseball, cracker box, pitcher, potted meat and
    soup cans, 2026-12-24): the largest neighbourhood 1 200 - 4 066 points, the fullest
    image volume 900 - 3 953 points, 800 - 3 700 of the 4 000 candidates valid. InputError
    for a bad value.
    """

    perceive: PerceiveConfig = PerceiveConfig()
    view_points: int = 20_000
    max_neighbors: int | None = 4096
    max_candidates: int | None = None
    max_image_points: int | None = 4096

    def __post_init__(self):
        check_count(self.view_points, "view_points", minimum=MIN_POINTS)
        for name in ("max_neighbors", "max_candidates", "max_image_points"):
            if getattr(self, name) is not None:
                check_count(getattr(self, name), name)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ProgramOutput:
    """One view's result, fixed shapes (K = num), best first by S' with the kept grasps first.

    completion: the CompletionResult (view frame). keep (K,): which rows are grasps (a cloud
    with fewer scored candidates than num has False rows at the end). poses (K, 4, 4),
    widths, scores S, scores_uncertainty S', uncertainty U, rank_before (rank by S),
    contact_points (K, 8, 3), n_cropped, std_sum, std_mean, candidate_index: as
    `GraspResult`'s. num_valid (): candidates past every filter; num_scored (): those scored
    (rejected ones excluded); removed: {filter: () count}; truncated: {TRUNCATIONS: () count}.
    w_u (): the weight applied. robust: the robust score over the MC samples (None unless
    the config keeps the samples).
    """

    completion: CompletionResult
    keep: Bool[Array, " k"]
    poses: Float[Array, "k 4 4"]
    widths: Float[Array, " k"]
    scores: Float[Array, " k"]
    scores_uncertainty: Float[Array, " k"]
    uncertainty: Float[Array, " k"]
    rank_before: Int[Array, " k"]
    contact_points: Float[Array, "k 8 3"]
    n_cropped: Int[Array, " k"]
    std_sum: Float[Array, " k"]
    std_mean: Float[Array, " k"]
    candidate_index: Int[Array, " k"]
    num_valid: Int[Array, ""]
    num_scored: Int[Array, ""]
    removed: dict[str, Int[Array, ""]]
    truncated: dict[str, Int[Array, ""]]
    w_u: Float[Array, ""]
    robust: RobustResult | None = None


def _completion(graphdef, params, view, mask, key, R, config: PerceiveConfig):
    """`models.complete` of a padded view, inside jit (R: the up rotation, or None)."""
    if R is not None:
        view = jnp.where(mask[:, None], jnp.dot(view, R.T, precision=_HIGHEST), 0.0)
    std_kind = STD_ALIASES.get(config.std_kind, config.std_kind)
    res = _complete(graphdef, params, view, mask, key, config.num_samples, config.dropout,
                    config.keep_samples, std_kind)  # fmt: skip
    return res if R is None else _rotated_back(res, R)


def _detection(pts, std, samples, key, w_u, smodel, config: ProgramConfig):
    """`detect_grasps` of a completed cloud inside jit, with the config's fixed sizes."""
    det = config.perceive.detect
    cfg, geom, scorer = det.candidates, det.geom, get_scorer(det.scorer)
    n_real = pts.shape[0]
    pts, std, samples, mask = pad_cloud(pts, std, samples, xp=jnp)
    n = pts.shape[0]
    k_cand, k_score = jax.random.split(key)
    normals = estimate_cloud_normals(pts, mask, None, k=min(cfg.normals_k, n_real),
                                     radius=cfg.normals_radius)  # fmt: skip
    max_nb = n if config.max_neighbors is None else min(config.max_neighbors, n)
    search = dataclasses.replace(cfg, max_neighbors=max_nb)
    cands = generate_candidates(pts, normals, mask, k_cand, None, config=search, geom=geom)
    if det.support_plane is not None:
        cands = support_filter(cands, det.support_plane, geom)
    removed, valid = dict(cands.removed), cands.valid
    C = valid.shape[0]
    K = C if config.max_candidates is None else min(config.max_candidates, C)
    num_valid = jnp.sum(valid, dtype=jnp.int32)
    idx = jnp.nonzero(valid, size=K, fill_value=0)[0].astype(jnp.int32)
    real = jnp.arange(K) < num_valid
    idx = jnp.where(real, idx, idx[0])  # padding repeats the first, as `pad_indices` does
    inputs = ScoreInputs(pts, normals, mask, cands, idx, real, None, k_score, cfg.image_batch,
                         config.max_image_points)  # fmt: skip
    s, good, overflow = scorer.score_traced(smodel, inputs)
    good = good & real
    slot = jnp.where(real, idx, C)  # padding rows fall outside and are dropped
    scores = jnp.full((C,), -jnp.inf, jnp.float32).at[slot].set(
        jnp.where(good, s.astype(jnp.float32), -jnp.inf), mode="drop")  # fmt: skip
    ok = jnp.zeros((C,), bool).at[slot].set(good, mode="drop")
    if scorer.rejects is not None:
        removed[scorer.rejects] = jnp.sum(real & ~good, dtype=jnp.int32)
    top_i, keep, cps, res = _select_rescore(
        scores, ok, cands.poses, cands.widths, pts, std, mask, w_u, num=min(det.num, C),
        geom=geom, reduction=det.reduction,
    )  # fmt: skip
    robust = None
    if samples is not None:
        robust = robust_score(support_quality, samples, cps, mask, kappa=det.kappa,
                              grasp_mask=keep)  # fmt: skip
    order = res.order_after
    pick = lambda a: a[order]
    truncated = {
        "neighbors": cands.num_truncated,
        "candidates": jnp.maximum(num_valid - K, 0).astype(jnp.int32),
        "image_points": overflow.astype(jnp.int32),
    }
    if robust is not None:
        robust = jax.tree.map(pick, robust)
    top = top_i[order]
    return dict(
        keep=keep[order], poses=cands.poses[top], widths=cands.widths[top],
        scores=pick(res.score), scores_uncertainty=pick(res.score_uncertainty),
        uncertainty=pick(res.uncertainty), rank_before=pick(res.rank_before),
        contact_points=pick(cps), n_cropped=pick(res.n_cropped), std_sum=pick(res.std_sum),
        std_mean=pick(res.std_mean), candidate_index=top.astype(jnp.int32),
        num_valid=num_valid, num_scored=jnp.sum(ok, dtype=jnp.int32), removed=removed,
        truncated=truncated, robust=robust,
    )  # fmt: skip


@partial(jax.jit, static_argnames=("graphdef", "sgraph", "config"))
def _program(graphdef, params, sgraph, sstate, view, mask, key, R, w_u, config: ProgramConfig):
    pc = config.perceive
    completion = _completion(graphdef, params, view, mask, key, R, pc)
    smodel = None if sgraph is None else nnx.merge(sgraph, sstate)
    std = completion.std if pc.dropout else jnp.zeros_like(completion.std)
    samples = completion.samples if pc.keep_samples else None
    out = _detection(completion.points, std, samples, key, w_u, smodel, config)
    return ProgramOutput(completion=completion, w_u=w_u, **out)


class GraspProgram:
    """`perceive` of a raw view as one compiled program (see the module's doc).

    model: the completion network (`perception.load_completion`, `models.load_checkpoint`).
    config: a ProgramConfig. scorer_model: a loaded scorer (`scorers.load_scorer`; None
    loads the config's weights or the shipped ones).

      program = GraspProgram(model, ProgramConfig(PerceiveConfig(detect=DetectConfig("pointnet"))))
      perceived = program(cloud, key=0)              # a Perceived, as `perceive` returns
      out = program.run(view, mask, key)             # the jitted core: fixed-shape ProgramOutput

    InputError for a bad config, view or missing scorer weights.
    """

    def __init__(self, model: CompletionNet, config: ProgramConfig = ProgramConfig(), *,
                 scorer_model=None):  # fmt: skip
        if not isinstance(model, CompletionNet):
            raise InputError(f"GraspProgram needs a CompletionNet, got {type(model).__name__}")
        if not isinstance(config, ProgramConfig):
            raise InputError(f"config: expected a ProgramConfig, got {type(config).__name__}")
        det = config.perceive.detect
        self.config = config
        self.graphdef, self.params = nnx.split(model)
        smodel = load_scorer(det.scorer, det.scorer_weights if scorer_model is None
                             else scorer_model)  # fmt: skip
        self.scorer_graph, self.scorer_state = (None, None) if smodel is None else nnx.split(smodel)
        self.w_u = det.applied_weight(config.perceive.dropout)

    def pad_view(self, cloud, key=0) -> tuple[np.ndarray, np.ndarray]:
        """A user's view (M, 3), checked (`validate.check_cloud`), padded to the config's V
        points: (V, 3) float32 and its mask (V,). More than V points: V of them uniformly at
        random (the key's seed), logged."""
        pts = check_cloud(cloud, "cloud", min_points=MIN_POINTS)
        V = self.config.view_points
        if len(pts) > V:
            logger.warning("cloud: %d points, resampled uniformly to the program's %d",
                           len(pts), V)  # fmt: skip
            seed = _key_seed(as_key(key))
            pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), V, replace=False))]
        view = np.zeros((V, 3), np.float32)
        view[: len(pts)] = pts
        return view, np.arange(V) < len(pts)

    def run(self, view, mask, key, up=None) -> ProgramOutput:
        """The compiled program on a padded view (V, 3) and mask (V,) (`pad_view`): key a
        PRNG key or an int seed, up (3,) the up direction in the view's frame (None: z up).
        Asynchronous, as any jitted call; vmap it over views of one size."""
        R = None if up is None else jnp.asarray(up_rotation(up))
        return _program(self.graphdef, self.params, self.scorer_graph, self.scorer_state,
                        jnp.asarray(view, jnp.float32), jnp.asarray(mask, bool), as_key(key),
                        R, jnp.float32(self.w_u), config=self.config)  # fmt: skip

    def __call__(self, cloud, key=0, *, up=None) -> Perceived:
        """`perceive(cloud, model, key, config.perceive, up=up)` through the program: a
        Perceived in the cloud's frame. A truncated size is logged with its count."""
        view, mask = self.pad_view(cloud, key)
        t = time.perf_counter()
        out = jax.device_get(self.run(view, mask, key, up))
        seconds = {"program": time.perf_counter() - t}
        return to_perceived(out, np.asarray(cloud, np.float32), self.config, seconds)


def to_perceived(
    out: ProgramOutput, cloud: np.ndarray, config: ProgramConfig, seconds: dict | None = None
) -> Perceived:
    """A (host) ProgramOutput as `perceive`'s Perceived, its GraspResult holding the kept
    rows; truncations are logged."""
    det = config.perceive.detect
    for name, count in out.truncated.items():
        if int(count):
            logger.warning("grasp program: %d truncated by %s (raise it in ProgramConfig)",
                           int(count), name)  # fmt: skip
    k = int(np.sum(out.keep))
    cut = lambda a, dt=np.float32: np.asarray(a)[:k].astype(dt)
    filters = {name: int(v) for name, v in out.removed.items()}
    valid = int(out.num_valid)
    total = int(det.candidates.num_samples * det.candidates.num_orientations)
    rejects = get_scorer(det.scorer).rejects  # counted in filters, not in the message
    message = removal_message(valid, total, {n: v for n, v in filters.items() if n != rejects})
    rob = {}
    if out.robust is not None and k:
        score = cut(out.robust.score)
        rob = dict(
            robust_score=score,
            robust_mean=cut(out.robust.mean),
            robust_std=cut(out.robust.std),
            robust_rank=np.argsort(np.argsort(-score, kind="stable")).astype(np.int32),
        )
    applied = det.applied_weight(config.perceive.dropout)
    grasps = GraspResult(
        poses=cut(out.poses), widths=cut(out.widths), scores=cut(out.scores),
        scores_uncertainty=cut(out.scores_uncertainty), uncertainty=cut(out.uncertainty),
        rank_before=cut(out.rank_before, np.int32), rank_after=np.arange(k, dtype=np.int32),
        contact_points=cut(out.contact_points), n_cropped=cut(out.n_cropped, np.int32),
        std_sum=cut(out.std_sum), std_mean=cut(out.std_mean),
        w_u=applied if k else 0.0, scorer=det.scorer, reduction=det.reduction,
        filters=filters, message=message, candidate_index=cut(out.candidate_index, np.int32),
        num_candidates=total, num_valid=valid, **rob,
    )  # fmt: skip
    comp = out.completion
    std = np.asarray(comp.std) if config.perceive.dropout else None
    return Perceived(cloud, comp, np.asarray(comp.points), std, grasps, dict(seconds or {}))
