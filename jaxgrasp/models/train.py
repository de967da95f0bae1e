"""Training of the completion network: one jitted step, Orbax checkpoints that resume.

The recipe is 3DSGrasp's (PoinTr's ShapeNet-55 training): AdamW, lr 5e-4, weight decay 5e-4,
lr x max(0.76^(epoch / 21), 0.02) (PoinTr's LambdaLR, stepped per epoch), loss = CD-L1 of the
coarse points + CD-L1 of the dense points against the ground truth, in the network's
normalised frame (both clouds centred and scaled by the partial's centroid and radius).

Determinism: the data order of epoch e is a permutation drawn from (seed, e), the dropout and
augmentation keys of step s from (seed, s). A run interrupted and resumed from its last
checkpoint therefore takes exactly the steps of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxgrasp.atomic import write_json
from jaxgrasp.errors import InputError
from jaxgrasp.models.config import CompletionConfig, get_config
from jaxgrasp.models.inference import fit_normalization, normalize, sample_indices
from jaxgrasp.models.pointr import apply, init_model
from jaxgrasp.ops import chamfer_l1

# 3DSGrasp / PoinTr ShapeNet-55 optimiser (cfgs/ShapeNet55_models/PoinTr.yaml).
LR = 5e-4
WEIGHT_DECAY = 5e-4
LR_DECAY = 0.76  # lr_decay
LR_DECAY_EPOCHS = 21  # decay_step
LR_FLOOR = 0.02  # lowest_decay


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run (defaults: the paper's optimiser, the `small` preset)."""

    preset: str = "small"
    dropout: float | None = None  # None keeps the preset's rate
    dtype: str = "float32"  # activation dtype: float32 or bfloat16
    batch_size: int = 32
    epochs: int = 60
    steps_per_epoch: int | None = None  # None: one pass over the training views
    max_steps: int | None = None  # stop early (e.g. to fit a time budget); resumes later
    lr: float = LR
    weight_decay: float = WEIGHT_DECAY
    lr_decay: float = LR_DECAY
    lr_decay_epochs: float = LR_DECAY_EPOCHS
    lr_floor: float = LR_FLOOR
    grad_clip: float | None = 10.0  # global-norm clip; None turns it off
    random_yaw: bool = True  # rotate partial and truth together about the world z axis
    jitter_m: float = 0.001  # Gaussian jitter of the partial's points, meters
    seed: int = 0
    ckpt_every: int = 500
    keep_checkpoints: int = 2
    val_views: int = 256
    log_every: int = 50
    init_from: str | None = None  # exported weights (save_checkpoint folder) to start from
    start_step: int = 0  # with init_from: the step those weights had (keeps the lr schedule)
    # data parallel over this many devices (None: all, of every process; see jaxgrasp.parallel):
    # the batch is split over them, the parameters replicated; same numbers as one device
    num_devices: int | None = 1

    def model_config(self) -> CompletionConfig:
        over = {"dtype": self.dtype}
        if self.dropout is not None:
            over["dropout"] = self.dropout
        return get_config(self.preset, **over)


def lr_schedule(cfg: TrainConfig, steps_per_epoch: int):
    """Step -> learning rate: PoinTr's per-epoch LambdaLR."""

    def schedule(step):
        epoch = jnp.floor(step / steps_per_epoch)
        return cfg.lr * jnp.maximum(cfg.lr_decay ** (epoch / cfg.lr_decay_epochs), cfg.lr_floor)

    return schedule


@functools.lru_cache(maxsize=8)
def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """AdamW on the schedule, after global-norm clipping. Cached: the jitted step takes the
    optimiser as a static argument, so a resumed run must get the very same object."""
    adamw = optax.adamw(lr_schedule(cfg, steps_per_epoch), weight_decay=cfg.weight_decay)
    if cfg.grad_clip is None:
        return adamw
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adamw)


def _yaw(key, points, complete):
    """Rotate both clouds by one random yaw about the vertical through the partial's centre."""
    a = jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)
    c, s = jnp.cos(a), jnp.sin(a)
    R = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    o = jnp.mean(points, axis=0) * jnp.array([1.0, 1.0, 0.0])
    return (points - o) @ R.T + o, (complete - o) @ R.T + o


def _example_loss(graphdef, params, partial_m, complete_m, key, cfg: TrainConfig, n_in: int):
    """Loss of one example (meters in, normalised-frame CD-L1 sum out)."""
    k_yaw, k_jit, k_drop = jax.random.split(key, 3)
    if cfg.random_yaw:
        partial_m, complete_m = _yaw(k_yaw, partial_m, complete_m)
    partial_m = partial_m + cfg.jitter_m * jax.random.normal(k_jit, partial_m.shape)
    if partial_m.shape[0] != n_in:
        partial_m = partial_m[sample_indices(partial_m, jnp.ones(len(partial_m), bool), n_in)]
    center, scale = fit_normalization(partial_m)
    points = normalize(partial_m, center, scale)
    coarse, dense = apply(graphdef, params, points, k_drop, False)
    # PoinTr's coarse output is its predicted proxies plus FPS(input, Q): the loss sees both
    n_q = coarse.shape[0]
    coarse = jnp.concatenate([coarse, points[sample_indices(points, jnp.ones(n_in, bool), n_q)]])
    gt = normalize(complete_m, center, scale)
    return chamfer_l1(coarse, gt) + chamfer_l1(dense, gt)


@partial(jax.jit, static_argnames=("graphdef", "tx", "cfg", "n_in"), donate_argnums=(1, 2))
def train_step(graphdef, params, opt_state, partial_m, complete_m, key, tx, cfg, n_in):
    """One optimiser step on a batch (B, P, 3), (B, M, 3) meters; returns the new state and
    the batch-mean loss."""

    def loss_fn(p):
        keys = jax.random.split(key, partial_m.shape[0])
        one = lambda a, b, k: _example_loss(graphdef, p, a, b, k, cfg, n_in)
        return jnp.mean(jax.vmap(one)(partial_m, complete_m, keys))

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


@partial(jax.jit, static_argnames=("graphdef", "n_in"))
def eval_batch(graphdef, params, partial_m, complete_m, n_in):
    """Deterministic CD-L1 in meters (B,) of the dense output against the truth."""

    def one(p, c):
        p = p[sample_indices(p, jnp.ones(len(p), bool), n_in)] if p.shape[0] != n_in else p
        center, scale = fit_normalization(p)
        _, dense = apply(graphdef, params, normalize(p, center, scale), None, True)
        return chamfer_l1(dense * scale + center, c)

    return jax.vmap(one)(partial_m, complete_m)


def _batch_indices(cfg: TrainConfig, step: int, n: int, steps_per_epoch: int) -> np.ndarray:
    epoch, b = divmod(step, steps_per_epoch)
    perm = np.random.default_rng([cfg.seed, epoch]).permutation(n)
    return perm[(b * cfg.batch_size + np.arange(cfg.batch_size)) % n]


def _step_key(cfg: TrainConfig, step: int):
    return jax.random.fold_in(jax.random.key(cfg.seed), step)


class _Checkpoints:
    """Orbax CheckpointManager over the flattened (params, opt_state) leaves and the step."""

    def __init__(self, directory: Path, keep: int):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        self.mgr = ocp.CheckpointManager(directory.absolute(), options=options)

    def latest(self) -> int | None:
        return self.mgr.latest_step()

    def save(self, step: int, tree) -> None:
        leaves = jax.tree_util.tree_leaves(tree)
        self.mgr.save(step, args=self._ocp.args.StandardSave({"leaves": leaves}), force=True)
        self.mgr.wait_until_finished()

    def restore(self, step: int, like):
        leaves, treedef = jax.tree_util.tree_flatten(like)
        abstract = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        try:
            got = self.mgr.restore(step, args=self._ocp.args.StandardRestore({"leaves": abstract}))
        except Exception as e:  # orbax raises many kinds; the message is what matters
            raise InputError(f"checkpoint at step {step} does not match this run: {e}") from None
        return jax.tree_util.tree_unflatten(treedef, got["leaves"])

    def close(self) -> None:
        self.mgr.close()


def _as_arrays(data: dict) -> tuple[jax.Array, jax.Array]:
    partial_m = np.asarray(data["partial"], np.float32)
    complete_m = np.asarray(data["complete"], np.float32)
    if partial_m.ndim != 3 or complete_m.ndim != 3 or len(partial_m) != len(complete_m):
        raise InputError("training data: expected partial (V,P,3) and complete (V,M,3)")
    if not (np.isfinite(partial_m).all() and np.isfinite(complete_m).all()):
        raise InputError("training data: NaN or Inf in the clouds")
    return jnp.asarray(partial_m), jnp.asarray(complete_m)


def evaluate(graphdef, params, data: dict, batch_size: int, n_in: int, limit=None) -> float:
    """Mean deterministic CD-L1 (meters) of the dense output over (up to `limit`) views."""
    partial_m, complete_m = _as_arrays(data)
    n = len(partial_m) if limit is None else min(limit, len(partial_m))
    out = []
    for i in range(0, n, batch_size):
        idx = np.arange(i, i + batch_size) % n  # a full last batch: one compiled shape
        cd = eval_batch(graphdef, params, partial_m[idx], complete_m[idx], n_in)
        out.append(np.asarray(cd)[: min(batch_size, n - i)])
    return float(np.concatenate(out).mean())


def fit(
    cfg: TrainConfig,
    train: dict,
    val: dict | None,
    out_dir: str | os.PathLike,
    time_budget_s: float | None = None,
    progress: bool = True,
) -> dict:
    """Train (or resume) in `out_dir`; returns the final model and a summary.

    out_dir gets `config.json`, `checkpoints/` (Orbax; the latest is resumed from),
    `tb/` (tensorboardX scalars) and `history.jsonl` (one line per validation). With
    `time_budget_s` the run checkpoints and returns once the budget is spent; calling it
    again continues where it stopped.
    """
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcfg = cfg.model_config()
    partial_m, complete_m = _as_arrays(train)
    n_train = len(partial_m)
    spe = cfg.steps_per_epoch or max(n_train // cfg.batch_size, 1)
    total = cfg.epochs * spe if cfg.max_steps is None else min(cfg.epochs * spe, cfg.max_steps)
    graphdef, params = nnx.split(init_model(mcfg, seed=cfg.seed))
    tx = make_optimizer(cfg, spe)
    opt_state = tx.init(params)
    ckpt = _Checkpoints(out / "checkpoints", cfg.keep_checkpoints)
    step = ckpt.latest() or 0
    if step:
        params, opt_state = ckpt.restore(step, (params, opt_state))
    elif cfg.init_from is not None:  # warm start: weights only, fresh optimiser moments
        params = _init_params(cfg, mcfg, params)
        step = cfg.start_step
    mesh = None
    if cfg.num_devices != 1:
        from jaxgrasp import parallel

        mesh = parallel.data_mesh(cfg.num_devices)
        parallel.check_divisible(cfg.batch_size, mesh, "batch_size")
        params, opt_state = parallel.replicate((params, opt_state), mesh)
    _write_run_config(out, cfg, mcfg, n_train, spe, total)
    writer = SummaryWriter(str(out / "tb"))
    bar = tqdm(total=total, initial=step, disable=not progress, unit="step")
    loss = float("nan")
    stopped_early = False
    step0, t_loop = step, time.perf_counter()
    while step < total:
        idx = _batch_indices(cfg, step, n_train, spe)
        batch = (partial_m[idx], complete_m[idx])
        if mesh is not None:
            batch = parallel.shard(batch, mesh)
        params, opt_state, loss_arr = train_step(
            graphdef, params, opt_state, *batch, _step_key(cfg, step), tx, cfg, mcfg.num_input,
        )  # fmt: skip
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == total:
            loss = float(loss_arr)
            writer.add_scalar("train/loss", loss, step)
            writer.add_scalar("train/lr", float(lr_schedule(cfg, spe)(step)), step)
            bar.set_postfix(loss=f"{loss:.4f}")
        if step % spe == 0 and val is not None:
            _validate(graphdef, params, val, cfg, mcfg, step, spe, writer, out, bar)
        if step % cfg.ckpt_every == 0 or step == total:
            ckpt.save(step, (params, opt_state))
        if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
            ckpt.save(step, (params, opt_state))
            stopped_early = step < total
            break
    bar.close()
    writer.close()
    ckpt.close()
    model = nnx.merge(graphdef, params)
    return {"model": model, "step": step, "total_steps": total, "loss": loss,
            "finished": not stopped_early and step >= total,
            "steps_run": step - step0, "loop_s": time.perf_counter() - t_loop}  # fmt: skip


def _init_params(cfg: TrainConfig, mcfg: CompletionConfig, like):
    from jaxgrasp.models.checkpoint import load_checkpoint

    model, got, _ = load_checkpoint(cfg.init_from, expect_preset=mcfg.preset)
    if dataclasses.replace(got, dropout=mcfg.dropout, dtype=mcfg.dtype) != mcfg:
        raise InputError(f"init_from {cfg.init_from}: its network differs from this run's")
    params = nnx.split(model)[1]
    return jax.tree_util.tree_map(lambda a, b: jnp.asarray(a, b.dtype), params, like)


def _validate(graphdef, params, val, cfg, mcfg, step, spe, writer, out: Path, bar) -> None:
    cd = evaluate(graphdef, params, val, cfg.batch_size, mcfg.num_input, cfg.val_views)
    writer.add_scalar("val/cd_l1_mm", cd * 1e3, step)
    bar.write(f"epoch {step // spe}: val CD-L1 {cd * 1e3:.2f} mm")
    with open(out / "history.jsonl", "a") as fh:
        fh.write(json.dumps({"step": step, "epoch": step // spe, "val_cd_l1_m": cd}) + "\n")


def _write_run_config(out: Path, cfg, mcfg, n_train, spe, total) -> None:
    write_json(
        out / "config.json",
        {
            "train": dataclasses.asdict(cfg),
            "model": mcfg.to_dict(),
            "n_train_views": n_train,
            "steps_per_epoch": spe,
            "total_steps": total,
        },
    )
