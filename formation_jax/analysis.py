"""Checks of the design ([Th1], [N]) and the SAS amplification ([def:SALS1]).

These are hard checks on concrete gains (NumPy/SciPy eigenvalues), not part
of any differentiated computation: eigenvalue gradients of non-symmetric
matrices are unreliable (DESIGN.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .agents import _sq_rows
from .control import Gains

__all__ = [
    "desired_interconnection",
    "closed_loop_matrix",
    "control_deviation_matrix",
    "spectral_abscissa",
    "contractivity_eta",
    "contractivity_matrix",
    "contractivity_margin",
    "amplification",
]


def _stack(gains: Gains):
    K, J, R = (np.asarray(getattr(gains, k), dtype=float) for k in ("K", "Jbar", "Rbar"))
    N = max(a.shape[0] if a.ndim == 3 else 1 for a in (K, J, R))
    return tuple(np.broadcast_to(a, (N,) + a.shape[-2:]) for a in (K, J, R))


def _mass(M, n, count):
    M = np.eye(n) if M is None else np.asarray(M, dtype=float)
    return np.broadcast_to(M, (count, n, n)) if M.ndim == 2 else M


def desired_interconnection(gains: Gains) -> np.ndarray:
    """F_d = [[0, I], [-I, Jb - Rb]] ([N]), (2n, 2n), or (N, 2n, 2n) for per-agent gains."""
    K, J, R = _stack(gains)
    n = K.shape[-1]
    eye = np.broadcast_to(np.eye(n), J.shape)
    F = np.block([[np.zeros_like(J), eye], [-eye, J - R]])
    return F[0] if not gains.per_agent else F


def closed_loop_matrix(gains: Gains, M=None) -> np.ndarray:
    """A = [[0, M0^-1], [-K, (Jb - Rb) M0^-1]]: the tracking-error dynamics of one agent."""
    K, J, R = _stack(gains)
    n = K.shape[-1]
    Minv = np.linalg.inv(_mass(M, n, K.shape[0]))
    A = np.block([[np.zeros_like(K), Minv], [-K, (J - R) @ Minv]])
    return A[0] if not gains.per_agent else A


def control_deviation_matrix(gains: Gains, agents) -> np.ndarray:
    """C with u - u_ff = C x for one agent's tracking error x = (q - q_ref, p - p_ref), (n, 2n):
    C = [Hess U - K, (Jb - Rb + G + R) M0^-1], the agents' potential U linearised at the origin
    (exact for the Clohessy-Wiltshire model).  Shared gains and agents (n x n M, G, R; no
    per-agent potential parameters)."""
    if gains.per_agent or agents.M.ndim != 2 or agents.G.ndim != 2 or agents.potential_params is not None:
        raise ValueError("`gains` and `agents` must be shared by every agent (n x n matrices)")
    n = gains.n
    K = np.asarray(gains.K, float)
    F = np.asarray(gains.Jbar, float) - np.asarray(gains.Rbar, float)
    Minv = np.linalg.inv(np.asarray(agents.M, float))
    hess = np.asarray(jax.jit(jax.hessian(agents.potential))(jnp.zeros(n)))  # jitted: 0.3 s, eager 2.5 s
    G = np.asarray(agents.G, float) + np.asarray(agents.R, float)
    return np.hstack([hess - K, (F + G) @ Minv])


def spectral_abscissa(gains: Gains) -> float:
    """max Re eig(F_d) (over agents for per-agent gains); Hurwitz iff < 0."""
    F = desired_interconnection(gains)
    return float(np.linalg.eigvals(F).real.max())


def contractivity_eta(gains: Gains, M=None) -> np.ndarray:
    """eta = 1 - alpha / beta of the Hessian blockdiag(K, M0^-1) of H_d ([cond3]), per agent."""
    K, _, _ = _stack(gains)
    n = K.shape[-1]
    K, Minv = np.broadcast_arrays(K, np.linalg.inv(_mass(M, n, K.shape[0])))
    lam = np.concatenate(
        [
            np.linalg.eigvalsh(0.5 * (K + np.swapaxes(K, -1, -2))),
            np.linalg.eigvalsh(0.5 * (Minv + np.swapaxes(Minv, -1, -2))),
        ],
        axis=-1,
    )
    return 1.0 - lam.min(axis=-1) / lam.max(axis=-1)


def contractivity_matrix(gains: Gains, eps: float, M=None) -> np.ndarray:
    """N(eps) = [[F_d, eta F_d F_d^T], [-(eta + eps) I, -F_d^T]] ([eq:N]), per agent."""
    return _Agents(gains, M).matrix(eps)


#: Real parts below this times (1 + spectral radius of N) are on the imaginary axis.
ZERO_TOL = 1e-10

#: The eps of the margin's search: 1e-12 .. 1e2, 8 points a decade.
EPS_GRID = np.logspace(-12, 2, 113)


class _Agents:
    """N(eps) of many agents with its eps-free blocks built once.

    ``matrix(eps, idx)`` is N(eps) of the agents ``idx`` (default all); ``at(eps, idx)`` gives
    their min |Re eig N_i(eps)| and max |eig N_i(eps)|."""

    def __init__(self, gains: Gains, M):
        self.eta = contractivity_eta(gains, M)
        F = desired_interconnection(gains)
        F = np.broadcast_to(F, self.eta.shape + F.shape[-2:])
        FT = np.swapaxes(F, -1, -2)
        self.top = np.concatenate([F, self.eta[:, None, None] * F @ FT], axis=-1)
        self.right = -FT
        self.m, self.count = F.shape[-1], F.shape[0]

    def matrix(self, eps, idx=None) -> np.ndarray:
        """N(eps) of the agents ``idx``, (agents, 2m, 2m); for an array of eps (E,), (E, agents, 2m, 2m)."""
        sel = slice(None) if idx is None else idx
        top, right, eta = self.top[sel], self.right[sel], self.eta[sel]
        m = self.m
        eps = np.asarray(eps, dtype=float)
        lower = np.zeros(eps.shape + right.shape[:1] + (m, m))
        lower[..., np.arange(m), np.arange(m)] = -(eta + eps[..., None])[..., None]
        rows = np.concatenate([lower, np.broadcast_to(right, lower.shape)], axis=-1)
        return np.concatenate([np.broadcast_to(top, rows.shape), rows], axis=-2)

    def at(self, eps, idx=None):
        """Per agent (and per eps for an array of them), min |Re eig N_i(eps)| and max |eig N_i(eps)|."""
        ev = np.linalg.eigvals(self.matrix(eps, idx))
        return np.abs(ev.real).min(axis=-1), np.abs(ev).max(axis=-1)

    def scores(self, grid, idx=None) -> np.ndarray:
        """`_score` at every eps of ``grid``: the matrices of all of them in one `eigvals` call
        where they fit in GRID_MATRICES, else one call per eps (the same numbers)."""
        grid = np.asarray(grid, dtype=float)
        count = self.count if idx is None else len(idx)
        if grid.size * count > GRID_MATRICES:
            return np.array([_score(*self.at(e, idx)) for e in grid])
        return _score(*self.at(grid, idx))


#: The most matrices N(eps) (12 x 12 for n = 3) that `_Agents.scores` builds at once (about 0.2 GB).
GRID_MATRICES = 200_000


def _score(low, radius):
    """The margin at one eps from the agents' smallest |Re eig| and largest |eig| (their last
    axis): their minimum, or 0 when it is round-off of eigvals (below ZERO_TOL (1 + the largest
    |eig|)).  A float for one eps, an array over leading eps axes."""
    m, top = low.min(axis=-1), radius.max(axis=-1)
    out = np.where(m <= ZERO_TOL * (1.0 + top), 0.0, m)
    return float(out) if out.ndim == 0 else out


def _search(f, grid, refine, on_grid=None):
    """max of f over the grid, refined by a golden-section search around the best grid point;
    ``on_grid(grid)``, if given, is f at every grid point at once."""
    vals = np.array([f(e) for e in grid]) if on_grid is None else on_grid(grid)
    k = int(np.argmax(vals))
    best_eps, best = float(grid[k]), float(vals[k])
    if refine and grid.size > 2:
        lo = np.log10(grid[max(k - 1, 0)])
        hi = np.log10(grid[min(k + 1, grid.size - 1)])
        s, val = _golden_max(lambda s: f(10.0**s), lo, hi, xatol=1e-3)
        if val > best:
            best, best_eps = val, float(10.0**s)
    return best, best_eps


def _margin_every_agent(gains: Gains, M=None) -> tuple[float, float]:
    """The margin's search with every agent at every eps: the definition the candidate search of
    `contractivity_margin` is held to (tests, benchmarks)."""
    agents = _Agents(gains, M)
    return _search(lambda e: _score(*agents.at(e)), EPS_GRID, True)


#: Per-agent gains: the search runs on this many agents at a time (the lowest margins), checked
#: against every agent at the eps it finds.
CANDIDATES = 32


def contractivity_margin(gains: Gains, M=None, eps=None) -> tuple[float, float]:
    """Margin of Theorem [Th1]: max over eps > 0 of min |Re eig N(eps)|, and the best eps.

    The search is a log grid of eps (default `EPS_GRID`: 1e-12 .. 1e2, 8 points a decade)
    refined by a bounded scalar search around the best grid point.  For
    per-agent gains the margin is the smallest over agents at a common eps.
    A positive margin means N(eps) has no imaginary-axis eigenvalue for that
    eps, so (with F_d Hurwitz) the target dynamics are contractive.  An
    eigenvalue whose real part is below ``ZERO_TOL * (1 + |eig N|_max)``
    (round-off of eigvals) is on the axis: that eps scores 0.

    Per-agent gains: identical gain sets are checked once, and the search over eps runs on the
    `CANDIDATES` agents with the smallest margins at the first grid point.  The eps it finds is
    then checked on every agent; if one scores lower there, the lowest agents join the candidates
    and the search runs again.  Since the candidates' minimum bounds every agent's minimum from
    above at each eps, the returned margin (every agent's minimum at the eps found) is the largest
    over all the eps the search visited; on the tests' gain sets it equals the search over every
    agent to the last digit.  At N = 16384 it costs a few evaluations of every agent instead of
    about 130 (0.45 s instead of 39 s, benchmarks/RESULTS.md); when the eps found is the grid's first
    point, that evaluation of every agent is the one the candidates were chosen by.
    """
    grid = EPS_GRID if eps is None else np.asarray(eps, dtype=float).ravel()
    if np.any(grid <= 0):
        raise ValueError("`eps` values must be > 0")
    refine = eps is None
    agents = _distinct(gains, M)
    if agents.count <= 2 * CANDIDATES:
        return _search(lambda e: _score(*agents.at(e)), grid, refine, agents.scores)
    first = agents.at(float(grid[0]))
    cand = np.argsort(first[0], kind="stable")[:CANDIDATES]
    while True:
        best, best_eps = _search(
            lambda e, c=cand: _score(*agents.at(e, c)), grid, refine, lambda g, c=cand: agents.scores(g, c)
        )
        # Every agent at the eps found (often the grid's first point, already evaluated).
        low, radius = first if best_eps == float(grid[0]) else agents.at(best_eps)
        every = _score(low, radius)
        # An agent outside the candidates lower at that eps: the lowest ones join the search.
        more = np.union1d(cand, np.argsort(low, kind="stable")[:CANDIDATES])
        if every >= best or more.size == cand.size:
            return every, best_eps
        cand = more


def _distinct(gains: Gains, M) -> _Agents:
    """`_Agents` of the distinct (K, Jbar, Rbar, M) sets among the agents (repeats change no
    minimum or maximum over agents)."""
    K, J, R = _stack(gains)
    K, J, R, Ms = np.broadcast_arrays(K, J, R, _mass(M, K.shape[-1], K.shape[0]))
    rows = np.concatenate([a.reshape(a.shape[0], -1) for a in (K, J, R, Ms)], axis=1)
    _, first = np.unique(rows, axis=0, return_index=True)
    first = np.sort(first)
    return _Agents(Gains(K[first], J[first], R[first]), Ms[first])


def _golden_max(f, lo: float, hi: float, xatol: float) -> tuple[float, float]:
    """Golden-section search for a maximum of f on [lo, hi], to ``xatol`` in x: (x, f(x)).

    (Here rather than scipy.optimize.minimize_scalar: importing scipy.optimize costs 0.2-0.4 s,
    more than the whole check, in every command-line run.)"""
    invphi = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = float(lo), float(hi)
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > xatol:
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = f(d)
    return (c, fc) if fc >= fd else (d, fd)


@jax.jit
def _error_peaks(q, q_ref, p, p_ref):
    """(max over t and i, max over i at t = 0) of |(q_i - q_ref_i, p_i - p_ref_i)(t)|^2."""
    norm_sq = _sq_rows(q - q_ref) + _sq_rows(p - p_ref)  # (T, N)
    return jnp.max(norm_sq), jnp.max(norm_sq[0])


def amplification(traj) -> float:
    """SAS amplification c_N = sup_t max_i |(qt_i, pt_i)(t)| / max_i |(qt_i, pt_i)(0)|.

    ``traj`` is a `formation_jax.Trajectory` (or anything with ``q``, ``q_ref``, ``p``, ``p_ref``,
    or ``q_err`` and ``p_err``, of shape (T, N, n)); the sup is over its save grid.  Computed by
    one compiled program where the arrays are, without copies to the host (128 x 128, 201 saves:
    0.11 s on a first call, compilation included, against 0.95 s in NumPy).
    """
    if all(hasattr(traj, k) for k in ("q", "q_ref", "p", "p_ref")):
        arrays = (traj.q, traj.q_ref, traj.p, traj.p_ref)
    else:
        arrays = (traj.q_err, 0.0, traj.p_err, 0.0)
    peak, peak0 = (float(x) for x in _error_peaks(*(jnp.asarray(a) for a in arrays)))
    if peak0 == 0.0:
        raise ValueError("amplification is undefined: the initial errors are all zero")
    return float(np.sqrt(peak) / np.sqrt(peak0))
