"""Sharding of Monte Carlo / tuning batches over all JAX devices (1-D device mesh).

On one CPU there is one device and nothing changes.  With several devices
(GPUs, or ``XLA_FLAGS=--xla_force_host_platform_device_count=K`` on CPU, or a
run of several processes after `formation_jax.distributed.initialize`, where
``jax.devices()`` lists the devices of every process), the leading batch axis
of the initial states is split over a ``Mesh(devices, ("batch",))`` and
``jit`` partitions the vmapped solves accordingly; results are the same.

A batch is never left unsharded behind the user's back: `shard_batch` refuses a
batch that does not divide over the devices, and `pad_batch` pads one (the
Monte Carlo rollouts do, and drop the padding from every result).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from formation_jax import distributed

__all__ = ["batch_sharding", "shard_batch", "pad_batch"]


def batch_sharding(num: int, name: str = "batch"):
    """NamedSharding of a leading batch axis of ``num`` over all devices, or None for one device.

    Raises ``ValueError`` naming ``name`` when ``num`` is not a multiple of the device count."""
    devs = jax.devices()
    if len(devs) < 2:
        return None
    if num % len(devs):
        raise ValueError(
            f"`{name}` must be a multiple of the {len(devs)} devices to be split over them, got {num} "
            f"(use {num + len(devs) - num % len(devs)} or {max(len(devs), num - num % len(devs))})"
        )
    mesh = Mesh(np.asarray(devs), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def shard_batch(x, name: str = "batch"):
    """``x`` (the same host array on every process) with its leading axis sharded over the devices
    (unchanged on one device); see `batch_sharding` for the error on an uneven batch."""
    sh = batch_sharding(int(np.shape(x)[0]), name)
    return jax.device_put(x) if sh is None else distributed.global_array(x, sh)


def pad_batch(x, multiple: int | None = None):
    """``(x padded, count)``: ``x``'s leading axis padded to a multiple of the device count (or of
    ``multiple``) by repeating its last entry; ``count`` is the original length."""
    x = np.asarray(x)
    m = len(jax.devices()) if multiple is None else int(multiple)
    count = x.shape[0]
    extra = (-count) % m
    if extra:
        x = np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return x, count
