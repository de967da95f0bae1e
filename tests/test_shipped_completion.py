"""The shipped completion checkpoint: it loads by default and completes an unseen object."""

import numpy as np
import pytest

from jaxgrasp.data.objects import load_object
from jaxgrasp.data.shards import DatasetConfig, draw_view
from jaxgrasp.models import complete, default_checkpoint_dir, load_checkpoint
from jaxgrasp.models.metrics import cloud_metrics


@pytest.fixture(scope="module")
def shipped():
    folder = default_checkpoint_dir(must_exist=False)
    if not (folder / "config.json").is_file():
        pytest.fail("checkpoints/completion_small is not in the repository")
    return load_checkpoint(folder, expect_preset="small")


def test_shipped_checkpoint_is_the_small_preset_in_fp16(shipped):
    _, cfg, info = shipped
    assert cfg.preset == "small" and info["storage_dtype"] == "float16"
    assert (default_checkpoint_dir() / "weights.npz").stat().st_size <= 15 * 2**20
    assert info["metadata"]["steps"] > 0


def test_shipped_network_completes_a_built_in_object(shipped):
    """A built-in mug (never a training object: those are procedural draws and YCB) seen from
    one side: the MC mean is closer to the whole surface than the partial view, the std is
    millimetres, and the input points keep std 0."""
    model, _, _ = shipped
    view = draw_view("mug", load_object("mug"), 0, DatasetConfig(seed=3))
    partial = np.asarray(view.partial_world)
    gt = np.asarray(view.complete_world)
    out = complete(model, partial, 0, num_samples=8)
    pts, std = np.asarray(out.points), np.asarray(out.std)
    assert cloud_metrics(pts, gt).cd_l1 < 0.8 * cloud_metrics(partial, gt).cd_l1
    pred = ~np.asarray(out.is_input)
    assert np.all(std[~pred] == 0)
    assert 2e-4 < np.median(std[pred]) < 2e-2
