"""Per-edge storage of the fixed-step simulator: where each edge's value lives, how senders'
values reach their edges and how a receiver sums over its in-edges.

With packet drops (and in the saturated loop) every edge carries its own value: what its
receiver holds, whether its latest packet arrived, its weight.  Two layouts, one interface:

* `EdgeList` (any digraph): the network's edge order; a send is a gather ``x[src]`` and the
  sum over in-edges one gather per in-edge slot.
* `MeshSlots` (meshes): slot-major, slot k of agent i the edge from ``i - e_k`` along the
  k-th non-singleton axis (S = D N slots, those on the mesh's lower faces padding).  A send is
  D zero-padded shifts of the grid and the sum a sum over slots: dense and fused like
  `formation_jax.Network.neighbour_mean`, no gathers.  Padding slots receive zeros from every
  send, so they hold zeros and add nothing (their weight is 0 too).

Both take per-edge values in the network's order (``of_network``; the random packet draws
stay in that order, so both layouts see the same packets) and give each network edge's
position (``positions``), so the loop solvers' edge ids can be relabelled.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import device_array
from ._loop import pad_row
from .network import mesh_shifts

__all__ = ["EdgeList", "MeshSlots", "make_edges", "edge_rows"]


class EdgeList(eqx.Module):
    """Per-edge values in the network's edge order (E, ...)."""

    src: jax.Array  # (E,)
    into: jax.Array  # (Q, N) the ids of each agent's in-edges in increasing order, padded with E
    weight: jax.Array  # (E,) 1 / Q of the edge's receiver

    @property
    def size(self) -> int:
        return int(self.src.shape[0])

    def send(self, x):
        """(E, ...) each edge's sender's value from per-agent ``x`` (N, ...)."""
        return x[self.src]

    def sum(self, R):
        """``sum_{e: dst(e) = i} R_e`` for every agent, (N, ...), as one gather per in-edge slot (a
        scatter-add, `jax.ops.segment_sum`, costs 2x that on CPU: 0.28 against 0.13 ms for (E, 3) at
        128x128)."""
        R_pad = pad_row(R)
        out = R_pad[self.into[0]]
        for k in range(1, self.into.shape[0]):
            out = out + R_pad[self.into[k]]
        return out

    def sum_sent(self, live, x):
        """``sum_{e: dst(e) = i, live_e} x_src(e)`` for every agent, (N, ...)."""
        return self.sum(jnp.where(live[:, None], x[self.src], 0.0))

    def of_network(self, x):
        """Per-edge values in the network's edge order, in this layout: themselves."""
        return x

    def positions(self) -> np.ndarray:
        return np.arange(self.size)


class MeshSlots(eqx.Module):
    """Per-edge values of a mesh, slot-major (S = D N, ...): slot k of agent i (position k N + i)
    is the edge from ``i - e_k`` along the k-th non-singleton axis ``axes[k]``."""

    net_edge: jax.Array  # (S,) the network's id of each slot's edge, E on padding
    weight: jax.Array  # (S,) 1 / Q of the slot's agent, 0 on padding
    shape: tuple[int, ...] = eqx.field(static=True)
    axes: tuple[int, ...] = eqx.field(static=True)
    num_edges: int = eqx.field(static=True)

    @property
    def size(self) -> int:
        return len(self.axes) * int(np.prod(self.shape))

    def send(self, x):
        """(S, ...) each slot's sender's value from per-agent ``x`` (N, ...), zero on padding."""
        return jnp.concatenate(list(mesh_shifts(x, self.shape)), axis=0)

    def sum_sent(self, live, x):
        """``sum_{e: dst(e) = i, live_e} x_src(e)`` for every agent, (N, ...): slot by slot, the
        shifted grid where the slot is live, never the (S, ...) values of all edges (XLA on CPU
        writes out a concatenation it could read from its parts: a 0.27 ms kernel for (S, 3) at
        128x128 in the profile of delayed links with drops)."""
        N = x.shape[0]
        parts = [jnp.where(live[c * N : (c + 1) * N, None], s, 0.0) for c, s in enumerate(mesh_shifts(x, self.shape))]
        out = parts[0]
        for part in parts[1:]:
            out = out + part
        return out

    def sum(self, R):
        """``sum_{e: dst(e) = i} R_e`` for every agent, (N, ...): the sum over the slots."""
        N = R.shape[0] // len(self.axes)
        out = R[:N]
        for k in range(1, len(self.axes)):
            out = out + R[k * N : (k + 1) * N]
        return out

    def of_network(self, x):
        """(S, ...) per-edge values given in the network's edge order (zero / False on padding)."""
        return pad_row(x)[self.net_edge]

    def positions(self) -> np.ndarray:
        """(E,) the slot of each network edge."""
        net_edge = np.asarray(self.net_edge)
        pos = np.empty(self.num_edges, np.int64)
        live = net_edge < self.num_edges
        pos[net_edge[live]] = np.flatnonzero(live)
        return pos


def edge_rows(net) -> int:
    """How many per-edge rows `make_edges` keeps for ``net`` (D N on a mesh, E otherwise), for
    the memory estimate, without building it."""
    E = int(np.asarray(net.dst).size)
    if net.shape is not None and E:
        return sum(int(r) > 1 for r in net.shape) * int(net.num_agents)
    return E


def make_edges(net) -> EdgeList | MeshSlots:
    """The per-edge layout of ``net``: slots on a mesh, the edge list otherwise."""
    dst, src = np.asarray(net.dst, np.int64), np.asarray(net.src, np.int64)
    N, E = net.num_agents, dst.size
    inv_deg = np.asarray(net.inv_degree)
    if net.shape is not None and E:
        shape = tuple(int(r) for r in net.shape)
        axes = tuple(k for k, r in enumerate(shape) if r > 1)
        strides = {int(np.prod(shape[k + 1 :])): c for c, k in enumerate(axes)}
        slot = np.array([strides.get(int(s), -1) for s in dst - src])
        idx = np.stack(np.unravel_index(dst, shape), axis=1)  # (E, D)
        if np.all(slot >= 0) and np.all(idx[np.arange(E), np.array(axes)[slot]] > 0):
            pos = slot * N + dst
            net_edge = np.full(len(axes) * N, E, np.int64)
            net_edge[pos] = np.arange(E)
            if np.unique(pos).size == E:
                weight = np.zeros(len(axes) * N)
                weight[pos] = inv_deg[dst]
                return MeshSlots(device_array(net_edge), device_array(weight), shape, axes, E)
        raise ValueError("`net` has a mesh shape but its edges are not the mesh's links i - e_k -> i")
    return EdgeList(device_array(src), device_array(_in_edges(dst, N)), device_array(inv_deg[dst]))


def _in_edges(dst, N) -> np.ndarray:
    """(Q, N): the ids of agent i's in-edges in increasing order, padded with E (Q the largest
    in-degree, at least 1)."""
    E = dst.size
    order = np.argsort(dst, kind="stable")
    indeg = np.bincount(dst, minlength=N)
    Q = max(int(indeg.max()) if E else 0, 1)
    into = np.full((Q, N), E, np.int64)
    slot = np.arange(E) - np.concatenate([[0], np.cumsum(indeg)])[dst[order]]
    into[slot, dst[order]] = order
    return into
