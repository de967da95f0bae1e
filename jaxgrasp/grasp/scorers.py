"""The grasp scorers by name: how each scores candidates, where its weights come from, and
the paper's W_u for its score's scale.

  antipodal  `antipodal.antipodal_quality_poses`, in [0, 1], no weights.
  gpd        GPD's 15-channel images (`gpd_images.hand_images`) and its LeNet with GPD's
             trained conv weights ($JAXGRASP_GPD_ROOT) and dense weights trained here
             (checkpoints/grasp_gpd); score logit[1] - logit[0]. The image points are the
             whole cloud (GPD: those within 0.10 m of the sample; the image volume lies within
             that radius except at its far corners). The shadow channels come from the camera
             position (`gpd_images.gpd_shadow` of the whole cloud as one neighbourhood);
             without a camera they are empty.
  pointnet   PointNetGPD (`pointnet.pointnet_score`) on the points of the closing region at
             the hand's maximum opening (`gripper.closing_region`), weights from
             checkpoints/grasp_pointnet; candidates with fewer than MIN_REGION_POINTS points
             there are rejected as PointNetGPD does (counted in filters["pointnet_points"]).

A learned scorer without its weights file is an InputError naming the file: never random
weights. `register_scorer` adds a scorer of your own; `detect_grasps` then takes its name.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.antipodal import antipodal_quality_poses
from jaxgrasp.grasp.buckets import MIN_BUCKET, bucket
from jaxgrasp.grasp.gpd_images import (
    gpd_shadow,
    grasp_images,
    hand_images,
    point_counts,
    quarter_octave,
)
from jaxgrasp.grasp.gpd_net import GPDLeNet, gpd_score, load_dense_weights, load_gpd_conv_weights
from jaxgrasp.grasp.gripper import closing_region
from jaxgrasp.grasp.pointnet import (
    MIN_REGION_POINTS,
    N_POINTS,
    PointNetGPD,
    crop_to_grippers,
    load_weights,
    pointnet_score,
)

# "Measuring Uncertainty in Shape Completion to Improve Grasp Quality" (2024), Algorithm 1:
W_U_GPD = 1e5  # W_u for GPD scores (CNN logit differences, hundreds to thousands)
W_U_PROB = 0.1  # W_u for scores in [0, 1] (PointNetGPD probabilities)
# W_u by rule (docs/calibration.md, "The W_u rule"): the exchange rate between U and S of a
# logistic model of success on both (centred within each placement, standardised), fitted on
# per-grasp outcomes of YCB train and val objects only (`eval/w_u_rule.py`), for the paper's
# U (point std summed over the closing region). For both learned scorers U did not lower
# the odds of success there (its coefficient was >= 0), so the rule gives W_u = 0.
W_U_RULE_GPD = 0.0
W_U_RULE_POINTNET = 0.0
# The names `DetectConfig.w_u` and `--w-u` take besides a number.
W_U_NAMES = ("paper", "rule")
POINTNET_FILTER = "pointnet_points"  # filters key: too few points for PointNetGPD
_CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
# GPD grasp images per lax.map step by JAX backend (CandidateConfig.image_batch "auto"); a
# backend not listed images each chunk of `gpd_images.HAND_CHUNK` hands in one vmap. On a CPU
# wider steps gain nothing (a mug view: 1.7-1.9 s with 32, 1.9-2.8 s with 128 or 512), and 16
# took 5-10% less than 32 on four of GPD's views (2-core CPU, 2026-12-24, best of 5 each,
# interleaved: baseball 2.82 / 3.05 s, gelatin box 2.25 / 2.50, clamp 2.04 / 2.16, chips can
# 3.37 / 3.62; 8 was level with 16); on a GPU each step is a loop of small kernels, and a
# whole chunk in one vmap took the gpd stage 11% under 32 per step (H100, 2026-12-15,
# bench/grasp.py --image-batch 32). The images are the same bits at any batch. With no
# shadow and a whole chunk per vmap, `_score_gpd` images every hand in one call.
GPD_IMAGE_BATCH = MappingProxyType({"cpu": 16})


@dataclasses.dataclass(frozen=True)
class ScoreInputs:
    """What a scorer sees of one cloud (all in its frame, meters).

    points (N, 3), normals (N, 3) and mask (N,) (False: padding); cands: the Candidates;
    idx (K,) the candidate slots to score (padded, `buckets.pad_indices`) and real (K,)
    which of them are real; camera (3,) or None; key: for the scorer's own draws;
    image_batch: `CandidateConfig.image_batch`. max_image_points: for a scorer's `traced`
    function (gpd: each image's points compacted to this many, None: the whole cloud).
    """

    points: jax.Array
    normals: jax.Array
    mask: np.ndarray
    cands: object
    idx: np.ndarray
    real: np.ndarray
    camera: np.ndarray | None
    key: jax.Array
    image_batch: int | None | str
    max_image_points: int | None = None


@dataclasses.dataclass(frozen=True)
class Scorer:
    """One grasp scorer.

    score(model, inputs: ScoreInputs) -> (scores (K,), scored (K,) bool): a candidate not
    scored (too few points, ...) is dropped. load(path) -> model, or None for a scorer with
    no weights. weights: the default weights file. w_u: the paper's W_u for this score's
    scale. model_type: the loaded model's class. rejects: the `filters` key counting the
    candidates the scorer refused, if it refuses any. weights_kind: how error messages name
    the weights file. w_u_rule: W_u by the fitted rule (None: no rule fitted for it).
    """

    name: str
    score: Callable
    w_u: float
    load: Callable[[Path], object] | None = None
    weights: Path | None = None
    model_type: type | None = None
    rejects: str | None = None
    weights_kind: str = "weights"
    w_u_rule: float | None = None
    traced: Callable | None = None

    def score_traced(self, model, inputs: ScoreInputs):
        """(scores (K,), scored (K,), overflow ()) inside jit: `traced`, else `score`."""
        if self.traced is not None:
            return self.traced(model, inputs)
        s, ok = self.score(model, inputs)
        return s, ok, jnp.zeros((), jnp.int32)


_REGISTRY: dict[str, Scorer] = {}
SCORERS: Mapping[str, Scorer] = MappingProxyType(_REGISTRY)


def register_scorer(scorer: Scorer) -> Scorer:
    """Add (or replace) a scorer under its name."""
    _REGISTRY[scorer.name] = scorer
    return scorer


def get_scorer(name: str) -> Scorer:
    """The registered scorer `name`; InputError naming the known ones otherwise."""
    if name not in _REGISTRY:
        raise InputError(f"scorer: unknown {name!r}; expected one of {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def default_w_u(scorer: str) -> float:
    """The paper's W_u for a scorer's name ("gpd" W_U_GPD; "pointnet", "antipodal" W_U_PROB)."""
    return get_scorer(scorer).w_u


def named_w_u(scorer: str, name: str) -> float:
    """W_u of a scorer by name: "paper" (the paper's value) or "rule" (the fitted rule's)."""
    sc = get_scorer(scorer)
    if name == "paper":
        return sc.w_u
    if name == "rule":
        if sc.w_u_rule is None:
            fitted = [n for n, x in _REGISTRY.items() if x.w_u_rule is not None]
            raise InputError(f"w_u: no W_u rule is fitted for the scorer {scorer!r} (it is "
                             f"for {', '.join(fitted)}); give a number or 'paper'")  # fmt: skip
        return sc.w_u_rule
    raise InputError(f"w_u: expected a number >= 0 or one of {', '.join(W_U_NAMES)}, "
                     f"got {name!r}")  # fmt: skip


def load_scorer(scorer: str, weights: str | os.PathLike | object | None = None):
    """The model of a scorer (None for one without weights, such as "antipodal").

    weights: a weights file (gpd: `gpd_net.save_dense_weights`' npz of ip1/ip2, GPD's conv
    layers then come from $JAXGRASP_GPD_ROOT; pointnet: `pointnet.save_weights`' npz), an
    already loaded model, or None for the scorer's shipped weights. InputError when the file
    is missing: a learned scorer never runs on random weights.
    """
    s = get_scorer(scorer)
    if s.load is None:
        return None
    if s.model_type is not None and isinstance(weights, nnx.Module):
        if not isinstance(weights, s.model_type):
            raise InputError(f"scorer {scorer!r} needs a {s.model_type.__name__}, "
                             f"got {type(weights).__name__}")  # fmt: skip
        return weights
    path = Path(weights) if weights is not None else s.weights
    if path is None or not path.is_file():
        raise InputError(
            f"{scorer} scorer: trained {s.weights_kind} file {path} not found; train them "
            "(train/train_grasp_scorer.py) or pass --scorer-weights PATH"
        )
    return s.load(path)


# ---------------------------------------------------------------------------- antipodal


def _score_antipodal(model, x: ScoreInputs):
    poses = x.cands.poses[x.idx]
    return antipodal_quality_poses(x.points, x.normals, x.mask, poses, x.real, x.cands.geom), x.real


# ---------------------------------------------------------------------------------- gpd


def gpd_shadow_points(points, camera, key) -> tuple[np.ndarray, np.ndarray]:
    """GPD's shadow of the whole cloud seen from `camera`, padded: (S, 3), (S,) mask."""
    if camera is None:
        return np.zeros((MIN_BUCKET, 3), np.float32), np.zeros(MIN_BUCKET, bool)
    seed = int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))
    shadow = gpd_shadow(points, np.asarray(camera)[None], seed=seed).astype(np.float32)
    size = bucket(len(shadow))
    out = np.zeros((size, 3), np.float32)
    out[: len(shadow)] = shadow
    return out, np.arange(size) < len(shadow)


def resolve_image_batch(setting) -> int | None:
    """CandidateConfig.image_batch resolved for the default backend."""
    return GPD_IMAGE_BATCH.get(jax.default_backend()) if setting == "auto" else setting


def gpd_hand_images(points, normals, mask, camera, key, hands, image_batch="auto"):
    """GPD's images of `hands` (rotations, samples, bottoms, centers) as the detector makes
    them: the cloud's points under `mask`, its shadow seen from `camera` (None: no shadow, a
    complete cloud), padded (`gpd_shadow_points`)."""
    shadow, shadow_mask = gpd_shadow_points(np.asarray(points)[np.asarray(mask)], camera, key)
    return hand_images(points, normals, mask, shadow, shadow_mask, *hands,
                       batch_size=resolve_image_batch(image_batch))  # fmt: skip


@functools.partial(jax.jit, static_argnames=("graphdef", "max_points"))
def _gpd_one_call(graphdef, state, points, normals, mask, hands, max_points: int):
    """A complete cloud's GPD scores of all `hands` in one call: images (every hand in one
    vmap, its volume's points compacted to max_points) and LeNet."""
    shadow, shadow_mask = gpd_shadow_points(None, None, None)
    images = grasp_images(points, normals, mask, shadow, shadow_mask, *hands,
                          max_points=max_points)  # fmt: skip
    logits = nnx.merge(graphdef, state)(images)
    return logits[:, 1] - logits[:, 0]


def _score_gpd(model, x: ScoreInputs):
    c, i = x.cands, x.idx
    hands = (c.rotations[i], c.samples[i], c.bottoms[i], c.centers[i])
    if x.camera is None and resolve_image_batch(x.image_batch) is None:
        # No shadow and all of a chunk's hands in one vmap anyway (an accelerator's
        # default): one call for every hand, its size the fullest volume's (one host sync),
        # instead of `hand_images`' chunks sized by their own fullest volumes, whose host
        # work left an H100 idle for half of the 157 ms it took to score 1586 hands.
        counts = np.asarray(point_counts(x.points, x.mask, *hands))
        size = min(quarter_octave(counts.max(initial=0)), int(np.shape(x.points)[0]))
        return _gpd_one_call(*nnx.split(model), x.points, x.normals, x.mask, hands, size), x.real
    images = gpd_hand_images(x.points, x.normals, x.mask, x.camera, x.key, hands,
                             x.image_batch)  # fmt: skip
    return gpd_score(model, images), x.real


def _score_gpd_traced(model, x: ScoreInputs):
    """`_score_gpd` inside jit, for a complete cloud (no camera, so no shadow): each hand's
    image from its volume's points compacted to x.max_image_points (the same bits unless a
    volume holds more; those hands are counted)."""
    c, i = x.cands, x.idx
    hands = (c.rotations[i], c.samples[i], c.bottoms[i], c.centers[i])
    shadow, shadow_mask = gpd_shadow_points(None, None, None)
    images = grasp_images(x.points, x.normals, x.mask, shadow, shadow_mask, *hands,
                          batch_size=resolve_image_batch(x.image_batch),
                          max_points=x.max_image_points)  # fmt: skip
    logits = model(images)
    overflow = jnp.zeros((), jnp.int32)
    if x.max_image_points is not None:
        counts = point_counts(x.points, x.mask, *hands)
        overflow = jnp.sum(x.real & (counts > x.max_image_points), dtype=jnp.int32)
    return logits[:, 1] - logits[:, 0], x.real, overflow


def _load_gpd(path: Path) -> GPDLeNet:
    model = GPDLeNet(nnx.Rngs(0))
    load_gpd_conv_weights(model)  # GPD's conv1/conv2 (and its ip1 bias / ip2, replaced next)
    load_dense_weights(model, path)
    return model


# ----------------------------------------------------------------------------- pointnet


def _score_pointnet(model, x: ScoreInputs):
    geom = x.cands.geom
    region = closing_region(geom, geom.max_aperture)
    crops, masks = crop_to_grippers(x.points, x.cands.poses[x.idx], region, N_POINTS, x.key,
                                    point_mask=x.mask)  # fmt: skip
    enough = jnp.sum(masks, axis=1) >= MIN_REGION_POINTS
    return pointnet_score(model, crops, enough), enough


register_scorer(Scorer("antipodal", _score_antipodal, W_U_PROB))
register_scorer(Scorer("gpd", _score_gpd, W_U_GPD, load=_load_gpd,
                       weights=_CHECKPOINTS / "grasp_gpd" / "dense.npz",  # save_dense_weights
                       model_type=GPDLeNet, weights_kind="dense (ip1/ip2) weights",
                       w_u_rule=W_U_RULE_GPD, traced=_score_gpd_traced))  # fmt: skip
register_scorer(Scorer("pointnet", _score_pointnet, W_U_PROB, load=load_weights,
                       weights=_CHECKPOINTS / "grasp_pointnet" / "weights.npz",  # save_weights
                       model_type=PointNetGPD, rejects=POINTNET_FILTER,
                       w_u_rule=W_U_RULE_POINTNET))  # fmt: skip
