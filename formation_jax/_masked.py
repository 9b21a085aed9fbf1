"""The loop structures of a fixed-step run: per-edge sums (packet drops) and the exact solvers
of the masked and the saturated acceleration loops (ideal links with drops or saturation).

With ideal links and drops a follower's acceleration is its own part plus the weighted sum over
the in-edges that are up of its neighbours' accelerations (the edges that are down hold their
last value): ``a = b + W_w a`` with per-edge weights ``w`` that change at every packet, lower
triangular in a topological order, so solved exactly by forward substitution.  Under saturation
the loop is nonlinear, ``a_i = drift_i + sat(v_i + sum_e w_e a_src(e))``, solved the same way.
`formation_jax._channels.Ideal` calls them; `formation_jax._loop` has the solvers themselves.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._loop import LevelSolver, WavefrontSolver, level_solver, pad_row
from ._rows import materialized as _materialized
from .comm import Comm, Saturation
from .network import Network

__all__ = ["Loop", "make_loop"]


def _chain_edges(net: Network) -> jax.Array | None:
    """For a chain in C order (edge i-1 -> i for every i >= 1): the edge id into each agent."""
    dst = np.asarray(net.dst)
    src = np.asarray(net.src)
    N = net.num_agents
    if dst.size != N - 1 or not np.array_equal(np.sort(dst), np.arange(1, N)):
        return None
    if not np.array_equal(src[np.argsort(dst)], np.arange(N - 1)):
        return None
    into = np.full(N, dst.size, np.int64)
    into[dst] = np.arange(dst.size)
    return jnp.asarray(into)


class Loop(eqx.Module):
    """The acceleration loop solvers available to a discrete run: a chain's associative scan,
    a mesh's wavefronts (`formation_jax._loop.WavefrontSolver` with per-edge weights), or
    topological levels for any other acyclic graph."""

    levels: LevelSolver | None
    chain_into: jax.Array | None
    wave: WavefrontSolver | None = None
    into: jax.Array | None = None  # (Q, N) the ids of each agent's in-edges, padded with E (drops)

    def edge_sum(self, R):
        """``sum_{e: dst(e) = i} R_e`` for every agent, (N, ...), as one gather per in-edge slot (a
        scatter-add, `jax.ops.segment_sum`, costs 2x that on CPU: 0.28 against 0.13 ms for (E, 3) at
        128x128)."""
        R_pad = pad_row(R)
        out = R_pad[self.into[0]]
        for k in range(1, self.into.shape[0]):
            out = out + R_pad[self.into[k]]
        return out

    def masked(self, b, edge_w):
        """Exact ``a = b + W_w a`` with edge weights ``edge_w`` (lower triangular after ordering)."""
        if self.chain_into is not None:
            w = pad_row(edge_w)[self.chain_into]

            def combine(x, y):
                return x[0] * y[0], y[0][..., None] * x[1] + y[1]

            _, a = jax.lax.associative_scan(combine, (w, b))
            return a
        if self.wave is not None:
            return self.wave.solve(_materialized(b), edge_w)
        return self.levels.solve(b, edge_w)

    @property
    def forward_substitution(self) -> bool:
        """Whether a nonlinear loop (saturation) can be solved: the graph is acyclic."""
        return self.wave is not None or self.levels is not None

    def nonlinear(self, like, edge_w, post, args):
        """Exact ``a_i = post(sum_e w_e a_src(e), *args_i)``, agent after agent in a topological
        order (wavefronts on a mesh, levels otherwise); ``like`` gives the shape and dtype."""
        if self.wave is not None:
            return self.wave.solve(like, edge_w, post=post, args=tuple(_materialized(x) for x in args))
        return self.levels.solve(like, edge_w, post=post, args=args)


def make_loop(net: Network, comm: Comm | None = None, saturation: Saturation | None = None) -> Loop:
    """The loop structures a run needs: the in-edge slots of the per-edge means with drops (any
    mode), and the masked or saturated loop's solver with ideal communication and drops or
    saturation (the other modes have no loop; plain ideal uses the network's own solver).  With
    ``comm`` None all are built."""
    into = _in_edges(net) if comm is None or comm.lossy else None
    if comm is not None and not (comm.mode == "ideal" and (comm.lossy or saturation is not None)):
        return Loop(levels=None, chain_into=None, into=into)
    chain = _chain_edges(net)
    wave = None
    if isinstance(net.solver, WavefrontSolver):
        wave = net.solver.with_edges(net.dst, net.src, net.num_agents)
    if comm is None:  # every structure (tests compare them)
        return Loop(levels=_levels_of(net), chain_into=chain, wave=wave, into=into)
    if chain is not None and saturation is None:
        return Loop(levels=None, chain_into=chain, into=into)
    return Loop(levels=None if wave is not None else _levels_of(net), chain_into=None, wave=wave, into=into)


def _levels_of(net: Network) -> LevelSolver | None:
    """The level solver of the network's graph with its edge ids, or None when followers form a
    directed cycle."""
    return level_solver(net.num_agents, net.dst, net.src)


def _in_edges(net: Network) -> jax.Array:
    """(Q, N): the ids of agent i's in-edges in increasing order, padded with E (Q the largest
    in-degree, at least 1)."""
    dst = np.asarray(net.dst)
    N, E = net.num_agents, dst.size
    order = np.argsort(dst, kind="stable")
    indeg = np.bincount(dst, minlength=N)
    Q = max(int(indeg.max()) if E else 0, 1)
    into = np.full((Q, N), E, np.int64)
    slot = np.arange(E) - np.concatenate([[0], np.cumsum(indeg)])[dst[order]]
    into[slot, dst[order]] = order
    return jnp.asarray(into)
