"""Train the learned grasp scorers (thin: parses arguments, calls jaxgrasp.scorer_training's
grasp_set, train and report).

  JAXGRASP_YCB_ROOT=... JAXGRASP_GPD_ROOT=... python train/train_grasp_scorer.py \
      --scorer both --cache-dir runs/scorer_data

Builds (or loads from --cache-dir) the labelled grasp sets: YCB train objects plus procedural
ones for training, YCB test objects for the held-out numbers; trains `pointnet` and/or the
dense layers of `gpd`; writes the weights, metrics.json and model_card.md to the checkpoint
folders.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from jaxgrasp.errors import InputError
from jaxgrasp.scorer_training import grasp_set as gs
from jaxgrasp.scorer_training import report as sr
from jaxgrasp.scorer_training import train as ts


@dataclass(frozen=True)
class Args:
    scorer: Literal["pointnet", "gpd", "both"] = "both"
    data: gs.GraspSetConfig = gs.GraspSetConfig()
    test_views: int = 4  # views per held-out (YCB test) object
    procedural: int = 44  # procedural objects drawn (those of the train split are used)
    pointnet: ts.PointNetTrainConfig = field(default_factory=ts.PointNetTrainConfig)
    gpd: ts.GPDTrainConfig = field(default_factory=ts.GPDTrainConfig)
    pointnet_out: Path = Path("checkpoints/grasp_pointnet")
    gpd_out: Path = Path("checkpoints/grasp_gpd")
    gpd_root: Path | None = None  # GPD's conv weights; default $JAXGRASP_GPD_ROOT
    cache_dir: Path | None = None  # keep the labelled grasp sets here and reuse them


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def main(args: Args) -> int:
    timer = gs.CpuTimer()
    names = gs.training_objects(args.procedural)
    train, built = gs.cached_grasp_set(
        args.cache_dir, "train", names, args.data, args.gpd_root, log
    )
    test_cfg = dataclasses.replace(args.data, views_per_object=args.test_views)
    test, built_test = gs.cached_grasp_set(
        args.cache_dir, "test", gs.test_objects(), test_cfg, args.gpd_root, log
    )
    timer.mark("load_data")
    timer.seconds.update(build_train_set=built, build_test_set=built_test)
    log(f"train {len(train['gpd'])} grasps, test {len(test['gpd'])}")
    info = dict(data=args.data, test_views=args.test_views, train=train, test=test)
    fit = gs.subset(train, 3000)  # the training fit, on a sample of the training grasps
    if args.scorer in ("pointnet", "both"):
        crops, classes = gs.pointnet_training_data(train)
        model, losses = ts.train_pointnet(crops, classes, args.pointnet, log)
        timer.mark("train_pointnet")
        held_out, train_fit = sr.evaluate_pointnet(model, test), sr.evaluate_pointnet(model, fit)
        timer.mark("evaluate_pointnet")
        sr.save_scorer(
            "pointnet",
            model,
            args.pointnet_out,
            held_out,
            losses,
            args.pointnet,
            info,
            timer,
            train_fit,
        )
        log(f"wrote {args.pointnet_out}: held-out accuracy {held_out['all']['accuracy']:.3f}")
    if args.scorer in ("gpd", "both"):
        model, losses = ts.train_gpd_dense(
            train["features"], train["gpd"], args.gpd_root, args.gpd, log
        )
        timer.mark("train_gpd")
        held_out, train_fit = sr.evaluate_gpd(model, test), sr.evaluate_gpd(model, fit)
        timer.mark("evaluate_gpd")
        sr.save_scorer(
            "gpd", model, args.gpd_out, held_out, losses, args.gpd, info, timer, train_fit
        )
        log(f"wrote {args.gpd_out}: held-out accuracy {held_out['all']['accuracy']:.3f}")
    print(json.dumps(timer.seconds, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Args)))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
