"""Data parallelism over the devices of one host or of several (jax.sharding, jax.distributed).

One mesh axis, "data": a batch (training views, MC completions of many clouds, simulated
worlds) is split along its first axis over the devices; parameters and other shared inputs
are replicated. The jitted functions are the single-device ones: XLA partitions them from
the shardings of their inputs (the batch-mean loss and its gradients become an all-reduce),
so one device and many give the same numbers up to the order of floating-point sums.

Several hosts: call `init_distributed()` first in every process (jax.distributed reads the
coordinator and process ids from the cluster's environment, e.g. SLURM, or from
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID); `data_mesh()` then spans the
devices of all processes. On one host nothing is needed.

  from jaxgrasp import parallel
  mesh = parallel.data_mesh()                 # every device
  batch = parallel.shard(batch, mesh)         # (B, ...) split over "data"
  params = parallel.replicate(params, mesh)
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxgrasp.errors import InputError

AXIS = "data"


def init_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:  # fmt: skip
    """Join a multi-process run: jax.distributed.initialize() with the given values, or those
    it detects from the cluster (SLURM, Open MPI) or from JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID. A single process (none of those set) does nothing
    and gets False. Call it before anything else touches JAX."""
    cluster = any(
        int(os.environ.get(k, "1") or 1) > 1 for k in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")
    )
    if (
        coordinator_address is None
        and not cluster
        and not os.environ.get("JAX_COORDINATOR_ADDRESS")
    ):
        return False
    jax.distributed.initialize(coordinator_address, num_processes, process_id)
    return True


def data_mesh(num_devices: int | None = None) -> Mesh:
    """A one-axis ("data") mesh over the first `num_devices` devices (None: all of them, of
    every process)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise InputError(f"num_devices: {num_devices!r}, but {len(devices)} device(s) are visible")
    return Mesh(np.asarray(devices[:n]), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_divisible(n: int, mesh: Mesh, what: str = "batch") -> None:
    d = mesh.devices.size
    if n % d:
        raise InputError(
            f"{what} of {n} does not split evenly over {d} devices: use a multiple of {d}"
        )


def shard(tree, mesh: Mesh):
    """Every array of `tree` split along its first axis over the mesh (a multiple of its
    size), as global arrays."""
    for leaf in jax.tree.leaves(tree):
        check_divisible(np.shape(leaf)[0], mesh)
    return jax.device_put(tree, batch_sharding(mesh))


def replicate(tree, mesh: Mesh):
    """Every array of `tree` copied to every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))


def pad_to_devices(x: np.ndarray, mesh: Mesh) -> tuple[np.ndarray, int]:
    """x (B, ...) padded along axis 0 (repeating its last row) to a multiple of the mesh
    size, and B: for sweeps whose count is the user's, not a multiple of the devices."""
    x = np.asarray(x)
    d = mesh.devices.size
    pad = (-len(x)) % d
    if pad:
        x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
    return x, len(x) - pad
