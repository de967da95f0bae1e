"""GPD's grasp candidate search (ten Pas et al., IJRR 2017) in JAX, one jitted pure function.

For one cloud (fixed N, a validity mask): sample S points (farthest point sampling or seeded
random among the valid points), estimate each sample's local frame from the normals of its
neighbours within 1 cm (GPD's `LocalFrame`: the normal is the principal eigenvector of
sum n n^T, the curvature axis the least one, binormal = axis x normal), then try
num_orientations hands about the curvature axis, angles linspace(-pi/2, pi/2) without the
end point, each searched as `candidates_filters.search_hands` describes (finger placement,
deepening, closing region, antipodal label). Every (sample, orientation) is one candidate:
C = S * num_orientations fixed slots, sample-major, with a validity mask and the filter that
removed each invalid one. vmap it over clouds of equal N.

Filters, in order (each removed candidate counted once, under the first that applies):
  sample     the slot has no distinct valid sample (fewer valid points than samples)
  collision  no collision-free finger placement (fingers or palm hit points)
  enclosure  no (or too few) points between the fingers
  aperture   the object is wider than the hand opens: no placement fits because the points
             under the fingertips span more than the opening, or the grasp width lies
             outside [min_aperture, max_aperture] (GPD's filter)
  antipodal  GPD's full-antipodal test fails (config.filter_antipodal; GPD's detector only
             labels candidates this way, its training data generation filters by it)
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.candidates_filters import (
    APERTURE_WIDE,
    COLLISION,
    ENCLOSURE,
    OK,
    compact,
    hand_rotations,
    local_frame,
    normal_moments,
    sample_indices,
    search_consts,
    search_hands,
    slab_ball,
    to_frame,
)
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry, make_pose
from jaxgrasp.ops.normals import estimate_normals, estimate_normals_radius
from jaxgrasp.validate import check_cloud, is_concrete

FILTERS = ("sample", "collision", "enclosure", "aperture", "antipodal")
_CODE = {name: i + 1 for i, name in enumerate(FILTERS)}  # 0 = valid
# Fewer points cannot hold GPD's 2 x 6 antipodal points nor a 16-neighbour normal estimate.
MIN_POINTS = 16
_HIGHEST = jax.lax.Precision.HIGHEST


@dataclass(frozen=True)
class CandidateConfig:
    """GPD's candidate-search parameters; defaults are GPD's (atenpas/gpd cfg/ros_eigen_params.cfg
    and cfg/eigen_params.cfg, src/gpd/candidate/*.cpp)."""

    num_samples: int = 500  # ros_eigen_params.cfg (eigen_params.cfg: 30)
    num_orientations: int = 8  # eigen_params.cfg num_orientations
    num_finger_placements: int = 10  # eigen_params.cfg num_finger_placements
    frame_radius: float = 0.01  # eigen_params.cfg nn_radius (m): LocalFrame neighbourhood
    deepen_hand: bool = True  # eigen_params.cfg deepen_hand
    deepen_step: float = 0.005  # FingerHand::deepenHand DEEPEN_STEP_SIZE (m)
    friction_coeff_deg: float = 20.0  # eigen_params.cfg friction_coeff (degrees)
    min_viable: int = 6  # eigen_params.cfg min_viable (points per side)
    extremal_thresh: float = 0.003  # HandSet::labelHypothesis (m)
    min_closing_points: int = 1  # HandSet::evalHands skips an empty closing region
    filter_antipodal: bool = True  # GPD's detector does not filter (labels only)
    sampling: str = "random"  # GPD: Cloud::subsampleUniformly (pcl::RandomSample); or "fps"
    normals_k: int = 16  # neighbours for estimate_normals when no normals are given
    # or PCA over this radius (m) instead (GPD's normals_radius is 0.03: its normals)
    normals_radius: float | None = None
    max_neighbors: int | None = None  # hand-search points per sample; None = all N (exact)
    sample_batch: int | None = 64  # samples per lax.map step (bounds memory); None = all at once
    # GPD grasp images per lax.map step (scorer "gpd"; ~40 B x points x batch of memory);
    # None: a whole chunk of hands in one vmap; "auto": the backend's (scorers.GPD_IMAGE_BATCH)
    image_batch: int | None | str = "auto"

    def __post_init__(self):
        if self.sampling not in ("fps", "random"):
            raise InputError(
                f"CandidateConfig.sampling must be 'fps' or 'random', got {self.sampling!r}"
            )
        for name in ("num_samples", "num_orientations", "min_viable"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"CandidateConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_finger_placements < 2:
            raise InputError("CandidateConfig.num_finger_placements must be >= 2")
        ib = self.image_batch
        count = isinstance(ib, int) and not isinstance(ib, bool) and ib >= 1
        if not (ib is None or ib == "auto" or count):
            raise InputError(
                f"CandidateConfig.image_batch must be >= 1, None or 'auto', got {ib!r}"
            )
        if self.max_neighbors is not None and self.max_neighbors < 1:
            raise InputError("CandidateConfig.max_neighbors must be >= 1 or None")
        if self.normals_radius is not None and not self.normals_radius > 0:
            raise InputError("CandidateConfig.normals_radius must be > 0 (m) or None")

    @property
    def angles(self) -> np.ndarray:
        """Hand orientations about the curvature axis: GPD's linspace(-pi/2, pi/2, O + 1)[:O]."""
        return np.linspace(-np.pi / 2, np.pi / 2, self.num_orientations + 1)[:-1]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Candidates:
    """C = num_samples * num_orientations grasp candidates of one cloud (leading batch axes
    when vmapped). Frames: the input cloud's; lengths in m.

    poses (C, 4, 4): T_frame_grasp, docs/contracts.md's grasp frame (x approach, y closing, origin
      the TCP between the pad centres); the TCP is centred on the closing-region points when
      the open hand fits there, else at GPD's finger placement (`offsets` says by how much).
    widths (C,): GPD's grasp width, the closing-region points' extent along y.
    valid (C,): passed every filter. reason (C,) int32: 0 valid, else 1 + FILTERS index.
    antipodal (C,): GPD's full-antipodal label (whether or not it was used as a filter).
    rotations (C, 3, 3): GPD's hand frame [approach, binormal, axis] (= the poses' rotation).
    samples (C, 3): the hand frame's origin s; sample_indices (C,) its index in the cloud.
    bottoms, tops, centers (C,): GPD's closing box (x from bottom to top, centred at `center`
      along y), in the hand frame; what `gpd_image.grasp_image` takes.
    offsets (C,): our TCP's shift along y from GPD's center, so that TCP = GPD's position
      (`gpd_hand_frames`) + geom.tcp_depth * approach + offset * binormal; num_closing (C,)
      int32 points in the closing region.
    removed: {filter: () int32} candidates removed by each filter.
    num_truncated (): samples whose hand-search neighbourhood exceeded max_neighbors (their
      hands saw only the first max_neighbors points); 0 when exact.
    geom: the HandGeometry searched with (static).
    """

    poses: Float[Array, "C 4 4"]
    widths: Float[Array, " C"]
    valid: Bool[Array, " C"]
    reason: Int[Array, " C"]
    antipodal: Bool[Array, " C"]
    rotations: Float[Array, "C 3 3"]
    samples: Float[Array, "C 3"]
    sample_indices: Int[Array, " C"]
    bottoms: Float[Array, " C"]
    tops: Float[Array, " C"]
    centers: Float[Array, " C"]
    offsets: Float[Array, " C"]
    num_closing: Int[Array, " C"]
    removed: dict[str, Int[Array, ""]]
    num_truncated: Int[Array, ""]
    geom: HandGeometry = dataclasses.field(metadata={"static": True})


# Slack on the neighbourhood size estimate (m): the estimate (by matrix products) must not
# undercount the hand search's own (by differences) on boundary points.
_COUNT_SLACK = 1e-6


def _prepare_one(s, centred, sq_norms, mask, moments, consts, frame_radius):
    """Local frame and hand-search neighbourhood size (an upper bound) of one sample; the
    distances by |p|^2 + |s|^2 - 2 p.s so that a batch of samples is one matrix product."""
    dot = lambda a, b: jnp.dot(a, b, precision=_HIGHEST)
    d2 = sq_norms + jnp.sum(s * s) - 2.0 * dot(centred, s)
    F = local_frame((mask & (d2 <= frame_radius**2)).astype(jnp.float32), moments)
    along_axis = dot(centred, F[:, 2]) - jnp.dot(s, F[:, 2])
    near = (d2 <= (consts.radius + _COUNT_SLACK) ** 2) & (
        jnp.abs(along_axis) < consts.height + _COUNT_SLACK
    )
    return F, jnp.sum(mask & near).astype(jnp.int32)


def _search_one(s, F, points, normals, mask, consts, max_nb, cos_t, sin_t):
    nbr, u = slab_ball(points, mask, s, F, consts)
    nrm = normals
    if max_nb < points.shape[0]:
        keep, nbr = compact(nbr, max_nb)
        u, nrm = u[keep], normals[keep]
    return search_hands(u, to_frame(nrm, F), nbr, cos_t, sin_t, consts)


def _reasons(res, slot_ok, geom: HandGeometry, config: CandidateConfig):
    """(S, O) int32 filter codes, 0 for valid."""
    width_bad = (res.width > geom.max_aperture) | (res.width < geom.min_aperture)
    steps = [
        (~slot_ok[:, None], "sample"),
        (res.status == APERTURE_WIDE, "aperture"),
        (res.status == COLLISION, "collision"),
        (res.status == ENCLOSURE, "enclosure"),
        (width_bad, "aperture"),
    ]
    if config.filter_antipodal:
        steps.append((~res.antipodal, "antipodal"))
    reason = jnp.zeros(res.status.shape, jnp.int32)
    for hit, name in reversed(steps):  # the first failing step wins
        reason = jnp.where(hit, _CODE[name], reason)
    return reason


def _check_arrays(points, normals, mask):
    points = jnp.asarray(points, jnp.float32)
    normals = jnp.asarray(normals, jnp.float32)
    mask = jnp.asarray(mask, bool)
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise InputError(f"points: expected shape (N, 3) with N > 0, got {points.shape}")
    if normals.shape != points.shape or mask.shape != points.shape[:1]:
        raise InputError(f"normals {normals.shape} / mask {mask.shape} do not match points")
    return points, normals, mask


def _map(f, xs, batch: int | None):
    """f over the leading axis: one vmap (batch None) or lax.map in batches of `batch`."""
    return jax.vmap(f)(xs) if batch is None else jax.lax.map(f, xs, batch_size=batch)


def _angles(config: CandidateConfig):
    a = config.angles
    return jnp.asarray(np.cos(a), jnp.float32), jnp.asarray(np.sin(a), jnp.float32)


def _prepare(points, normals, mask, key, sample_idx, config: CandidateConfig, geom: HandGeometry):
    """Samples, their local frames and slab-ball sizes: (S,) idx, (S,) slot_ok, (S, 3, 3), (S,)."""
    if key is None:
        key = jax.random.PRNGKey(0)
    consts = search_consts(geom, config)
    if sample_idx is None:
        idx, slot_ok = sample_indices(points, mask, config.num_samples, config.sampling, key)
    else:
        idx = jnp.asarray(sample_idx, jnp.int32)
        slot_ok = mask[idx]
    centred = points - jnp.sum(points * mask[:, None], axis=0) / jnp.maximum(jnp.sum(mask), 1)
    sq_norms = jnp.sum(centred * centred, axis=-1)
    moments = normal_moments(normals)
    one = lambda s: _prepare_one(s, centred, sq_norms, mask, moments, consts, config.frame_radius)
    frames, sizes = _map(one, centred[idx], config.sample_batch)
    return idx, slot_ok, frames, sizes


def _search(points, normals, mask, idx, slot_ok, frames, sizes, max_nb, config, geom):
    consts = search_consts(geom, config)
    cos_t, sin_t = _angles(config)
    one = lambda sF: _search_one(*sF, points, normals, mask, consts, max_nb, cos_t, sin_t)
    res = _map(one, (points[idx], frames), config.sample_batch)
    cands = _assemble(res, idx, slot_ok, frames, points, geom, config)
    truncated = jnp.sum(slot_ok & (sizes > max_nb)).astype(jnp.int32)
    return dataclasses.replace(cands, num_truncated=truncated)


@functools.partial(jax.jit, static_argnames=("config", "geom"))
def generate_candidates(
    points: Float[ArrayLike, "N 3"],
    normals: Float[ArrayLike, "N 3"],
    mask: Bool[ArrayLike, " N"],
    key: PRNGKeyArray | None = None,
    sample_idx: Int[ArrayLike, " S"] | None = None,
    config: CandidateConfig = CandidateConfig(),
    geom: HandGeometry = ROBOTIQ_2F85,
) -> Candidates:
    """GPD's candidate search on one cloud: a pure jitted function, vmap-able over clouds.

    points, normals (N, 3): the cloud (m) and unit normals pointing out of the object (GPD
    orients them toward the camera); mask (N,): valid points. key: for random sampling
    (None = PRNGKey(0)). sample_idx (S,): sample these cloud points instead (e.g. another
    detector's samples; C = S * O then). Each sample's hand search sees config.max_neighbors
    points of its neighbourhood (None = all N, exact; `num_truncated` counts samples that
    had more).
    Shapes are checked at trace time, nothing else (`grasp_candidates` checks user input and
    picks the smallest exact max_neighbors). Returns `Candidates` with C = S * O slots.
    """
    points, normals, mask = _check_arrays(points, normals, mask)
    prep = _prepare(points, normals, mask, key, sample_idx, config, geom)
    n = points.shape[0]
    max_nb = n if config.max_neighbors is None else min(config.max_neighbors, n)
    return _search(points, normals, mask, *prep, max_nb, config, geom)


_prepare_jit = jax.jit(_prepare, static_argnames=("config", "geom"))
_search_jit = jax.jit(_search, static_argnames=("max_nb", "config", "geom"))


def neighbourhood_bucket(largest: int, n: int) -> int:
    """The hand-search size for a largest neighbourhood of `largest` points among n: the next
    of 256, 384, 512, 768, 1024, ... (steps of about sqrt 2, so few distinct compiled shapes
    and at most ~40% padding), at most n."""
    size, step = 256, 0
    while size < largest:
        size = size * 3 // 2 if step % 2 == 0 else size * 4 // 3
        step += 1
    return min(size, n)


def _assemble(res, idx, slot_ok, frames, points, geom, config) -> Candidates:
    S, O = res.status.shape  # noqa: E741 (samples, orientations)
    rot = hand_rotations(frames, config.angles)
    samples = jnp.broadcast_to(points[idx][:, None, :], (S, O, 3))
    local_tcp = jnp.stack(
        [res.top - geom.pad / 2.0, res.center + res.shift, jnp.zeros_like(res.top)], axis=-1
    )
    tcp = samples + jnp.einsum("soij,soj->soi", rot, local_tcp, precision=_HIGHEST)
    reason = _reasons(res, slot_ok, geom, config)
    flat = lambda a: a.reshape((S * O,) + a.shape[2:])
    removed = {name: jnp.sum(reason == _CODE[name]).astype(jnp.int32) for name in FILTERS}
    return Candidates(
        poses=flat(make_pose(rot, tcp)),
        widths=flat(res.width),
        valid=flat(reason == 0),
        reason=flat(reason),
        antipodal=flat(res.antipodal & (res.status == OK)),
        rotations=flat(rot),
        samples=flat(samples),
        sample_indices=flat(jnp.broadcast_to(idx[:, None], (S, O))),
        bottoms=flat(res.bottom),
        tops=flat(res.top),
        centers=flat(res.center),
        offsets=flat(res.shift),
        num_closing=flat(res.num_closing),
        removed=removed,
        num_truncated=jnp.zeros((), jnp.int32),
        geom=geom,
    )


def estimate_cloud_normals(
    points: Float[ArrayLike, "N 3"],
    mask: Bool[ArrayLike, " N"] | None = None,
    viewpoint: Float[ArrayLike, " 3"] | None = None,
    k: int = CandidateConfig.normals_k,
    radius: float | None = None,
) -> Float[Array, "N 3"]:
    """Unit normals for the candidate search (`ops.estimate_normals`, k neighbours; or with
    `radius` (m) `ops.estimate_normals_radius`, GPD's estimate at 0.03), facing `viewpoint`
    (the camera) when given, else away from the cloud's centroid."""
    if radius is not None:
        return estimate_normals_radius(points, radius, mask=mask, viewpoint=viewpoint)[0]
    return estimate_normals(points, k=k, mask=mask, viewpoint=viewpoint)[0]


def grasp_candidates(
    points: Float[ArrayLike, "N 3"],
    normals: Float[ArrayLike, "N 3"] | None = None,
    mask: Bool[ArrayLike, " N"] | None = None,
    viewpoint: Float[ArrayLike, " 3"] | None = None,
    key: PRNGKeyArray | None = None,
    sample_idx: Int[ArrayLike, " S"] | None = None,
    config: CandidateConfig = CandidateConfig(),
    geom: HandGeometry = ROBOTIQ_2F85,
) -> Candidates:
    """GPD's grasp candidates of a cloud given in meters, with the user-facing checks.

    Raises InputError for a malformed cloud (see `validate.check_cloud`), fewer than
    MIN_POINTS valid points, or normals of the wrong shape. Normals are estimated
    (`estimate_cloud_normals`) when not given. key defaults to PRNGKey(0). The search itself
    is `search_candidates`.
    """
    pts = check_cloud(points, "points", min_points=MIN_POINTS)
    m = np.ones(len(pts), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (len(pts),):
        raise InputError(f"mask: expected shape ({len(pts)},), got {m.shape}")
    if m.sum() < MIN_POINTS:
        raise InputError(f"points: {int(m.sum())} valid point(s), at least {MIN_POINTS} needed")
    if normals is None:
        normals = estimate_cloud_normals(pts, m, viewpoint, k=min(config.normals_k, len(pts)),
                                         radius=config.normals_radius)  # fmt: skip
    elif np.shape(normals) != pts.shape:
        raise InputError(f"normals: expected shape {pts.shape}, got {np.shape(normals)}")
    if key is None:
        key = jax.random.PRNGKey(0)
    if sample_idx is not None:
        sample_idx = np.asarray(sample_idx)
        if (
            sample_idx.ndim != 1
            or len(sample_idx) == 0
            or not np.issubdtype(sample_idx.dtype, np.integer)
        ):
            raise InputError("sample_idx: expected a non-empty 1-D array of point indices")
        if sample_idx.min() < 0 or sample_idx.max() >= len(pts):
            raise InputError(f"sample_idx: indices must lie in [0, {len(pts)})")
    return search_candidates(pts, normals, m, key, sample_idx, config, geom)


def search_candidates(
    points: Float[ArrayLike, "N 3"],
    normals: Float[ArrayLike, "N 3"],
    mask: Bool[ArrayLike, " N"],
    key: PRNGKeyArray,
    sample_idx: Int[ArrayLike, " S"] | None = None,
    config: CandidateConfig = CandidateConfig(),
    geom: HandGeometry = ROBOTIQ_2F85,
) -> Candidates:
    """`grasp_candidates` on checked inputs (float32 points (N, 3) with at least MIN_POINTS
    valid, unit normals (N, 3), mask (N,) bool, a key): no checks here. With
    config.max_neighbors None, the hand search sees each sample's whole neighbourhood
    (exact), padded to `neighbourhood_bucket` of the largest one (one extra host sync)."""
    if config.max_neighbors is not None:
        return generate_candidates(points, normals, mask, key, sample_idx, config=config,
                                   geom=geom)  # fmt: skip
    arrays = _check_arrays(points, normals, mask)
    prep = _prepare_jit(*arrays, key, sample_idx, config=config, geom=geom)
    max_nb = neighbourhood_bucket(int(jnp.max(prep[3])), len(points))
    return _search_jit(*arrays, *prep, max_nb=max_nb, config=config, geom=geom)


def gpd_hand_frames(cands: Candidates) -> tuple[Float[Array, "C 3"], Float[Array, "C 3 3"]]:
    """GPD's (position, rotation) of each candidate, as GPD reports its hands:
    position = sample + R [bottom, center, 0] (the hand base at GPD's finger placement, before
    our re-centring), rotation columns [approach, binormal, axis]. Compare with GPD's own
    candidates (reference_runs/grasps columns p, a, b, h)."""
    local = jnp.stack([cands.bottoms, cands.centers, jnp.zeros_like(cands.bottoms)], axis=-1)
    pos = cands.samples + jnp.einsum("...ij,...j->...i", cands.rotations, local, precision=_HIGHEST)
    return pos, cands.rotations


def explain(cands: Candidates) -> str:
    """One line: how many candidates are valid and what removed the others (largest first)."""
    if not is_concrete(cands.valid) or cands.valid.ndim != 1:
        raise InputError("explain: pass the Candidates of one cloud, outside jit")
    total, valid = int(cands.valid.shape[0]), int(np.sum(np.asarray(cands.valid)))
    return removal_message(valid, total, cands.removed)


def removal_message(valid: int, total: int, removed: dict) -> str:
    """`explain`'s line from the counts: valid of total, then each filter's removals
    (largest first)."""
    counts = {k: int(v) for k, v in removed.items()}
    parts = [f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]) if v]
    why = f"; removed by {', '.join(parts)}" if parts else ""
    return f"{valid} of {total} candidates valid{why}"
