"""Completion training: the loss falls, checkpoints resume to exactly the same result."""

import jax
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.models.train import TrainConfig, evaluate, fit

CFG = TrainConfig(
    preset="tiny", batch_size=4, epochs=3, steps_per_epoch=4, ckpt_every=2, val_views=8,
    log_every=1, lr=1e-3,
)  # fmt: skip


@pytest.fixture(scope="module")
def data():
    """Spheres of random centre and radius (meters); the partial is their upper half."""
    rng = np.random.default_rng(0)
    n = 16
    d = rng.normal(size=(n, 1024, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    r = rng.uniform(0.03, 0.08, (n, 1, 1))
    c = rng.uniform(-0.2, 0.2, (n, 1, 3))
    complete = (c + r * d).astype(np.float32)
    up = np.argsort(-d[..., 2], axis=1)[:, :512]
    partial = np.take_along_axis(complete, up[..., None], axis=1)
    return {"partial": partial, "complete": complete}


def _params(model):
    return jax.tree_util.tree_leaves(nnx.state(model, nnx.Param))


def test_training_lowers_the_validation_error_and_writes_its_files(data, tmp_path):
    out = fit(CFG, data, data, tmp_path, progress=False)
    assert out["finished"] and out["step"] == 12
    graphdef, params = nnx.split(out["model"])
    import jaxgrasp.models as m

    fresh = nnx.split(m.init_model(CFG.model_config(), seed=CFG.seed))
    before = evaluate(*fresh, data, 4, 512)
    after = evaluate(graphdef, params, data, 4, 512)
    assert after < 0.8 * before
    assert (tmp_path / "config.json").exists() and (tmp_path / "history.jsonl").exists()
    assert any((tmp_path / "tb").iterdir())
    assert len(list((tmp_path / "checkpoints").iterdir())) <= CFG.keep_checkpoints


def test_interrupted_run_resumes_to_the_same_weights(data, tmp_path):
    whole = fit(CFG, data, None, tmp_path / "a", progress=False)
    first = fit(CFG, data, None, tmp_path / "b", progress=False, time_budget_s=0.0)
    assert not first["finished"] and first["step"] == 1
    # a second interruption at another point, then to the end
    fit(CFG.__class__(**{**CFG.__dict__, "max_steps": 7}), data, None, tmp_path / "b",
        progress=False)  # fmt: skip
    resumed = fit(CFG, data, None, tmp_path / "b", progress=False)
    assert resumed["finished"] and resumed["step"] == whole["step"]
    for a, b in zip(_params(whole["model"]), _params(resumed["model"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_warm_start_from_exported_weights(data, tmp_path):
    """init_from starts from exported weights at the given step; a bad folder is an error."""
    import dataclasses

    from jaxgrasp.errors import InputError
    from jaxgrasp.models.checkpoint import save_checkpoint

    short = dataclasses.replace(CFG, max_steps=4)
    first = fit(short, data, None, tmp_path / "a", progress=False)
    save_checkpoint(first["model"], CFG.model_config(), tmp_path / "export", {})
    warm = dataclasses.replace(CFG, init_from=str(tmp_path / "export"), start_step=4, max_steps=4)
    same = fit(warm, data, None, tmp_path / "b", progress=False)
    assert same["step"] == 4  # nothing left to do: the weights are the exported ones
    for a, b in zip(_params(first["model"]), _params(same["model"]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-3, rtol=1e-2)
    more = fit(dataclasses.replace(warm, max_steps=6), data, None, tmp_path / "c", progress=False)
    assert more["step"] == 6 and np.isfinite(more["loss"])
    with pytest.raises(InputError):
        fit(dataclasses.replace(warm, init_from=str(tmp_path / "nowhere")), data, None,
            tmp_path / "d", progress=False)  # fmt: skip
