"""The expected tuning loss of identical gains in the paper's setting, in closed form, and its
minimum over identical gains."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

import formation_jax as fj
from formation_jax.scenarios import P_SPREAD, Q_SPREAD

from . import params
from .optimizer import Feasibility, check_feasible

__all__ = ["expected_loss", "loss_matrix", "best_identical_gains", "Optimum"]


def _horizon(horizon) -> float:
    T = fj.orbit_period() if horizon is None else float(horizon)
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"`horizon` must be a positive number of hours, got {horizon!r}")
    return T


def _setting(n: int, rho: float, model: str):
    """The plant's constant pieces: (M0^-1, Hess U(0), G + R) as float64 arrays."""
    if not rho >= 0:
        raise ValueError(f"`rho` must be >= 0, got {rho!r}")
    plant = fj.hill(model)
    zero = fj.Gains(np.eye(n), np.zeros((n, n)), np.eye(n))
    C = fj.control_deviation_matrix(zero, plant)  # [Hess U - I, (-I + G + R) M0^-1]
    Minv = np.linalg.inv(np.asarray(plant.M, float))
    hess = C[:, :n] + np.eye(n)
    GR = C[:, n:] @ np.asarray(plant.M, float) + np.eye(n)
    return Minv, hess, GR


def _sigma(n: int, alpha):
    """The diagonal of one agent's initial-error covariance (docs/model.md's uniform draws)."""
    return jnp.concatenate([jnp.full(n, (alpha * Q_SPREAD) ** 2 / 3), jnp.full(n, (alpha * P_SPREAD) ** 2 / 3)])


def _W(K, J, R, Minv, hess, GR, rho, T):
    """W(T) (traceable in the gains): A, C as in `loss_matrix`, the Lyapunov equation solved as
    the linear system (I (x) A^T + A^T (x) I) vec W = -vec Q."""
    n = K.shape[-1]
    F = J - R
    A = jnp.block([[jnp.zeros((n, n)), Minv], [-K, F @ Minv]])
    C = jnp.hstack([hess - K, (F + GR) @ Minv])
    Q = jnp.zeros((2 * n, 2 * n)).at[:n, :n].set(jnp.eye(n)) + rho * C.T @ C
    eye = jnp.eye(2 * n)
    lyap = jnp.kron(eye, A.T) + jnp.kron(A.T, eye)
    W_inf = jnp.linalg.solve(lyap, -Q.T.reshape(-1)).reshape(2 * n, 2 * n).T
    E = jax.scipy.linalg.expm(A * T)
    W = W_inf - E.T @ W_inf @ E
    return 0.5 * (W + W.T)


_loss_matrix_jit = jax.jit(_W)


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
    n = gains.n
    consts = _setting(n, rho, model)
    T = _horizon(horizon)
    K, J, R = (np.asarray(getattr(gains, k), float) for k in ("K", "Jbar", "Rbar"))
    return np.asarray(_loss_matrix_jit(K, J, R, *consts, float(rho), T))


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
    return float(np.sum(np.diag(W) * np.asarray(_sigma(gains.n, alpha))) / _horizon(horizon))


class Optimum(NamedTuple):
    """`best_identical_gains`' result."""

    gains: fj.Gains  # the minimiser
    loss: float  # its expected loss
    grad_norm: float  # |d loss / d theta| there (theta of `tuning.params.shared`)
    steps: int  # BFGS iterations run
    feasibility: Feasibility  # docs/model.md's checks at the minimiser


@functools.partial(jax.jit, static_argnames="par")
def _value_and_grad(theta, consts, rho, T, sigma, par):
    def loss(th):
        g = par.gains(th)
        return jnp.sum(jnp.diag(_W(g.K, g.Jbar, g.Rbar, *consts, rho, T)) * sigma) / T

    return jax.value_and_grad(loss)(theta)


def best_identical_gains(
    horizon: float | None = None,
    rho: float = 1e-2,
    model: str = "cw",
    alpha: float = 1.0,
    margin_floor: float = 1e-3,
    start: fj.Gains | None = None,
    steps: int = 200,
) -> Optimum:
    """The identical gains with the least `expected_loss`, and that loss: the tuner's target.

    Minimises ``expected_loss`` over the theta of `tuning.params.shared` by BFGS
    (``scipy.optimize.minimize``) with JAX's exact gradient (the Lyapunov equation as a linear
    system and ``expm``, differentiated), from ``start`` (default the paper's gains), until the
    gradient's largest entry is below 1e-12 or after ``steps`` iterations (it raises if the
    gradient is then still above 1e-8).  The loss does not depend on the graph or N (every agent's
    error evolves on its own), so this is the optimum of every ideal network.

    The minimiser is then held to docs/model.md's checks (F_d Hurwitz, contractivity margin >=
    ``margin_floor``).  It has no constraint in the search: if the minimiser fails the checks this
    raises, since the best *feasible* gains then lie on the boundary and are not found here.  With
    the defaults it passes with a margin of 0.26.
    """
    if not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"`steps` must be an integer >= 1, got {steps!r}")
    par = params.shared(3)
    start = fj.paper_gains() if start is None else start
    if start.per_agent or start.n != par.n:
        raise ValueError(f"`start` must be identical 3 x 3 gains, got per_agent={start.per_agent}, n={start.n}")
    consts = tuple(jnp.asarray(c) for c in _setting(par.n, rho, model))
    T = _horizon(horizon)
    theta0 = par.theta(start)
    sigma = _sigma(par.n, float(alpha))

    def fun(x):
        v, g = _value_and_grad(jnp.asarray(x), consts, float(rho), T, sigma, par)
        return float(v), np.asarray(g, float)

    res = scipy.optimize.minimize(fun, theta0, jac=True, method="BFGS", options=dict(gtol=1e-12, maxiter=steps))
    v, gnorm = res.fun, float(np.linalg.norm(res.jac))
    if not gnorm <= 1e-8:
        raise ValueError(f"the search did not converge in `steps` = {steps} iterations (gradient norm {gnorm:.3g})")
    g = par.gains(jnp.asarray(res.x))
    gains = fj.Gains(*(np.asarray(getattr(g, k), float) for k in ("K", "Jbar", "Rbar")))
    feas = check_feasible(gains, margin_floor)
    if not feas.ok:
        raise ValueError(
            f"the least expected loss {float(v):.6g} is at gains that fail the checks (abscissa "
            f"{feas.abscissa:.3g}, margin {feas.margin:.3g} < `margin_floor` {margin_floor}): the best feasible "
            "gains are on the boundary, which this unconstrained search does not find"
        )
    return Optimum(gains, float(v), gnorm, int(res.nit), feas)
