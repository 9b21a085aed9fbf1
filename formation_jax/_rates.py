"""What one evaluation of the fixed-step simulator computes from what an agent holds: the
controller's feedback given the received forcing, and the running cost of docs/model.md's loss.
Shared by the stepper (`formation_jax._discrete.rollout`) and its reverse pass
(`formation_jax._adjoint`)."""

from __future__ import annotations

import jax.numpy as jnp

from ._rows import mv as _mv
from .agents import _sq_rows

__all__ = ["feedback", "cost_rate"]


def feedback(net, K, F, lead, qr, vr, ar, qm, vm, f):
    """``f - K q + F v`` with the leaders' forcing ``K (q_r + f_i) - F qdot_r + M qddot_r`` and
    the followers' ``f + K offsets``, as one product with K and one with F (each product with a
    gain is a reduction in reverse mode)."""
    N, n = qm.shape
    Mm = net.model.M
    q_target = jnp.where(lead, qr[None, :] + net.formation, net.mean_offsets)
    v_target = jnp.where(lead, vr[None, :], 0.0)
    m_ar = (Mm @ ar)[None, :] if Mm.ndim == 2 else _mv(Mm, jnp.broadcast_to(ar[None, :], (N, n)))
    return _mv(K, q_target - qm) - _mv(F, v_target - vm) + jnp.where(lead, m_ar, f)


def cost_rate(net, t, qr, q, u, rho):
    """(|q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2) / N per agent, (N,), with q_i^ref = q_r(t) + f_i.

    Per agent, summed once at the end: a reduction over agents at every evaluation costs more
    than the rest of the cost rate (XLA's CPU reductions; benchmarks/RESULTS.md)."""
    q_ref = qr[None, :] + net.formation
    return (_sq_rows(q - q_ref) + rho * _sq_rows(u - net.feedforward(t))) / q.shape[0]
