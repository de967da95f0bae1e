"""Benchmark rows in their own process, under a time budget: `run_row` waits for one row
(bench/mc_dropout.py, bench/program.py), `stream_rows` passes on a group's rows as they come
(bench/grasp.py). A process that runs past its budget is cut off and says so, so one slow
configuration never hides the rest."""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import time


def run_row(cmd: list[str], budget_s: float, label: str) -> dict | None:
    """Run `cmd` (a script printing its row as JSON on its last stdout line) for at most
    budget_s seconds. Returns the row, or None after printing why there is none: a table row
    `| label | cut off ... |` (with the last line the row had written to stderr; its last 80
    lines go to stderr), or the row's stderr when it failed."""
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


def stream_rows(cmd: list[str], budget_s: float):
    """Run `cmd` (a script printing JSON lines) for at most budget_s seconds; yield each
    JSON line as it comes, then None if the process was cut off at the budget, or
    {"failed": exit code} if it failed."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=os.environ)
    deadline = time.monotonic() + budget_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(timeout=left):
                proc.kill()
                proc.wait()
                yield None
                return
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("{"):
                yield json.loads(line)
    if proc.wait():
        yield {"failed": proc.returncode}
