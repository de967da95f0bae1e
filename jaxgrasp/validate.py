"""Checks at the library's boundary: the command line, file readers and public entry points.

Each raises `jaxgrasp.errors.InputError` with a one-line message that names the problem and
what to pass instead. They run once, where data enters; code behind a public entry point
trusts its inputs (its docstring says what they are). Shape checks work on traced arrays
too (they read static shapes); value checks only on concrete ones (`is_concrete`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.errors import InputError

# Largest extent accepted as meters: a tabletop object seen by a wrist camera spans at most
# about a metre; a cloud spanning more than this was almost certainly given in millimetres.
MAX_EXTENT_M = 3.0
# No cloud of fewer points than this is a cloud: a single point has no extent or shape.
MIN_CLOUD_POINTS = 2


def is_concrete(*xs) -> bool:
    """True when every x holds a value now (none is a tracer inside jit, vmap or grad)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def check_cloud(points, name: str = "cloud", min_points: int = MIN_CLOUD_POINTS) -> np.ndarray:
    """Validate a point cloud given in meters and return it as float32 (N, 3).

    Raises InputError for a non-numeric array, a shape other than (N, 3), fewer than
    `min_points` points, NaN or Inf values, or an extent over MAX_EXTENT_M (millimetres).
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None
    if arr.ndim != 2 or arr.shape[-1] != 3:
        raise InputError(f"{name}: expected shape (N, 3), got {tuple(arr.shape)}")
    n = arr.shape[0]
    if n == 0:
        raise InputError(f"{name}: the cloud is empty")
    if n < max(min_points, MIN_CLOUD_POINTS):
        raise InputError(
            f"{name}: {n} point(s), at least {max(min_points, MIN_CLOUD_POINTS)} needed"
        )
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: {int(bad.sum())} of {n} points have NaN or Inf coordinates")
    check_extent(float((arr.max(axis=0) - arr.min(axis=0)).max()), name)
    return arr.astype(np.float32)


def check_extent(extent: float, name: str) -> None:
    """InputError when a cloud's largest extent (m) is over MAX_EXTENT_M: millimetres."""
    if extent > MAX_EXTENT_M:
        raise InputError(
            f"{name}: spans {extent:.1f} in its units, more than {MAX_EXTENT_M:.0f} m if "
            f"those are meters; the values look like millimetres ({extent:.0f} mm = "
            f"{extent / 1000:.3g} m): pass meters (divide by 1000)"
        )


# An object the 2F-85 can take lies between these sizes (m, its largest extent): the gripper
# opens 85 mm and a tabletop object is at most about half a metre across.
MIN_OBJECT_EXTENT_M = 0.01
MAX_OBJECT_EXTENT_M = 0.5


def object_extent_problem(points, name: str) -> str | None:
    """Why a cloud (N, 3) m given as one object is not one (its largest extent over
    MAX_OBJECT_EXTENT_M or under MIN_OBJECT_EXTENT_M), naming the likely cause and what to
    pass; None when its size is an object's."""
    pts = np.asarray(points, np.float64)
    extent = float((pts.max(axis=0) - pts.min(axis=0)).max())
    if extent > MAX_OBJECT_EXTENT_M:
        return (f"{name}: spans {extent:.2f} m, more than any object the gripper can take "
                f"({MAX_OBJECT_EXTENT_M} m): a cloud normalised to the unit sphere spans about "
                "2 (pass it in meters), and a whole scene (a table, a room) needs its objects "
                "found first: pass --scene (perception.perceive_scene)")  # fmt: skip
    if extent < MIN_OBJECT_EXTENT_M:
        return (f"{name}: spans {extent * 1000:.1f} mm, less than the "
                f"{MIN_OBJECT_EXTENT_M * 1000:.0f} mm of anything the gripper can grasp: a "
                "cloud scaled down (decimetres, a normalisation) must be passed in meters")
    return None


def check_points(points, name: str) -> None:
    """InputError unless `points` has shape (N, 3) with N >= 1 (static shapes: jit-safe)."""
    shape = tuple(jnp.shape(points))
    if len(shape) != 2 or shape[1] != 3:
        raise InputError(f"{name}: expected shape (N, 3), got {shape}")
    if shape[0] == 0:
        raise InputError(f"{name}: the cloud is empty")


def check_shape(x, expected: tuple, name: str, dims: str) -> None:
    """InputError unless x's shape matches `expected` (None: any size on that axis); `dims`
    is how the message writes the expected shape, e.g. "(G, 8, 3)"."""
    shape = tuple(np.shape(x))
    same = len(shape) == len(expected)
    if not same or any(e not in (None, s) for e, s in zip(expected, shape, strict=False)):
        raise InputError(f"{name}: expected shape {dims}, got {shape}")


def as_float32(x, name: str) -> jax.Array:
    """x as a float32 JAX array; InputError when it is not numeric."""
    try:
        return jnp.asarray(x, dtype=jnp.float32)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None


def check_mask(mask, n: int, name: str) -> jax.Array | None:
    """A validity mask as a bool array of shape (n,), or None (all valid) when not given."""
    if mask is None:
        return None
    check_shape(mask, (n,), name, f"({n},)")
    return jnp.asarray(mask).astype(bool)


def all_valid_or(mask, n: int) -> jax.Array:
    """`mask`, or all True (n,) for None; inside or outside jit."""
    return jnp.ones((n,), dtype=bool) if mask is None else mask


def resolve_mask(mask, n: int, name: str) -> jax.Array:
    """The validity mask as bool (n,) (shape checked); all True when `mask` is None."""
    return all_valid_or(check_mask(mask, n, name), n)


def check_nonnegative(x, name: str) -> float:
    """x as a float; InputError unless it is a finite number >= 0 (a weight, kappa, ...)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {x!r}") from None
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{name}: must be a finite number >= 0, got {v}")
    return v


def check_count(x, name: str, minimum: int = 1) -> int:
    """x as an int; InputError unless it is an integer (not a bool) >= minimum."""
    if isinstance(x, bool) or not isinstance(x, int | np.integer) or x < minimum:
        raise InputError(f"{name}: expected an integer >= {minimum}, got {x!r}")
    return int(x)


def check_vector3(x, name: str) -> np.ndarray:
    """x as a float32 (3,) of finite numbers (a position or direction in meters)."""
    try:
        v = np.asarray(x, np.float32)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected 3 finite numbers, got {x!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(f"{name}: expected 3 finite numbers, got {np.asarray(x).tolist()}")
    return v
