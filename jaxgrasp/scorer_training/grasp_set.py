"""Labelled grasp sets for training and testing the learned grasp scorers.

`build_grasp_set`: for each object, partial views (`shards.draw_view`: the wrist camera, table
removal, segmentation) give two clouds, the partial one (FPS to 2048 points, the completion
network's input) and the complete one (8192 surface samples, the completion's output size);
GPD's candidate search (`grasp_candidates`, the antipodal filter off so that both classes
occur) runs on each, and every kept candidate is labelled against the full posed mesh
(`labels.label_grasps`). Each candidate's inputs are stored as the scorers see them:
PointNetGPD's gripper-frame crop (`pointnet.crop_to_grippers`, 500 points) and GPD's ip1 input
(the 7200 features of its trained conv1/conv2 applied to the 15-channel image of `gpd_images`).
`cached_grasp_set` keeps a built set as .npz; `training_objects` / `test_objects` name the
objects of each split.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zlib
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from jaxgrasp.errors import InputError
from jaxgrasp.grasp.candidates import CandidateConfig, estimate_cloud_normals, grasp_candidates
from jaxgrasp.grasp.gpd_image import ImageGeometry, grasp_image
from jaxgrasp.grasp.gpd_images import gpd_shadow
from jaxgrasp.grasp.gpd_net import GPDLeNet, load_gpd_conv_weights
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, HandGeometry, closing_region
from jaxgrasp.grasp.pointnet import (
    MIN_REGION_POINTS,
    N_POINTS,
    POINTNETGPD_REGION,
    crop_to_grippers,
)
from jaxgrasp.scorer_training.labels import LabelConfig, label_grasps

PARTIAL_POINTS = 2048  # the completion network's input (2048 points in)
COMPLETE_POINTS = 8192  # its output (8192 out)
GPD_IMAGE = ImageGeometry()  # GPD's 15-channel image volume
# Padded sizes of the per-grasp point sets of `gpd_images` (few distinct compiled shapes).
_BUCKETS = (256, 1024, 4096, 16384, 65536, 262144)


@dataclass(frozen=True)
class GraspSetConfig:
    """How `build_grasp_set` draws views and candidates."""

    views_per_object: int = 2
    clouds: tuple[str, ...] = ("partial", "complete")
    num_samples: int = 32  # GPD samples per cloud (x 8 orientations)
    max_grasps: int = 48  # candidates kept per cloud (a seeded subset of the valid ones)
    n_points: int = N_POINTS  # PointNetGPD input points
    # PointNetGPD's crop box: "closing" = the hand's closing region at its maximum opening
    # (`gripper.closing_region`, what `pipeline.detect_grasps` crops), "pointnetgpd" =
    # upstream's training box (`pointnet.POINTNETGPD_REGION`).
    pointnet_region: str = "closing"
    # GPD's shadow on complete clouds from the view's camera; False leaves it empty, as
    # `pipeline.detect_grasps` does for a completed cloud (no camera_position).
    complete_shadow: bool = False
    gpd: bool = True  # also GPD's conv features (needs the conv weights)
    seed: int = 0

    def __post_init__(self):
        if self.pointnet_region not in ("closing", "pointnetgpd"):
            raise InputError("GraspSetConfig.pointnet_region: 'closing' or 'pointnetgpd'")
        if not set(self.clouds) <= {"partial", "complete"} or not self.clouds:
            raise InputError("GraspSetConfig.clouds: a subset of ('partial', 'complete')")


def _key(seed: int, *parts) -> int:
    return zlib.crc32("/".join(map(str, (seed, *parts))).encode())


def _bucket(n: int) -> int:
    return next((b for b in _BUCKETS if b >= n), n)


def pad_to(a: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """`a` zero-padded along its first axis to `size` rows, and which rows are real (size,)."""
    out = np.zeros((size,) + a.shape[1:], a.dtype)
    out[: len(a)] = a
    return out, np.arange(size) < len(a)


def _in_volume(p, rots, samples, bottoms, centers, geom: ImageGeometry, margin: float):
    """(G, n) whether each point may lie in each grasp's image volume (a superset by `margin`
    of `grasp_image`'s strict crop, so no float32 rounding can drop a point)."""
    local = np.einsum("gji,gnj->gni", rots, p[None] - samples[:, None])  # R^T (p - s)
    x, y, z = local[..., 0], local[..., 1] - centers[:, None], local[..., 2]
    lo = bottoms[:, None] - margin
    return (
        (x > lo)
        & (x < lo + geom.volume_depth + 2 * margin)
        & (np.abs(y) < geom.volume_width / 2 + margin)
        & (np.abs(z) < geom.volume_height + margin)
    )


def _compact(keep, *arrays):
    """Per grasp, the kept rows of each (n, 3) array in their original order, padded to a
    bucket: the (G, size, 3) arrays and the (G, size) validity mask."""
    size = _bucket(max(int(keep.sum(axis=1).max(initial=0)), 1))
    n = keep.shape[1]
    if n < size:  # pad with unused rows so that every grasp gets `size` slots
        keep = np.pad(keep, ((0, 0), (0, size - n)))
        arrays = [np.concatenate([a, np.zeros((size - n, 3), a.dtype)]) for a in arrays]
    order = np.argsort(~keep, axis=1, kind="stable")[:, :size]
    return [a[order] for a in arrays] + [np.take_along_axis(keep, order, axis=1)]


@partial(jax.jit, static_argnames=("geom",))
def _images(points, normals, mask, shadow, shadow_mask, rots, samples, bottoms, centers, geom):
    return jax.vmap(partial(grasp_image, geom=geom))(
        points, normals, mask, shadow, shadow_mask, rots, samples, bottoms, centers
    )


def gpd_images(points, normals, shadow, cands, idx, geom: ImageGeometry = GPD_IMAGE, chunk=16):
    """GPD's 15-channel images (len(idx), 60, 60, 15) uint8 of candidates `idx` of a cloud.

    points, normals (N, 3): the cloud the candidates came from (m, outward unit normals);
    shadow (S, 3): its shadow points (`gpd_shadow`, one set for the cloud where GPD makes one
    per sample from its neighbourhood; S = 0 for none). A grasp sees the points within
    0.10 m of its sample (GPD's neighbourhood). Each grasp gets only the points and shadow
    points near its image volume, in the cloud's order (the image is then exactly the same,
    and a few ms), and `chunk` grasps go through one vmapped `grasp_image`.
    """
    pts, nrm = np.asarray(points, np.float32), np.asarray(normals, np.float32)
    sh = np.asarray(shadow, np.float32).reshape(-1, 3)
    hands = [
        np.asarray(a, np.float32)[idx]
        for a in (cands.rotations, cands.samples, cands.bottoms, cands.centers)
    ]
    size = geom.image_size
    out = np.zeros((len(idx), size, size, geom.num_channels), np.uint8)
    for i in range(0, len(idx), chunk):
        h = [pad_to(a[i : i + chunk], chunk)[0] for a in hands]
        real = (np.arange(chunk) < len(idx) - i)[:, None]  # padding rows see nothing
        near = np.sum((pts[None] - h[1][:, None]) ** 2, axis=-1) <= geom.shadow_length**2
        keep = real & near & _in_volume(pts, *h, geom, margin=1e-3)
        p, n, mask = _compact(keep, pts, nrm)
        q, qmask = _compact(real & _in_volume(sh, *h, geom, margin=1e-3), sh)
        img = np.asarray(_images(p, n, mask, q, qmask, *h, geom=geom))
        out[i : i + chunk] = img[: len(idx) - i]
    return out


@nnx.jit
def _conv_features(model: GPDLeNet, images):
    return model.features(images)


def gpd_features(model: GPDLeNet, images, batch: int = 64) -> np.ndarray:
    """GPD's ip1 inputs (n, 7200) float32 of uint8 images, in batches of `batch`."""
    n = len(images)
    feats = np.zeros((n, 7200), np.float32)
    for i in range(0, n, batch):
        chunk, _ = pad_to(np.asarray(images[i : i + batch]), batch)
        feats[i : i + batch] = np.asarray(_conv_features(model, chunk))[: min(batch, n - i)]
    return feats


def _region_box_counts(points, poses, widths, geom: HandGeometry) -> np.ndarray:
    """Points inside the box of the 8 contact points (Algorithm 1's crop) per grasp (G,)."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    local = np.einsum("gji,gnj->gni", R, points[None] - t[:, None])  # R^T (p - t)
    half = np.stack(
        [np.full(len(widths), geom.pad / 2), widths / 2, np.full(len(widths), geom.hand_height)],
        axis=-1,
    )
    return np.sum(np.all(np.abs(local) <= half[:, None], axis=-1), axis=1)


def cloud_grasps(
    points,
    camera,
    mesh_world,
    cfg: GraspSetConfig,
    tag,
    gpd_model=None,
    geom: HandGeometry = ROBOTIQ_2F85,
    view_normals: bool = True,
    shadow_camera=None,
) -> dict:
    """Candidates of one cloud (world frame, m), their labels against `mesh_world` and the
    scorers' inputs; `tag` (a tuple) seeds every random choice. Normals face `camera` when
    `view_normals` (else away from the centroid); GPD's shadow is seen from `shadow_camera`
    (None: no shadow). Arrays of length G."""
    seed = _key(cfg.seed, *tag)
    rng = np.random.default_rng(seed)
    viewpoint = camera if view_normals else None
    normals = np.asarray(estimate_cloud_normals(points, None, viewpoint))
    region = POINTNETGPD_REGION
    if cfg.pointnet_region == "closing":
        region = closing_region(geom, geom.max_aperture)
    cc = CandidateConfig(num_samples=cfg.num_samples, filter_antipodal=False)
    cands = grasp_candidates(points, normals, key=jax.random.PRNGKey(seed), config=cc, geom=geom)
    idx = np.flatnonzero(np.asarray(cands.valid))
    if len(idx) > cfg.max_grasps:
        idx = np.sort(rng.choice(idx, cfg.max_grasps, replace=False))
    poses, widths = np.asarray(cands.poses)[idx], np.asarray(cands.widths)[idx]
    lab = label_grasps(mesh_world, poses, geom, LabelConfig())
    out = dict(
        poses=poses.astype(np.float32),
        widths=widths,
        gpd=lab.gpd,
        level=lab.level,
        canny=lab.canny,
        pointnet_class=lab.pointnet_class,
        collides=lab.collides,
        antipodal_cloud=np.asarray(cands.antipodal)[idx],
        n_box=_region_box_counts(points, poses, widths, geom),
    )
    if len(idx) == 0:
        out["crops"] = np.zeros((0, cfg.n_points, 3), np.float16)
        out["n_region"] = np.zeros(0, np.int64)
        if gpd_model is not None:
            out["features"] = np.zeros((0, 7200), np.float16)
        return out
    crops, masks = crop_to_grippers(
        points, poses, region, n_points=cfg.n_points, key=jax.random.PRNGKey(seed + 1)
    )
    out["crops"] = np.asarray(crops).astype(np.float16)
    out["n_region"] = np.asarray(masks).sum(axis=1)
    if gpd_model is not None:
        shadow = np.zeros((0, 3))
        if shadow_camera is not None:
            shadow = gpd_shadow(points, np.asarray(shadow_camera)[None], seed=rng)
        images = gpd_images(points, normals, shadow, cands, idx)
        out["features"] = gpd_features(gpd_model, images).astype(np.float16)
    return out


def build_grasp_set(
    names, cfg: GraspSetConfig = GraspSetConfig(), gpd_root=None, ycb_root=None, log=None
) -> dict[str, np.ndarray]:
    """Candidates, labels and scorer inputs of `cfg.views_per_object` views of every object.

    Returns arrays concatenated over all clouds, plus `object`, `cloud` ("partial" /
    "complete"), `group` (one id per cloud, for per-cloud rankings). Deterministic in cfg.
    """
    from jaxgrasp.data.objects import load_object
    from jaxgrasp.data.shards import DatasetConfig, draw_view, resample_fps

    gpd_model = None
    if cfg.gpd:
        gpd_model = GPDLeNet(nnx.Rngs(0))
        load_gpd_conv_weights(gpd_model, gpd_root)
    dcfg = DatasetConfig(
        views_per_object=cfg.views_per_object, seed=cfg.seed, n_complete=COMPLETE_POINTS
    )
    parts, group = [], 0
    for name in names:
        mesh = load_object(name, ycb_root=ycb_root)
        for v in range(cfg.views_per_object):
            view = draw_view(name, mesh, v, dcfg)
            if view is None:
                continue
            mesh_world = mesh.copy().apply_transform(view.T_world_obj)
            camera = view.T_world_cam[:3, 3]
            for kind in cfg.clouds:
                pts = (
                    resample_fps(view.partial_world, PARTIAL_POINTS)
                    if kind == "partial"
                    else view.complete_world
                )
                rec = cloud_grasps(
                    pts,
                    camera,
                    mesh_world,
                    cfg,
                    (name, v, kind),
                    gpd_model,
                    view_normals=kind == "partial",
                    shadow_camera=camera if kind == "partial" or cfg.complete_shadow else None,
                )
                g = len(rec["poses"])
                rec.update(object=np.full(g, name), cloud=np.full(g, kind), group=np.full(g, group))
                parts.append(rec)
                group += 1
            if log is not None:
                log(f"{name} view {v}: {sum(len(p['poses']) for p in parts)} grasps so far")
    keys = parts[0].keys() if parts else ()
    return {k: np.concatenate([p[k] for p in parts if k in p]) for k in keys}


def data_summary(data: dict) -> dict:
    """Objects, clouds and label balance of a grasp set."""
    return dict(
        objects=sorted(set(map(str, data["object"]))),
        grasps=int(len(data["gpd"])),
        clouds={
            k: int(len(set(data["group"][data["cloud"] == k]))) for k in ("partial", "complete")
        },
        gpd_positive=int(data["gpd"].sum()),
        pointnet_classes=np.bincount(data["pointnet_class"], minlength=3).tolist(),
        collides=int(data["collides"].sum()),
        antipodal_cloud=int(data["antipodal_cloud"].sum()),
    )


# ----------------------------------------------------------------------- objects and caching


class CpuTimer:
    """Wall and process CPU seconds of the phases of a run (`mark` ends a phase)."""

    def __init__(self):
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        self.seconds: dict[str, dict[str, float]] = {}

    def mark(self, phase: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.seconds[phase] = dict(wall=round(wall - self._wall, 1), cpu=round(cpu - self._cpu, 1))
        self._wall, self._cpu = wall, cpu


def training_objects(num_procedural: int, ycb_root=None) -> list[str]:
    """YCB train-split objects and the train-split ones of `procedural_names(n)`."""
    from jaxgrasp.data.objects import procedural_names
    from jaxgrasp.data.shards import split_for
    from jaxgrasp.data.ycb import load_split, ycb_names

    ycb_names(ycb_root)  # InputError (with how to get YCB) when there is no YCB folder
    procedural = [n for n in procedural_names(num_procedural) if split_for(n) == "train"]
    return list(load_split()["train"]) + procedural


def test_objects() -> list[str]:
    """The held-out YCB objects (the shipped split's test objects)."""
    from jaxgrasp.data.ycb import load_split

    return list(load_split()["test"])


def cached_grasp_set(cache_dir, name, objects, cfg: GraspSetConfig, gpd_root=None, log=None):
    """(`build_grasp_set`, its build seconds {"wall", "cpu"}), kept as cache_dir/<name>.npz
    and reused when the objects and config match; no cache when cache_dir is None."""
    from jaxgrasp.atomic import write_npz

    stamp = json.dumps(dict(objects=list(objects), config=dataclasses.asdict(cfg)))
    path = None if cache_dir is None else Path(cache_dir) / f"{name}.npz"
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if str(z["stamp"]) == stamp:
                skip = ("stamp", "build_seconds")
                data = {k: z[k] for k in z.files if k not in skip}
                built = z["build_seconds"] if "build_seconds" in z.files else "{}"
                return data, json.loads(str(built))
    timer = CpuTimer()
    data = build_grasp_set(objects, cfg, gpd_root, log=log)
    timer.mark(name)
    if path is not None:
        extra = dict(stamp=np.array(stamp), build_seconds=np.array(json.dumps(timer.seconds[name])))
        write_npz(path, **extra, **data)
    return data, timer.seconds[name]


def subset(data: dict, n: int, seed: int = 0) -> dict:
    """n rows of a grasp set drawn without replacement (all when it has fewer)."""
    rows = len(data["gpd"])
    pick = np.sort(np.random.default_rng(seed).permutation(rows)[: min(n, rows)])
    return {k: v[pick] for k, v in data.items()}


def pointnet_training_data(data: dict):
    """Crops and classes of the grasps PointNetGPD keeps (>= 50 points in the region)."""
    ok = data["n_region"] >= MIN_REGION_POINTS
    return data["crops"][ok], data["pointnet_class"][ok]
