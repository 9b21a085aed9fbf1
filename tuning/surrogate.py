"""A smooth contractivity surrogate that steers the tuner inside the feasible set.

The hard check of docs/model.md (no imaginary-axis eigenvalue of N(eps), margin
>= floor) is discontinuous in the gains: it drops from a positive margin to
0 in one step, so its gradient says nothing.  N(eps) is the Hamiltonian
matrix of the bounded-real lemma for F_d with B = sqrt(eta) F_d and
C = sqrt(eta + eps) I: for Hurwitz F_d it has no imaginary eigenvalue iff

    sqrt(eta (eta + eps)) || (sI - F_d)^-1 F_d ||_inf < 1,

so ``h = eta || (sI - F_d)^-1 F_d ||_inf`` (the eps -> 0 limit) is a
continuous measure of the same condition: h < 1 <=> a positive margin exists
for small eps.  ``h`` is evaluated on a log frequency grid (a lower bound of
the H-infinity norm; the hard eigenvalue check stays the judge) and enters
the training loss as the barrier ``-mu log(1 - h)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import formation_jax as fj

__all__ = ["hinf_ratio", "barrier"]

#: Frequencies (rad/h) of the grid on which the H-infinity norm is sampled.
OMEGAS = np.concatenate([[0.0], np.logspace(-3, 3, 241)])


def _one(K, J, R, Minv, omegas):
    n = K.shape[-1]
    eye = jnp.eye(n)
    F = jnp.block([[jnp.zeros((n, n)), eye], [-eye, J - R]])
    lam = jnp.concatenate([jnp.linalg.eigvalsh(0.5 * (K + K.T)), jnp.linalg.eigvalsh(0.5 * (Minv + Minv.T))])
    eta = 1.0 - jnp.min(lam) / jnp.max(lam)
    I2 = jnp.eye(2 * n)

    def sig2(w):
        G = jnp.linalg.solve(1j * w * I2 - F, F.astype(complex))
        return jnp.max(jnp.linalg.eigvalsh(G.conj().T @ G))

    s2 = jax.vmap(sig2)(jnp.asarray(omegas))
    return eta * jnp.sqrt(jnp.max(s2))


def hinf_ratio(gains: fj.Gains, M=None, omegas=OMEGAS):
    """h = eta ||(sI - F_d)^-1 F_d||_inf on a frequency grid (max over agents). Differentiable."""
    n = gains.n
    Minv = jnp.eye(n) if M is None else jnp.linalg.inv(jnp.asarray(M))
    if not gains.per_agent:
        return _one(gains.K, gains.Jbar, gains.Rbar, Minv, omegas)
    N = max(getattr(gains, k).shape[0] for k in ("K", "Jbar", "Rbar") if getattr(gains, k).ndim == 3)
    K, J, R = (jnp.broadcast_to(getattr(gains, k), (N, n, n)) for k in ("K", "Jbar", "Rbar"))
    return jnp.max(jax.vmap(lambda a, b, c: _one(a, b, c, Minv, omegas))(K, J, R))


def barrier(gains: fj.Gains, mu: float, M=None):
    """-mu log(1 - h), +inf for h >= 1."""
    h = hinf_ratio(gains, M)
    return jnp.where(h < 1.0, -mu * jnp.log1p(-jnp.minimum(h, 1.0 - 1e-12)), jnp.inf)
