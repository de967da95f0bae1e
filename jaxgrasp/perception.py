"""From what the camera sees to ranked grasps: `observe` and `perceive`, one place each.

  observe(mesh, T_world_obj, T_world_cam, rng)    render -> sensor -> back-project -> segment
                                                  (`jaxgrasp.data.observe`; datasets and the
                                                  simulated trials use it)
  perceive(cloud, model, key, PerceiveConfig())   complete (MC dropout, one call) -> detect
                                                  grasps -> Algorithm 1; with no model, the
                                                  grasps of the cloud itself

Everything comes back in the frame of the cloud passed in, in meters. The trials
(`jaxgrasp.sim`), the experiments, the viewer, `jaxgrasp demo` and `jaxgrasp grasp` all
perceive through `perceive`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from jaxgrasp.data.observe import Observation, ViewRejected, observe
from jaxgrasp.data.scene_segment import SceneSegments, segment_scene
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.detect import DetectConfig, GraspResult, detect_grasps
from jaxgrasp.models import CompletionResult, complete, default_checkpoint_dir, load_checkpoint
from jaxgrasp.models.inference import DEFAULT_NUM_SAMPLES, MIN_POINTS, STD_KINDS
from jaxgrasp.validate import check_cloud, check_count

__all__ = [
    "Observation", "PerceiveConfig", "Perceived", "ViewRejected", "complete_cloud",
    "complete_files", "load_completion", "load_models", "object_completion", "observe",
    "perceive", "perceive_scene", "PerceivedScene", "complete_scene",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PerceiveConfig:
    """How a cloud is perceived.

    detect: the grasp detection (`DetectConfig`: scorer, W_u, ...). num_samples: the MC
    dropout passes T (the paper: 60). dropout: False completes with one deterministic pass
    (the 3DSGrasp baseline): the grasps then get no std. std_kind: "paper" (= "point",
    the paper's per-point std), "surface" or "tta" (`models.inference.STD_KINDS`).
    keep_samples: keep the T passes, and give them to the detector for the robust score.
    """

    detect: DetectConfig = DetectConfig()
    num_samples: int = DEFAULT_NUM_SAMPLES
    dropout: bool = True
    std_kind: str = "paper"
    keep_samples: bool = False

    def __post_init__(self):
        check_count(self.num_samples, "num_samples")
        if self.std_kind not in STD_KINDS:
            raise InputError(f"std_kind: expected one of {STD_KINDS}, got {self.std_kind!r}")


@dataclasses.dataclass(frozen=True)
class Perceived:
    """What `perceive` found, in the input cloud's frame (meters).

    cloud (M, 3): the input. completion: the CompletionResult (None without a model).
    points (N, 3), std (N,) or None: the cloud the grasps were found on and its per-point
    std. grasps: the GraspResult, best first by S'. seconds: wall time per stage.
    """

    cloud: np.ndarray
    completion: CompletionResult | None
    points: np.ndarray
    std: np.ndarray | None
    grasps: GraspResult
    seconds: dict[str, float]


def perceive(
    cloud,
    model=None,
    key=0,
    config: PerceiveConfig = PerceiveConfig(),
    *,
    camera_position=None,
    up=None,
    scorer_model=None,
    completion: CompletionResult | None = None,
) -> Perceived:
    """Complete `cloud` (M, 3) with `model` and detect its grasps rescored by the std.

    model: a completion network (`models.load_checkpoint`, `load_completion`), or None to
    detect on the cloud itself. key: a PRNG key or an int seed, for the dropout masks and
    the detector's draws alike. camera_position (3,): where the camera was, in the cloud's
    frame; it orients the normals and GPD's shadow of an uncompleted cloud (a completed
    cloud is seen all round: no camera). up (3,): the up direction in the cloud's frame,
    for the network (`models.complete`; None: z up). scorer_model: a loaded scorer
    (`grasp.scorers.load_scorer`). completion: a completion of this cloud made before (with
    this config's passes), to detect with another scorer without completing again.
    InputError for a bad cloud or config.
    """
    seconds = {}
    if model is None and completion is None:
        t = time.perf_counter()
        grasps = detect_grasps(cloud, None, config.detect, key=key,
                               camera_position=camera_position, scorer_model=scorer_model)
        seconds["grasps"] = time.perf_counter() - t
        pts = np.asarray(cloud, np.float32)
        return Perceived(pts, None, pts, None, grasps, seconds)  # fmt: skip
    if completion is None:
        t = time.perf_counter()
        completion = complete_cloud(cloud, model, key, config, up=up)
        seconds["completion"] = time.perf_counter() - t
    points = np.asarray(completion.points)
    std = np.asarray(completion.std) if config.dropout else None
    samples = completion.samples if config.keep_samples else None
    t = time.perf_counter()
    grasps = detect_grasps(points, std, config.detect, key=key, samples=samples,
                           scorer_model=scorer_model)  # fmt: skip
    seconds["grasps"] = time.perf_counter() - t
    return Perceived(np.asarray(cloud, np.float32), completion, points, std, grasps, seconds)


@dataclasses.dataclass(frozen=True)
class PerceivedScene:
    """A scene's objects, each perceived, in the input cloud's frame (meters). segments: the
    table plane, up and each object's point indices (`data.scene_segment.SceneSegments`);
    indices: which objects (0 = the largest) were perceived; objects: their `Perceived`;
    seconds: wall time per stage."""

    segments: SceneSegments
    indices: list[int]
    objects: list[Perceived]
    seconds: dict[str, float]


def complete_scene(cloud, model, key=0, config: PerceiveConfig = PerceiveConfig(), *,
                   sensor=(0.0, 0.0, 0.0), up=None, objects=None):  # fmt: skip
    """`perceive_scene`'s first half: (segments, the picked objects' indices, their clouds,
    keys and CompletionResults), all objects completed in one batched call."""
    from jaxgrasp.models import complete_batch

    pts = check_cloud(cloud, "cloud", min_points=MIN_POINTS)
    base = jax.random.key(key) if isinstance(key, int | np.integer) else key
    seed = int(np.asarray(jax.random.key_data(base), np.uint64).sum())  # RANSAC's draws
    seg = segment_scene(pts, np.random.default_rng(seed), sensor, up)
    picked = list(range(len(seg.objects))) if objects is None else list(objects)
    if not picked or any(not 0 <= i < len(seg.objects) for i in picked):
        raise InputError(f"object: the scene has {len(seg.objects)} object(s) (0 to "
                         f"{len(seg.objects) - 1}), got {picked}")  # fmt: skip
    clouds = [pts[seg.objects[i]] for i in picked]
    keys = [jax.random.fold_in(base, i) for i in picked]
    batch = jax.block_until_ready(complete_batch(
        model, clouds, keys, num_samples=config.num_samples, dropout=config.dropout,
        std_kind=config.std_kind, up=seg.up))  # fmt: skip
    results = [jax.tree.map(lambda a, j=j: a[j], batch) for j in range(len(picked))]
    return seg, picked, clouds, keys, results


def perceive_scene(
    cloud,
    model,
    key=0,
    config: PerceiveConfig = PerceiveConfig(),
    *,
    sensor=(0.0, 0.0, 0.0),
    up=None,
    scorer_model=None,
    objects=None,
) -> PerceivedScene:
    """Perceive every object of a raw tabletop scene (N, 3) m in any frame, the camera's
    included: the table plane by RANSAC, up from its normal (toward `sensor`, the camera's
    position: the origin of a camera-frame cloud), the objects on it
    (`data.scene_segment.segment_scene`); all objects completed in one batched call
    (`models.complete_batch`, with that up) and their grasps detected with the table as the
    support plane. up (3,): the up direction when known (a camera pose), which the plane
    search then follows. objects: indices (largest object = 0) to perceive, None for all.
    The robust score needs each pass and is left out here. InputError for a bad cloud, no
    table or no object on it.
    """
    t = time.perf_counter()
    seg, picked, clouds, keys, results = complete_scene(cloud, model, key, config,
                                                        sensor=sensor, up=up, objects=objects)
    seconds = {"segmentation and completion": time.perf_counter() - t}
    detect = dataclasses.replace(config.detect, support_plane=tuple(seg.plane))
    cfg = dataclasses.replace(config, detect=detect, keep_samples=False)
    t = time.perf_counter()
    found = [perceive(c, model, k, cfg, scorer_model=scorer_model, completion=r)
             for c, k, r in zip(clouds, keys, results, strict=True)]  # fmt: skip
    seconds["grasps"] = time.perf_counter() - t
    return PerceivedScene(seg, picked, found, seconds)


def complete_cloud(cloud, model, key=0, config: PerceiveConfig = PerceiveConfig(), *,
                   up=None) -> CompletionResult:  # fmt: skip
    """`perceive`'s completion alone: `models.complete` of the cloud with the config's passes,
    dropout, std kind and samples, finished on the device (for honest timing)."""
    return jax.block_until_ready(complete(
        model, cloud, key, num_samples=config.num_samples, dropout=config.dropout,
        return_samples=config.keep_samples, std_kind=config.std_kind, up=up))  # fmt: skip


def load_completion(checkpoint=None):
    """(model, info, message): the given completion checkpoint or the shipped one, its
    `models.load_checkpoint` info and a line naming it; (None, None, why) when none is given
    and none is shipped (grasps are then found on the partial cloud). InputError for a given
    folder that is not a checkpoint."""
    if checkpoint is None:
        shipped = default_checkpoint_dir(must_exist=False)
        if not (shipped / "config.json").is_file():
            return None, None, (
                "no completion checkpoint is shipped with this version: grasps are found on "
                "the partial cloud (pass --checkpoint DIR for the completion)"
            )
        checkpoint = shipped
    model, _, info = load_checkpoint(Path(checkpoint))
    return model, info, f"completion: {info['name']} ({info['preset']})"


def load_models(checkpoint=None, scorers=()):
    """(completion model, {scorer: its model}, a line naming the completion) for an
    experiment: InputError when no completion checkpoint is given and none is shipped, or a
    learned scorer lacks its weights."""
    from jaxgrasp.grasp.scorers import load_scorer

    model, _, message = load_completion(checkpoint)
    if model is None:
        raise InputError(message)
    return model, {s: load_scorer(s) for s in scorers}, message


def object_completion(name: str, seed: int = 0, passes: int = DEFAULT_NUM_SAMPLES,
                      checkpoint=None) -> dict:  # fmt: skip
    """Completion-file arrays (`completion_io.completion_arrays`) of one object's view, as
    `jaxgrasp demo` makes it: a partial view in the world frame of `jaxgrasp.data` (z up,
    table top z = 0), `passes` MC dropout passes of the checkpoint (default the shipped
    one), samples kept. InputError for an unknown object or a bad pass count."""
    from jaxgrasp.completion_io import completion_arrays
    from jaxgrasp.data.objects import object_spec
    from jaxgrasp.data.shards import object_view

    check_count(passes, "MC passes")
    object_spec(name)  # an unknown name fails before the checkpoint loads
    model, _, info = load_checkpoint(Path(checkpoint) if checkpoint else default_checkpoint_dir())
    partial = np.asarray(object_view(name, seed).partial_world, np.float32)
    result = complete(model, partial, jax.random.key(seed), num_samples=passes,
                      return_samples=True)  # fmt: skip
    return completion_arrays(result, seed, passes, info)


def complete_files(inputs, outputs, checkpoint=None, seed: int = 0,
                   num_samples: int = DEFAULT_NUM_SAMPLES, save_samples: bool = False,
                   std_kind: str = "paper", up=None, model=None) -> list[Path]:  # fmt: skip
    """Complete each input cloud file into its output completion file (.npz), with one
    loaded model (`jaxgrasp complete`): num_samples MC passes (1: one deterministic pass),
    the samples kept when asked, std_kind, up as in `models.complete`; model: a loaded
    (model, info) pair instead of the checkpoint. All inputs are read and checked before any
    work, so a bad file writes nothing."""
    from jaxgrasp.atomic import write_npz
    from jaxgrasp.completion_io import completion_arrays
    from jaxgrasp.data.cloud_io import read_cloud

    if len(inputs) != len(outputs):
        raise InputError("one output per input is needed")
    clouds = [read_cloud(p, min_points=MIN_POINTS) for p in inputs]
    if model is None:
        path = Path(checkpoint) if checkpoint else default_checkpoint_dir()
        model, _, info = load_checkpoint(path)
    else:
        model, info = model
    config = PerceiveConfig(num_samples=num_samples, dropout=num_samples > 1,
                            std_kind=std_kind, keep_samples=save_samples)  # fmt: skip
    written = []
    for cloud, out in zip(clouds, outputs, strict=True):
        result = complete_cloud(cloud, model, jax.random.key(seed), config, up=up)
        arrays = completion_arrays(result, seed, num_samples, info, std_kind)
        written.append(write_npz(out, **arrays))
    return written
