"""One link's frequency response: how a follower's trajectory follows its neighbour's.

With exact cancellation a follower i that receives from one neighbour j obeys, in Laplace form
(positions in km, s in rad/h),

    (M0 s^2 - F s + K) q_i(s) = M0 a_hat(s) + (K - F s) q_hat(s),     F = Jbar - Rbar,

where q_hat and a_hat are the position and acceleration that i receives of j (its momentum enters
as M0 s q_hat).  So q_i = T(s) q_j with, per setting,

* ideal: T = I (the neighbour's trajectory passes with gain exactly 1);
* delayed by H: T = exp(-s H) I (gain 1 at every frequency, a lag of H per link);
* sampled every Ts (all agents send at the same instants, receivers hold): between two followers
  T = exp(-s Ts) I exactly, a lag of one period per link at gain 1.  Every follower reacts to held
  data the same way, so in steady state follower i repeats its neighbour's trajectory one period
  later.  The first link, from a leader that moves continuously, is the hold's first harmonic
  (1 - exp(-s Ts)) / (s Ts): gain |sinc(w Ts / 2)| <= 1 and a lag of Ts / 2;
* estimated, filter tau: a_hat = s^2 / (tau s + 1) q_j, so
  T = (M0 s^2 - F s + K)^-1 (M0 s^2 / (tau s + 1) - F s + K), whose gain exceeds 1 at low
  frequencies for every gain choice.

A follower at depth d of a chain therefore follows the leader through T(s)^d.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .analysis import _golden_max
from .comm import Comm
from .control import Gains

__all__ = ["LinkResponse", "link_response"]

#: Default frequency grid, rad/h.
FREQUENCIES = np.logspace(-2, 3, 501)


@dataclasses.dataclass(frozen=True)
class LinkResponse:
    """T(jw) of one link and what it implies (see `link_response`)."""

    w: np.ndarray  # (W,) frequencies, rad/h
    T: np.ndarray  # (W, n, n) complex, neighbour's trajectory -> follower's
    gain: np.ndarray  # (W,) largest singular value of T(jw)
    peak_gain: float  # sup over w of the gain (refined around the grid's best point)
    peak_frequency: float  # where it occurs, rad/h (0 when the gain never exceeds its value at 0)
    lag: float  # hours a disturbance takes per link at low frequency, -d arg T / dw at w -> 0

    @property
    def string_stable(self) -> bool:
        """Errors do not grow down a chain: peak gain <= 1 (up to round-off)."""
        return self.peak_gain <= 1.0 + 1e-9


def _transfer(gains: Gains, comm: Comm, M, s, predictor: int = 0):
    """T(s) at complex frequencies ``s`` (W,): (W, n, n)."""
    n = gains.n
    eye = np.eye(n)
    s = np.asarray(s, dtype=complex)[:, None, None]
    if comm.mode == "ideal":
        return np.broadcast_to(eye, (s.shape[0], n, n)).astype(complex)
    K = np.asarray(gains.K, dtype=float)
    F = np.asarray(gains.Jbar, dtype=float) - np.asarray(gains.Rbar, dtype=float)
    if comm.mode == "delayed" and predictor:
        # The receiver extrapolates over the delay with the received derivatives: q_hat = q + H v
        # (+ H^2 / 2 a), v_hat = v + H a, a_hat = a; all of them received H late.
        sh = s * comm.delay
        taylor_q = 1 + sh + (sh**2 / 2 if predictor >= 2 else 0)
        taylor_v = 1 + sh
        right = np.exp(-sh) * (M * s**2 + K * taylor_q - F * s * taylor_v)
        return np.linalg.solve(M * s**2 - F * s + K, right)
    if comm.mode == "delayed":
        return np.exp(-s * comm.delay) * eye
    if comm.mode == "sampled":  # follower to follower (module doc)
        return np.exp(-s * comm.sample_period) * eye
    left = M * s**2 - F * s + K
    right = M * (s**2 / (comm.filter_tau * s + 1.0)) - F * s + K
    return np.linalg.solve(left, right)


def _gain(gains, comm, M, w, predictor=0):
    T = _transfer(gains, comm, M, 1j * np.atleast_1d(np.asarray(w, dtype=float)), predictor)
    return np.linalg.svd(T, compute_uv=False)[:, 0]


def link_response(gains: Gains, comm: Comm | None = None, w=None, M=None, predictor: int = 0) -> LinkResponse:
    """The frequency response T(jw) of one link under ``comm`` (module doc), from the neighbour's
    trajectory to the follower's, with its peak gain and where it occurs.

    Args:
        gains: shared gains (n, n).
        comm: the communication setting (default ideal).  Packet drops are out of scope: a lossy
            link is not time-invariant.
        w: frequencies in rad/h (default 501 points from 0.01 to 1000, log-spaced).
        M: the shared mass matrix M0 (default I).
        predictor: delayed links only: the receiver extrapolates what it receives over the known
            delay, to first order (``1``: q + H v, v + H a) or second (``2``: also H^2 / 2 a in q);
            ``0`` (default) uses the values as received.

    Returns:
        A `LinkResponse`: ``T`` (W, n, n), its largest singular value ``gain`` on ``w``, the
        ``peak_gain`` (the grid's best point refined by a golden-section search), its
        ``peak_frequency``, the low-frequency ``lag`` per link (hours) and ``string_stable``.
    """
    if not isinstance(gains, Gains):
        raise ValueError(f"`gains` must be formation_jax Gains, got {type(gains).__name__}")
    if gains.per_agent:
        raise ValueError("`gains` must be shared (n, n): one link's response is defined for identical agents")
    comm = Comm() if comm is None else comm
    if not isinstance(comm, Comm):
        raise ValueError(f"`comm` must be a formation_jax Comm, got {type(comm).__name__}")
    if predictor not in (0, 1, 2) or (predictor and comm.mode != "delayed"):
        raise ValueError(f"`predictor` must be 0, or 1 or 2 with comm.mode='delayed', got {predictor!r}")
    if comm.lossy:
        raise ValueError(
            f"`comm.drop_prob` is {comm.drop_prob}: a lossy link is not time-invariant, so it has no transfer "
            "function; link_response covers the lossless settings"
        )
    n = gains.n
    M = np.eye(n) if M is None else np.asarray(M, dtype=float)
    if M.shape != (n, n):
        raise ValueError(f"`M` must be the shared ({n}, {n}) mass matrix, got shape {M.shape}")
    w = FREQUENCIES if w is None else np.asarray(w, dtype=float).ravel()
    if w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("`w` must be a non-empty array of frequencies >= 0 (rad/h)")
    T = _transfer(gains, comm, M, 1j * w, predictor)
    gain = np.linalg.svd(T, compute_uv=False)[:, 0]
    # The peak: the best point of a log grid wide enough for any setting, refined in log w.
    grid = np.logspace(-3, 4, 701)
    g = _gain(gains, comm, M, grid, predictor)
    k = int(np.argmax(g))
    peak, where = float(g[k]), float(grid[k])
    g0 = float(_gain(gains, comm, M, 0.0, predictor)[0])
    if peak <= g0 + 1e-12:
        peak, where = g0, 0.0
    elif 0 < k < grid.size - 1:  # refine in log w with the margin search's golden section
        s, gx = _golden_max(
            lambda s: float(_gain(gains, comm, M, 10.0**s, predictor)[0]),
            np.log10(grid[k - 1]),
            np.log10(grid[k + 1]),
            xatol=1e-9,
        )
        if gx > peak:
            peak, where = gx, float(10.0**s)
    # Low-frequency lag: -d arg T / dw at w -> 0, from the first diagonal entry (T(0) = I in every setting).
    eps = 1e-4
    phase = np.angle(_transfer(gains, comm, M, np.array([1j * eps]), predictor)[0, 0, 0])
    lag = float(-phase / eps)
    lag = lag if abs(lag) > 1e-9 else 0.0
    return LinkResponse(w=w, T=T, gain=gain, peak_gain=peak, peak_frequency=where, lag=lag)
