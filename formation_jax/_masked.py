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
import numpy as np

from ._checks import device_array
from ._edges import EdgeList, MeshSlots, make_edges
from ._loop import LevelSolver, WavefrontSolver, level_solver, pad_row
from ._rows import materialized as _materialized
from .comm import Comm, Saturation
from .network import Network

__all__ = ["Loop", "make_loop"]


def _chain_edges(net: Network) -> np.ndarray | None:
    """For a chain in C order (edge i-1 -> i for every i >= 1): the edge id into each agent (E
    for the first)."""
    dst = np.asarray(net.dst)
    src = np.asarray(net.src)
    N = net.num_agents
    if dst.size != N - 1 or not np.array_equal(np.sort(dst), np.arange(1, N)):
        return None
    if not np.array_equal(src[np.argsort(dst)], np.arange(N - 1)):
        return None
    into = np.full(N, dst.size, np.int64)
    into[dst] = np.arange(dst.size)
    return into


class Loop(eqx.Module):
    """The acceleration loop solvers available to a discrete run: a chain's associative scan,
    a mesh's wavefronts (`formation_jax._loop.WavefrontSolver` with per-edge weights), or
    topological levels for any other acyclic graph; with the per-edge layout ``edges``
    (`formation_jax._edges`) whose positions their edge ids index."""

    levels: LevelSolver | None
    chain_into: jax.Array | None
    wave: WavefrontSolver | None = None
    edges: EdgeList | MeshSlots | None = None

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
    """The loop structures a run needs: the per-edge layout with drops (any mode) or saturation,
    and the masked or saturated loop's solver with ideal communication and drops or saturation
    (the other modes have no loop; plain ideal uses the network's own solver).  With ``comm``
    None all are built."""
    ideal_loop = comm is None or (comm.mode == "ideal" and (comm.lossy or saturation is not None))
    edges = make_edges(net) if ideal_loop or comm.lossy else None
    if not ideal_loop:
        return Loop(levels=None, chain_into=None, edges=edges)
    pos = np.append(edges.positions(), edges.size)  # network edge id (E: none) -> position in `edges`

    def relabel(ids):
        return device_array(pos[np.asarray(ids)])

    chain = _chain_edges(net)
    chain = None if chain is None else relabel(chain)
    if comm is not None and chain is not None and saturation is None:
        return Loop(levels=None, chain_into=chain, edges=edges)
    wave = None
    if isinstance(net.solver, WavefrontSolver):
        wave = net.solver.with_edges(net.dst, net.src, net.num_agents)
        wave = eqx.tree_at(lambda m: (m.e_fold, m.e_axes), wave, (relabel(wave.e_fold), relabel(wave.e_axes)))
    levels = None
    if comm is None or wave is None:  # with ``comm`` None every structure (tests compare them)
        levels = _levels_of(net)
        if levels is not None:
            levels = eqx.tree_at(lambda m: m.edges, levels, relabel(levels.edges))
    return Loop(levels=levels, chain_into=chain if comm is None else None, wave=wave, edges=edges)


def _levels_of(net: Network) -> LevelSolver | None:
    """The level solver of the network's graph with its edge ids, or None when followers form a
    directed cycle."""
    return level_solver(net.num_agents, net.dst, net.src)
