"""JAX's persistent compilation cache for the command line and the long evaluations.

The perception stack and each MJX scene compile for tens of seconds on a GPU (minutes on a
CPU), and every new process compiles them again: each `jaxgrasp` call, each object's child
process of eval/table1.py, each resumed run. With the cache on, XLA keeps every compiled
program that took at least a second to build in a folder, keyed by the program, the device
and the JAX/jaxlib versions, and a later process loads it instead of compiling.

`enable_compile_cache()` turns it on unless the user chose otherwise:
  JAXGRASP_JAX_CACHE=off           no cache
  JAXGRASP_JAX_CACHE=DIR           that folder
  JAX_COMPILATION_CACHE_DIR=DIR    JAX's own setting, left as it is
  neither                          $XDG_CACHE_HOME/jaxgrasp/xla (default ~/.cache/jaxgrasp/xla)
Library imports never turn it on; benchmarks leave it off (their compile times are what a
fresh process pays) unless JAX_COMPILATION_CACHE_DIR is set.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "JAXGRASP_JAX_CACHE"
MIN_COMPILE_SECONDS = 1.0  # JAX's default: only programs that took this long to compile


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxgrasp" / "xla"


def enable_compile_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache (see the module); the folder, or None."""
    import jax

    choice = os.environ.get(ENV, "").strip()
    if choice.lower() in ("off", "0", "false", "no"):
        return None
    theirs = jax.config.jax_compilation_cache_dir  # JAX reads JAX_COMPILATION_CACHE_DIR
    if theirs and not choice:
        return Path(theirs)
    path = Path(choice).expanduser() if choice else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # read-only home, say: run without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
