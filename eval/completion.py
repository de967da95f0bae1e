"""Completion on held-out objects: baselines, the network, MC dropout calibration.

  python eval/completion.py --checkpoint checkpoints/completion_small --views 4 --out eval_out

For each test-split YCB object (JAXGRASP_YCB_ROOT; or --objects), --views partial views are
drawn (seeded) and completed four ways (`jaxgrasp.experiments.completion_eval`). Prints the
markdown tables (CD-L1 x1e3 [m], CD-L2 x1e3 [m^2], F-score@1cm; the calibration of the
paper's point std and of the surface std) and writes them with per-view rows to --out.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jaxgrasp.errors import InputError


def main(argv=None) -> int:
    from jaxgrasp.atomic import atomic_path, write_json
    from jaxgrasp.data.objects import resolve_object_list
    from jaxgrasp.experiments import completion_eval as CE
    from jaxgrasp.models import default_checkpoint_dir, load_checkpoint

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="default: the shipped completion_small")
    p.add_argument("--objects", default="ycb:test")
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--samples", type=int, default=60)
    p.add_argument("--dropout", type=float, default=None, help="MC dropout rate override")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--out", default=None, help="folder for results.json and table.md")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    try:
        ckpt = Path(a.checkpoint) if a.checkpoint else default_checkpoint_dir()
        model, _, _ = load_checkpoint(ckpt)
        model = model if a.dropout is None else CE.with_dropout(model, a.dropout)
        names = resolve_object_list(a.objects)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = CE.evaluate(model, names, a.views, a.samples, a.seed)
    text = CE.table(rows)
    name = a.checkpoint or "the shipped completion_small"
    print(f"{len(rows)} views of {len(names)} objects, checkpoint {name}, "
          f"T = {a.samples}, {time.perf_counter() - t0:.0f} s\n\n{text}")  # fmt: skip
    if a.out:
        out = Path(a.out)
        write_json(out / "results.json", {"checkpoint": name, "rows": rows,
                                          "config": vars(a)})  # fmt: skip
        with atomic_path(out / "table.md") as tmp:
            tmp.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
