"""Data parallelism over a `jax.sharding.Mesh`: the batch is split along its leading axis over
the "data" axis; parameters are replicated, or (fsdp) each large leaf is split along its first
axis that divides evenly, ZeRO-3 style, and XLA gathers it where it is used. Multi-host runs call
`jax.distributed.initialize()` first and see every host's devices in one mesh.

A sweep (`mwmjax.train.sweep`) stacks K runs on a leading axis: its mesh has axes ("runs",
"data"), every stacked leaf is split over "runs" (whole runs per device) and each run's batch
over "data" where devices are left over (`runs_mesh`, `shard_runs`).
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mwmjax.errors import MWMError


def init_distributed() -> None:
    """Join a multi-host run (coordinator and process ids from the environment, e.g. on TPU pods
    or under SLURM); a no-op for a single process."""
    import os

    if any(k in os.environ for k in ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "SLURM_JOB_ID", "TPU_WORKER_ID")):
        jax.distributed.initialize()


def make_mesh(num_devices: int | None = None) -> Mesh:
    devs = jax.devices()
    n = len(devs) if num_devices in (None, 0) else num_devices
    if n > len(devs):
        raise MWMError(f"asked for {n} devices but JAX sees {len(devs)} ({jax.default_backend()})")
    return Mesh(np.asarray(devs[:n]), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def param_shardings(tree, mesh: Mesh, fsdp: bool = False, min_size: int = 2**16):
    """A sharding per leaf: replicated, or with fsdp the first evenly divisible axis over "data"."""
    n = mesh.shape["data"]

    def one(a):
        shape = getattr(a, "shape", ())
        if fsdp and int(np.prod(shape, dtype=np.int64)) >= min_size:
            for ax, d in enumerate(shape):
                if d % n == 0:
                    return NamedSharding(mesh, P(*([None] * ax + ["data"])))
        return NamedSharding(mesh, P())

    return jax.tree_util.tree_map(one, tree)


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Put a host batch on the mesh, split along its leading (batch) axis."""
    n = mesh.shape["data"]
    sh = batch_sharding(mesh)
    out = {}
    for k, v in batch.items():
        if np.ndim(v) == 0:
            out[k] = v
            continue
        if v.shape[0] % n:
            raise MWMError(f"batch size {v.shape[0]} ({k}) is not divisible by the {n} devices of the mesh")
        out[k] = jax.device_put(v, sh)
    return out


def put_tree(tree, shardings):
    return jax.tree_util.tree_map(lambda a, s: jax.device_put(a, s), tree, shardings)


def runs_mesh(num_devices: int | None, runs: int, batch_size: int) -> Mesh | None:
    """A ("runs", "data") mesh for K stacked runs: as many devices on "runs" as divide both the
    device count and K, then as many of the rest on "data" as divide the batch. None when that
    is one device. num_devices: None or 0 for all."""
    devs = jax.devices()
    n = len(devs) if num_devices in (None, 0) else num_devices
    if n > len(devs):
        raise MWMError(f"asked for {n} devices but JAX sees {len(devs)} ({jax.default_backend()})")
    r = math.gcd(runs, n)
    d = math.gcd(batch_size, n // r)
    if r * d == 1:
        return None
    return Mesh(np.asarray(devs[: r * d]).reshape(r, d), ("runs", "data"))


def shard_runs(tree, mesh: Mesh, batch: bool = False):
    """Put a stacked tree (every leaf (K, ...)) on the mesh split over "runs"; with `batch`, the
    second axis (each run's batch) also over "data"."""
    spec = P("runs", "data") if batch else P("runs")
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, NamedSharding(mesh, spec)), tree)
