"""GPD's grasp classifier: the LeNet of its default Eigen classifier, as a Flax NNX module.

conv1 (15 -> 20, 5x5 VALID) -> maxpool 2 -> conv2 (20 -> 50, 5x5 VALID) -> maxpool 2 ->
HWC flatten (7200) -> ip1 (7200 -> 500) + ReLU -> ip2 (500 -> 2); no activation after the
convolutions and no input scaling (uint8 values 0..255 as float32), as in GPD's
src/gpd/net/eigen_classifier.cpp. The score is GPD's: logit[1] - logit[0].

GPD's trained conv1, conv2, ip1 bias and ip2 load from a folder laid out like GPD's shared
reference copy (`lenet_15ch.npz` or `params/*.bin`), given by the caller or by the
environment variable JAXGRASP_GPD_ROOT. GPD's trained ip1 weights are not available, so
the dense layers are trained here; `dense_filter` selects them (the conv layers stay GPD's).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, UInt8

from jaxgrasp.atomic import write_npz
from jaxgrasp.errors import InputError
from jaxgrasp.ops.split_precision import resolve as resolve_split
from jaxgrasp.ops.split_precision import split_conv

GPD_ROOT_ENV = "JAXGRASP_GPD_ROOT"
IMAGE_SIZE = 60
IMAGE_CHANNELS = 15
FLAT_FEATURES = 12 * 12 * 50  # pool2 output, flattened row, col, channel (GPD's order)
HIDDEN = 500
# GPD's parameter files (models/lenet/15channels/params/) and their C-order shapes; the
# conv weights are OIHW, the dense weights [in, out] (see the shared GPD README).
GPD_PARAM_SHAPES = {
    "conv1_w": (20, 15, 5, 5),
    "conv1_b": (20,),
    "conv2_w": (50, 20, 5, 5),
    "conv2_b": (50,),
    "ip1_w": (FLAT_FEATURES, HIDDEN),
    "ip1_b": (HIDDEN,),
    "ip2_w": (HIDDEN, 2),
    "ip2_b": (2,),
}
GPD_PARAM_FILES = {
    "conv1_w": "conv1_weights.bin",
    "conv1_b": "conv1_biases.bin",
    "conv2_w": "conv2_weights.bin",
    "conv2_b": "conv2_biases.bin",
    "ip1_w": "ip1_weights.bin",
    "ip1_b": "ip1_biases.bin",
    "ip2_w": "ip2_weights.bin",
    "ip2_b": "ip2_biases.bin",
}
DENSE_KEYS = ("ip1_w", "ip1_b", "ip2_w", "ip2_b")

# The trainable dense layers (ip1, ip2); conv1/conv2 are GPD's trained filters.
dense_filter = nnx.All(nnx.Param, nnx.Any(nnx.PathContains("ip1"), nnx.PathContains("ip2")))
conv_filter = nnx.All(nnx.Param, nnx.Any(nnx.PathContains("conv1"), nnx.PathContains("conv2")))


def _max_pool2(x: Float[Array, "n h w c"]) -> Float[Array, "n h2 w2 c"]:
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")


class GPDLeNet(nnx.Module):
    """GPD's LeNet for 15-channel 60x60 grasp images; __call__ gives the two logits (N, 2).

    Parameters are named conv1, conv2, ip1, ip2 (GPD's names). All layers compute in float32:
    the dense ones at `precision` (HIGHEST by default, so an accelerator does not round to
    TF32/bf16), the convolutions by `conv` (`ops.split_precision.split_conv`: "float32" at
    HIGHEST; "bf16x6" / "bf16x3" as matrix products of input windows on bfloat16 units, the
    operands split into bfloat16 parts, float32's accuracy / about 1e-5; "auto": float32 on
    a CPU, bf16x6 elsewhere). conv1's input, the images' integers 0..255, is exact in
    bfloat16, so only its weights are split (3 terms) in either bf16 mode. On an H100
    GPD's convolutions in float32 took 70 ms for 2048 images (cuDNN's direct kernel), most
    of the grasp stage.
    """

    def __init__(self, rngs: nnx.Rngs, precision=jax.lax.Precision.HIGHEST, conv: str = "auto"):
        resolve_split(conv)  # a bad mode fails here, not at the first call
        self.conv_mode = conv
        conv = dict(padding="VALID", precision=precision, rngs=rngs)
        self.conv1 = nnx.Conv(IMAGE_CHANNELS, 20, (5, 5), **conv)
        self.conv2 = nnx.Conv(20, 50, (5, 5), **conv)
        self.ip1 = nnx.Linear(FLAT_FEATURES, HIDDEN, precision=precision, rngs=rngs)
        self.ip2 = nnx.Linear(HIDDEN, 2, precision=precision, rngs=rngs)

    def features(self, images: UInt8[Array, "n 60 60 15"]) -> Float[Array, "n 7200"]:
        """GPD's ip1 input: conv1 -> pool -> conv2 -> pool, flattened in HWC order."""
        shape = tuple(jnp.shape(images))
        if len(shape) != 4 or shape[1:] != (IMAGE_SIZE, IMAGE_SIZE, IMAGE_CHANNELS):
            raise InputError(f"GPD images: expected shape (N, 60, 60, 15), got {shape}")
        x = jnp.asarray(images).astype(jnp.float32)
        mode = resolve_split(self.conv_mode)
        if mode == "float32":
            x = _max_pool2(self.conv1(x))
            x = _max_pool2(self.conv2(x))
        else:
            c1, c2 = self.conv1, self.conv2
            x = _max_pool2(split_conv(x, c1.kernel[...], mode, exact_input=True) + c1.bias[...])
            x = _max_pool2(split_conv(x, c2.kernel[...], mode) + c2.bias[...])
        return x.reshape(x.shape[0], FLAT_FEATURES)

    def __call__(self, images: UInt8[Array, "n 60 60 15"]) -> Float[Array, "n 2"]:
        h = jax.nn.relu(self.ip1(self.features(images)))
        return self.ip2(h)


@nnx.jit
def gpd_score(model: GPDLeNet, images: UInt8[Array, "g 60 60 15"]) -> Float[Array, " g"]:
    """GPD's grasp score logit[1] - logit[0] (G,); positive = viable, sigmoid = P(class 1)."""
    logits = model(images)
    return logits[:, 1] - logits[:, 0]


def resolve_gpd_root(gpd_root: str | os.PathLike | None = None) -> Path:
    """The GPD weights folder: `gpd_root`, else $JAXGRASP_GPD_ROOT; InputError if neither."""
    if gpd_root is None:
        gpd_root = os.environ.get(GPD_ROOT_ENV)
        if not gpd_root:
            raise InputError(
                f"GPD's trained convolutions are not here: set {GPD_ROOT_ENV} (or pass "
                "--gpd-root DIR) to GPD's folder; `jaxgrasp data download-gpd DIR` fetches it"
            )
    root = Path(gpd_root)
    if not root.is_dir():
        raise InputError(f"GPD weights: {root} is not a folder (`jaxgrasp data download-gpd "
                         f"{root}` fetches GPD's trained network into it)")  # fmt: skip
    return root


def read_gpd_params(gpd_root: str | os.PathLike | None = None) -> dict[str, np.ndarray]:
    """GPD's LeNet parameters as float32 arrays in GPD's layout (GPD_PARAM_SHAPES).

    Reads `lenet_15ch.npz`, else the raw little-endian float32 `params/*.bin` files. Every
    key but ip1_w is required (GPD's trained ip1 weights are usually missing).
    """
    root = resolve_gpd_root(gpd_root)
    npz = root / "lenet_15ch.npz"
    if npz.is_file():
        params = _read_npz(npz, GPD_PARAM_SHAPES, required=set(GPD_PARAM_SHAPES) - {"ip1_w"})
    else:
        params = {}
        for key, name in GPD_PARAM_FILES.items():
            f = root / "params" / name
            if f.is_file():
                params[key] = _checked(
                    np.fromfile(f, "<f4"), key, GPD_PARAM_SHAPES[key], f, flat=True
                )
            elif key != "ip1_w":
                raise InputError(
                    f"GPD weights: {root} has neither lenet_15ch.npz nor params/{name}"
                )
    return params


def load_gpd_conv_weights(model: GPDLeNet, gpd_root: str | os.PathLike | None = None) -> tuple:
    """Load GPD's trained conv1, conv2, ip1 bias and ip2 into `model` (in place).

    OIHW conv weights become HWIO kernels. ip1's kernel is loaded too when the folder has
    GPD's ip1 weights (it usually does not); otherwise it keeps its current values.
    Returns the names of the GPD arrays loaded.
    """
    p = read_gpd_params(gpd_root)
    for layer in ("conv1", "conv2"):
        conv = getattr(model, layer)
        conv.kernel.set_value(jnp.asarray(p[f"{layer}_w"].transpose(2, 3, 1, 0)))
        conv.bias.set_value(jnp.asarray(p[f"{layer}_b"]))
    model.ip1.bias.set_value(jnp.asarray(p["ip1_b"]))
    model.ip2.kernel.set_value(jnp.asarray(p["ip2_w"]))
    model.ip2.bias.set_value(jnp.asarray(p["ip2_b"]))
    if "ip1_w" in p:
        model.ip1.kernel.set_value(jnp.asarray(p["ip1_w"]))
    return tuple(sorted(p))


def save_dense_weights(model: GPDLeNet, path: str | os.PathLike) -> Path:
    """Write ip1/ip2 as npz (ip1_w, ip1_b, ip2_w, ip2_b; GPD's [in, out] layout), atomically."""
    arrays = {
        "ip1_w": model.ip1.kernel.get_value(),
        "ip1_b": model.ip1.bias.get_value(),
        "ip2_w": model.ip2.kernel.get_value(),
        "ip2_b": model.ip2.bias.get_value(),
    }
    return write_npz(path, **{k: np.asarray(v, np.float32) for k, v in arrays.items()})


def load_dense_weights(model: GPDLeNet, path: str | os.PathLike) -> None:
    """Load ip1/ip2 written by `save_dense_weights` into `model` (in place).

    InputError for a missing or unreadable file, a missing key, a wrong shape or
    non-finite values; the model is left unchanged then.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"GPD dense weights: {path} does not exist")
    shapes = {k: GPD_PARAM_SHAPES[k] for k in DENSE_KEYS}
    p = _read_npz(path, shapes, required=set(DENSE_KEYS))
    model.ip1.kernel.set_value(jnp.asarray(p["ip1_w"]))
    model.ip1.bias.set_value(jnp.asarray(p["ip1_b"]))
    model.ip2.kernel.set_value(jnp.asarray(p["ip2_w"]))
    model.ip2.bias.set_value(jnp.asarray(p["ip2_b"]))


def placeholder_ip1_weights() -> np.ndarray:
    """The placeholder ip1 weights (7200, 500) [in, out] of GPD's recorded test vectors and
    reference runs (not trained): for file index i, in uint32 arithmetic,
    h = i * 2654435761 + 12345, w = ((h >> 8) * 2**-24 - 0.5) * 0.002 as float32."""
    i = np.arange(FLAT_FEATURES * HIDDEN, dtype=np.uint32)
    h = i * np.uint32(2654435761) + np.uint32(12345)
    w = ((h >> np.uint32(8)).astype(np.float64) * 2.0**-24 - 0.5) * 0.002
    return w.astype(np.float32).reshape(FLAT_FEATURES, HIDDEN)


def _read_npz(path: Path, shapes: dict, required: set) -> dict[str, np.ndarray]:
    """Arrays of `shapes` present in the npz at `path`, checked; InputError on any problem."""
    try:
        with np.load(path, allow_pickle=False) as f:
            files = set(f.files)
            missing = sorted(required - files)
            if missing:
                raise InputError(f"{path}: missing array(s) {', '.join(missing)}")
            return {k: _checked(f[k], k, s, path) for k, s in shapes.items() if k in files}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(f"{path}: not a readable npz file ({type(e).__name__})") from None


def _checked(arr: np.ndarray, key: str, shape: tuple, path, flat: bool = False) -> np.ndarray:
    """`arr` as float32 of `shape` (a `flat` .bin array is reshaped in C order), else InputError."""
    arr = np.asarray(arr)
    if flat and arr.size == int(np.prod(shape)):
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise InputError(f"{path}: {key} has shape {arr.shape}, expected {shape}")
    if not np.issubdtype(arr.dtype, np.floating) or not np.isfinite(arr).all():
        raise InputError(f"{path}: {key} is not finite floating point data")
    return arr.astype(np.float32)
