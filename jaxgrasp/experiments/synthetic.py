"""Synthetic inputs of the grasp stage: a built-in object's complete cloud with a std shaped
like a completion's, and random grasps on a cloud (bench/grasp.py, the tests).

`cloud_with_std(name, n, seed)`: n surface points of a built-in object (m) and a per-point
std that is 0 on the side facing +x (the side a single view saw) and uniform in FAR_STD_M on
the other half, the paper's 2-6 mm on the far side of objects.
`random_grasps(points, g, seed)`: g grasps at random cloud points with random rotations and
a 5 cm opening, as (scores (g,), contact points (g, 8, 3)) for Algorithm 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.data.procedural import make_builtin
from jaxgrasp.data.views import complete_cloud
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, contact_points
from jaxgrasp.ops.transforms import random_rotation

FAR_STD_M = (0.002, 0.006)  # the paper's std on the far side of objects: 2 to 6 mm
GRASP_WIDTH_M = 0.05


def cloud_with_std(name: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) float32 m, std (n,) float32 m) of built-in object `name` (see the
    module)."""
    pts = complete_cloud(make_builtin(name), n).astype(np.float32)
    rng = np.random.default_rng(seed)
    far = pts[:, 0] < np.median(pts[:, 0])
    std = np.where(far, rng.uniform(*FAR_STD_M, n), 0.0).astype(np.float32)
    return pts, std


def random_grasps(points, g: int, seed: int) -> tuple[jax.Array, jax.Array]:
    """(scores (g,), contact points (g, 8, 3)) of g random grasps on `points` (see the
    module)."""
    points = jnp.asarray(points)
    keys = jax.random.split(jax.random.key(seed), g + 2)
    rot = jax.vmap(random_rotation)(keys[2:])
    idx = jax.random.choice(keys[0], points.shape[0], (g,), replace=g > points.shape[0])
    pose = jnp.zeros((g, 4, 4)).at[:, :3, :3].set(rot).at[:, :3, 3].set(points[idx])
    pose = pose.at[:, 3, 3].set(1)
    widths = jnp.full((g,), GRASP_WIDTH_M, jnp.float32)
    scores = jax.random.normal(keys[1], (g,))
    return scores, contact_points(pose, widths, ROBOTIQ_2F85)
