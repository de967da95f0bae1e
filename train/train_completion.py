"""Train the completion network (thin: parses arguments, calls jaxgrasp.models.train).

  python train/train_completion.py --out runs/small --data data/train_set \
      --make-data.procedural 2000 --time-budget-s 500

Makes the dataset first if `--data` holds none (YCB train + val objects from
JAXGRASP_YCB_ROOT when set, plus procedural objects), then trains, resuming from the newest
checkpoint in `--out`, and exports the weights in the shipped format to `--out/export`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from jaxgrasp.errors import InputError
from jaxgrasp.models.train import TrainConfig


@dataclass(frozen=True)
class MakeData:
    """The dataset made when `--data` holds none."""

    ycb: bool = True  # the YCB train and val splits (needs JAXGRASP_YCB_ROOT)
    ycb_views: int = 24
    procedural: int = 2000  # distinct procedural objects
    procedural_views: int = 4
    seed: int = 0
    workers: int = 8


@dataclass(frozen=True)
class Args:
    out: Path  # run folder: checkpoints, tensorboard, config.json, export/
    data: Path  # folder of dataset shards (train_*.npz, val_*.npz)
    train: TrainConfig = field(default_factory=TrainConfig)
    make_data: MakeData = MakeData()
    time_budget_s: float | None = None  # stop (checkpointed) this long after start; rerun resumes
    progress: bool = True


def make_data(args: Args) -> None:
    from jaxgrasp.data.objects import procedural_names, resolve_object_list
    from jaxgrasp.data.shards import DatasetConfig, make_dataset

    m = args.make_data
    if m.ycb:
        names = resolve_object_list("ycb:train") + resolve_object_list("ycb:val")
        make_dataset(names, args.data / "ycb", DatasetConfig(views_per_object=m.ycb_views,
                     seed=m.seed), workers=m.workers, progress=args.progress)  # fmt: skip
    if m.procedural:
        names = procedural_names(m.procedural, seed=m.seed)
        make_dataset(names, args.data / "procedural", DatasetConfig(
            views_per_object=m.procedural_views, seed=m.seed), workers=m.workers,
            progress=args.progress)  # fmt: skip


def main(args: Args) -> int:
    from jaxgrasp.data.shards import load_shards
    from jaxgrasp.models.checkpoint import save_checkpoint
    from jaxgrasp.models.train import fit

    t0 = time.perf_counter()
    if not list(args.data.glob("**/train_*.npz")):
        make_data(args)
    train = load_shards(sorted(args.data.glob("**/train_*.npz")))
    val_paths = sorted(args.data.glob("**/val_*.npz"))
    val = load_shards(val_paths) if val_paths else None
    print(f"data: {len(train['partial'])} train views, {0 if val is None else len(val['partial'])}"
          f" val views ({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    budget = args.time_budget_s
    if budget is not None:  # the budget counts from the start of this script
        budget = max(budget - (time.perf_counter() - t0), 0.0)
    out = fit(args.train, train, val, args.out, budget, args.progress)
    meta = {
        "train": dataclasses.asdict(args.train),
        "steps": out["step"],
        "total_steps": out["total_steps"],
        "finished": out["finished"],
        "train_views": int(len(train["partial"])),
        "objects": sorted(set(map(str, train["object"]))),
    }
    history = args.out / "history.jsonl"
    if history.exists():
        meta["validation"] = [json.loads(line) for line in history.read_text().splitlines()]
    save_checkpoint(out["model"], args.train.model_config(), args.out / "export", meta)
    rate = out["steps_run"] / max(out["loop_s"], 1e-9)
    print(
        f"step {out['step']}/{out['total_steps']} ({out['steps_run']} steps this run, "
        f"{rate:.2f} steps/s incl. compile and validation), exported to {args.out / 'export'}"
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Args)))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
