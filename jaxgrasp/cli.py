"""The `jaxgrasp` command: parses arguments and calls library functions.

Bad input ends with one line on stderr naming the problem and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from jaxgrasp import cli_grasp
from jaxgrasp.cli_grasp import EXIT_NO_GRASP  # noqa: F401 (documented exit codes)
from jaxgrasp.compile_cache import enable_compile_cache
from jaxgrasp.errors import InputError

EXIT_BAD_INPUT = 2


def _cmd_demo(args: argparse.Namespace) -> int:
    from jaxgrasp.demo import run_demo

    run_demo(args.object, args.out, args.seed, args.checkpoint, args.scorer)
    return 0


def _cmd_data_make(args: argparse.Namespace) -> int:
    from jaxgrasp.data.objects import procedural_names, resolve_object_list
    from jaxgrasp.data.shards import DatasetConfig, make_dataset

    names = resolve_object_list(args.objects) if args.objects else []
    names += procedural_names(args.procedural, seed=args.seed) if args.procedural else []
    if not names:
        raise InputError("no objects: pass --objects and/or --procedural N")
    if args.views < 1:
        raise InputError(f"--views must be at least 1, got {args.views}")
    cfg = DatasetConfig(
        views_per_object=args.views,
        seed=args.seed,
        n_complete=args.complete_points,
        shard_size=args.shard_size,
    )
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    report = make_dataset(names, args.out, cfg, progress=not args.quiet, workers=args.workers)
    rejected = ", ".join(f"{k}: {v}" for k, v in sorted(report.rejected.items())) or "none"
    print(
        f"wrote {report.n_views} views of {report.n_objects} objects to {report.out_dir} "
        f"in {len(report.shards)} shard(s), {report.seconds:.1f} s "
        f"({report.views_per_second:.1f} views/s)"
    )
    print(f"rejected views (redrawn): {rejected}")
    if report.missing_views:
        print(f"views given up after {cfg.max_attempts} attempts: {report.missing_views}")
    return 0


def _cmd_data_download_gpd(args: argparse.Namespace) -> int:
    from jaxgrasp.data.download import download_gpd

    kwargs = {"base_url": args.base_url} if args.base_url else {}
    root = download_gpd(args.dir, **kwargs)
    print(f"GPD's LeNet parameters in {root}; use them with: export JAXGRASP_GPD_ROOT={root}")
    return 0


def _cmd_data_download(args: argparse.Namespace) -> int:
    from jaxgrasp.data.download import download_ycb

    objects = args.objects.split(",") if args.objects else None
    kwargs = {"base_url": args.base_url} if args.base_url else {}
    root = download_ycb(args.dir, objects=objects, **kwargs)
    print(f"YCB meshes in {root}; use them with: export JAXGRASP_YCB_ROOT={root}")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    import json

    from jaxgrasp.atomic import write_json
    from jaxgrasp.sim.report import format_table, to_json
    from jaxgrasp.sim.trial_loop import run_trials

    if args.trials < 1:
        raise InputError(f"--trials must be at least 1, got {args.trials}")
    result = run_trials(args.object, args.trials, seed=args.seed, scorer=args.scorer,
                        impl=args.impl, checkpoint=args.checkpoint,
                        completion=not args.no_completion,
                        scorer_weights=args.scorer_weights,
                        planner_skip=not args.no_planner_skip)  # fmt: skip
    print(f"jaxgrasp: {result.completion}", file=sys.stderr)
    doc = to_json(result)
    if args.out is not None:
        write_json(args.out, doc)
    print(json.dumps(doc) if args.json else format_table(result))
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from jaxgrasp.data.scene import TABLE_PLANE
    from jaxgrasp.grasp.scorers import load_scorer
    from jaxgrasp.inputs import up_vector
    from jaxgrasp.perception import object_completion
    from jaxgrasp.viz.viewer import import_viser, serve

    import_viser()  # before any work: the optional extra is installed
    if (args.result is None) == (args.object is None):
        raise InputError("give exactly one of RESULT (a completion .npz) or --object NAME")
    if args.object is not None and args.grasps is not None:
        raise InputError("--grasps goes with a RESULT file, not with --object")
    for name in ("top", "candidates", "passes"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name} must be at least 1, got {getattr(args, name)}")
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must be in [0, 65535], got {args.port}")
    weights = None if args.grasps else load_scorer(args.scorer, args.scorer_weights)
    if args.object is not None:
        print(f"jaxgrasp: completing a view of {args.object} ({args.passes} MC passes)",
              file=sys.stderr)  # fmt: skip
        completion = object_completion(args.object, args.seed, args.passes, args.checkpoint)
        # jaxgrasp.data's world frame: the table top is z = 0
        plane, title = args.support_plane or TABLE_PLANE, args.object
    else:
        completion, plane, title = args.result, args.support_plane, None
    handle = serve(completion, args.grasps, top=args.top, scorer=args.scorer,
                   num_candidates=args.candidates, w_u=args.w_u, seed=args.seed,
                   support_plane=plane, scorer_weights=weights, up=up_vector(args.up),
                   host=args.host, port=args.port, title=title, block=False)  # fmt: skip
    print(f"jaxgrasp view: open {handle.url} (Ctrl+C to stop)", flush=True)
    handle.wait()
    return 0


GPD_ROOT_HELP = "GPD's folder for --scorer gpd (default $JAXGRASP_GPD_ROOT; data download-gpd)"
# The default scorer: of those that need no download, the one that does best on Table I
# (PointNetGPD with the shipped weights; gpd needs GPD's convolutions, antipodal is not in it).
DEFAULT_SCORER = "pointnet"
SCORER_HELP = (
    "grasp scorer (jaxgrasp.grasp.scorers): pointnet (the default, shipped weights), gpd "
    "(shipped dense layers on GPD's convolutions, $JAXGRASP_GPD_ROOT) or antipodal (no "
    "weights); --scorer-weights for others"
)
def _add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="auto", choices=("auto", "yes", "no"),
                   help="a raw scene (a table and objects, any frame): find the table, up and "
                   "the objects, complete all of them; auto: depth images and clouds wider "
                   "than 0.5 m")  # fmt: skip
    p.add_argument("--object", type=int, default=None, metavar="N",
                   help="of a scene, only object N (0 = the largest); default all")
    p.add_argument("--camera-pose", default=None, metavar="FILE",
                   help="T_world_cam of a camera-frame cloud (4x4 .npy or text): up from it")
    for k in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{k}", type=float, default=None,
                       help=f"a depth PNG's intrinsics: {k} in pixels")  # fmt: skip


UP_HELP = (
    "the up direction in the cloud's frame, 3 numbers or an axis (+x ... -z); default: z up, "
    "or for a scene the table's normal; a camera-frame cloud: the third row of T_world_cam's "
    "rotation (or --camera-pose)"
)


def _w_u(text: str):
    """--w-u: a number or a name of `grasp.scorers.W_U_NAMES`."""
    from jaxgrasp.grasp.scorers import W_U_NAMES

    if text in W_U_NAMES:
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number or one of {', '.join(W_U_NAMES)}, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxgrasp",
        description="Uncertainty-aware grasping from a single view (JAX).",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the pipeline on a built-in object")
    demo.add_argument("--object", default="mug", help="built-in, procedural or YCB object name")
    demo.add_argument("--out", default="jaxgrasp_demo", help="folder for figures and results")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--checkpoint", default=None, help="default: the shipped completion_small")
    demo.add_argument("--scorer", default=DEFAULT_SCORER, help=SCORER_HELP)
    demo.add_argument("--gpd-root", default=None, metavar="DIR", help=GPD_ROOT_HELP)
    demo.set_defaults(func=_cmd_demo)

    comp = sub.add_parser("complete", help="complete partial clouds with MC dropout uncertainty")
    comp.add_argument("inputs", nargs="+", help=".ply, .pcd, .npy or .npz clouds in meters (one "
                      "object each, or scenes: --scene), or depth images (.png, .npz)")
    comp.add_argument("--out", default=None, help="output .npz (one input)")
    comp.add_argument("--out-dir", default=None, help="folder for <stem>.npz per input")
    comp.add_argument("--seed", type=int, default=0)
    comp.add_argument("--num-samples", type=int, default=60, help="MC dropout passes T")
    comp.add_argument("--save-samples", action="store_true", help="store every pass (fp16)")
    comp.add_argument("--checkpoint", default=None, help="default: the shipped completion_small")
    comp.add_argument("--std", default="paper",
                      help="paper (or point): each point's spread over the passes; surface: "
                      "RMS distance of the mean point to each pass's cloud; tta: the surface "
                      "std over the passes and over the input seen at other yaws")  # fmt: skip
    comp.add_argument("--up", nargs="+", default=None, metavar="UP", help=UP_HELP)
    _add_scene_args(comp)
    comp.set_defaults(func=cli_grasp.complete_command)

    gr = sub.add_parser("grasp", help="grasps of a cloud, rescored by its uncertainty")
    gr.add_argument("input", help="completion .npz (points + std), a .ply/.pcd/.npy/.npz cloud "
                    "(one object, or a scene: --scene), or a depth image (.png with --fx --fy "
                    "--cx --cy, or .npz with depth and K)")
    gr.add_argument("--uncertainty", action=argparse.BooleanOptionalAction, default=None,
                    help="rescore by the std (Algorithm 1); default: whenever the input has a "
                    "std (a completion file, --complete, a scene)")  # fmt: skip
    gr.add_argument("--scorer", default=DEFAULT_SCORER, help=SCORER_HELP)
    gr.add_argument("--gpd-root", default=None, metavar="DIR", help=GPD_ROOT_HELP)
    gr.add_argument("--num", type=int, default=15, help="grasps kept and rescored (paper: 15)")
    gr.add_argument("--top", type=int, default=5, help="grasps shown in the table")
    gr.add_argument("--w-u", type=_w_u, default=None, metavar="W_U",
                    help="W_u: a number, 'paper' (the default: 1e5 gpd, 0.1 else) or 'rule' "
                    "(fitted on YCB train and val objects, docs/calibration.md)")  # fmt: skip
    gr.add_argument("--reduction", default="sum",
                    help="how the std in a grasp's closing region becomes its uncertainty U: "
                    "sum (the paper), mean, max, predicted (the mean over predicted points), "
                    "pads (weighted toward the finger pads)")  # fmt: skip
    gr.add_argument("--json", action="store_true", help="print the Grasp JSON instead")
    gr.add_argument("--out", default=None, help="also write the Grasp JSON to this file")
    gr.add_argument("--figure", default=None, metavar="PNG",
                    help="draw the top grasps (numbered by rank) over the cloud")
    gr.add_argument("--complete", action="store_true", help="complete a raw cloud first")
    gr.add_argument("--checkpoint", default=None, help="completion checkpoint for --complete")
    gr.add_argument("--num-samples", type=int, default=60, help="MC passes T for --complete")
    gr.add_argument("--up", nargs="+", default=None, metavar="UP", help=UP_HELP)
    _add_scene_args(gr)
    gr.add_argument("--candidate-samples", type=int, default=500, help="GPD's num_samples")
    gr.add_argument("--seed", type=int, default=0)
    gr.add_argument("--support-plane", type=float, nargs=4, default=None,
                    metavar=("A", "B", "C", "D"), help="the table, a x + b y + c z + d = 0 with "
                    "(a, b, c) toward the object, in the cloud's frame: hands reaching below it "
                    "are removed (world frame of jaxgrasp data: 0 0 1 0)")  # fmt: skip
    gr.add_argument("--scorer-weights", default=None, help="trained gpd/pointnet weights .npz")
    gr.set_defaults(func=cli_grasp.grasp_command)

    sim = sub.add_parser("sim", help="grasp trials in MuJoCo: Gen3 + 2F-85, success and cause")
    sim.add_argument("--object", default="box", help="built-in, procedural or YCB object name")
    sim.add_argument("--trials", type=int, default=1, help="trials (random placements)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--scorer", default=DEFAULT_SCORER, help=SCORER_HELP)
    sim.add_argument("--gpd-root", default=None, metavar="DIR", help=GPD_ROOT_HELP)
    sim.add_argument("--scorer-weights", default=None, help="trained gpd/pointnet weights .npz")
    sim.add_argument(
        "--impl",
        default="c",
        choices=("c", "jax", "warp"),
        help="c: MuJoCo on CPU threads; jax: MJX (GPU); warp: MJX on MuJoCo Warp",
    )
    sim.add_argument("--checkpoint", default=None, help="default: the shipped completion_small")
    sim.add_argument("--no-completion", action="store_true", help="grasp the partial cloud")
    sim.add_argument("--no-planner-skip", action="store_true",
                     help="execute the top 5 as ranked, even those the arm cannot reach "
                     "(default: skip those, as a motion planner would)")  # fmt: skip
    sim.add_argument("--json", action="store_true", help="print JSON instead of the table")
    sim.add_argument("--out", default=None, help="also write the JSON to this file")
    sim.set_defaults(func=_cmd_sim)

    view = sub.add_parser("view", help="interactive 3D viewer in the browser (viser)")
    view.add_argument("result", nargs="?", default=None,
                      help="completion .npz (jaxgrasp complete / demo)")  # fmt: skip
    view.add_argument("--object", default=None, help="instead of RESULT: a partial view of "
                      "this object and its MC completion")  # fmt: skip
    view.add_argument("--grasps", default=None, help="grasp JSON (jaxgrasp grasp --json) of "
                      "RESULT; default: candidates found on RESULT by --scorer")  # fmt: skip
    view.add_argument("--scorer", default=DEFAULT_SCORER, help=SCORER_HELP)
    view.add_argument("--gpd-root", default=None, metavar="DIR", help=GPD_ROOT_HELP)
    view.add_argument("--scorer-weights", default=None, help="trained gpd/pointnet weights .npz")
    view.add_argument("--candidates", type=int, default=50,
                      help="candidate grasps re-ranked live by the W_u slider")  # fmt: skip
    view.add_argument("--top", type=int, default=5, help="grasps drawn at first (paper: 5)")
    view.add_argument("--w-u", type=float, default=None, help="initial W_u (default: 1e5 gpd, "
                      "0.1 else)")  # fmt: skip
    view.add_argument("--passes", type=int, default=60, help="MC dropout passes for --object")
    view.add_argument("--checkpoint", default=None, help="completion checkpoint for --object")
    view.add_argument("--seed", type=int, default=0)
    view.add_argument("--support-plane", type=float, nargs=4, default=None,
                      metavar=("A", "B", "C", "D"), help="the table in the file's frame, as for "
                      "jaxgrasp grasp (--object: 0 0 1 0)")  # fmt: skip
    view.add_argument("--up", nargs="+", default=["+z"], metavar="UP",
                      help="the scene's up direction (default +z; a camera-frame cloud: -y)")
    view.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    view.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    view.set_defaults(func=_cmd_view)

    data = sub.add_parser("data", help="datasets of partial views, YCB download")
    dsub = data.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    make = dsub.add_parser("make", help="render partial views into .npz shards")
    make.add_argument(
        "--objects",
        default="",
        help="comma-separated names or mesh files (meters), or builtin, ycb, ycb:train, "
        "ycb:val, ycb:test, dir:FOLDER (its mesh files)",
    )
    make.add_argument("--procedural", type=int, default=0, help="add N procedural objects")
    make.add_argument("--views", type=int, default=4, help="views per object")
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--complete-points", type=int, default=8192, choices=(8192, 16384))
    make.add_argument("--shard-size", type=int, default=256)
    make.add_argument("--out", required=True, help="output folder")
    make.add_argument(
        "--workers", type=int, default=min(os.cpu_count() or 1, 8), help="rendering processes"
    )
    make.add_argument("--quiet", action="store_true", help="no progress bar")
    make.set_defaults(func=_cmd_data_make)

    dl = dsub.add_parser("download-ycb", help="download the YCB google_16k meshes")
    dl.add_argument("dir", help="destination folder (then set JAXGRASP_YCB_ROOT to it)")
    dl.add_argument("--objects", default="", help="comma-separated YCB ids (default: all 79)")
    dl.add_argument("--base-url", default="", help="mirror of the YCB data server")
    dl.set_defaults(func=_cmd_data_download)

    dg = dsub.add_parser("download-gpd", help="download GPD's trained LeNet (for --scorer gpd)")
    dg.add_argument("dir", help="destination folder (then set JAXGRASP_GPD_ROOT to it)")
    dg.add_argument("--base-url", default="", help="mirror of GPD's repository (raw files)")
    dg.set_defaults(func=_cmd_data_download_gpd)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "gpd_root", None):  # --scorer gpd reads GPD's convolutions from there
        os.environ["JAXGRASP_GPD_ROOT"] = args.gpd_root
    enable_compile_cache()
    try:
        return args.func(args)
    except InputError as e:
        print(f"jaxgrasp: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("jaxgrasp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
