"""Device mesh and shardings: one code path for 1 CPU, 8 GPUs or many hosts.

The mesh has two axes, `DATA_AXIS` and `FSDP_AXIS`. The batch is split over both; every
parameter (and its optimiser state) larger than `min_fsdp_size` elements is split along its
largest dimension divisible by the FSDP axis size, the rest is replicated. On one device both
axes have size 1 and every sharding is trivially replicated.

Multi-host is opt-in: `maybe_initialize_distributed` calls `jax.distributed.initialize` only
when asked (flag or the CFJAX_DISTRIBUTED environment variable), never by itself.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)


def maybe_initialize_distributed(
    enabled: bool | None = None,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Start `jax.distributed` if asked to; returns whether it did.

    `enabled=None` reads CFJAX_DISTRIBUTED ("1" to enable). The address, process count and id
    default to CFJAX_COORDINATOR, CFJAX_NUM_PROCESSES and CFJAX_PROCESS_ID when set, else to
    JAX's own cluster auto-detection.
    """
    if enabled is None:
        enabled = os.environ.get("CFJAX_DISTRIBUTED", "0") == "1"
    if not enabled:
        return False
    env = os.environ
    coordinator_address = coordinator_address or env.get("CFJAX_COORDINATOR")
    if num_processes is None and "CFJAX_NUM_PROCESSES" in env:
        num_processes = int(env["CFJAX_NUM_PROCESSES"])
    if process_id is None and "CFJAX_PROCESS_ID" in env:
        process_id = int(env["CFJAX_PROCESS_ID"])
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
    )
    return True


def make_mesh(fsdp: int = 1, devices: list | None = None) -> Mesh:
    """A (data, fsdp) mesh over all (or the given) devices; data = n_devices / fsdp."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp < 1 or n % fsdp:
        raise ValueError(f"fsdp={fsdp} must divide the number of devices ({n})")
    return Mesh(np.asarray(devices).reshape(n // fsdp, fsdp), BATCH_AXES)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) dim split over data and fsdp; other dims replicated."""
    return NamedSharding(mesh, P(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def fsdp_spec(shape: tuple[int, ...], fsdp_size: int, min_fsdp_size: int = 2**14) -> P:
    """Split the largest dim divisible by `fsdp_size`; replicate small or indivisible arrays."""
    if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) < min_fsdp_size:
        return P()
    for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
        if shape[dim] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[dim] = FSDP_AXIS
            return P(*spec)
    return P()


def fsdp_shardings(tree, mesh: Mesh, min_fsdp_size: int = 2**14):
    """NamedShardings for a pytree of arrays or ShapeDtypeStructs (e.g. from eval_shape)."""
    size = mesh.shape[FSDP_AXIS]

    def one(x):
        shape = getattr(x, "shape", ())
        return NamedSharding(mesh, fsdp_spec(tuple(shape), size, min_fsdp_size))

    return jax.tree.map(one, tree)


def shard_batch(batch, mesh: Mesh):
    """Per-process host batch -> global arrays split over the batch axes.

    Each process passes its own slice (its share of the global batch); on one process this
    is a plain `device_put`.
    """
    sharding = batch_sharding(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch
    )
