"""Sharding of Monte Carlo / tuning batches over all JAX devices (1-D device mesh).

On one CPU there is one device and nothing changes.  With several devices
(GPUs, or ``XLA_FLAGS=--xla_force_host_platform_device_count=K`` on CPU, or a
multi-host run after ``jax.distributed.initialize()``), the leading batch
axis of the initial states is split over a ``Mesh(devices, ("batch",))`` and
``jit`` partitions the vmapped solves accordingly; results are the same.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["batch_sharding", "shard_batch"]


def batch_sharding(num: int):
    """NamedSharding of a leading batch axis over all devices, or None for one device
    (or a batch that does not divide evenly)."""
    devs = jax.devices()
    if len(devs) < 2 or num % len(devs):
        return None
    mesh = Mesh(np.asarray(devs), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def shard_batch(x):
    """``x`` with its leading axis sharded over the devices (unchanged on one device)."""
    sh = batch_sharding(int(np.shape(x)[0]))
    return x if sh is None else jax.device_put(x, sh)
