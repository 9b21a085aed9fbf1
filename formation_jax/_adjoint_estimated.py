"""The reverse pass of the fixed-step loss over estimated accelerations, written out: RK4's
discrete adjoint through the acceleration filter.

Where it applies (`applies` and `formation_jax._adjoint.reverse_pass`: estimated links without
drops, the controller's model equal to the plant, shared gains and mass, no saturation, noise or
packets) each agent's state is y_i = (q_i, p_i, w_i), w the filter's, and
`formation_jax._discrete.rollout` integrates

    q_i' = M^-1 p_i,   p_i' = -K q_i + F M^-1 p_i + f_i + r_i(t),   w_i' = e_i = (p_i - w_i) / tau,
    f = L x,   x_j = K q_j - F M^-1 p_j + e_j,

with L the neighbour mean (its rows of leaders are zero) and r_i the leaders' reference terms
and the followers' offsets, which do not depend on y.  The loop is linear in y, and the exact
gradient of the discrete loss runs backwards over the sub-steps with a cotangent lambda of y:

    kappa_4 = h/6 lambda,  kappa_3 = h/3 lambda + h mu_4,  kappa_2 = h/3 lambda + h/2 mu_3,
    kappa_1 = h/6 lambda + h/2 mu_2,  mu_i = J_i^T kappa_i + sigma_i,  lambda <- lambda + sum_i mu_i,

where each stage's transpose J_i^T (`stage_t`) takes the cotangent alpha = kappa_p + beta of its
momentum rate (beta the running cost's, of the control) through K and F, and the received
forcing's, xi = L^T alpha, back to the senders; sigma_i is the running cost's direct cotangent of
the stage's state.  The gains' cotangent is sum over stages of alpha (x) (the feedback's points)
and xi (x) (what was sent).

The forward pass records each sub-step's start (3 arrays of (sub-steps, N, n), as much as JAX's
checkpoints).  What does not depend on the cotangents (the stages' states, beta, sigma, the
points the gains' cotangents are taken at) is rebuilt for chunks of sub-steps at once, the
recursion runs over them one by one, and the gains' cotangents of a chunk are one product (the
stages' states against delta = xi - alpha) and sums of alpha, as in `formation_jax._adjoint`'s
pass for delayed links.  It is the same gradient as JAX's reverse mode of the checkpointed scan
(tests compare them to round-off); a cotangent it does not cover sends the whole pass there
(`formation_jax._adjoint.fixed_step`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _clock, _rates
from ._rows import drift as _drift
from ._rows import materialized as _materialized
from ._rows import mv as _mv

__all__ = ["applies", "reverse"]


def applies(net, gains, comm, plan) -> bool:
    """Whether `reverse` serves a run without saves whose loop is linear in the state (no drops,
    saturation or noise, the controller's model the plant: `formation_jax._adjoint.reverse_pass`):
    estimated accelerations with shared gains and mass, sub-steps of the step grid."""
    return comm.mode == "estimated" and not gains.per_agent and not net.hetero_mass and plan.splits == 0


#: Sub-steps rebuilt per chunk: about this many agent rows (8 to 64 sub-steps).  At 32x32, 16
#: sub-steps against 8: 0.886 / 0.919 against 0.946 / 0.962 s (benchmarks/RESULTS.md).
CHUNK_ROWS = 16384


def _chunk(num_agents: int, num_substeps: int) -> int:
    return max(1, min(max(CHUNK_ROWS // num_agents, 8), 64, num_substeps))


def reverse(steps, ct_cost, diff, plan, loop, rho):
    """The module doc's backward recursion: cotangents of the gains, q0 and p0.

    Chunks of sub-steps (`_chunk`), last first, in three passes: their stages rebuilt from the
    recorded starts, with the running cost's cotangents there (batched over the chunk); the
    recursion over them one by one; and the gains' cotangents of the chunk as one product."""
    del loop
    gains, q0, p0, net, comm = diff
    net = net.with_mass_inverse()
    qs, ps, _, ws = steps  # every sub-step's start
    N, n = q0.shape
    T, dt, tau = plan.num_substeps, plan.dt, comm.filter_tau
    lead = net.leaders[:, None]
    model, plant = net.model, net.plant
    K, F, Mi = gains.K, gains.F, model.M_inv
    KT, FT, MiT = K.T, F.T, Mi.T
    c_in = (0.0, 0.5, 0.5, 1.0)
    w_rk = (1.0, 2.0, 2.0, 1.0)
    zero = jnp.zeros_like(q0)
    _, mean_t = jax.vjp(net.neighbour_mean, zero)  # L^T (linear: any point)

    def rebuild(y, s, h):
        """A sub-step's stages from its start y = (q, p, w): per stage its state (q, v = M^-1 p),
        the cost's cotangent beta of u and its direct cotangents of (q, v); and the points the
        gains' cotangents are taken at, (q, v) and the leaders' reference (q_r, -qdot_r)."""
        out, k = [], None
        for i in range(4):
            Yq, Yp, Yw = y if i == 0 else tuple(a + (c_in[i] * h) * b for a, b in zip(y, k))
            si = s + c_in[i] * h
            qr, vr, ar = _rates.leader_state(net, si)
            # The stage's rates materialised: XLA otherwise fuses the chain of stages into each of
            # their consumers and recomputes it (the neighbour mean's shifted reads above all).
            kq = _materialized(_mv(Mi, Yp))
            est = (Yp - Yw) / tau
            f = net.neighbour_mean(_materialized(_mv(K, Yq) - _mv(F, kq) + est))
            kp = _materialized(_rates.feedback(net, K, F, lead, qr, vr, ar, Yq, kq, f))
            k = (kq, kp, est)
            wc = (h * w_rk[i] / 6.0) * ct_cost
            d, drift_t = jax.vjp(lambda q, v: _drift(plant, q, v), Yq, kq)
            beta = _materialized((2.0 * rho * wc / N) * (kp - d - net.feedforward(si, (qr, vr, ar))))
            d_q, d_v = drift_t(beta)
            dq = (2.0 * wc / N) * (Yq - (qr[None, :] + net.formation)) - d_q
            out.append((beta, dq, -d_v, jnp.concatenate([Yq, kq], axis=1), jnp.concatenate([qr, -vr])))
        beta, dq, dv, pts, refs = zip(*out)
        return beta, dq, dv, (jnp.stack(pts), jnp.stack(refs))

    def stage_t(kap, beta, dq, dv):
        """A stage's transpose: the cotangent of its state (q, p, w) from those of its rates
        ``kap`` and the cost's (beta on u, dq and dv on q and v); and the cotangent alpha of its
        momentum rate with delta = xi - alpha, xi = L^T alpha the cotangent of what it sends (for
        the gains' cotangents)."""
        kq, kp, kw = kap
        alpha = _materialized(kp + beta)
        xi = mean_t(alpha)[0]
        # delta, e and mq materialised: fused, each column of their consumers recomputed the
        # transposed mean and the stages' chain before it (0.94 -> 0.80 s; benchmarks/RESULTS.md).
        delta = _materialized(xi - alpha)
        e = _materialized((delta + alpha + kw) / tau)
        mq = _materialized(_mv(KT, delta) + dq)
        mp = _materialized(_mv(MiT, kq - _mv(FT, delta) + dv) + e)
        return (mq, mp, -e), alpha, delta

    def chain(lam, h, beta, dq, dv):
        """RK4's transposed stages, last first, from the cotangent ``lam`` (q, p, w) of the
        sub-step's end: the cotangent of its start less ``lam``, and every stage's alpha and
        delta."""
        alphas, deltas = [None] * 4, [None] * 4
        mu, total = None, None
        for i in (3, 2, 1, 0):
            kap = tuple((h * w_rk[i] / 6.0) * x for x in lam)
            if i < 3:
                kap = tuple(a + (c_in[i + 1] * h) * b for a, b in zip(kap, mu))
            mu, alphas[i], deltas[i] = stage_t(kap, beta[i], dq[i], dv[i])
            total = mu if total is None else tuple(a + b for a, b in zip(total, mu))
        return total, alphas, deltas

    def recursion(lam, xs):
        """One sub-step of the recursion (last first): RK4's transposed stages."""
        h, beta, dq, dv = xs
        parts = (lam[:, :n], lam[:, n : 2 * n], lam[:, 2 * n :])
        mu, alphas, deltas = chain(parts, h, beta, dq, dv)
        return lam + jnp.concatenate(mu, axis=1), (jnp.stack(alphas), jnp.stack(deltas))

    def chunk(carry, xs):
        lam, g, alpha_sum = carry
        q, p, w, s, h = xs
        beta, dq, dv, (pts, refs) = jax.vmap(rebuild)((q, p, w), s, h)
        lam, (alpha, delta) = jax.lax.scan(recursion, lam, (h, beta, dq, dv), reverse=True)  # (C, 4, N, n)
        # The gains' cotangents of the chunk: at every stage the feedback's K x_K + F x_F (cotangent
        # alpha) and what it sends, K q - F v (cotangent xi).  With x_K = c - q (c the leaders'
        # q_r + f, the followers' mean offsets) and x_F = v - 1_leaders qdot_r that is
        #     sum delta (x) (q, -v) + sum alpha (x) (c, -1_leaders qdot_r),
        # one product over the stages' (q, v), the leaders' rows' sum against their reference, and
        # alpha summed over the stages (`alpha_sum`) against the constant offsets at the end: half
        # the rows the products read before (benchmarks/RESULTS.md).
        gd = delta.reshape(-1, n).T @ pts.reshape(-1, 2 * n)
        lead_sum = jnp.sum(jnp.where(lead[None, None], alpha, 0.0), axis=2).reshape(-1, n)
        gk = jnp.concatenate([gd[:, :n], -gd[:, n:]], axis=1) + lead_sum.T @ refs.reshape(-1, 2 * n)
        return (lam, g + gk, alpha_sum + jnp.sum(alpha, axis=(0, 1))), None

    # Chunks of sub-steps; the last one filled up with idle sub-steps (length 0, at the last state).
    C = _chunk(N, T)
    starts = dt * jnp.arange(T, dtype=q0.dtype)
    lengths = jnp.full((T,), dt, q0.dtype)
    xs = _clock.chunks((qs, ps, ws, starts, lengths), (qs[-1], ps[-1], ws[-1], starts[-1], 0.0), C)
    carry = (jnp.zeros((N, 3 * n), q0.dtype), jnp.zeros((n, 2 * n), q0.dtype), zero)
    (lam, g, alpha_sum), _ = jax.lax.scan(chunk, carry, xs, reverse=True)
    offsets = alpha_sum.T @ jnp.where(lead, net.formation, net.mean_offsets)  # the constant part of c
    g = g + jnp.concatenate([offsets, jnp.zeros_like(offsets)], axis=1)
    _, gains_vjp = eqx.filter_vjp(lambda gn: (gn.K, gn.F), gains)
    (g_gains,) = gains_vjp((g[:, :n], g[:, n:]))
    # y_0 = (q0, p0, w0 = p0): the filter starts at the initial velocities (momenta, shared mass).
    return g_gains, lam[:, :n], lam[:, n : 2 * n] + lam[:, 2 * n :]
