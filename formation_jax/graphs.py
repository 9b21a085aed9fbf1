"""Leader-rooted communication digraphs: meshes, chains and general edge lists.

Conventions (docs/model.md, "Communication graph"):

* an edge ``(i, j)`` means *agent i receives from agent j*;
* the offset of that edge is ``Delta_ij = q_i - q_j`` on the formation;
* a D-dimensional mesh of shape ``(r1, ..., rD)`` numbers its agents in C order
  of their zero-based grid index, agent 0 (the origin) is the only leader and
  agent ``i`` receives from ``i - e_k`` along every axis where that exists.

A `Graph` is plain validated NumPy data (it is built once, outside any
``jit``).  It carries the in-neighbour index arrays used for gathers and
segment sums, the formation offsets ``f_i`` (``q_i^ref = q_r(t) + f_i``) and a
description of how the acceleration loop ``(I - W) a = b`` is solved exactly
(see `formation_jax._loop`).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Sequence

import numpy as np

__all__ = ["Graph", "mesh", "chain", "from_edges", "parse_mesh", "DEFAULT_OFFSETS"]

#: docs/model.md's default per-axis offsets Delta_k (km) of the paper's example.
DEFAULT_OFFSETS = ((10.0, 0.0, 0.0), (0.0, 20.0, 0.0), (0.0, 0.0, 15.0))


@dataclasses.dataclass(frozen=True, eq=False)
class Graph:
    """A validated leader-rooted digraph.

    Attributes (N agents, E edges, n degrees of freedom):
        num_agents: N.
        leaders: (N,) bool, True for leaders.
        dst, src: (E,) int, edge e means ``dst[e]`` receives from ``src[e]``.
            Sorted by ``dst`` then ``src``.
        edge_offsets: (E, n) float, ``Delta_{dst, src}``.
        in_degree: (N,) int, Q_i (0 for leaders).
        formation: (N, n) float, f_i with ``f_i - f_j = Delta_ij`` on every edge;
            ``q_i^ref(t) = q_r(t) + f_i``.
        shape: mesh shape (D,) or None for a general digraph.
        axis_offsets: (D, n) per-axis offsets Delta_k of a mesh, or None.
        levels: (N,) int topological level (longest path from a leader), or
            None when the graph has a directed cycle among followers.
    """

    num_agents: int
    leaders: np.ndarray
    dst: np.ndarray
    src: np.ndarray
    edge_offsets: np.ndarray
    in_degree: np.ndarray
    formation: np.ndarray
    shape: tuple[int, ...] | None = None
    axis_offsets: np.ndarray | None = None
    levels: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Degrees of freedom per agent (length of the offset vectors)."""
        return int(self.formation.shape[1])

    @property
    def is_mesh(self) -> bool:
        return self.shape is not None

    @property
    def is_acyclic(self) -> bool:
        return self.levels is not None

    @property
    def grid_index(self) -> np.ndarray:
        """(N, D) zero-based grid index of every agent of a mesh."""
        if self.shape is None:
            raise ValueError("`grid_index` exists only for mesh graphs")
        return np.stack(np.unravel_index(np.arange(self.num_agents), self.shape), axis=1)

    def coordinates(self) -> np.ndarray:
        """(N, D) mesh coordinate z in [0, 1]^D of [definition3] (delta^k = 1/(r^k - 1))."""
        idx = self.grid_index.astype(float)
        den = np.array([max(r - 1, 1) for r in self.shape], dtype=float)
        return idx / den

    def predecessors(self, i: int) -> np.ndarray:
        """The agents that agent ``i`` receives from."""
        return self.src[self.dst == i]

    def __repr__(self) -> str:
        kind = f"mesh{self.shape}" if self.shape is not None else "digraph"
        return (
            f"Graph({kind}, N={self.num_agents}, edges={self.dst.size}, leaders={int(self.leaders.sum())}, n={self.n})"
        )


def _as_offsets(offsets, count: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(offsets, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"`{name}` must be numeric, got {offsets!r}") from exc
    if arr.ndim != 2 or arr.shape[0] != count:
        raise ValueError(
            f"`{name}` must have shape ({count}, n) (one offset vector per "
            f"{'axis' if name == 'offsets' else 'edge'}), got shape {arr.shape}"
        )
    if arr.shape[1] < 1:
        raise ValueError(f"`{name}` vectors must have length n >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{name}` must be finite, got {arr.tolist()}")
    return arr


def parse_mesh(text: str) -> tuple[int, ...]:
    """Parse ``"3x2"``, ``"16"`` or ``"4x4x3"`` into a mesh shape."""
    parts = str(text).lower().replace("×", "x").split("x")
    try:
        shape = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(
            f"`mesh` must look like '16', '3x2' or '4x4x3' (positive integers joined by 'x'), got {text!r}"
        ) from None
    if not shape or any(r < 1 for r in shape):
        raise ValueError(f"`mesh` sizes must be positive integers, got {text!r}")
    return shape


def mesh(shape: Sequence[int] | int, offsets=None, n: int | None = None) -> Graph:
    """The directed D-dimensional mesh of [definition3] / [remark2].

    Args:
        shape: ``(r1, ..., rD)``; an int means a chain.
        offsets: (D, n) per-axis offsets Delta_k (``Delta_{i, i - e_k}``).
            Default: docs/model.md's ``[10,0,0]``, ``[0,20,0]``, ``[0,0,15]``.
        n: degrees of freedom; only used to check ``offsets`` (default 3 when
            ``offsets`` is None).
    """
    if isinstance(shape, (int, np.integer)):
        shape = (int(shape),)
    try:
        shape = tuple(int(r) for r in shape)
    except (TypeError, ValueError):
        raise ValueError(f"`shape` must be a sequence of positive ints, got {shape!r}") from None
    if len(shape) == 0 or any(r < 1 for r in shape):
        raise ValueError(f"`shape` must be a non-empty sequence of positive ints, got {shape!r}")
    D = len(shape)
    if offsets is None:
        if D > len(DEFAULT_OFFSETS):
            raise ValueError(f"`offsets` has no default for a {D}-dimensional mesh; pass (D, n) offsets")
        offsets = np.asarray(DEFAULT_OFFSETS[:D], dtype=float)
    offsets = _as_offsets(offsets, D, "offsets")
    if n is not None and offsets.shape[1] != n:
        raise ValueError(f"`offsets` vectors must have length n={n}, got {offsets.shape[1]}")
    N = int(np.prod(shape))
    idx = np.stack(np.unravel_index(np.arange(N), shape), axis=1)  # (N, D)
    dst, src, axis = [], [], []
    strides = np.array([int(np.prod(shape[k + 1 :])) for k in range(D)])
    for k in range(D):
        has = idx[:, k] > 0
        i = np.nonzero(has)[0]
        dst.append(i)
        src.append(i - strides[k])
        axis.append(np.full(i.size, k))
    dst = np.concatenate(dst)
    src = np.concatenate(src)
    axis = np.concatenate(axis)
    order = np.lexsort((src, dst))
    dst, src, axis = dst[order], src[order], axis[order]
    leaders = np.zeros(N, bool)
    leaders[0] = True
    return Graph(
        num_agents=N,
        leaders=leaders,
        dst=dst,
        src=src,
        edge_offsets=offsets[axis],
        in_degree=np.bincount(dst, minlength=N),
        formation=idx @ offsets,
        shape=shape,
        axis_offsets=offsets,
        levels=idx.sum(axis=1),
    )


def chain(num_agents: int, offset=None) -> Graph:
    """A chain of ``num_agents`` (a 1-D mesh): agent i receives from i - 1.

    ``offset`` is the (n,) vector Delta (default ``[10, 0, 0]``).
    """
    offsets = None if offset is None else np.asarray(offset, dtype=float)[None, :]
    return mesh((int(num_agents),), offsets)


def from_edges(num_agents: int, edges, offsets, leaders=(0,), leader_offsets=None) -> Graph:
    """A general leader-rooted digraph.

    Args:
        num_agents: N.
        edges: (E, 2) pairs ``(i, j)``: agent i receives from agent j.
        offsets: (E, n) offsets ``Delta_ij = q_i - q_j`` on the formation.
        leaders: indices of the leaders (at least one). A leader tracks its
            own reference and receives from nobody: an edge into a leader is
            an error.
        leader_offsets: optional (len(leaders), n) formation positions f_l of
            the leaders; where a leader's position follows from the edges it
            must agree.

    Validation (``ValueError`` naming the problem): no leader; a leader index
    out of range; an edge into a leader; self-loops; duplicate edges; edge
    indices out of range; offsets of the wrong shape; a follower that no
    leader can reach along the edges; offsets inconsistent around a cycle.
    """
    N = int(num_agents)
    if N < 1:
        raise ValueError(f"`num_agents` must be >= 1, got {num_agents!r}")
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2) if len(edges) else np.zeros((0, 2), np.int64)
    E = edges.shape[0]
    leaders_idx = np.asarray(leaders, dtype=np.int64).ravel()
    if leaders_idx.size == 0:
        raise ValueError("`leaders` is empty: a graph needs at least one leader")
    if np.any((leaders_idx < 0) | (leaders_idx >= N)):
        raise ValueError(f"`leaders` must be indices in [0, {N}), got {leaders_idx.tolist()}")
    if np.unique(leaders_idx).size != leaders_idx.size:
        raise ValueError(f"`leaders` has repeated indices: {leaders_idx.tolist()}")
    offsets = np.asarray(offsets, dtype=float)
    if offsets.ndim != 2 or offsets.shape[0] != E:
        raise ValueError(f"`offsets` must have shape (E, n) = ({E}, n), one vector per edge, got {offsets.shape}")
    n = offsets.shape[1] if E else (np.asarray(leader_offsets, float).shape[1] if leader_offsets is not None else 3)
    if E and not np.all(np.isfinite(offsets)):
        raise ValueError("`offsets` must be finite")
    if np.any((edges < 0) | (edges >= N)):
        bad = edges[np.any((edges < 0) | (edges >= N), axis=1)][0]
        raise ValueError(f"`edges` has an agent index outside [0, {N}): {tuple(bad)}")
    loops = edges[:, 0] == edges[:, 1]
    if np.any(loops):
        raise ValueError(f"`edges` has a self-loop at agent {int(edges[loops][0, 0])}")
    keys = edges[:, 0] * N + edges[:, 1]
    uniq, counts = np.unique(keys, return_counts=True)
    if np.any(counts > 1):
        k = uniq[counts > 1][0]
        raise ValueError(f"`edges` has a duplicate edge ({k // N}, {k % N})")
    is_leader = np.zeros(N, bool)
    is_leader[leaders_idx] = True
    into_leader = is_leader[edges[:, 0]]
    if np.any(into_leader):
        raise ValueError(
            f"`edges` has an edge into leader {int(edges[into_leader][0, 0])}: leaders "
            "track their reference and receive from nobody"
        )
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    dst, src = edges[order, 0], edges[order, 1]
    offsets = offsets[order]

    # Reachability from the leaders along edge direction (j -> i for edge (i, j)).
    out_adj: list[list[int]] = [[] for _ in range(N)]
    for i, j in zip(dst, src):
        out_adj[j].append(i)
    seen = is_leader.copy()
    queue = deque(leaders_idx.tolist())
    while queue:
        j = queue.popleft()
        for i in out_adj[j]:
            if not seen[i]:
                seen[i] = True
                queue.append(i)
    if not seen.all():
        raise ValueError(
            f"follower {int(np.nonzero(~seen)[0][0])} cannot be reached from any leader "
            "along the edges (every follower needs a directed path from a leader)"
        )

    # Formation positions f by search over the undirected edges; check every edge.
    formation = np.full((N, n), np.nan)
    if leader_offsets is not None:
        lo = np.asarray(leader_offsets, dtype=float)
        if lo.shape != (leaders_idx.size, n):
            raise ValueError(f"`leader_offsets` must have shape ({leaders_idx.size}, {n}), got {lo.shape}")
    und: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(N)]
    for e in range(dst.size):
        und[dst[e]].append((src[e], offsets[e]))  # f_src = f_dst - Delta
        und[src[e]].append((dst[e], -offsets[e]))
    for r, root in enumerate(leaders_idx):
        if not np.isnan(formation[root, 0]):
            continue
        formation[root] = 0.0 if leader_offsets is None else lo[r]
        queue = deque([int(root)])
        while queue:
            a = queue.popleft()
            for b, d in und[a]:
                if np.isnan(formation[b, 0]):
                    formation[b] = formation[a] - d
                    queue.append(b)
    if leader_offsets is not None:
        bad = ~np.all(np.isclose(formation[leaders_idx], lo, atol=1e-9, rtol=1e-12), axis=1)
        if np.any(bad):
            raise ValueError(
                f"`leader_offsets` of leader {int(leaders_idx[bad][0])} disagree with the "
                "offsets along the edges that connect it to another leader"
            )
    resid = formation[dst] - formation[src] - offsets
    scale = 1.0 + np.abs(offsets).max() if E else 1.0
    bad = np.any(np.abs(resid) > 1e-9 * scale, axis=1)
    if np.any(bad):
        e = int(np.nonzero(bad)[0][0])
        raise ValueError(
            f"`offsets` are inconsistent around a cycle through edge ({int(dst[e])}, "
            f"{int(src[e])}): Delta_ik must equal Delta_ij + Delta_jk on every cycle"
        )
    return Graph(
        num_agents=N,
        leaders=is_leader,
        dst=dst,
        src=src,
        edge_offsets=offsets,
        in_degree=np.bincount(dst, minlength=N),
        formation=formation,
        levels=_levels(N, dst, src, is_leader),
    )


def _levels(N: int, dst: np.ndarray, src: np.ndarray, leaders: np.ndarray) -> np.ndarray | None:
    """Longest-path level of every agent (leaders 0), or None if there is a cycle."""
    indeg = np.bincount(dst, minlength=N)
    out_adj: list[list[int]] = [[] for _ in range(N)]
    for i, j in zip(dst, src):
        out_adj[j].append(i)
    level = np.zeros(N, np.int64)
    remaining = indeg.copy()
    queue = deque(np.nonzero(remaining == 0)[0].tolist())
    done = 0
    while queue:
        j = queue.popleft()
        done += 1
        for i in out_adj[j]:
            level[i] = max(level[i], level[j] + 1)
            remaining[i] -= 1
            if remaining[i] == 0:
                queue.append(i)
    return level if done == N else None
