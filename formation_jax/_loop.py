"""Exact solvers of the acceleration loop ``(I - W) a = b``.

With ideal communication a follower's reference acceleration is the mean of
its in-neighbours' *actual* accelerations at the same instant (docs/model.md,
"Controller"), so at every evaluation of the vector field

    a_i = b_i + (1 / Q_i) * sum_{j in N(i)} a_j      (followers),
    a_i = b_i                                        (leaders),

i.e. ``(I - W) a = b`` with ``W`` the row-normalised in-neighbour matrix.  The
loop must be solved exactly: any lag or truncation breaks the gain-1
propagation of errors down the mesh and shows up as false amplification on
long chains.  Three exact solvers, chosen from the graph:

* `ChainSolver` (1-D mesh, also any mesh with one non-singleton axis):
  ``a = cumsum(b)``.  O(N) work, parallel.
* `WavefrontSolver` (D >= 2 meshes): forward substitution by wavefronts
  ``s = i^1 + ... + i^D``.  The data is laid out "skewed", one row per
  wavefront, so each of the ``sum(r^k) - D + 1`` sequential steps is a few
  dense vector operations on one wavefront (shifts, no gathers); the layout
  change is one gather each way.  O(N) work, no N x N matrix.
* `LevelSolver` (general acyclic digraphs): the same forward
  substitution by topological levels with padded gathers.  O(L * W * Qmax)
  work for L levels of width at most W.
* `DenseSolver` (digraphs with a directed cycle among followers):
  multiplication by the precomputed ``(I - W)^-1``.  O(N^2) memory and work
  per evaluation: fine for hundreds of agents, not for 10^4.

All are linear in ``b`` and written with ``lax`` primitives, so ``jax.grad``
and ``jax.vmap`` pass through them.

In the paper's setting (controller model = plant, shared mass and gains) the
network does not call them per evaluation: ``(I - W)^-1 b`` has a closed form
there (`formation_jax.Network._accelerations_reduced`), whose two
constants are solved once with these solvers when the network is built.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import device_array
from .graphs import Graph
from .graphs import _levels as _graph_levels


def pad_row(x):
    """``x`` with one zero row appended along axis 0: the target of the padded indices (N, E)."""
    return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)], axis=0)


class ChainSolver(eqx.Module):
    """``a = cumsum(b)``: the loop of a chain (every follower has Q = 1)."""

    def __call__(self, b):
        return jnp.cumsum(b, axis=0)


class WavefrontSolver(eqx.Module):
    """Forward substitution of a D-dimensional mesh by wavefronts (see module doc)."""

    skew_index: jax.Array  # (L * P,) index into b padded with one zero row
    unskew_index: jax.Array  # (N,) index into the skewed (L * P) rows
    w_fold: jax.Array  # (L, P) weight of the predecessor along the folded axis
    w_axes: jax.Array  # (L, P, D - 1) weight of the predecessor along each other axis
    strides: tuple[int, ...] = eqx.field(static=True)
    num_levels: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    # With `with_edges`: the id of the edge from each predecessor (E where there is none), so that
    # `solve` can take per-edge weights at call time (the masked loop of packet drops).
    e_fold: jax.Array | None = None  # (L, P)
    e_axes: jax.Array | None = None  # (L, P, D - 1)

    def skew(self, x):
        """(N, ...) per-agent values in the skewed layout (L, P, ...), zero on padding."""
        return pad_row(x)[self.skew_index].reshape((self.num_levels, self.width) + x.shape[1:])

    def unskew(self, rows):
        """The inverse of `skew`: (L, P, ...) -> (N, ...)."""
        rest = rows.shape[2:]
        return rows.reshape((-1,) + rest)[self.unskew_index]

    def __call__(self, b):
        return self.solve(b)

    def solve(self, b, edge_w=None, post=None, args=()):
        """``a_i = b_i + sum_e w_e a_src(e)``, or ``a_i = post(m_i, *args_i)`` with
        ``m_i = sum_e w_e a_src(e)`` (nonlinear, e.g. saturated), wavefront by wavefront.

        ``edge_w`` (E,): per-edge weights in the network's edge order (needs `with_edges`);
        default the mesh's 1 / Q_i.  ``args``: (N, ...) per-agent arrays handed to ``post``
        row by row in the skewed layout (``post`` must map zero arguments to finite values with
        finite derivatives: padding cells see them)."""
        rest = b.shape[1:]
        if edge_w is None:
            wf, wa = self.w_fold, self.w_axes
        else:
            if self.e_fold is None:
                raise ValueError("per-edge weights need the solver's edge ids (`with_edges`)")
            w_pad = pad_row(edge_w)
            wf, wa = w_pad[self.e_fold], w_pad[self.e_axes]
        expand = (slice(None),) + (None,) * len(rest)
        xs = (wf, wa, self.skew(b) if post is None else tuple(self.skew(x) for x in args))

        def step(a_prev, row):
            w_f, w_a, data = row
            m = w_f[expand] * a_prev
            for k, stride in enumerate(self.strides):
                m = m + w_a[:, k][expand] * jnp.roll(a_prev, stride, axis=0)
            a = data + m if post is None else post(m, *data)
            return a, a

        _, rows = jax.lax.scan(step, jnp.zeros((self.width,) + rest, b.dtype), xs)
        return self.unskew(rows)

    def with_edges(self, dst, src, num_agents: int) -> "WavefrontSolver":
        """This solver with the edge id of every predecessor link, from the network's edge list
        ``src[e] -> dst[e]`` (the mesh's own edges, in any order)."""
        dst, src = np.asarray(dst, np.int64), np.asarray(src, np.int64)
        N, E = int(num_agents), dst.size
        key = dst * (N + 1) + src
        order = np.argsort(key)
        sorted_key = key[order]
        skew = np.asarray(self.skew_index).reshape(self.num_levels, self.width)
        prev = np.concatenate([np.full((1, self.width), N), skew[:-1]], axis=0)  # row s - 1

        def ids(pred, live):
            k = skew * (N + 1) + pred
            pos = np.clip(np.searchsorted(sorted_key, k), 0, max(E - 1, 0))
            found = live & (sorted_key[pos] == k) if E else np.zeros_like(live)
            if np.any(live & ~found):
                raise ValueError("the network's edges are not the mesh's predecessor links")
            return np.where(found, order[pos] if E else 0, E)

        e_fold = ids(prev, np.asarray(self.w_fold) > 0)
        cols = [ids(np.roll(prev, s, axis=1), np.asarray(self.w_axes)[..., k] > 0) for k, s in enumerate(self.strides)]
        e_axes = np.stack(cols, axis=-1) if cols else np.zeros(skew.shape + (0,), np.int64)
        return eqx.tree_at(
            lambda m: (m.e_fold, m.e_axes),
            self,
            (device_array(e_fold), device_array(e_axes)),
            is_leaf=lambda x: x is None,
        )


class LevelSolver(eqx.Module):
    """Forward substitution of an acyclic digraph by topological levels."""

    nodes: jax.Array  # (L, Wd) agent indices per level, padded with N
    preds: jax.Array  # (L, Wd, Qmax) in-neighbours, padded with N
    weights: jax.Array  # (L, Wd, Qmax) 1 / Q_i, 0 on padding
    edges: jax.Array  # (L, Wd, Qmax) the ids of those in-edges in the edge list, padded with E

    def __call__(self, b):
        return self.solve(b)

    def solve(self, b, edge_w=None, post=None, args=()):
        """``a_i = b_i + sum_e w_e a_src(e)``, or ``a_i = post(m_i, *args_i)`` with
        ``m_i = sum_e w_e a_src(e)`` (nonlinear, e.g. saturated), level by level.

        ``edge_w`` (E,): per-edge weights in the edge list's order (default 1 / Q_i, the loop of
        ideal links); ``args``: (N, ...) per-agent arrays handed to ``post`` for the agents of
        each level (``post`` must map zero arguments to finite values: padding sees them)."""
        rest = b.shape[1:]
        w = self.weights if edge_w is None else pad_row(edge_w)[self.edges]
        b_pad, args_pad = pad_row(b), tuple(pad_row(x) for x in args)
        expand = (slice(None), slice(None)) + (None,) * len(rest)

        def step(a_pad, xs):
            nodes, preds, w = xs
            m = jnp.sum(w[expand] * a_pad[preds], axis=1)
            val = b_pad[nodes] + m if post is None else post(m, *(x[nodes] for x in args_pad))
            return a_pad.at[nodes].set(val), None

        a_pad, _ = jax.lax.scan(step, jnp.zeros_like(b_pad), (self.nodes, self.preds, w))
        return a_pad[:-1]


class DenseSolver(eqx.Module):
    """``a = (I - W)^-1 b`` with the inverse precomputed: O(N^2) per call."""

    inverse: jax.Array  # (N, N)

    def __call__(self, b):
        flat = b.reshape(b.shape[0], -1)
        return (self.inverse @ flat).reshape(b.shape)


def solve_numpy(graph: Graph, b) -> np.ndarray:
    """``(I - W)^-1 b`` in NumPy, for the constants a network solves once when it is built.

    Forward substitution by topological levels on acyclic graphs (each level's agents add
    their in-neighbours' solved values, O(edges)), a dense solve when followers form a
    cycle.  The same exact solve as `make_solver`'s (tested equal), without compiling
    an XLA program for a single call (0.15-0.2 s at start-up).
    """
    b = np.asarray(b, dtype=float)
    if not graph.is_acyclic:
        return np.linalg.solve(np.eye(graph.num_agents) - weight_matrix(graph), b)
    a = b.copy()
    dst, src = np.asarray(graph.dst), np.asarray(graph.src)
    if dst.size == 0:
        return a
    w = 1.0 / np.asarray(graph.in_degree, dtype=float)[dst]
    lev = np.asarray(graph.levels)[dst]
    order = np.argsort(lev, kind="stable")
    dst, src, w, lev = dst[order], src[order], w[order], lev[order]
    cuts = np.flatnonzero(np.diff(lev)) + 1
    expand = (slice(None),) + (None,) * (b.ndim - 1)
    for d, s_, ww in zip(np.split(dst, cuts), np.split(src, cuts), np.split(w, cuts)):
        np.add.at(a, d, ww[expand] * a[s_])  # sources sit on lower levels: already solved
    return a


def weight_matrix(graph: Graph) -> np.ndarray:
    """Dense row-normalised in-neighbour matrix W (for tests and small graphs)."""
    N = graph.num_agents
    W = np.zeros((N, N))
    W[graph.dst, graph.src] = 1.0 / graph.in_degree[graph.dst]
    return W


def make_solver(graph: Graph, method: str = "auto"):
    """The exact loop solver for ``graph``.

    ``method``: ``"auto"`` (chain / wavefront for meshes, levels for DAGs,
    dense for cyclic digraphs), or force one of ``"chain"``, ``"wavefront"``,
    ``"levels"``, ``"dense"``.
    """
    methods = ("auto", "chain", "wavefront", "levels", "dense")
    if method not in methods:
        raise ValueError(f"`method` must be one of {methods}, got {method!r}")
    if method == "auto":
        if graph.is_mesh:
            nontrivial = [r for r in graph.shape if r > 1]
            method = "chain" if len(nontrivial) <= 1 else "wavefront"
        else:
            method = "levels" if graph.is_acyclic else "dense"
    if method == "chain":
        if not graph.is_mesh or sum(r > 1 for r in graph.shape) > 1:
            raise ValueError("`method='chain'` needs a mesh with one non-singleton axis")
        return ChainSolver()
    if method == "wavefront":
        if not graph.is_mesh:
            raise ValueError("`method='wavefront'` needs a mesh graph")
        return _wavefront(graph.shape)
    if method == "levels":
        if not graph.is_acyclic:
            raise ValueError("`method='levels'` needs an acyclic graph")
        return _levels(graph)
    W = weight_matrix(graph)
    return DenseSolver(device_array(np.linalg.inv(np.eye(graph.num_agents) - W)))


def _wavefront(shape: tuple[int, ...]) -> WavefrontSolver:
    shape = tuple(int(r) for r in shape)
    N = int(np.prod(shape))
    axes = [k for k, r in enumerate(shape) if r > 1]
    if len(axes) < 2:
        raise ValueError(f"`shape` {shape} needs two non-singleton axes for a wavefront solve")
    fold = max(axes, key=lambda k: shape[k])  # fold the longest axis: fewest skewed cells
    others = [k for k in axes if k != fold]
    sizes = [shape[k] for k in others]
    P = int(np.prod(sizes))
    L = sum(shape[k] for k in axes) - len(axes) + 1
    m = shape[fold]
    # Multi-index of every cell of one wavefront row (C order over `others`).
    cell = np.stack(np.unravel_index(np.arange(P), sizes), axis=1) if sizes else np.zeros((1, 0), int)
    s = np.arange(L)[:, None]
    j = s - cell.sum(axis=1)[None, :]  # index along the folded axis, (L, P)
    valid = (j >= 0) & (j < m)
    full = np.zeros((L, P, len(shape)), np.int64)
    for c, k in enumerate(others):
        full[:, :, k] = cell[None, :, c]
    full[:, :, fold] = np.clip(j, 0, m - 1)
    flat = np.ravel_multi_index(tuple(full[..., k] for k in range(len(shape))), shape)
    skew_index = np.where(valid, flat, N).reshape(-1)
    unskew = np.empty(N, np.int64)
    unskew[flat[valid]] = (np.arange(L)[:, None] * P + np.arange(P)[None, :])[valid]
    has_fold = valid & (j > 0)
    has_axis = np.stack([valid & (cell[None, :, c] > 0) for c in range(len(others))], axis=-1)
    Q = has_fold.astype(float) + has_axis.sum(axis=-1)
    inv_q = np.where(Q > 0, 1.0 / np.maximum(Q, 1.0), 0.0)
    strides = tuple(int(np.prod(sizes[c + 1 :])) for c in range(len(others)))
    return WavefrontSolver(
        skew_index=device_array(skew_index),
        unskew_index=device_array(unskew),
        w_fold=device_array(inv_q * has_fold),
        w_axes=device_array(inv_q[..., None] * has_axis),
        strides=strides,
        num_levels=L,
        width=P,
    )


def _levels(graph: Graph) -> LevelSolver:
    return level_solver(graph.num_agents, graph.dst, graph.src, graph.levels)


def level_solver(num_agents: int, dst, src, levels=None) -> LevelSolver | None:
    """The `LevelSolver` of the digraph with edges ``src[e] -> dst[e]`` (in any order; the edge
    ids of per-edge weights are positions in it), or None when it has a directed cycle.
    ``levels``: the longest-path level of every agent, computed when not given."""
    N = int(num_agents)
    dst, src = np.asarray(dst, np.int64), np.asarray(src, np.int64)
    E = dst.size
    lev = _graph_levels(N, dst, src, None) if levels is None else np.asarray(levels, np.int64)
    if lev is None:
        return None
    L = int(lev.max()) + 1
    Wd = int(np.bincount(lev, minlength=L).max())
    indeg = np.bincount(dst, minlength=N)
    qmax = max(int(indeg.max()) if E else 0, 1)
    nodes = np.full((L, Wd), N, np.int64)
    preds = np.full((L, Wd, qmax), N, np.int64)
    weights = np.zeros((L, Wd, qmax))
    edges = np.full((L, Wd, qmax), E, np.int64)
    order = np.argsort(dst, kind="stable")
    starts = np.searchsorted(dst[order], np.arange(N + 1))
    fill = np.zeros(L, np.int64)
    for i in np.argsort(lev, kind="stable"):
        lv, c = lev[i], fill[lev[i]]
        nodes[lv, c] = i
        es = order[starts[i] : starts[i + 1]]
        preds[lv, c, : es.size] = src[es]
        edges[lv, c, : es.size] = es
        if es.size:
            weights[lv, c, : es.size] = 1.0 / es.size
        fill[lv] += 1
    return LevelSolver(device_array(nodes), device_array(preds), device_array(weights), device_array(edges))
