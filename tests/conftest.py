"""Shared fixtures. Data-dependent tests fail (not skip) under CI=true when data is missing."""

from __future__ import annotations

import gc
import os
import sys
from pathlib import Path

import pytest

# The tests measure behaviour from fresh compiles and must not fill the user's cache folder:
# the command line's persistent compilation cache (jaxgrasp.compile_cache) stays off here,
# for this process and the command-line subprocesses it starts.
os.environ.setdefault("JAXGRASP_JAX_CACHE", "off")


# Linux caps a process's memory mappings (vm.max_map_count, 65530 by default), and each XLA
# CPU executable holds some of its own. One pytest process runs every module: kept, the
# suite's programs passed the cap (test_gpd left about 10k mappings, test_sim_jax 20k more)
# and XLA's compiler aborted for want of memory. Past this many, a module's end drops them.
MAX_KEPT_MAPPINGS = 20_000


def _mappings() -> int | None:
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:  # no /proc (macOS): no such cap to keep under
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After a test module, once the process holds more than MAX_KEPT_MAPPINGS memory
    mappings, drop what was compiled: JAX's caches and the library's own caches (MJX models
    and runners, jitted scorers, loaded meshes)."""
    yield
    n = _mappings()
    if "jax" not in sys.modules or n is None or n < MAX_KEPT_MAPPINGS:
        return
    import jax

    for name, mod in list(sys.modules.items()):
        if name.startswith("jaxgrasp") and mod is not None:
            for obj in list(vars(mod).values()):
                if callable(getattr(obj, "cache_clear", None)) and hasattr(obj, "cache_info"):
                    obj.cache_clear()
    jax.clear_caches()
    gc.collect()


def _require_env_dir(var: str, marker_file: str) -> Path:
    value = os.environ.get(var)
    path = Path(value) if value else None
    if path is not None and (path / marker_file).exists():
        return path
    msg = f"{var} is not set to a folder with {marker_file}"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{msg}; CI must provide it")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def ycb_root() -> Path:
    """The YCB folder (with MANIFEST.json) from JAXGRASP_YCB_ROOT."""
    return _require_env_dir("JAXGRASP_YCB_ROOT", "MANIFEST.json")


@pytest.fixture(scope="session")
def menagerie_root() -> Path:
    """The MuJoCo Menagerie folder from MENAGERIE_ROOT."""
    return _require_env_dir("MENAGERIE_ROOT", "kinova_gen3")


@pytest.fixture(scope="session")
def gpd_root() -> Path:
    """GPD's reference folder (lenet_15ch.npz, test_vectors.npz) from JAXGRASP_GPD_ROOT."""
    return _require_env_dir("JAXGRASP_GPD_ROOT", "test_vectors.npz")


@pytest.fixture(scope="session")
def pointnetgpd_root() -> Path:
    """The PointNetGPD reference folder from JAXGRASP_POINTNETGPD_ROOT."""
    from jaxgrasp.grasp import pointnet as pn

    return _require_env_dir(pn.REFERENCE_ENV, pn.REFERENCE_WEIGHTS)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A `tiny` completion checkpoint with random weights (shapes and plumbing, not quality)."""
    from jaxgrasp.models import get_config, init_model, save_checkpoint

    cfg = get_config("tiny")
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(init_model(cfg, seed=0), cfg, path, {"note": "random weights, tests"})
    return path
