"""Float32 products on bfloat16 matrix units: each operand split into bfloat16 parts.

A float32 x is x_1 + x_2 + x_3 with each x_i a bfloat16 (8 significant bits each, 24 in
all); a product of two bfloat16s is exact in float32, so summing the significant cross
products in float32 gives float32 accuracy from bfloat16 matrix units (the "bf16x3" /
"bf16x6" schemes of XLA's dot algorithms, written here as plain bfloat16 products so that
every backend runs and tests them):

  float32   one float32 product at Precision.HIGHEST (the CPU's; on a GPU plain FMA units)
  bf16x3    two parts each, the products hh + hl + lh: relative error about 2^-16 (1e-5)
  bf16x6    three parts each, hh + hm + mh + hl + lh + mm: about float32's own rounding

The terms are stacked along the contracted axis, so one bfloat16 product with a float32
accumulator computes their sum (3 or 6 times the multiply-adds of one pass, on units that
run bfloat16 15-30x faster than float32 FMA on an H100). `exact_input` says the left
operand is exactly a bfloat16 already (integers up to 256, as GPD's uint8 images): then only
the right one is split, in three parts, for float32 accuracy in 3 terms.

`resolve(mode, accelerator)` maps "auto" to "float32" on a CPU (whose float32 units are its
fastest) and to `accelerator` elsewhere (by default `ACCELERATOR_MODE`). On an H100
(2026-12-24, `bench/scorer_nets.py`), PointNetGPD's layers for 1586 grasps took 19.2 ms in
float32, 11.6 ms in bf16x3 and 15.6 ms in bf16x6 (its products are wide and its outputs
large, so memory traffic stays: 3.2 GB of 1024-channel activations per layer).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

MODES = ("float32", "bf16x3", "bf16x6")
ACCELERATOR_MODE = "bf16x6"  # "auto" off the CPU: float32 accuracy, bfloat16 units
# (part of x, part of w) of each term, parts numbered from the most significant
_TERMS = {
    "bf16x3": ((0, 0), (0, 1), (1, 0)),
    "bf16x6": ((0, 0), (0, 1), (1, 0), (0, 2), (2, 0), (1, 1)),
}


def resolve(mode: str, accelerator: str = ACCELERATOR_MODE) -> str:
    """`mode`, with "auto" resolved for the default backend: float32 on a CPU, else
    `accelerator` (see the module)."""
    if mode == "auto":
        return "float32" if jax.default_backend() == "cpu" else accelerator
    if mode not in MODES:
        raise ValueError(f"split precision: mode must be 'auto' or one of {MODES}, got {mode!r}")
    return mode


def _head(x: jax.Array) -> jax.Array:
    """x (float32) truncated to its sign, exponent and top 7 mantissa bits: a bfloat16 value,
    cut by a bit mask rather than a rounding convert (a compiler may drop a float32 ->
    bfloat16 -> float32 round trip as excess precision; a mask it keeps)."""
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32) & jnp.uint32(0xFFFF0000)
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def split_bf16(x: jax.Array, parts: int) -> list[jax.Array]:
    """`parts` bfloat16 arrays whose float32 sum is x to 8 * parts significant bits (each
    part exact in bfloat16: converting it loses nothing). Gradients pass straight through the
    first part (d part_1 / dx = 1; the bit mask alone has none), so a split product trains."""
    x = jnp.asarray(x, jnp.float32)
    out = []
    for k in range(parts):
        head = _head(x)
        if k == 0:
            head = x + jax.lax.stop_gradient(head - x)  # the same value, gradient 1
        out.append(head.astype(jnp.bfloat16))
        x = x - head
    return out


def _stacked(x, w, mode: str, exact_input: bool, x_axis: int, w_axis: int):
    """x and w with the terms of `mode` stacked along their contracted axes."""
    if exact_input:
        ws = split_bf16(w, 3)
        return jnp.concatenate([x.astype(jnp.bfloat16)] * 3, x_axis), jnp.concatenate(ws, w_axis)
    terms = _TERMS[mode]
    parts = 1 + max(max(t) for t in terms)
    xs, ws = split_bf16(x, parts), split_bf16(w, parts)
    return (jnp.concatenate([xs[i] for i, _ in terms], x_axis),
            jnp.concatenate([ws[j] for _, j in terms], w_axis))  # fmt: skip


def split_dot(x: jax.Array, w: jax.Array, mode: str = "auto", exact_input: bool = False):
    """x (..., K) @ w (K, N) in float32, by `mode` (see the module)."""
    mode = resolve(mode)
    if mode == "float32":
        return jnp.matmul(x, w, precision=jax.lax.Precision.HIGHEST)
    xs, ws = _stacked(x, w, mode, exact_input, -1, 0)
    return jax.lax.dot_general(xs, ws, (((xs.ndim - 1,), (0,)), ((), ())),
                               preferred_element_type=jnp.float32)  # fmt: skip


def _patches(x: jax.Array, kh: int, kw: int) -> jax.Array:
    """(N, H, W, C) -> (N, H - kh + 1, W - kw + 1, kh * kw * C): each output pixel's input
    window, ordered (dy, dx, c) as an HWIO kernel reshaped to (kh * kw * C, O)."""
    oh, ow = x.shape[1] - kh + 1, x.shape[2] - kw + 1
    wins = [x[:, dy : dy + oh, dx : dx + ow, :] for dy in range(kh) for dx in range(kw)]
    return jnp.concatenate(wins, -1)


def _conv_gemm(x, w, mode: str, exact_input: bool):
    """The VALID convolution as one bfloat16 product of input windows: the parts of x
    stacked along the contracted axis, the parts of w along the output one, a term's
    block wherever (part of x, part of w) is one of `mode`'s terms, zero elsewhere; the
    output groups then summed in float32."""
    kh, kw, c, o = w.shape
    if exact_input:
        xs, ws, terms = [x.astype(jnp.bfloat16)], split_bf16(w, 3), ((0, 0), (0, 1), (0, 2))
    else:
        terms = _TERMS[mode]
        parts = 1 + max(max(t) for t in terms)
        xs, ws = split_bf16(x, parts), split_bf16(w, parts)
    wins = jnp.concatenate([_patches(xi, kh, kw) for xi in xs], -1)
    flat = [wj.reshape(kh * kw * c, o) for wj in ws]
    zero = jnp.zeros_like(flat[0])
    kernel = jnp.block([[flat[j] if (i, j) in terms else zero for j in range(len(ws))]
                        for i in range(len(xs))])  # fmt: skip
    out = jax.lax.dot_general(wins, kernel, (((3,), (0,)), ((), ())),
                              preferred_element_type=jnp.float32)  # fmt: skip
    return out.reshape(*out.shape[:-1], len(ws), o).sum(-2)


def split_conv(x: jax.Array, w: jax.Array, mode: str = "auto", exact_input: bool = False,
               batch: int = 256) -> jax.Array:  # fmt: skip
    """A stride-1 VALID 2-D convolution of x (N, H, W, C) with w (kh, kw, C, O) in float32,
    by `mode` (see the module). The bfloat16 modes multiply input windows by the kernel as
    one matrix product (cuDNN's bfloat16 convolutions of these odd channel counts ran
    4-6x slower than its float32 one on an H100; matrix products run at the units' rate),
    `batch` images at a time to bound the windows' memory (about 2 * kh * kw * C * parts
    bytes per output pixel)."""
    mode = resolve(mode)
    if mode == "float32":
        return jax.lax.conv_general_dilated(x, w, (1, 1), "VALID",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                            precision=jax.lax.Precision.HIGHEST)  # fmt: skip
    one = partial(_conv_gemm, w=w, mode=mode, exact_input=exact_input)
    if x.shape[0] <= batch:
        return one(x)
    return jax.lax.map(lambda xb: one(xb[None])[0], x, batch_size=batch)
