"""The command line's persistent compilation cache: where it goes, when it stays off."""

import os
import subprocess
import sys

PROBE = """
import jax, jax.numpy as jnp
from jaxgrasp.compile_cache import enable_compile_cache
path = enable_compile_cache()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even this one
jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.arange(7.0)).block_until_ready()
print(path)
"""


def run_probe(env_extra, tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAXGRASP_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR")}  # fmt: skip
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PLATFORMS="cpu", **env_extra)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         timeout=300, check=True)  # fmt: skip
    return out.stdout.strip().splitlines()[-1]


def test_default_folder_receives_compiled_programs(tmp_path):
    path = run_probe({}, tmp_path)
    assert path == str(tmp_path / "xdg" / "jaxgrasp" / "xla")
    assert any(os.scandir(path))  # the compiled program was written there


def test_env_picks_the_folder_or_turns_it_off(tmp_path):
    mine = tmp_path / "mine"
    assert run_probe({"JAXGRASP_JAX_CACHE": str(mine)}, tmp_path) == str(mine)
    assert any(os.scandir(mine))
    assert run_probe({"JAXGRASP_JAX_CACHE": "off"}, tmp_path) == "None"
    assert not (tmp_path / "xdg").exists()
    theirs = tmp_path / "theirs"
    assert run_probe({"JAX_COMPILATION_CACHE_DIR": str(theirs)}, tmp_path) == str(theirs)
