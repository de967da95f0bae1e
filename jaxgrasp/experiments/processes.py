"""Long experiments in child processes: one object per child, restarted while it asks.

One process that perceives many views piles up compiled programs (every new padded size of
the grasp stage is a program) and its memory mappings; a child per object, which stops
after a number of trials and is started again from its saved trials, keeps each process
short. The experiments' thin scripts run themselves as the children.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterable

# A child's exit status when it stopped its object's perception to be started afresh.
EXIT_RESUME = 75


def run_children(names: Iterable[str], is_done: Callable[[str], bool], command,
                 run=subprocess.run) -> int:  # fmt: skip
    """Each of `names` not `is_done` by a child process of its own: `command(name)` is the
    child's argv, `run` how it is started. A child that exits EXIT_RESUME stopped to
    continue afresh and is started again. 0, or the first failing child's status."""
    for name in names:
        while not is_done(name):
            rc = run(command(name)).returncode
            if rc not in (0, EXIT_RESUME):
                return rc
            if rc == 0 and not is_done(name):
                print(f"{name}: its child process wrote no results", file=sys.stderr)
                return 1
    return 0


def without_option(argv: list[str], option: str) -> list[str]:
    """argv less `option` and its values (up to the next --option)."""
    if option not in argv:
        return list(argv)
    i = j = argv.index(option)
    j += 1
    while j < len(argv) and not argv[j].startswith("--"):
        j += 1
    return argv[:i] + argv[j:]
