"""Completion files (.npz, the DESIGN.md "Completion file" format) and completing files."""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from jaxgrasp.atomic import write_npz
from jaxgrasp.errors import InputError

# The paper's number of MC dropout passes (T = 60).
DEFAULT_NUM_SAMPLES = 60


def completion_arrays(
    result, seed: int, num_samples: int, checkpoint_info: dict, std_kind: str = "point"
) -> dict:
    """The arrays of a completion file from a CompletionResult (all in the caller's frame)."""
    out = {
        "points": np.asarray(result.points, np.float32),
        "std": np.asarray(result.std, np.float32),
        "is_input": np.asarray(result.is_input, bool),
        "partial": np.asarray(result.partial, np.float32),
        "num_samples": np.array(num_samples),
        "seed": np.array(seed),
        "checkpoint": np.array(f"{checkpoint_info['name']} sha256:{checkpoint_info['sha256']}"),
        "norm_center": np.asarray(result.norm_center, np.float32),
        "norm_scale": np.asarray(result.norm_scale, np.float32),
        "norm_rotation": np.asarray(getattr(result, "norm_rotation", np.eye(3)), np.float32),
        "std_kind": np.array(std_kind),
    }
    if result.samples is not None:
        out["samples"] = np.asarray(result.samples, np.float16)
    return out


def complete_files(
    inputs: list[str | os.PathLike],
    outputs: list[Path],
    checkpoint: str | os.PathLike | None = None,
    seed: int = 0,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    save_samples: bool = False,
    std_kind: str = "point",
    up=None,
) -> list[Path]:
    """Complete each input cloud file into its output .npz, with one loaded model.

    up: the up direction in the clouds' frame (see `models.complete`); None: z up.
    All inputs are read and checked before any work, so a bad file writes nothing.
    """
    import jax

    from jaxgrasp.data.cloud_io import read_cloud
    from jaxgrasp.models import complete, default_checkpoint_dir, load_checkpoint

    if len(inputs) != len(outputs):
        raise InputError("one output per input is needed")
    clouds = [read_cloud(p, min_points=64) for p in inputs]
    path = Path(checkpoint) if checkpoint else default_checkpoint_dir()
    model, _, info = load_checkpoint(path)
    written = []
    for cloud, out in zip(clouds, outputs, strict=True):
        result = complete(model, cloud, jax.random.key(seed), num_samples=num_samples,
                          dropout=num_samples > 1, return_samples=save_samples,
                          std_kind=std_kind, up=up)  # fmt: skip
        arrays = completion_arrays(result, seed, num_samples, info, std_kind)
        written.append(write_npz(out, **arrays))
    return written


def load_completion(path: str | os.PathLike) -> dict:
    """The arrays of a completion file; InputError for a missing or malformed one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise InputError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    missing = {"points", "std", "is_input"} - set(data)
    if missing:
        raise InputError(f"{path}: not a completion file, missing {sorted(missing)}")
    return data
