"""Training of the learned grasp scorers: `pointnet` and `gpd`'s dense layers.

Both train on the labelled sets of `grasp_set.build_grasp_set`, one jitted step per scorer on
class-balanced batches (`balanced_batches`).
- pointnet: PointNetGPD from scratch, BatchNorm in train mode, softmax cross-entropy on the 3
  classes, Adam lr 0.005 halved every 30/200 of the run (main_1v_mc.py: Adam 0.005, StepLR 30
  epochs gamma 0.5 over 200 epochs), as upstream.
- gpd: ip1/ip2 only, GPD's conv1/conv2 frozen. They were trained by GPD on its own (much larger)
  set of these same images, the data here is small, and frozen convolutions let the features be
  computed once. Caffe's solver of GPD (lenet_solver_15_channels.prototxt): SGD momentum 0.9,
  lr 0.01 with the "inv" policy (gamma 1e-4, power 0.75), weight decay 5e-4, batch 64, xavier
  init. GPD feeds raw 0..255 pixels, so the features are large; training runs on standardised
  features and the standardisation is folded into ip1 afterwards (exactly, in float64).
`pointnet_probs` and `gpd_dense_scores` score a trained model (batched, fixed shapes).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxgrasp.grasp.gpd_net import GPDLeNet, dense_filter, load_gpd_conv_weights
from jaxgrasp.grasp.pointnet import PointNetGPD
from jaxgrasp.scorer_training.grasp_set import pad_to


@dataclass(frozen=True)
class PointNetTrainConfig:
    steps: int = 800
    batch_size: int = 32
    lr: float = 0.005  # main_1v_mc.py
    decay_every: float = 30 / 200  # StepLR(30) over 200 epochs, as a share of the run
    gamma: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class GPDTrainConfig:
    steps: int = 4000
    batch_size: int = 64  # GPD's Caffe train prototxt
    lr: float = 0.01  # lenet_solver_15_channels.prototxt base_lr, momentum, weight_decay,
    momentum: float = 0.9  # lr_policy "inv": lr (1 + gamma t)^-power
    weight_decay: float = 5e-4
    inv_gamma: float = 1e-4
    inv_power: float = 0.75
    seed: int = 0


def balanced_batches(labels, num_classes: int, batch_size: int, steps: int, seed: int):
    """(steps, batch_size) indices into `labels`, each batch with (almost) equal counts of
    every class present; each class is walked through in seeded random order, reshuffled
    when used up (epochs per class)."""
    labels = np.asarray(labels)
    rng = np.random.default_rng(seed)
    present = [c for c in range(num_classes) if np.any(labels == c)]
    if not present:
        raise ValueError("balanced_batches: no labels")
    share = np.full(len(present), batch_size // len(present))
    share[: batch_size % len(present)] += 1
    cols = []
    for c, k in zip(present, share, strict=True):
        members = np.flatnonzero(labels == c)
        need = steps * k
        reps = -(-need // len(members))
        order = np.concatenate([rng.permutation(members) for _ in range(reps)])[:need]
        cols.append(order.reshape(steps, k))
    batches = np.concatenate(cols, axis=1)
    return rng.permuted(batches, axis=1)


# ---------------------------------------------------------------------------------- pointnet


def _pointnet_loss(graphdef, params, rest, x, y):
    model = nnx.merge(graphdef, params, rest, copy=True)
    logits = model(x, use_running_average=False)  # BatchNorm in train mode
    loss = optax.softmax_cross_entropy_with_integer_labels(logits, y).mean()
    return loss, nnx.state(model, nnx.BatchStat)


@functools.lru_cache(maxsize=16)
def pointnet_optimizer(cfg: PointNetTrainConfig) -> optax.GradientTransformation:
    """Adam with PointNetGPD's step decay (cached per config, so jit caches hit)."""
    every = max(1, round(cfg.steps * cfg.decay_every))
    schedule = optax.exponential_decay(cfg.lr, every, cfg.gamma, staircase=True)
    return optax.adam(schedule)


@partial(jax.jit, static_argnames=("graphdef", "tx"))
def pointnet_train_step(params, rest, opt_state, x, y, *, graphdef, tx):
    """One Adam step of PointNetGPD in train mode (BatchNorm on batch statistics): points
    x (B, n, 3) in the gripper frame, classes y (B,). Returns (params, batch_stats,
    opt_state, loss)."""
    grad_fn = jax.value_and_grad(_pointnet_loss, argnums=1, has_aux=True)
    (loss, rest), grads = grad_fn(graphdef, params, rest, x, y)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), rest, opt_state, loss


def train_pointnet(crops, classes, cfg: PointNetTrainConfig = PointNetTrainConfig(), log=None):
    """PointNetGPD trained from scratch on crops (n, N, 3) and classes (n,): (model in eval
    mode, per-step losses)."""
    model = PointNetGPD(3, rngs=nnx.Rngs(cfg.seed))
    graphdef, params, rest = nnx.split(model, nnx.Param, nnx.BatchStat)
    tx = pointnet_optimizer(cfg)
    opt_state = tx.init(params)
    step = partial(pointnet_train_step, graphdef=graphdef, tx=tx)
    batches = balanced_batches(classes, 3, cfg.batch_size, cfg.steps, cfg.seed)
    losses = []
    for i, b in enumerate(batches):
        x = jnp.asarray(np.asarray(crops[b], np.float32))
        y = jnp.asarray(np.asarray(classes)[b], jnp.int32)
        params, rest, opt_state, loss = step(params, rest, opt_state, x, y)
        losses.append(float(loss))
        if log is not None and (i % 50 == 0 or i == cfg.steps - 1):
            log(f"pointnet step {i}: loss {np.mean(losses[-50:]):.4f}")
    model = nnx.merge(graphdef, params, rest)
    model.eval()
    return model, np.asarray(losses)


@jax.jit
def _pointnet_probs(graphdef, state, x):
    return jax.nn.softmax(nnx.merge(graphdef, state)(x, use_running_average=True), axis=-1)


def pointnet_probs(model: PointNetGPD, crops, batch: int = 64) -> np.ndarray:
    """Class probabilities (n, 3), BatchNorm running statistics (eval mode)."""
    graphdef, state = nnx.split(model)
    probs = [
        np.asarray(
            _pointnet_probs(
                graphdef,
                state,
                jnp.asarray(pad_to(np.asarray(crops[i : i + batch], np.float32), batch)[0]),
            )
        )[: len(crops[i : i + batch])]
        for i in range(0, len(crops), batch)
    ]
    return np.concatenate(probs) if probs else np.zeros((0, 3), np.float32)


# ---------------------------------------------------------------------------------- gpd dense


def _dense_logits(model: GPDLeNet, z):
    return model.ip2(jax.nn.relu(model.ip1(z)))


def _gpd_loss(graphdef, dense, rest, z, y):
    model = nnx.merge(graphdef, dense, rest, copy=True)
    return optax.softmax_cross_entropy_with_integer_labels(_dense_logits(model, z), y).mean()


@functools.lru_cache(maxsize=16)
def gpd_optimizer(cfg: GPDTrainConfig) -> optax.GradientTransformation:
    """GPD's Caffe solver: SGD with momentum, L2 weight decay, the "inv" lr policy."""

    def schedule(t):
        return cfg.lr * (1.0 + cfg.inv_gamma * t) ** (-cfg.inv_power)

    return optax.chain(
        optax.add_decayed_weights(cfg.weight_decay), optax.sgd(schedule, momentum=cfg.momentum)
    )


@partial(jax.jit, static_argnames=("graphdef", "tx"))
def gpd_train_step(dense, rest, opt_state, z, y, *, graphdef, tx):
    """One SGD step of ip1/ip2 on standardised ip1 inputs z (B, 7200) and labels y (B,);
    conv1/conv2 (in `rest`) stay fixed. Returns (dense, opt_state, loss)."""
    loss, grads = jax.value_and_grad(_gpd_loss, argnums=1)(graphdef, dense, rest, z, y)
    updates, opt_state = tx.update(grads, opt_state, dense)
    return optax.apply_updates(dense, updates), opt_state, loss


def _xavier(model: GPDLeNet, seed: int) -> None:
    """Caffe's xavier filler, U(+-sqrt(3 / fan_in)), biases 0 (GPD's train prototxt)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 2)
    for layer, key in zip((model.ip1, model.ip2), keys, strict=True):
        d_in, d_out = layer.kernel.shape
        bound = float(np.sqrt(3.0 / d_in))
        layer.kernel.set_value(jax.random.uniform(key, (d_in, d_out), jnp.float32, -bound, bound))
        layer.bias.set_value(jnp.zeros((d_out,), jnp.float32))


def fold_standardisation(model: GPDLeNet, mean: np.ndarray, scale: float) -> None:
    """ip1(z) with z = (f - mean) / scale becomes ip1(f): W' = W / scale,
    b' = b - mean @ W / scale (float64, in place)."""
    w = np.asarray(model.ip1.kernel.get_value(), np.float64)
    b = np.asarray(model.ip1.bias.get_value(), np.float64)
    model.ip1.kernel.set_value(jnp.asarray((w / scale).astype(np.float32)))
    model.ip1.bias.set_value(jnp.asarray((b - (mean @ w) / scale).astype(np.float32)))


def train_gpd_dense(
    features, labels, gpd_root=None, cfg: GPDTrainConfig = GPDTrainConfig(), log=None
):
    """GPD's LeNet with its trained convolutions and ip1/ip2 trained on the ip1 inputs
    `features` (n, 7200) and labels (n,) bool: (model with the folded dense layers, losses)."""
    model = GPDLeNet(nnx.Rngs(cfg.seed))
    load_gpd_conv_weights(model, gpd_root)
    _xavier(model, cfg.seed)
    f64 = np.asarray(features, np.float64)
    mean = f64.mean(axis=0)
    scale = float(np.sqrt(np.mean((f64 - mean) ** 2))) or 1.0
    graphdef, dense, rest = nnx.split(model, dense_filter, ...)
    tx = gpd_optimizer(cfg)
    opt_state = tx.init(dense)
    step = partial(gpd_train_step, graphdef=graphdef, tx=tx)
    y_all = np.asarray(labels).astype(np.int32)
    batches = balanced_batches(y_all, 2, cfg.batch_size, cfg.steps, cfg.seed)
    mean32 = mean.astype(np.float32)
    losses = []
    for i, b in enumerate(batches):
        z = jnp.asarray((np.asarray(features[b], np.float32) - mean32) / np.float32(scale))
        dense, opt_state, loss = step(dense, rest, opt_state, z, jnp.asarray(y_all[b]))
        losses.append(float(loss))
        if log is not None and (i % 500 == 0 or i == cfg.steps - 1):
            log(f"gpd step {i}: loss {np.mean(losses[-500:]):.4f}")
    model = nnx.merge(graphdef, dense, rest)
    fold_standardisation(model, mean, scale)
    return model, np.asarray(losses)


@nnx.jit
def _dense_scores(model: GPDLeNet, f):
    logits = _dense_logits(model, f)
    return logits[:, 1] - logits[:, 0]


def gpd_dense_scores(model: GPDLeNet, features, batch: int = 256) -> np.ndarray:
    """GPD's score logit[1] - logit[0] (n,) from ip1 inputs (n, 7200)."""
    out = [
        np.asarray(
            _dense_scores(model, jnp.asarray(np.asarray(features[i : i + batch], np.float32)))
        )
        for i in range(0, len(features), batch)
    ]
    return np.concatenate(out) if out else np.zeros(0, np.float32)
