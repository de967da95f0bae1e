"""Where a jitted call spends its device time: a JAX profiler trace of warm calls, summarised.

  from devprof import device_profile        # bench/devprof.py, beside the benchmarks
  print(device_profile(lambda: f(x), repeats=3))

`device_profile` calls fn once (compile), then traces `repeats` more calls with
jax.profiler and reads the trace back (jax.profiler.ProfileData). It returns a markdown
table of the accelerator's events (kernels and copies, from the device plane's stream
lines) grouped by name: count and microseconds per call, share of the device time, largest
first, then the device's busy time per call against the calls' wall time. On a CPU there is
no device plane; the table then says so.
"""

from __future__ import annotations

import glob
import os
import tempfile
import time
from collections import defaultdict

import jax


def _device_events(path: str):
    """(line name, event name, duration ns) of every event on the device planes."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(path)
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            for ev in line.events:
                yield line.name, ev.name, ev.duration_ns


def device_profile(fn, repeats: int = 3, top: int = 25, keep: str | None = None) -> str:
    """Markdown summary of the device time of `repeats` warm calls of fn (see the module).

    keep: a folder to keep the raw trace in (e.g. for TensorBoard); None: a temporary one."""
    jax.block_until_ready(fn())
    out = keep or tempfile.mkdtemp(prefix="trace_")
    t0 = time.perf_counter()
    with jax.profiler.trace(out):
        for _ in range(repeats):
            jax.block_until_ready(fn())
    wall = (time.perf_counter() - t0) / repeats
    files = sorted(glob.glob(os.path.join(out, "**", "*.xplane.pb"), recursive=True))
    if not files:
        return f"no trace written under {out}"
    return summarise(_device_events(files[-1]), repeats, wall, top)


def summarise(events, repeats: int, wall: float, top: int = 25) -> str:
    """The markdown table of `device_profile` from (line, name, duration ns) events of
    `repeats` calls that took `wall` seconds each."""
    by_line = defaultdict(float)
    total, count = defaultdict(float), defaultdict(int)
    for line, name, ns in events:
        by_line[line] += ns
        # Stream lines hold the kernels and copies; the others ("XLA Modules", "XLA Ops",
        # "Steps", ...) repeat the same time under other names.
        if "stream" in line.lower():
            total[name] += ns
            count[name] += 1
    if not total:
        lines = ", ".join(sorted(by_line)) or "none"
        return f"no device stream events in the trace (device lines: {lines}; a CPU has none)"
    busy = sum(total.values())
    rows = sorted(total.items(), key=lambda kv: -kv[1])
    text = [
        f"device events of {repeats} warm calls: {sum(count.values()) / repeats:.0f} per call, "
        f"{busy / repeats / 1e3:.1f} us busy per call, wall {wall * 1e6:.1f} us per call "
        f"(traced; busy / wall {busy / repeats / 1e9 / wall:.0%})",
        "",
        "| event | per call | us per call | share |",
        "|---|---:|---:|---:|",
    ]
    for name, ns in rows[:top]:
        short = name if len(name) <= 90 else name[:87] + "..."
        text.append(f"| `{short}` | {count[name] / repeats:g} | {ns / repeats / 1e3:.1f} "
                    f"| {ns / busy:.1%} |")  # fmt: skip
    rest = rows[top:]
    if rest:
        ns = sum(v for _, v in rest)
        n = sum(count[k] for k, _ in rest)
        text.append(f"| {len(rest)} other names | {n / repeats:g} | {ns / repeats / 1e3:.1f} "
                    f"| {ns / busy:.1%} |")  # fmt: skip
    return "\n".join(text)
