"""Datasets of partial views as .npz shards (the "Dataset shard" of docs/contracts.md).

A shard holds V views of objects of one split:
  partial      (V, 2048, 3) float32  the partial cloud, world frame, resampled by FPS
  complete     (V, M, 3)    float32  ground-truth surface samples, world frame
  T_world_cam  (V, 4, 4)    float32  camera pose
  object       (V,)         str      object name
  split        ()           str      "train" | "val" | "test" | "builtin"
  view         (V, k)       float32  camera parameters (columns in `view_columns`)
  n_raw        (V,)         int32    partial points before resampling

Every view is drawn from its own generator seeded by (seed, object, view index, attempt),
so a dataset is the same whatever the order, the number of workers or the objects beside it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
import zlib
from collections import Counter
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from jaxgrasp.atomic import write_json, write_npz
from jaxgrasp.errors import InputError

# The network's input size (3DSGrasp / PoinTr ShapeNet-55: 2048 partial points).
PARTIAL_POINTS = 2048
# Partials are thinned to at most this many times PARTIAL_POINTS before FPS (see resample_fps).
FPS_THIN_FACTOR = 4


@dataclass(frozen=True)
class DatasetConfig:
    """How `make_dataset` draws views. Defaults follow the paper's wrist-camera set-up."""

    views_per_object: int = 4
    seed: int = 0
    n_partial: int = PARTIAL_POINTS
    n_complete: int = 8192
    shard_size: int = 256
    max_attempts: int = 8  # redraws of a rejected view before giving up on it
    min_points: int = 256  # a view with fewer object points than this is rejected


@dataclass
class DatasetReport:
    """What `make_dataset` wrote and what it refused."""

    out_dir: str
    n_views: int = 0
    n_objects: int = 0
    shards: list[str] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    missing_views: int = 0
    seconds: float = 0.0

    @property
    def views_per_second(self) -> float:
        return self.n_views / self.seconds if self.seconds > 0 else 0.0


def view_rng(seed: int, name: str, view: int, attempt: int) -> np.random.Generator:
    """The generator of one view attempt: independent of every other view."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), view, attempt])


def resample_fps(points: np.ndarray, n: int = PARTIAL_POINTS) -> np.ndarray:
    """Farthest-point resample an (M, 3) cloud to (n, 3) float32, starting at point 0.

    FPS costs M * n; a cloud of more than FPS_THIN_FACTOR * n points (a close camera gives
    30k) is first thinned to that many by an even stride, which changes no more than which
    of two neighbouring points FPS picks. Then the same points, in the same order, as
    `jaxgrasp.ops.farthest_point_sample` (fpsample's exact FPS: several times faster than a
    jitted loop on a CPU). A cloud of fewer than n points is repeated cyclically.
    """
    import fpsample

    points = np.ascontiguousarray(points, dtype=np.float32)
    m = len(points)
    if m <= n:
        return points[np.arange(n) % m]
    if m > FPS_THIN_FACTOR * n:
        points = points[np.linspace(0, m - 1, FPS_THIN_FACTOR * n).astype(np.int64)]
    return points[np.asarray(fpsample.fps_sampling(points, n, start_idx=0), np.int64)]


def split_for(name: str) -> str:
    """The split an object belongs to: YCB by the shipped file, built-ins apart, procedural
    objects and mesh files 90/10 train/val by a hash of the name (a file's: its file name,
    so the split does not depend on where the folder is)."""
    from jaxgrasp.data import procedural
    from jaxgrasp.data.objects import MESH_SUFFIXES
    from jaxgrasp.data.ycb import load_split

    if name in procedural.builtin_names():
        return "builtin"
    if name.lower().endswith(MESH_SUFFIXES):
        return "val" if zlib.crc32(os.path.basename(name).encode()) % 10 == 0 else "train"
    if procedural.parse_procedural_name(name) is not None:
        return "val" if zlib.crc32(name.encode()) % 10 == 0 else "train"
    for split, names in load_split().items():
        if name in names:
            return split
    raise InputError(f"object {name!r} is in no split")


def object_view(name: str, seed: int = 0, index: int = 0):
    """View `index` of object `name` with `DatasetConfig(seed=seed)` (`draw_view`, redrawn up
    to max_attempts times); InputError when none is usable or the object is unknown."""
    from jaxgrasp.data.objects import load_object

    cfg = DatasetConfig(seed=seed)
    view = draw_view(name, load_object(name), index, cfg)
    if view is None:
        raise InputError(f"{name}: no usable view in {cfg.max_attempts} attempts")
    return view


def draw_view(name: str, mesh, index: int, cfg: DatasetConfig, rejected: Counter | None = None):
    """View `index` of an object, redrawn up to cfg.max_attempts times when rejected.

    Returns the PartialView, or None when every attempt was rejected; each rejection's
    reason is counted in `rejected`.
    """
    from jaxgrasp.data.observe import ViewRejected
    from jaxgrasp.data.views import make_partial_view

    for attempt in range(cfg.max_attempts):
        rng = view_rng(cfg.seed, name, index, attempt)
        try:
            return make_partial_view(
                mesh, rng, name=name, n_complete=cfg.n_complete, min_points=cfg.min_points
            )
        except ViewRejected as e:
            if rejected is not None:
                rejected[e.reason] += 1
    return None


@dataclass
class ObjectViews:
    """The views of one object, ready for a shard (what a worker sends back)."""

    name: str
    split: str
    partial: np.ndarray  # (V, n_partial, 3) float32, world frame
    complete: np.ndarray  # (V, n_complete, 3) float32, world frame
    T_world_cam: np.ndarray  # (V, 4, 4) float32
    view: np.ndarray  # (V, k) float32
    n_raw: np.ndarray  # (V,) int32
    rejected: Counter


def object_views(name: str, cfg: DatasetConfig, ycb_root=None) -> ObjectViews:
    """Load one object and draw its cfg.views_per_object views (runs in a worker)."""
    from jaxgrasp.data.objects import load_object

    mesh = load_object(name, ycb_root=ycb_root)
    rejected: Counter = Counter()
    views = [draw_view(name, mesh, v, cfg, rejected) for v in range(cfg.views_per_object)]
    views = [v for v in views if v is not None]
    k = len(view_columns())
    stack = lambda f, shape, dt=np.float32: (
        np.stack([np.asarray(f(v), dt) for v in views]) if views else np.zeros(shape, dt)
    )
    return ObjectViews(
        name=name,
        split=split_for(name),
        partial=stack(
            lambda v: resample_fps(v.partial_world, cfg.n_partial), (0, cfg.n_partial, 3)
        ),
        complete=stack(lambda v: v.complete_world, (0, cfg.n_complete, 3)),
        T_world_cam=stack(lambda v: v.T_world_cam, (0, 4, 4)),
        view=stack(lambda v: v.view_params, (0, k)),
        n_raw=stack(lambda v: len(v.partial_world), (0,), np.int32),
        rejected=rejected,
    )


class _ShardWriter:
    """Buffers views of one split and writes a shard every `shard_size` views."""

    def __init__(self, out_dir: Path, split: str, cfg: DatasetConfig):
        self.out_dir, self.split, self.cfg = out_dir, split, cfg
        self.buffer: list[dict] = []
        self.written: list[str] = []

    def add(self, views: ObjectViews) -> None:
        for i in range(len(views.partial)):
            self.buffer.append(
                dict(
                    partial=views.partial[i],
                    complete=views.complete[i],
                    T_world_cam=views.T_world_cam[i],
                    object=views.name,
                    view=views.view[i],
                    n_raw=views.n_raw[i],
                )
            )
            if len(self.buffer) >= self.cfg.shard_size:
                self.flush()

    def flush(self) -> None:
        if not self.buffer:
            return
        path = self.out_dir / f"{self.split}_{len(self.written):04d}.npz"
        stack = lambda k, dt=None: np.stack([np.asarray(b[k], dt) for b in self.buffer])
        write_npz(
            path,
            partial=stack("partial"),
            complete=stack("complete"),
            T_world_cam=stack("T_world_cam"),
            object=np.array([b["object"] for b in self.buffer]),
            split=np.array(self.split),
            view=stack("view"),
            n_raw=stack("n_raw", np.int32),
        )
        self.written.append(path.name)
        self.buffer = []


def make_dataset(
    objects: Sequence[str],
    out_dir: str | os.PathLike,
    cfg: DatasetConfig = DatasetConfig(),
    ycb_root=None,
    progress: bool = True,
    workers: int = 1,
) -> DatasetReport:
    """Render cfg.views_per_object partial views of each object into shards under out_dir.

    Shards are grouped by split (`train_0000.npz`, `test_0000.npz`, ...); `dataset.json`
    records the configuration, the objects, the shards and the rejected views by reason.
    `workers` > 1 renders objects in that many processes; the files are the same.
    """
    from tqdm import tqdm

    from jaxgrasp.data.objects import object_spec

    for name in objects:  # fail on a bad name before any work is done
        object_spec(name, ycb_root=ycb_root)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = DatasetReport(out_dir=str(out), n_objects=len(objects))
    writers: dict[str, _ShardWriter] = {}
    rejected: Counter = Counter()
    start = time.perf_counter()
    bar = tqdm(total=len(objects) * cfg.views_per_object, disable=not progress, unit="view")
    with _object_map(workers) as map_fn:
        for views in map_fn(object_views, objects, cfg, ycb_root):
            if views.split not in writers:
                writers[views.split] = _ShardWriter(out, views.split, cfg)
            writers[views.split].add(views)
            rejected += views.rejected
            report.n_views += len(views.partial)
            report.missing_views += cfg.views_per_object - len(views.partial)
            bar.update(cfg.views_per_object)
            bar.set_postfix(rejected=sum(rejected.values()))
    bar.close()
    for w in writers.values():
        w.flush()
        report.shards += w.written
    report.seconds = time.perf_counter() - start
    report.rejected = dict(rejected)
    write_json(
        out / "dataset.json",
        {
            "config": asdict(cfg),
            "objects": list(objects),
            "shards": report.shards,
            "n_views": report.n_views,
            "rejected": report.rejected,
            "missing_views": report.missing_views,
            "view_columns": view_columns(),
        },
    )
    return report


@contextlib.contextmanager
def _object_map(workers: int):
    """An order-preserving map(fn, names, cfg, root) over objects, in-process or on a pool."""
    if workers <= 1:
        yield lambda fn, names, cfg, root: (fn(n, cfg, root) for n in names)
        return
    # spawn, not fork: the parent may hold JAX's threads, which do not survive a fork.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        yield lambda fn, names, cfg, root: pool.map(
            fn, names, [cfg] * len(names), [root] * len(names)
        )


def view_columns() -> list[str]:
    """Names of the columns of a shard's `view` array."""
    from jaxgrasp.data.scene import VIEW_PARAM_NAMES

    return list(VIEW_PARAM_NAMES)


def load_shards(paths: Iterable[str | os.PathLike]) -> dict[str, np.ndarray]:
    """Concatenate shards along the view axis; `split` becomes a per-view array."""
    parts = []
    for p in paths:
        try:
            with np.load(p, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise InputError(f"{p}: not a readable dataset shard ({e})") from None
        missing = {"partial", "complete", "T_world_cam", "object", "split", "view"} - set(d)
        if missing:
            raise InputError(f"{p}: not a dataset shard, missing {sorted(missing)}")
        d["split"] = np.full(len(d["object"]), str(d["split"]))
        parts.append(d)
    if not parts:
        raise InputError("no dataset shards given")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
