"""One formation over several devices: the agent axis of a network and its state, sharded."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import distributed
from .network import Network

__all__ = ["shard_agents"]


def shard_agents(net: Network, x0=None, devices=None):
    """Lay the agent axis of ``net`` (and of the initial state ``x0 = (q0, p0)``) over ``devices``.

    Every array of the network whose leading axis has the N agents (offsets, leader mask, the
    loop's constants, per-agent gains or masses) and both states are split into equal blocks of
    agents, one per device, along a 1-D mesh ``("agents",)``; the other arrays are replicated.
    `formation_jax.simulate` on the result runs one program over all devices: XLA partitions it
    and inserts the communication the dynamics need.  The numbers do not change (a sharding is
    a layout, not an approximation); what it pays depends on the setting:

    * the paper's setting (the loop in closed form, ``AffineTsit5``): every agent's step is
      elementwise, and one all-reduce per step forms the error norm;
    * the fixed-step simulator of the non-ideal settings: neighbour means on a mesh need only the
      neighbouring blocks (halo exchanges along the first mesh axis);
    * the explicit loop (model mismatch, per-agent gains or masses): the forward substitution by
      wavefronts runs across the whole mesh in sequence, so it cannot be split usefully.

    Args:
        net: the formation.
        x0: optional initial state ``(q0, p0)``, (N, n) each.
        devices: the devices (default: all of ``jax.devices()``); N must be a multiple of their number.

    Returns:
        ``net`` sharded, or ``(net, (q0, p0))`` when ``x0`` is given.
    """
    if not isinstance(net, Network):
        raise ValueError(f"`net` must be a formation_jax Network, got {type(net).__name__}")
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("`devices` must name at least one device, got none")
    N = net.num_agents
    if N % len(devs):
        raise ValueError(f"`net` has {N} agents, which do not divide over the {len(devs)} devices (`devices`)")
    mesh = Mesh(np.asarray(devs, dtype=object), ("agents",))
    by_agent = NamedSharding(mesh, PartitionSpec("agents"))
    replicated = NamedSharding(mesh, PartitionSpec())

    def place(x):
        if not isinstance(x, (jax.Array, np.ndarray)):
            return x
        sharding = by_agent if x.ndim >= 1 and x.shape[0] == N else replicated
        if jax.process_count() > 1:
            return distributed.global_array(x, sharding)
        return jax.device_put(x, sharding)

    net = jax.tree_util.tree_map(place, net)
    if x0 is None:
        return net
    q0, p0 = x0
    for name, a in (("q0", q0), ("p0", p0)):
        if np.shape(a)[:1] != (N,):
            raise ValueError(f"`x0` {name} must have {N} rows (one per agent), got shape {np.shape(a)}")
    return net, (place(np.asarray(q0, float)), place(np.asarray(p0, float)))
