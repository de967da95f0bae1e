"""Data parallelism (jaxgrasp.parallel) on 4 CPU devices: the same numbers as one device.

JAX fixes its device count when it starts, so the checks run in a child process started
with XLA_FLAGS=--xla_force_host_platform_device_count=4.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxgrasp import parallel
from jaxgrasp.errors import InputError

CHILD = textwrap.dedent(
    """
    import dataclasses, json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from flax import nnx
    assert jax.device_count() == 4, jax.devices()
    from jaxgrasp import parallel
    from jaxgrasp.models import complete, complete_batch, get_config, init_model
    from jaxgrasp.models.train import TrainConfig, fit

    rng = np.random.default_rng(0)
    d = rng.normal(size=(8, 1024, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    full = (rng.uniform(-0.2, 0.2, (8, 1, 3)) + 0.05 * d).astype(np.float32)
    up = np.argsort(-d[..., 2], axis=1)[:, :512]
    part = np.take_along_axis(full, up[..., None], axis=1)
    data = {"partial": part, "complete": full}
    cfg = TrainConfig(preset="tiny", batch_size=4, epochs=1, steps_per_epoch=1, ckpt_every=1,
                      log_every=1, lr=1e-3)
    out = {}
    losses = []
    for n in (1, 4):  # fit() end to end: one step's batch-mean loss
        with tempfile.TemporaryDirectory() as tmp:
            losses.append(fit(dataclasses.replace(cfg, num_devices=n), data, None, tmp,
                              progress=False)["loss"])
    out["loss"] = losses
    # one train_step with SGD at lr 1: the parameter change is minus the gradient, so the
    # sharded and the single-device gradients are compared directly (Adam would turn the
    # last-bit differences of near-zero gradients into +-lr steps)
    import optax
    from jaxgrasp.models.train import train_step
    tx = optax.sgd(1.0)
    graphdef, params = nnx.split(init_model(cfg.model_config(), seed=0))
    key = jax.random.key(7)
    def step(p, batch):  # train_step donates p: copy it first
        before = [np.asarray(b, np.float64) for b in jax.tree.leaves(p)]
        new, _, loss = train_step(graphdef, p, tx.init(p), *batch, key, tx, cfg, 512)
        return [np.asarray(a, np.float64) - b
                for a, b in zip(jax.tree.leaves(new), before)], float(loss)
    batch = (part[:4], full[:4])
    mesh = parallel.data_mesh()
    g1, l1 = step(jax.tree.map(jnp.array, params), batch)
    g4, l4 = step(parallel.replicate(params, mesh), parallel.shard(batch, mesh))
    out["grad_loss"] = [l1, l4]
    out["grad_max_diff"] = max(float(np.max(np.abs(a - b))) for a, b in zip(g1, g4))
    out["grad_max"] = max(float(np.max(np.abs(a))) for a in g1)

    model = init_model(get_config("tiny"), seed=0)
    clouds = [part[i, : 300 + 40 * i] for i in range(6)]  # 6 clouds over 4 devices: padded
    keys = [jax.random.key(10 + i) for i in range(6)]
    mesh = parallel.data_mesh()
    many = complete_batch(model, clouds, keys, num_samples=5, mesh=mesh)
    one_dev = complete_batch(model, clouds, keys, num_samples=5)
    singles = [complete(model, c, k, num_samples=5) for c, k in zip(clouds, keys)]
    out["shape"] = list(many.points.shape)
    gap = lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
    out["sharded_vs_one"] = gap(many.points, one_dev.points)
    out["batch_vs_single"] = max(gap(many.points[i], s.points) for i, s in enumerate(singles))
    out["std_vs_single"] = max(gap(many.std[i], s.std) for i, s in enumerate(singles))
    out["std_max"] = float(np.max(np.asarray(many.std)))
    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def four_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")  # fmt: skip
    run = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env,
                         timeout=900)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    line = [x for x in run.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_sharded_training_step_matches_one_device(four_devices):
    r = four_devices
    np.testing.assert_allclose(r["loss"][1], r["loss"][0], rtol=1e-5)
    np.testing.assert_allclose(r["grad_loss"][1], r["grad_loss"][0], rtol=1e-5)
    assert r["grad_max"] > 0
    assert r["grad_max_diff"] <= 1e-4 * r["grad_max"]


def test_sharded_mc_completion_sweep_matches_one_device_and_single_calls(four_devices):
    r = four_devices
    assert r["shape"] == [6, r["shape"][1], 3]
    assert r["sharded_vs_one"] < 1e-5  # meters
    assert r["batch_vs_single"] < 1e-5
    assert r["std_vs_single"] < 1e-5 and r["std_max"] > 0


def test_mesh_checks():
    mesh = parallel.data_mesh()
    assert mesh.devices.size >= 1 and mesh.axis_names == (parallel.AXIS,)
    with pytest.raises(InputError, match="device"):
        parallel.data_mesh(mesh.devices.size + 1)
    x, n = parallel.pad_to_devices(np.arange(5)[:, None], mesh)
    assert n == 5 and len(x) % mesh.devices.size == 0 and (x[n:] == 4).all()
    assert parallel.init_distributed() is False  # one process: nothing to join
