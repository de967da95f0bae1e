"""Pure JAX point operations: sampling, neighbours, distances, normals, voxels, transforms.

Every function works on one cloud with fixed shapes (padding marked by boolean masks) and
is jit- and vmap-able; batch with `jax.vmap`.
"""

from jaxgrasp.ops.chamfer import chamfer_l1, chamfer_l2, fscore, nearest_sq_dists, safe_sqrt
from jaxgrasp.ops.fps import farthest_point_sample, fps_points
from jaxgrasp.ops.knn import knn, pairwise_sq_dists
from jaxgrasp.ops.normals import estimate_normals, estimate_normals_radius
from jaxgrasp.ops.transforms import (
    apply_transform,
    invert_transform,
    look_at,
    make_transform,
    quaternion_to_matrix,
    random_rigid_transform,
    random_rotation,
    random_yaw,
    yaw_transform,
)
from jaxgrasp.ops.voxel import voxel_downsample

__all__ = [
    "apply_transform",
    "chamfer_l1",
    "chamfer_l2",
    "estimate_normals",
    "estimate_normals_radius",
    "farthest_point_sample",
    "fps_points",
    "fscore",
    "invert_transform",
    "knn",
    "look_at",
    "make_transform",
    "nearest_sq_dists",
    "pairwise_sq_dists",
    "quaternion_to_matrix",
    "random_rigid_transform",
    "random_rotation",
    "random_yaw",
    "safe_sqrt",
    "voxel_downsample",
    "yaw_transform",
]
