"""Hand-written reverse passes of the fixed-step loss (`fixed_step`, `reverse_pass`), and the one
over delayed links: RK4's discrete adjoint with the delay buffer (estimated accelerations have
theirs in `formation_jax._adjoint_estimated`).

Where it applies (`reverse_pass`: delayed links without drops, the controller's model equal to
the plant, no saturation or noise) every sub-step of `formation_jax._discrete.rollout` (steps are
split at the multiples of the delay, `formation_jax._clock`) is

    k_1 = g(t, y, f(t)),  k_2 = g(t + h/2, y + h/2 k_1, f(t + h/2)),  k_3 = ...,  k_4 = g(t + h, y + h k_3, f(t + h)),
    y' = y + h/6 (k_1 + 2 k_2 + 2 k_3 + k_4),        S_k = L(K q - F M^-1 p + a_1),

with g = (M^-1 p, a, l): a the closed loop's momentum rate (linear in y and in the received forcing
f), l the running cost per agent; f(s) the cubic interpolant of the sent rows S_j at s - H, and
S_k the row step k writes into the delay buffer (L the neighbour mean, a_1 = k_1's momentum
rate).  The exact gradient of the discrete loss then runs backwards over the steps with a
cotangent lambda of y and one, rho_j, of every sent row:

    kappa_4 = h/6 (lambda, 1),  mu_4 = J_4^T kappa_4,  kappa_3 = h/3 (lambda, 1) + h mu_4,  mu_3 = J_3^T kappa_3,
    kappa_2 = h/3 (lambda, 1) + h/2 mu_3,  mu_2 = J_2^T kappa_2,  kappa_1 = h/6 (lambda, 1) + h/2 mu_2 + (0, s_a),
    lambda <- lambda + mu_1 + mu_2 + mu_3 + mu_4 + (s_q, s_p),

where J_i^T is the transposed stage (written out in `_reverse`: products with K^T, F^T, M^-1^T
and the cost's gradient), (s_q, s_p, s_a) the transposed send of rho_k, and each stage's
cotangent of f is added into the rho of the 4 rows its cubic read (rows of earlier steps, so rho_k
is complete when step k is reached; a ring of as many rows as the delay buffer).  The gains'
cotangents are the sum of the stages' and the sends'.

JAX's reverse mode of the checkpointed scan keeps the whole delay ring in every step's
checkpoint, re-runs each step, transposes the ring's gather into a scatter and stacks the stage
loop's residuals.  Here the forward pass records each sub-step's start and sent row (3 arrays of
(sub-steps, N, n)), and everything that does not depend on the cotangents is batched over chunks
of sub-steps (`_reverse`), so the sequential part is a few products per stage
(benchmarks/RESULTS.md has the timings).

It is the same gradient (tests compare it with JAX's to round-off).  The gains and the initial
states are differentiated here; a cotangent of anything else (the network's arrays, a traced
delay, the peak or final errors) sends the whole pass to JAX's reverse mode instead
(``adjoint="checkpoint"``).  Reverse mode only: forward mode (``jax.jvp``) needs
``adjoint="checkpoint"``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _adjoint_estimated, _channels, _clock, _rates
from ._rows import drift as _drift
from ._rows import materialized as _materialized
from ._rows import mv as _mv

__all__ = ["reverse_pass", "fixed_step"]


def reverse_pass(net, gains, comm, plan, saturation, noise):
    """The hand-written reverse pass for a run without saves in these settings, or None where
    JAX's reverse mode serves it.  Both passes need a loop that is linear in the state: no drops,
    saturation or noise, and the controller's model equal to the plant.  Then delayed links take
    `_reverse` here (see the module doc), estimated accelerations with shared gains and mass
    `formation_jax._adjoint_estimated.reverse`."""
    if comm.lossy or saturation is not None or (noise is not None and noise.active) or not net.exact_model:
        return None
    if comm.mode == "delayed":
        return _reverse
    if _adjoint_estimated.applies(net, gains, comm, plan):
        return _adjoint_estimated.reverse
    return None


def _checkpointed(diff, plan, loop, rho, run, record=False):
    gains, q0, p0, net, comm = diff
    return run(net, gains, q0, p0, comm, plan, loop, None, None, rho, save=False, adjoint="checkpoint", record=record)


@eqx.filter_custom_vjp
def fixed_step(diff, plan, loop, rho, run, reverse):
    """`formation_jax._discrete.rollout`'s summary without saves of diff = (gains, q0, p0, net,
    comm), with the hand-written reverse pass ``reverse`` (`reverse_pass`; ``run`` is `rollout`
    itself)."""
    return _checkpointed(diff, plan, loop, rho, run)


@fixed_step.def_fwd
def _fixed_step_fwd(perturbed, diff, plan, loop, rho, run, reverse):
    result = _checkpointed(diff, plan, loop, rho, run, record=True)
    steps = result.pop("record")
    return result, steps


@fixed_step.def_bwd
def _fixed_step_bwd(steps, grads, perturbed, diff, plan, loop, rho, run, reverse):
    others = [v for k, v in grads.items() if k != "cost" and v is not None]
    if others or any(jax.tree_util.tree_leaves(perturbed[3:])):
        # Not what this pass covers: JAX's reverse mode of the same run.
        _, vjp = eqx.filter_vjp(lambda d: _checkpointed(d, plan, loop, rho, run), diff)
        result = jax.eval_shape(lambda: _checkpointed(diff, plan, loop, rho, run))
        ct = {k: (jnp.zeros(v.shape, v.dtype) if grads.get(k) is None else grads[k]) for k, v in result.items()}
        (out,) = vjp(ct)
        return _only(out, perturbed)
    if grads.get("cost") is None:
        return jax.tree_util.tree_map(lambda _: None, perturbed)
    g_gains, g_q0, g_p0 = reverse(steps, grads["cost"], diff, plan, loop, rho)
    return _only((g_gains, g_q0, g_p0, perturbed[3], perturbed[4]), perturbed)


def _only(tree, perturbed):
    """``tree``'s cotangents where the input is perturbed, None elsewhere."""
    return jax.tree_util.tree_map(lambda f, v: v if f else None, perturbed, tree)


#: The reverse pass takes the work per sub-step that does not depend on the cotangents for chunks
#: of sub-steps at once (`_reverse`): about this many agent rows per chunk (8 to 32 sub-steps).
#: Measured: at 8x8 32 sub-steps against 8, 0.245 against 0.275 s; at 32x32 (an older pass) 8
#: against 32, 0.185 against 0.263 s; at 32x32 now 16 against 8 and 32, 0.936-0.949 against
#: 0.979-1.006 and 0.961 s (benchmarks/RESULTS.md).
CHUNK_ROWS = 16384


def _chunk(num_agents: int, num_substeps: int) -> int:
    return max(1, min(max(CHUNK_ROWS // num_agents, 8), 32, num_substeps))


def _reverse(steps, ct_cost, diff, plan, loop, rho):
    """The module doc's backward recursion: cotangents of the gains, q0 and p0.

    The recursion is linear in the cotangents, and what it adds at each stage that does not depend
    on them (the running cost's gradient, the points the gains' cotangents are taken at) needs only
    that stage's state, which the recorded step start and the history of sent rows give without the
    recursion.  So chunks of sub-steps (`_chunk`), last first, are taken in three passes: their stages
    rebuilt together (batched over the chunk), the recursion over them one by one (a few products
    per stage), and the gains' cotangents of the whole chunk as one contraction."""
    gains, q0, p0, net, comm = diff
    net = net.with_mass_inverse()
    qs, ps, (sent,), _ = steps  # every sub-step's state and what it sent
    N, n = q0.shape
    slots, H, T, subs = plan.slots, comm.delay, plan.num_steps, plan.num_substeps
    # Where each sub-step starts, its length, its step and whether it sent that step's row: the same
    # for the whole batch under vmap (so the history's rows are read by slices, not gathers).
    starts, lengths, ks, written = _clock.schedule(plan.dt, H, T, subs, q0.dtype)
    lead = net.leaders[:, None]
    model, plant = net.model, net.plant
    K, F = gains.K, gains.F
    KF = (K, F)

    def link_of(K, F):
        return _channels.make_link(_channels.Wiring(net, gains, K, F, lead, loop, False), comm, plan, None)

    link = link_of(K, F)

    def send(KF, q, p, a):
        return link_of(*KF).transmit(q, p, a)[0]

    # The history of sent rows: rows j < 0 ("sent" before t = 0) are the initial one, row j >= 0 (what
    # the sub-step from t_j sent) at index j + slots: the delay spans fewer than slots - 4 steps, so
    # no read reaches further back.  A sub-step from inside a step (after a split) or past the end
    # sends nothing.
    # C + 8 rows more at the end keep a chunk's slice of the history (`chunk`) in range.  Every step
    # sends once, from its first sub-step, so step j's row is that of the j-th sending sub-step: one
    # gather (against a broadcast history and a scatter into it, 0.81 against 0.88-0.91 s at 32x32).
    zero = jnp.zeros_like(q0)
    first = send(KF, q0, p0, zero)
    C = _chunk(N, subs)
    sends = written & (ks < T)
    sender = jnp.nonzero(sends, size=T, fill_value=0)[0]
    before, after = (jnp.broadcast_to(first[None], (m,) + first.shape) for m in (slots, C + 8))
    history = jnp.concatenate([before, sent[sender], after])

    KT, FT = _t(K), _t(F)
    MiT = _t(model.M_inv)
    # (F + G + R)^T, one product in the rebuild; shared and per-agent matrices aligned as `Gains.F` does
    FGR_T = sum(jnp.broadcast_arrays(FT, _t(plant.G), _t(plant.R)))
    c_in = (0.0, 0.5, 0.5, 1.0)
    w_rk = (1.0, 2.0, 2.0, 1.0)

    def rebuild(q, p, s, h, fs):
        """A sub-step's stages from its start and the forcing each stage received, ``fs``: per stage
        the recursion's additions (sources of the cotangents of q and v = M^-1 p, and of the received
        forcing) and the points the gains' cotangents are taken at; and the first stage's momentum
        rate (what the step sent)."""
        out, kq, kp = [], None, None
        for i in range(4):
            Yq = q if i == 0 else q + (c_in[i] * h) * kq
            Yp = p if i == 0 else p + (c_in[i] * h) * kp
            si = s + c_in[i] * h
            f = fs[i]
            qr, vr, ar = _rates.leader_state(net, si)
            kq = _materialized(_mv(model.M_inv, Yp))
            kp = _materialized(_rates.feedback(net, K, F, lead, qr, vr, ar, Yq, kq, f))
            if i == 0:
                a1 = kp
            x_K = jnp.where(lead, qr[None, :] + net.formation, net.mean_offsets) - Yq  # a = K x_K + F x_F + ...
            x_F = kq - jnp.where(lead, vr[None, :], 0.0)
            # The running cost's cotangents, weighted as the stage is in y' (h w_i / 6) and by the
            # cost's own: beta of u = a - drift(q, M^-1 p) (so also of a), and of q directly.
            wc = (h * w_rk[i] / 6.0) * ct_cost
            beta = (2.0 * rho * wc / N) * (kp - _drift(plant, Yq, kq) - net.feedforward(si, (qr, vr, ar)))
            beta = _materialized(beta)
            _, hess_beta = jax.jvp(plant.grad_potential, (Yq,), (beta,))  # grad U's Jacobian is symmetric
            src_q = (2.0 * wc / N) * (Yq - (qr[None, :] + net.formation)) - _mv(KT, beta) + hess_beta
            src_v = _mv(FGR_T, beta)
            out.append((src_q, src_v, jnp.where(lead, 0.0, beta), jnp.concatenate([x_K, x_F], axis=1), beta))
        src_q, src_v, src_f, x, beta = zip(*out)
        # The stages' sources, 4 of q then 4 of v, as `stage_map` takes them side by side: left
        # apart here, the recursion's concatenation per sub-step reads them (joined here, the
        # sources of every stage were one fusion: 0.92-0.93 against 0.94-0.98 s).
        return tuple(src_q) + tuple(src_v), jnp.stack(src_f), jnp.stack(x), jnp.stack(beta), a1

    def reads(s, h):
        """How a sub-step's 4 stages read the sent rows: (5, 4) weights of the window's rows
        base + r in each stage's cubic (`Delayed.read`), and those rows' places in the ring."""
        base, P = link.window_start(s)
        coef = []
        for i in range(4):
            start, w = link.weights(base, P, s + c_in[i] * h - H)  # start: 0 or 1
            coef.append(
                [sum(jnp.where(start == r - j, w[j], 0.0) for j in range(4) if 0 <= r - j <= 1) for r in range(5)]
            )
        return jnp.asarray(coef).T, jnp.mod(base + jnp.arange(5), slots), base

    def stages_t(lq, lp, dq, dp, s_a, src_q, src_v, h, mv, settle=lambda x: x):
        """RK4's transposed stages of one sub-step (the module doc's kappa_i and mu_i), last first,
        from the cotangent (lq, lp) of its end and the sent row's cotangent s_a of the first
        stage's momentum rate: ``dq``, ``dp`` plus every stage's mu, and each stage's kappa_p.
        ``mv`` is the product with a gain (`_mv` on (N, n) rows or a matrix product for one agent),
        ``settle`` what each mu goes through (`_materialized` on rows)."""
        mq = mp = None
        kaps = [None] * 4
        for i in (3, 2, 1, 0):
            kap_q, kap_p = (h * w_rk[i] / 6.0) * lq, (h * w_rk[i] / 6.0) * lp
            if i < 3:  # the next stage's state is y + c h k_i
                kap_q, kap_p = kap_q + (c_in[i + 1] * h) * mq, kap_p + (c_in[i + 1] * h) * mp
            if i == 0:
                kap_p = kap_p + s_a
            mq = settle(src_q[i] - mv(KT, kap_p))
            mp = settle(mv(MiT, kap_q + mv(FT, kap_p) + src_v[i]))
            kaps[i] = kap_p
            dq, dp = dq + mq, dp + mp
        return dq, dp, kaps

    def recursion(carry, xs):
        """One sub-step of the recursion (last first): the transposed stages, linear in lambda.  The
        rows' cotangents are a ring of ``slots`` rows (row j at j mod slots): a row is complete when
        the sub-step that sent it is reached, and then cleared for the row ``slots`` earlier."""
        lq, lp, ring = carry
        (src_q, src_v, src_f), (coef, rows_at), h, k, sends_k = xs
        rho_k = jnp.where(sends_k, ring[jnp.mod(k, slots)], 0.0)
        _, send_t = jax.vjp(lambda q, p, a: send(KF, q, p, a), zero, zero, zero)  # linear: any point
        s_q, s_p, s_a = send_t(rho_k)
        dq, dp, kaps = stages_t(lq, lp, lq + s_q, lp + s_p, s_a, src_q, src_v, h, _mv, _materialized)
        ring = read_t(ring, kaps, src_f, coef, rows_at, k, sends_k)
        return (dq, dp, ring), (jnp.stack(kaps), rho_k)

    def read_t(ring, kaps, src_f, coef, rows_at, k, sends_k):
        """The reads' transpose: each stage's forcing cotangent (its kappa_p, the leaders' none, and
        the running cost's ``src_f``) added onto the 4 rows its cubic used; then row k's slot
        cleared if the sub-step sent row k (its rho_k is read before this).

        The slot is cleared last, when nothing reads rho_k any more (the reads never reach row k:
        the delay spans at least 5 steps).  Cleared before them, the old ring stayed alive for
        rho_k's readers and XLA copied the whole ring at every sub-step (1.02 against 1.14 s)."""
        cfs = [jnp.where(lead, 0.0, kaps[i]) + src_f[i] for i in range(4)]
        for j in range(5):
            row = coef[j, 0] * cfs[0] + coef[j, 1] * cfs[1] + coef[j, 2] * cfs[2] + coef[j, 3] * cfs[3]
            ring = ring.at[rows_at[j]].add(row)
        at = jnp.mod(k, slots)
        return ring.at[at].set(jnp.where(sends_k, 0.0, ring[at]))

    # With shared gains and mass every agent's transposed stages are the same linear map of
    # (lambda, the send's cotangent L^T rho, the stages' sources) to (lambda, the stages' kappa_p):
    # one (33, 18) matrix per sub-step length, so the recursion is one product per sub-step.
    shared = K.ndim == 2 and F.ndim == 2 and model.M_inv.ndim == 2

    def one_agent(h, x):
        """`recursion`'s stages for one agent, x = (lambda_q, lambda_p, L^T rho, 4 src_q, 4 src_v)."""
        lq, lp, r = x[0:n], x[n : 2 * n], x[2 * n : 3 * n]
        src_q = [x[(3 + i) * n : (4 + i) * n] for i in range(4)]
        src_v = [x[(7 + i) * n : (8 + i) * n] for i in range(4)]
        # The send K q - F M^-1 p + a, transposed: (K^T r, -M^-1^T F^T r, r).
        dq, dp, kaps = stages_t(lq, lp, lq + KT @ r, lp - MiT @ (FT @ r), r, src_q, src_v, h, jnp.matmul)
        return jnp.concatenate([dq, dp] + kaps)

    def stage_map(h):
        return jax.jacfwd(lambda x: one_agent(h, x))(jnp.zeros((11 * n,), q0.dtype)).T  # (33, 18)

    def recursion_shared(carry, xs):
        """`recursion` with shared gains and mass: the stages as one product with `stage_map`."""
        lq, lp, ring = carry
        (src_qv, src_f), (coef, rows_at), W, k, sends_k = xs
        rho_k = jnp.where(sends_k, ring[jnp.mod(k, slots)], 0.0)
        _, mean_t = jax.vjp(net.neighbour_mean, zero)  # linear: any point
        (r,) = mean_t(rho_k)
        y = jnp.concatenate([lq, lp, r, *src_qv], axis=1) @ W
        kap_p = y[:, 2 * n :]
        ring = read_t(ring, [kap_p[:, i * n : (i + 1) * n] for i in range(4)], src_f, coef, rows_at, k, sends_k)
        return (y[:, :n], y[:, n : 2 * n], ring), (kap_p, r)

    def chunk(carry, xs):
        lq, lp, ring, (gK, gF) = carry
        q, p, s, h, k, sends_k = xs
        # Every stage's received forcing in the chunk: the chunk's sub-steps span at most C steps and
        # a step's window moves by at most one row, so the rows they read are one slice of the
        # history (from b0); each stage's read is a weighted sum of its sub-step's 5 window rows.
        coef, rows_at, base = jax.vmap(reads)(s, h)
        b0 = base[0]
        block = jax.lax.dynamic_slice_in_dim(history, b0 + slots, C + 8, axis=0)
        window = block[(base - b0)[:, None] + jnp.arange(5)[None, :]]  # (C, 5, N, n)
        fs = sum(coef[:, r, :, None, None] * window[:, r, None] for r in range(5))  # (C, 4, N, n)
        src_qv, src_f, x, beta, a1 = jax.vmap(rebuild)(q, p, s, h, fs)
        if shared:
            xs_ = ((src_qv, src_f), (coef, rows_at), jax.vmap(stage_map)(h), k, sends_k)
            (lq, lp, ring), (kap, r) = jax.lax.scan(recursion_shared, (lq, lp, ring), xs_, reverse=True)
            kap_p = jnp.moveaxis(kap.reshape(kap.shape[0], N, 4, n), 2, 1)
            # The gains' cotangents of the chunk as one contraction: at every stage a = K x_K + F x_F
            # + ... (alpha = kappa_p + beta), and the send K q - F M^-1 p + a (from L^T rho).
            lhs = jnp.concatenate([(kap_p + beta).reshape(-1, n), r.reshape(-1, n)])
            v = _mv(model.M_inv, p.reshape(-1, n))
            rhs = jnp.concatenate([x.reshape(-1, 2 * n), jnp.concatenate([q.reshape(-1, n), -v], axis=1)])
            g = lhs.T @ rhs
            return (lq, lp, ring, (gK + g[:, :n], gF + g[:, n:])), None
        src_q = jnp.stack(src_qv[:4], axis=1)
        src_v = jnp.stack(src_qv[4:], axis=1)
        x_K, x_F = x[..., :n], x[..., n:]
        (lq, lp, ring), (kap_p, rho_k) = jax.lax.scan(
            recursion, (lq, lp, ring), ((src_q, src_v, src_f), (coef, rows_at), h, k, sends_k), reverse=True
        )
        # The gains' cotangents of the whole chunk: a = K x_K + F x_F + ... at every stage (alpha =
        # kappa_p + beta), and what each sub-step sent.
        alpha = kap_p + beta
        gK = gK + _outer(alpha.reshape(-1, N, n), x_K.reshape(-1, N, n), K.ndim == 3)
        gF = gF + _outer(alpha.reshape(-1, N, n), x_F.reshape(-1, N, n), F.ndim == 3)
        g_s = jax.vmap(lambda r, q, p, a: jax.vjp(lambda KF: send(KF, q, p, a), KF)[1](r)[0])(rho_k, q, p, a1)
        gK, gF = gK + jnp.sum(g_s[0], axis=0), gF + jnp.sum(g_s[1], axis=0)
        return (lq, lp, ring, (gK, gF)), None

    # Chunks of sub-steps; the last one filled up with idle sub-steps (length 0, sending nothing, at
    # the last state: their stages are evaluated, with zero weight).
    xs = _clock.chunks((qs, ps, starts, lengths, ks, sends), (qs[-1], ps[-1], starts[-1], 0.0, T, False), C)
    carry = (zero, zero, jnp.zeros((slots,) + first.shape, first.dtype), (jnp.zeros_like(K), jnp.zeros_like(F)))
    (lq, lp, ring, g), _ = jax.lax.scan(chunk, carry, xs, reverse=True)
    # What the ring still holds is the rows "sent" before t = 0: the initial one.
    _, first_vjp = jax.vjp(lambda KF, q, p: send(KF, q, p, zero), KF, q0, p0)
    g_0, s_q, s_p = first_vjp(jnp.sum(ring, axis=0))
    g = jax.tree_util.tree_map(jnp.add, g, g_0)
    _, gains_vjp = eqx.filter_vjp(lambda gn: (gn.K, gn.F), gains)
    (g_gains,) = gains_vjp(g)
    return g_gains, lq + s_q, lp + s_p


def _t(mat):
    """The transpose of a shared (n, n) or per-agent (N, n, n) matrix."""
    return jnp.swapaxes(mat, -1, -2)


def _outer(alpha, x, per_agent):
    """The cotangent of M in ``mv(M, x)`` from those of the products, ``alpha`` (S, N, n) at the
    points ``x`` (S, N, n): summed over S, per agent (N, n, n), or also over the agents for a
    shared M."""
    outer = alpha[..., :, None] * x[..., None, :]  # elementwise and reduced: a dot this thin is slower
    return jnp.sum(outer, axis=0 if per_agent else (0, 1))
