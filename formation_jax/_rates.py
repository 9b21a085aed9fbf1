"""What one evaluation of the fixed-step simulator computes from what an agent holds: the
controller's feedback given the received forcing, and the running cost of docs/model.md's loss.
Shared by the stepper (`formation_jax._discrete.rollout`) and its reverse pass
(`formation_jax._adjoint`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._rows import materialized as _materialized
from ._rows import mv as _mv
from .agents import _sq_rows

__all__ = ["feedback", "cost_rate", "rk4", "leader_state"]


def leader_state(net, t):
    """`Network.leader_state` at ``t``, each (n,) computed into a buffer of its own, for the
    reverse passes' rebuilt stages (`formation_jax._adjoint`, `formation_jax._adjoint_estimated`),
    which pass it on to the feedback and the feedforward.  Fused, its nested jvp (the reference's
    sines) was evaluated again for every element of every consumer: at 32x32 the delayed pass 0.999
    -> 0.954 s, the estimated one 0.80 -> 0.65 s (benchmarks/RESULTS.md).  Not in the forward step,
    where it made no difference (XLA fuses the single step differently)."""
    return tuple(_materialized(x[None])[0] for x in net.leader_state(t))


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


def cost_rate(net, t, leader, q, u, rho):
    """(|q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2) / N per agent, (N,), with q_i^ref = q_r(t) + f_i
    and ``leader`` = (q_r, qdot_r, qddot_r) at t.

    Per agent, summed once at the end: a reduction over agents at every evaluation costs more
    than the rest of the cost rate (XLA's CPU reductions; benchmarks/RESULTS.md)."""
    q_ref = leader[0][None, :] + net.formation
    return (_sq_rows(q - q_ref) + rho * _sq_rows(u - net.feedforward(t, leader))) / q.shape[0]


def rk4(fn, t, h, y):
    """One classical RK4 step of ``fn(t, y) -> (dy, aux)``; returns (y(t + h), the first stage's
    aux).

    The three later stages run as a loop rather than unrolled: each evaluation's result is then
    materialised once.  Unrolled, XLA on CPU fuses the cheap elementwise vector field into every
    later stage and the final combination, recomputing it (7x slower at N = 16384).
    """
    k1, aux = fn(t, y)
    tree = jax.tree_util.tree_map

    def stage(carry, coef):
        acc, k = carry
        c_in, w = coef[0], coef[1]
        k, _ = fn(t + c_in * h, tree(lambda a, b: a + (c_in * h) * b, y, k))
        return (tree(lambda a, b: a + w * b, acc, k), k), None

    coefs = jnp.asarray([[0.5, 2.0], [0.5, 2.0], [1.0, 1.0]], dtype=jnp.result_type(h))
    (acc, _), _ = jax.lax.scan(stage, (k1, k1), coefs)
    return tree(lambda a, b: a + (h / 6) * b, y, acc), aux
