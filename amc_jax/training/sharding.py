"""Device mesh and shardings for training: a ('data', 'fsdp') mesh, size-threshold FSDP, batch over both axes.

Parameters, optimizer state and EMA: an array of at least `min_bytes` (4 MiB) is sharded over 'fsdp' along its
largest axis divisible by the fsdp size; anything smaller, or with no divisible axis, is replicated (sharding tiny
arrays costs more in collectives than it saves in memory). The batch's leading axis is split over both mesh axes.

stack.md: `jax.make_mesh` creates Explicit axes by default, under which `with_sharding_constraint` errors; we pass
`AxisType.Auto` for both axes. Use `jax.set_mesh(mesh)` as a context to make it the ambient mesh.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from amc_jax.typing import PyTree

__all__ = [
    "BATCH_AXES",
    "DATA_AXIS",
    "FSDP_AXIS",
    "batch_sharding",
    "fsdp_sharding",
    "make_mesh",
    "replicated",
    "shard_batch",
]

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)
MIN_FSDP_BYTES = 4 * 2**20


def make_mesh(fsdp: int = 1, data: int | None = None, devices=None) -> jax.sharding.Mesh:
    """A ('data', 'fsdp') mesh over `devices` (default all); `data` defaults to n_devices // fsdp."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp < 1 or n % fsdp:
        raise ValueError(f"fsdp={fsdp} must be a positive divisor of the device count {n}")
    data = n // fsdp if data is None else data
    if data * fsdp != n:
        raise ValueError(f"mesh shape (data={data}, fsdp={fsdp}) does not cover the {n} devices")
    auto = (jax.sharding.AxisType.Auto,) * 2
    return jax.make_mesh((data, fsdp), BATCH_AXES, axis_types=auto, devices=devices)


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _fsdp_spec(shape: tuple[int, ...], itemsize: int, fsdp: int, min_bytes: int) -> P:
    if fsdp == 1 or math.prod(shape) * itemsize < min_bytes:
        return P()
    # Largest divisible axis first; ties go to the later axis (the contiguous one for row-major kernels).
    order = sorted(range(len(shape)), key=lambda i: (shape[i], i), reverse=True)
    for i in order:
        if shape[i] % fsdp == 0:
            spec = [None] * len(shape)
            spec[i] = FSDP_AXIS
            return P(*spec)
    return P()


def fsdp_sharding(tree: PyTree, mesh: jax.sharding.Mesh, min_bytes: int = MIN_FSDP_BYTES) -> PyTree:
    """NamedShardings for a pytree of arrays or ShapeDtypeStructs (see the module docstring for the rule)."""
    fsdp = mesh.shape[FSDP_AXIS]

    def one(x):
        if not hasattr(x, "shape") or x.ndim == 0:
            return replicated(mesh)
        return NamedSharding(mesh, _fsdp_spec(tuple(x.shape), np.dtype(x.dtype).itemsize, fsdp, min_bytes))

    return jax.tree.map(one, tree)


def batch_sharding(mesh: jax.sharding.Mesh, tree: PyTree | None = None) -> PyTree:
    """Sharding of the batch: leading axis over ('data', 'fsdp'); scalars replicated. Without `tree`, one sharding."""
    spec = NamedSharding(mesh, P(BATCH_AXES))
    if tree is None:
        return spec
    return jax.tree.map(lambda x: spec if np.ndim(x) >= 1 else replicated(mesh), tree)


def shard_batch(batch: PyTree, mesh: jax.sharding.Mesh) -> PyTree:
    """Place a host batch (numpy leaves, same on every process) on the mesh, leading axis split over all devices."""
    n = mesh.size

    def put(x):
        x = np.asarray(x)
        if x.ndim >= 1 and x.shape[0] % n:
            raise ValueError(f"batch leading axis {x.shape[0]} is not divisible by the {n} devices of the mesh")
        sharding = NamedSharding(mesh, P(BATCH_AXES)) if x.ndim >= 1 else replicated(mesh)
        return jax.device_put(x, sharding)

    return jax.tree.map(put, batch)
