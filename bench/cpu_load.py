"""CPU load of other jobs, for benchmarks on a shared CPU (bench/grasp.py, bench/vs_gpd.py)."""

from __future__ import annotations

import time


def cpu_busy(seconds: float = 1.0) -> float:
    """Share of all CPUs busy over `seconds` (/proc/stat; 0 where it cannot be read)."""

    def read():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[3] + v[4], sum(v)  # idle + iowait, all

    try:
        idle0, all0 = read()
        time.sleep(seconds)
        idle1, all1 = read()
    except (OSError, ValueError, IndexError):
        return 0.0
    return 1.0 - (idle1 - idle0) / max(all1 - all0, 1)


def wait_for_quiet(max_busy: float, max_wait_s: float) -> float:
    """Wait (at most max_wait_s) until other jobs keep at most max_busy of the CPUs busy while
    we are idle; returns the last share seen."""
    deadline = time.monotonic() + max_wait_s
    busy = cpu_busy()
    while busy > max_busy and time.monotonic() < deadline:
        time.sleep(5.0)
        busy = cpu_busy()
    return busy
