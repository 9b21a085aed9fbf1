"""The expected tuning loss of identical gains in the paper's setting, in closed form."""

from __future__ import annotations

import numpy as np
import scipy.linalg

import formation_jax as fj
from formation_jax.scenarios import P_SPREAD, Q_SPREAD

__all__ = ["expected_loss", "loss_matrix"]


def loss_matrix(gains: fj.Gains, horizon: float | None = None, rho: float = 1e-2, model: str = "cw") -> np.ndarray:
    """W(T) with one agent's loss ``(1 / T) x(0)^T W(T) x(0)``, x = (q - q_ref, p - p_ref), (2n, 2n).

    With ideal links and identical gains every agent's error obeys x' = A x on its own
    (``fj.closed_loop_matrix``; docs/model.md's oracle), and the control's deviation from the
    feedforward is linear in it where the drift is: u - u_ff = C x
    (`formation_jax.control_deviation_matrix`; exact for the Clohessy-Wiltshire model, a
    linearisation for the others).  So the running cost
    |q - q_ref|^2 + rho |u - u_ff|^2 is x^T Q x with Q = diag(I, 0) + rho C^T C, and
    W(T) = int_0^T exp(A^T t) Q exp(A t) dt = W_inf - exp(A^T T) W_inf exp(A T), where W_inf
    solves the Lyapunov equation A^T W_inf + W_inf A + Q = 0 (A is Hurwitz for every K, Rb > 0).
    ``horizon`` is T in hours (default one orbit).
    """
    if gains.per_agent:
        raise ValueError("`gains` must be identical (n x n) gains: per-agent errors do not evolve on their own")
    if not rho >= 0:
        raise ValueError(f"`rho` must be >= 0, got {rho!r}")
    T = fj.orbit_period() if horizon is None else float(horizon)
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"`horizon` must be a positive number of hours, got {horizon!r}")
    plant = fj.hill(model)
    n = gains.n
    A = np.asarray(fj.closed_loop_matrix(gains, plant.M), dtype=float)
    C = fj.control_deviation_matrix(gains, plant)
    Q = np.zeros((2 * n, 2 * n))
    Q[:n, :n] = np.eye(n)
    Q += rho * C.T @ C
    W_inf = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)  # A^T W + W A + Q = 0
    E = scipy.linalg.expm(A * T)
    W = W_inf - E.T @ W_inf @ E
    return 0.5 * (W + W.T)


def expected_loss(
    gains: fj.Gains, horizon: float | None = None, rho: float = 1e-2, model: str = "cw", alpha: float = 1.0
) -> float:
    """The tuning loss's expectation over docs/model.md's initial states, for identical gains.

    ``tr(W(T) Sigma) / T`` with `loss_matrix`'s W and the covariance of one agent's initial error,
    Sigma = diag((alpha^2 / 3) I, ((alpha / 2)^2 / 3) I): positions U[-1, 1]^3 km and momenta
    U[-0.5, 0.5]^3 km/h, scaled by ``alpha``.  The same for every agent (the leader too) and every
    graph.  Exact for the Clohessy-Wiltshire model; for the nonlinear Hill model the difference is
    below the Monte Carlo error of small batches at 1 km offsets (tested).
    """
    W = loss_matrix(gains, horizon, rho, model)
    n = gains.n
    sigma = np.concatenate([np.full(n, (alpha * Q_SPREAD) ** 2 / 3), np.full(n, (alpha * P_SPREAD) ** 2 / 3)])
    T = fj.orbit_period() if horizon is None else float(horizon)
    return float(np.sum(np.diag(W) * sigma) / T)
