"""`jaxgrasp complete` and `jaxgrasp grasp`: their inputs (one object, a scene, a depth
image, a completion file), what runs on each, and their outputs.

Exit codes: 0 done; 2 bad input (one line on stderr naming the problem); 3 `grasp` found no
grasp (on any object of a scene): stderr names the filter that removed most candidates and
what to try.
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from jaxgrasp.errors import InputError
from jaxgrasp.validate import MAX_OBJECT_EXTENT_M

EXIT_NO_GRASP = 3


@contextlib.contextmanager
def _as_scene(inp, args, name=None):
    """A cloud taken as a scene only for its size (--scene auto) that is no scene either: the
    error says both."""
    try:
        yield
    except InputError as e:
        if args.scene != "auto" or inp.kind != "cloud":
            raise
        extent = float((inp.points.max(0) - inp.points.min(0)).max())
        raise InputError(
            f"{name or args.input}: spans {extent:.2f} m, wider than any object the gripper "
            f"can take ({MAX_OBJECT_EXTENT_M} m), so it was taken as a scene, but {e}; if it "
            "is one object in normalised coordinates (a unit sphere spans about 2), pass it "
            "in meters"
        ) from None


def _completion_model(checkpoint):
    from jaxgrasp.perception import load_completion

    model, info, message = load_completion(checkpoint)
    if model is None:
        raise InputError(message)
    return model, info


def _complete_scene_file(inp, args, stem: str, model, info, config, up) -> list:
    """One completion file per object of a scene input, in --out-dir as <stem>_object<i>."""
    from pathlib import Path

    from jaxgrasp.atomic import write_npz
    from jaxgrasp.completion_io import completion_arrays
    from jaxgrasp.perception import complete_scene

    if args.out_dir is None:
        raise InputError("a scene gives one completion per object: pass --out-dir DIR")
    objects = None if args.object is None else [args.object]
    seg, picked, _, _, results = complete_scene(inp.points, model, args.seed, config, up=up,
                                                objects=objects)  # fmt: skip
    written = []
    for i, r in zip(picked, results, strict=True):
        arrays = completion_arrays(r, args.seed, config.num_samples, info, config.std_kind,
                                   support_plane=seg.plane)  # fmt: skip
        written.append(write_npz(Path(args.out_dir) / f"{stem}_object{i}.npz", **arrays))
    up_text = " ".join(f"{v:+.3f}" for v in seg.up)
    print(f"jaxgrasp: {stem}: {len(seg.objects)} object(s) on the table, up {up_text}",
          file=sys.stderr)  # fmt: skip
    return written


def complete_command(args: argparse.Namespace) -> int:
    from pathlib import Path

    from jaxgrasp import inputs
    from jaxgrasp.completion_io import read_grasp_input
    from jaxgrasp.models.inference import MIN_POINTS
    from jaxgrasp.perception import PerceiveConfig, complete_files

    if (args.out is None) == (args.out_dir is None):
        raise InputError("give exactly one of --out FILE (one input) or --out-dir DIR")
    if args.out is not None and len(args.inputs) != 1:
        raise InputError(f"--out takes one input, got {len(args.inputs)}: use --out-dir")
    stems = [Path(p).stem for p in args.inputs]
    if args.out_dir is not None and len(set(stems)) != len(stems):
        raise InputError("two inputs share a file name stem; their outputs would collide")
    config = PerceiveConfig(num_samples=args.num_samples, dropout=args.num_samples > 1,
                            std_kind=args.std, keep_samples=args.save_samples)  # fmt: skip
    up = inputs.resolve_up(args.up, inputs.read_camera_pose(args.camera_pose))
    read = [read_grasp_input(p, MIN_POINTS, args.fx, args.fy, args.cx, args.cy)
            for p in args.inputs]  # every input checked before any work  # fmt: skip
    scene = [inputs.is_scene(r.points, r.kind, args.scene) for r in read]
    for r, p, sc in zip(read, args.inputs, scene, strict=True):
        if r.kind == "completion":
            raise InputError(f"{p}: already a completion file (points + std)")
        if not sc:
            inputs.check_object(r.points, p)
    model, info = _completion_model(args.checkpoint)
    written = []
    for r, path, stem, sc in zip(read, args.inputs, stems, scene, strict=True):
        if sc:
            with _as_scene(r, args, path):
                written += _complete_scene_file(r, args, stem, model, info, config, up)
        else:
            out = Path(args.out) if args.out else Path(args.out_dir) / f"{stem}.npz"
            written += complete_files([path], [out], args.checkpoint, args.seed,
                                      args.num_samples, args.save_samples, args.std, up,
                                      model=(model, info))  # fmt: skip
    for path in written:
        print(f"wrote {path}")
    return 0


def _detect_config(args):
    import dataclasses

    from jaxgrasp.grasp.detect import DETECTION_CANDIDATES, DetectConfig

    if args.top < 1:
        raise InputError(f"--top must be at least 1, got {args.top}")
    if args.candidate_samples < 1:
        raise InputError(f"--candidate-samples must be at least 1, got {args.candidate_samples}")
    return DetectConfig(scorer=args.scorer, num=args.num, w_u=args.w_u,
                        uncertainty=args.uncertainty is not False, reduction=args.reduction,
                        # GPD's detector: the antipodal test labels, it does not filter
                        candidates=dataclasses.replace(DETECTION_CANDIDATES,
                                                       num_samples=args.candidate_samples),
                        support_plane=args.support_plane)  # fmt: skip


def _grasp_object(inp, args, config, scorer_model, up):
    """([GraspResult], points, std) of one object: a completion file's points and std
    (Algorithm 1 whenever there is a std, unless --no-uncertainty), or a raw cloud as it is
    or completed first (--complete)."""
    import dataclasses

    from jaxgrasp import inputs
    from jaxgrasp.grasp.detect import detect_grasps
    from jaxgrasp.perception import PerceiveConfig, perceive

    inputs.check_object(inp.points, args.input)
    if inp.kind == "completion" and args.complete:
        raise InputError(f"{args.input}: already a completion file (points + std); "
                         "drop --complete")  # fmt: skip
    if up is not None and not args.complete:
        raise InputError("--up goes with --complete or a scene (it orients the cloud for the "
                         "network)")  # fmt: skip
    if args.complete:
        model, _ = _completion_model(args.checkpoint)
        cfg = PerceiveConfig(detect=config, num_samples=args.num_samples)
        seen = perceive(inp.points, model, args.seed, cfg, up=up, scorer_model=scorer_model)
        return [seen.grasps], seen.points, seen.std
    if args.uncertainty and inp.std is None:
        raise InputError(
            f"{args.input}: --uncertainty needs per-point std: pass a completion .npz "
            "(jaxgrasp complete) or add --complete"
        )
    if config.support_plane is None and inp.support_plane is not None:
        config = dataclasses.replace(config, support_plane=tuple(inp.support_plane))
    result = detect_grasps(inp.points, inp.std, config, key=args.seed, scorer_model=scorer_model)
    return [result], inp.points, inp.std


def _grasp_scene(inp, args, config, scorer_model, up) -> dict:
    """The Grasp JSON of a scene input's objects (`perception.perceive_scene`)."""
    from jaxgrasp.grasp import grasp_json as gj
    from jaxgrasp.perception import PerceiveConfig, perceive_scene

    model, _ = _completion_model(args.checkpoint)
    cfg = PerceiveConfig(detect=config, num_samples=args.num_samples)
    objects = None if args.object is None else [args.object]
    seen = perceive_scene(inp.points, model, args.seed, cfg, up=up, scorer_model=scorer_model,
                          objects=objects)  # fmt: skip
    results = [o.grasps for o in seen.objects]
    if args.figure is not None:
        from jaxgrasp.viz.grasps import plot_scene_grasps

        plot_scene_grasps([o.points for o in seen.objects], [o.std for o in seen.objects],
                          results, seen.indices, args.figure, top=args.top,
                          up=seen.segments.up)  # fmt: skip
    return gj.scene_to_json(results, seen.indices, [len(o.cloud) for o in seen.objects],
                            seen.segments.plane, seen.segments.up), results  # fmt: skip


def grasp_command(args: argparse.Namespace) -> int:
    import json

    from jaxgrasp import inputs
    from jaxgrasp.atomic import write_json
    from jaxgrasp.completion_io import read_grasp_input
    from jaxgrasp.grasp import grasp_json as gj
    from jaxgrasp.grasp.candidates import MIN_POINTS
    from jaxgrasp.grasp.scorers import load_scorer

    config = _detect_config(args)
    up = inputs.resolve_up(args.up, inputs.read_camera_pose(args.camera_pose))
    model = load_scorer(args.scorer, args.scorer_weights)  # before any work: weights exist
    inp = read_grasp_input(args.input, MIN_POINTS, args.fx, args.fy, args.cx, args.cy)
    if inputs.is_scene(inp.points, inp.kind, args.scene):
        with _as_scene(inp, args):
            doc, results = _grasp_scene(inp, args, config, model, up)
        tables = [f"object {o['object']}: {o['points']} points\n" + gj.format_table(r, args.top)
                  for o, r in zip(doc["objects"], results, strict=True)]  # fmt: skip
    else:
        if args.object is not None:
            raise InputError("--object picks one of a scene's objects: add --scene")
        results, points, std = _grasp_object(inp, args, config, model, up)
        if args.figure is not None:
            from jaxgrasp.viz.grasps import plot_grasps

            plot_grasps(points, std, results[0], args.figure, top=args.top)
        doc, tables = gj.to_json(results[0]), [gj.format_table(results[0], args.top)]
    if args.out is not None:
        write_json(args.out, doc)
    print(json.dumps(doc) if args.json else "\n\n".join(tables))
    for r in results:
        if len(r) == 0:
            print(f"jaxgrasp: {gj.no_grasp_hint(r)}", file=sys.stderr)
    return EXIT_NO_GRASP if all(len(r) == 0 for r in results) else 0
