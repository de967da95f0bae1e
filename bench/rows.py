"""One benchmark row in its own process, under a time budget (bench/mc_dropout.py,
bench/program.py): a row that runs past its budget is printed as cut off, so one slow
configuration never hides the rest."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def run_row(cmd: list[str], budget_s: float, label: str) -> dict | None:
    """Run `cmd` (a script printing its row as JSON on its last stdout line) for at most
    budget_s seconds. Returns the row, or None after printing why there is none: a table row
    `| label | cut off ... |` (with the last line the row had written to stderr; its last 80
lines go to stderr), or the
    row's stderr when it failed."""
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ,
                             timeout=budget_s)  # fmt: skip
    except subprocess.TimeoutExpired as e:
        done = (e.stderr or b"").decode(errors="replace").strip().splitlines()
        print("\n".join(done[-80:]), file=sys.stderr, flush=True)  # what the row had found
        print(f"| {label} | cut off after {budget_s:g} s (--row-budget-s)"
              f"{'; last: ' + done[-1] if done else ''} |", flush=True)  # fmt: skip
        return None
    if out.returncode:
        print(out.stderr[-3000:], file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])
