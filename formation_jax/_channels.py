"""Link models of the fixed-step simulator: what the agents send, hold and receive.

Each communication setting of `formation_jax.comm` is a small module with its own state and
a few pure functions over it, the way an optax transformation is a pair of pure functions
over its state (docs/model.md, "Communication"):

* ``init(qm0, pm0)``: the state at t = 0 from the agents' measured (q, p) (before t = 0
  nothing was sent: the constant initial function (q(0), p(0), 0)), as three parts: the
  discrete state held between packets ``d`` (a dict), continuous link states integrated with
  the agents ``y`` (the estimator's filter), and a delay buffer ``hist`` (or None);
* ``transmit(qm, pm, a)``: what a sender writes into the delay buffer at a step of the grid;
* ``receive(t, y, d, win, qm, pm)``: what the followers receive at ``t``, as the received
  forcing ``f = K q* - F v* + M a*`` (`Wiring.received`; offsets excluded, linear in the
  received data), the time derivative of the link's continuous state, and what each edge now
  holds (with drops);
* ``on_packet(d, out, k)``: the discrete state after packet ``k``.

`Ideal` instead solves the acceleration loop exactly (``accelerations``).  Packet drops
(`Drops`) compose with every mode: the mode then transmits and holds per edge, and the
receivers average what their edges hold.  Measurement noise (`Sensor`) composes with all of
them.  `formation_jax._discrete.rollout` drives them with RK4 on a fixed grid.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _rates
from ._edges import EdgeList, MeshSlots
from ._rows import drift as _drift
from ._rows import gyro as _gyro
from ._rows import materialized as _materialized
from ._rows import mv as _mv
from .comm import Comm, Noise, Saturation
from .control import Gains
from .network import Network

__all__ = ["Wiring", "Drops", "Sensor", "Ideal", "Delayed", "Sampled", "Estimated", "make_link"]


class Wiring(eqx.Module):
    """What every link model reads: the network (masses inverted), the gains with their K and
    F = Jbar - Rbar formed once, the loop structures (`formation_jax._masked.Loop`) and whether
    measurements are noisy."""

    net: Network
    gains: Gains
    K: jax.Array
    F: jax.Array
    lead: jax.Array  # (N, 1) leaders
    loop: object | None
    noisy: bool = eqx.field(static=True)

    def to_v(self, x):
        """M^-1 x with per-agent masses (agents exchange velocities, docs/model.md); x otherwise."""
        return _mv(self.net.model.M_inv, x) if self.net.hetero_mass else x

    def from_v(self, x):
        """M x with per-agent masses; x otherwise."""
        return _mv(self.net.model.M, x) if self.net.hetero_mass else x

    @property
    def exact(self) -> bool:
        """The controller's model is the plant and measurements are exact: the measured velocities
        are the plant's, and without saturation the plant's grad U and (G + R) v cancel."""
        return self.net.exact_model and not self.noisy

    def v_true(self, p, vm):
        """The plant's velocities: the measured ones unless noise or another model separates them."""
        return vm if self.exact else _mv(self.net.plant.M_inv, p)

    def received(self, mq, sp_mean, ma):
        """Followers' received forcing ``K (q* + offsets) - F v* + M a*`` from neighbour means
        of sent positions, sent momenta (velocities with per-agent masses) and accelerations
        (``ma`` already in momentum-rate units), offsets excluded."""
        vstar = sp_mean if self.net.hetero_mass else _mv(self.net.model.M_inv, sp_mean)
        return _mv(self.K, mq) - _mv(self.F, vstar) + ma

    def received_from_nodes(self, sq, sp, sa, materialize=False):
        """`received` from the senders' (q, p or v, pdot or a) per node, no drops.  With shared gains
        and mass the mean commutes with K, F and M: one neighbour mean instead of three.

        ``materialize``: the mean's argument is computed into a buffer of its own first
        (`formation_jax._rows.materialized`).  At every evaluation (estimated links) that is 15-25 %
        faster per step at 128x128; once per step (the delay buffer) the copy costs more (7 %)
        than recomputing the argument in the mean's shifted reads."""
        net, K, F = self.net, self.K, self.F
        if not self.gains.per_agent and not net.hetero_mass:
            x = _mv(K, sq) - _mv(F, _mv(net.model.M_inv, sp)) + sa
            return net.neighbour_mean(_materialized(x) if materialize else x)
        return self.received(net.neighbour_mean(sq), net.neighbour_mean(sp), self.from_v(net.neighbour_mean(sa)))

    def received_from_sums(self, sq, sp, sa):
        """`received` from each agent's sums over its in-edges of what they hold (q, v, a)."""
        inv = self.net.inv_degree[:, None]
        return self.received(inv * sq, inv * sp, self.from_v(inv * sa))

    def sent_forcing(self, qm, pm, a):
        """What the delay buffer and the samples hold without drops: the received forcing of
        every follower from its neighbours' sent (q, p, pdot) (linear, so it commutes with the
        interpolation in time)."""
        return self.received_from_nodes(qm, self.to_v(pm), self.to_v(a))

    def sent0(self, qm0, pm0):
        """What each agent "sent" before t = 0, (N, 3n): (q(0), v(0), 0)."""
        return jnp.concatenate([qm0, self.to_v(pm0), jnp.zeros_like(qm0)], axis=1)


class Drops(eqx.Module):
    """Lossy links: each packet on each edge arrives with probability 1 - drop_prob (seeded, drawn
    per edge and packet); a receiver keeps what its edge held until a packet arrives again.

    State in ``d``, per edge in the layout ``edges`` (`formation_jax._edges`, S edges): ``held``
    (S, 3n), each edge's (q, v, a) as its receiver holds it, ``live`` (S,), whether the edge's
    latest packet arrived, and per agent ``held_sum`` (N, 3n), the sum of what its edges that are
    down hold: constant between packets, so an evaluation adds only the edges that are up
    (`sum_of`).  The packets are drawn per network edge, in the network's order."""

    drop_prob: jax.Array | float
    key: jax.Array
    edges: EdgeList | MeshSlots
    num_edges: int = eqx.field(static=True)
    n: int = eqx.field(static=True)

    def arrivals(self, k):
        """(S,) whether packet ``k`` arrives on each edge."""
        arrived = jax.random.bernoulli(jax.random.fold_in(self.key, k), 1.0 - self.drop_prob, (self.num_edges,))
        return self.edges.of_network(arrived)

    def init(self, sent0, live):
        return self.hold(self.edges.send(sent0), live)

    def hold(self, held, live):
        """The state after a packet: what the edges hold, which are up, and ``held_sum``."""
        return {"held": held, "live": live, "held_sum": self.edges.sum(jnp.where(live[:, None], 0.0, held))}

    def sum_of(self, d, x, block):
        """Per agent (N, n), the sum over its in-edges of what they hold of the senders' signal ``x``
        (N, n), block ``block`` of ``held`` (0: q, 1: v, 2: a): ``x`` of the sender where the edge is
        up, the held value where it is down.  The same sum as over `over_edges`' values (exactly on
        a 2-D mesh: each slot adds one of its two terms, the other is 0)."""
        n = self.n
        return self.edges.sum_sent(d["live"], x) + d["held_sum"][:, block * n : (block + 1) * n]

    def over_edges(self, d, sq, sp, sa=None):
        """What each edge's receiver holds: the sender's value where the packet arrived, else the
        held one; (rq, rp, ra), ``ra`` None without ``sa``."""
        n, send = self.n, self.edges.send
        live, held = d["live"][:, None], d["held"]  # held (S, 3n)
        rq = jnp.where(live, send(sq), held[:, :n])
        rp = jnp.where(live, send(sp), held[:, n : 2 * n])
        return rq, rp, (None if sa is None else jnp.where(live, send(sa), held[:, 2 * n :]))

    def on_packet(self, d, k):
        return {**d, **self.hold(d["held"], self.arrivals(k))}


class Sensor(eqx.Module):
    """What agents measure of themselves (and send): the true (q, p), or with `Noise` (q, p) plus
    seeded Gaussian errors redrawn at every packet, held in ``d["nu"]`` (N, 2n)."""

    noise: Noise | None
    key: jax.Array | None
    shape: tuple = eqx.field(static=True)  # (N, n)
    dtype: object = eqx.field(static=True)

    @property
    def noisy(self) -> bool:
        return self.noise is not None

    def draw(self, k):
        """(N, 2n) the errors of packet period ``k``: standard normal times (q_std, p_std) per axis.

        The normals are the Box-Muller transform of one 64-bit word ``b`` per agent and axis,
        (N, n) from ``fold_in(key, k)``: its high 40 bits give ``u0 = (b >> 24 + 1/2) 2^-40`` and
        its low 24 bits ``u1 = (b mod 2^24) 2^-24``; with ``r = sqrt(-2 ln u0)`` and
        ``theta = 2 pi u1`` the q error is ``r cos(theta)`` and the p error ``r sin(theta)``
        (independent standard normals, the radius cut at 7.5, beyond which the normal pair has
        probability 2^-41).  The angle, its cos and its sin are in single precision: they move a
        sample by at most about 3e-7 of its radius.  One word for both uniforms halves the threefry
        work of drawing two, and the single-precision angle halves the trigonometry: a noisy
        fixed-step run at N = 16384 took 2.92 ms per step with two float64 uniforms and the float64
        transform, 2.26 ms with this (a run without the draw 1.69 ms; benchmarks/RESULTS.md)."""
        N, n = self.shape
        b = jax.random.bits(jax.random.fold_in(self.key, k), (N, n), jnp.uint64)
        radius = (b >> 24).astype(self.dtype)  # exact: < 2^40
        angle = (b & ((1 << 24) - 1)).astype(jnp.float32)  # exact: < 2^24
        r = jnp.sqrt(-2.0 * jnp.log((radius + 0.5) * 2.0**-40))
        theta = jnp.float32(2.0 * jnp.pi * 2.0**-24) * angle
        z = jnp.concatenate([r * jnp.cos(theta).astype(self.dtype), r * jnp.sin(theta).astype(self.dtype)], axis=1)
        return z * jnp.concatenate([jnp.full((n,), self.noise.q_std), jnp.full((n,), self.noise.p_std)])[None, :]

    def init(self):
        return {"nu": self.draw(0)} if self.noisy else {}

    def measured(self, q, p, d):
        if not self.noisy:
            return q, p
        n = self.shape[1]
        return q + d["nu"][:, :n], p + d["nu"][:, n:]

    def on_packet(self, d, k):
        return {**d, "nu": self.draw(k)} if self.noisy else d


class _Link(eqx.Module):
    """What the link models share: no delay buffer, nothing received but the held packets, and
    with drops the edges' held values replaced by what they hold after each packet."""

    wiring: Wiring
    comm: Comm
    drops: Drops | None

    solves_loop = False  # `Ideal` solves the acceleration loop instead of receiving a forcing

    def window(self, hist, d, t):
        return None

    def transmit(self, qm, pm, a):
        return None

    def init(self, qm0, pm0):
        d = {} if self.drops is None else self.drops.init(self.wiring.sent0(qm0, pm0), self.drops.arrivals(0))
        return d, {}, None

    def on_packet(self, d, out, k):
        if self.drops is None:
            return d
        return self.drops.on_packet({**d, "held": out["recv"]}, k)


class Ideal(_Link):
    """The paper's links: a follower sees its neighbours' q, p and actual acceleration now, which
    closes the acceleration loop, solved exactly:

    * in the paper's setting (exact model, shared mass and gains, no noise) by its closed form
      (`Network.accelerations`), O(N) and parallel;
    * otherwise without drops or saturation by the network's loop solver;
    * with drops by a masked forward substitution over the edges that are up (the others
      hold their last acceleration);
    * with saturation by the nonlinear forward substitution
      ``pdot_i = drift_i + sat(v_i + mean_j pdot_j)``.
    """

    closed_form: bool = eqx.field(static=True, default=False)
    plain: bool = eqx.field(static=True, default=False)  # no drops, no saturation
    sat: Saturation | None = None

    solves_loop = True

    def accelerations(self, t, q, p, qm, pm, vm, qr, vr, ar, d):
        """(pdot, u, and with drops what each edge now holds (E, 3n), else None)."""
        w = self.wiring
        net, K, F, lead = w.net, w.K, w.F, w.lead
        model, plant = net.model, net.plant
        N, n = q.shape
        if self.closed_form:
            a, _ = net.accelerations(t, q, p, w.gains, controls=False)
            return a, a - _drift(plant, q, w.v_true(p, vm)), None
        drops = self.drops
        if drops is not None:
            inv = net.inv_degree[:, None]
            vm_sent = w.to_v(pm)
            mq, mp = inv * drops.sum_of(d, qm, 0), w.from_v(inv * drops.sum_of(d, vm_sent, 1))
        else:
            mq, mp = net.neighbour_mean(qm), w.from_v(net.neighbour_mean(w.to_v(pm)))
        lead_q = qr[None, :] + net.formation
        q_star = jnp.where(lead, lead_q, mq + net.mean_offsets)
        v_star = jnp.where(lead, vr[None, :], _mv(model.M_inv, mp))
        v_fb = model.grad_potential(qm) + _gyro(model, vm) - _mv(K, qm - q_star) + _mv(F, vm - v_star)
        pdot_r = _mv(model.M, jnp.broadcast_to(ar[None, :], (N, n)))
        drift = _drift(plant, q, w.v_true(p, vm))
        base = drift + v_fb + jnp.where(lead, pdot_r, 0.0)
        if self.plain:
            a = w.from_v(net.solver(w.to_v(base)))
            return a, a - drift, None
        # In accelerations alpha = M^-1 pdot: alpha_i = M_i^-1 base_i + mean over edges of
        # (alpha_src if the packet arrived, else the held alpha).
        edges = w.loop.edges
        if drops is not None:
            c = inv * d["held_sum"][:, 2 * n :]
            ew = self._up_weights(d, q.dtype)
        else:
            c = jnp.zeros_like(q)
            ew = edges.weight
        sat = self.sat
        if sat is None:
            alpha = w.loop.masked(w.to_v(base) + c, ew)
        else:
            v_all = v_fb + jnp.where(lead, pdot_r, 0.0)
            if net.hetero_mass:

                def post(m, dr, v, cc, M, Mi):
                    return _mv(Mi, dr + sat(v + _mv(M, cc + m)))

                args = (drift, v_all, c, net.model.M, net.model.M_inv)
            else:

                def post(m, dr, v_c):
                    return dr + sat(v_c + m)

                args = (drift, v_all + c)
            alpha = w.loop.nonlinear(drift, ew, post, args)
        a = w.from_v(alpha)
        recv = None
        if drops is not None:  # what each edge holds now (read at packets only)
            recv = jnp.concatenate(drops.over_edges(d, qm, vm_sent, alpha), axis=1)
        return a, a - drift, recv

    # Between two packets of a lossy run whose loop is linear (the controller's model is the plant,
    # exact measurements, no saturation), every agent's error against what it holds of its
    # neighbours evolves on its own (docs/computation.md, "Packet drops with ideal links"):
    #
    #     z_i = x_i - (1/Q_i) (sum over edges up of x_j + sum over edges down of their held x_j),
    #     zq_i' = V (zP_i + hP_i),   zP_i' = S (K_i (o_i - zq_i) + F_i V zP_i) + hA_i,
    #
    # with x = (q, P), P the sent momenta (velocities with per-agent masses), V their velocities
    # (M^-1 P with a shared mass), S = M_i^-1 with per-agent masses (the identity otherwise), o_i
    # the mean offsets and (hP_i, hA_i) = (1/Q_i) times the sum of what the edges that are down
    # hold of (P, P'): constant between packets.  A leader (no in-edges) has z = x and its
    # reference terms.  The map x -> z is affine and fixed between packets, and RK4 commutes with
    # such a map, so a sub-step stepped in z and mapped back is the sub-step stepped in x, to
    # round-off: one masked loop solve per sub-step instead of one per evaluation.

    def _up_weights(self, d, dtype):
        """(S,) the masked loop's edge weights: each edge's weight where its last packet arrived, else 0."""
        return d["live"].astype(dtype) * self.wiring.loop.edges.weight

    def _with_held(self, z, d):
        """``z`` (N, 2n) plus each agent's (1/Q_i) sum of what its edges that are down hold of (q, P):
        the right-hand side of the masked solve that maps errors back to states."""
        n = self.wiring.net.n
        return z + self.wiring.net.inv_degree[:, None] * d["held_sum"][:, : 2 * n]

    def errors_apply(self, cancel: bool) -> bool:
        """Whether `to_errors` / `error_rates` / `from_errors` step this run (see above)."""
        return self.drops is not None and self.sat is None and cancel

    def _sent_v(self, x):
        """V: velocities from sent momenta (M^-1 with shared mass; velocities are sent otherwise)."""
        net = self.wiring.net
        return x if net.hetero_mass else _mv(net.model.M_inv, x)

    def to_errors(self, y, d):
        """z (q, P) of the state ``y`` between packets, (N, 2n)."""
        w, n = self.wiring, self.wiring.net.n
        x = jnp.concatenate([y["q"], w.to_v(y["p"])], axis=1)
        held = d["held_sum"][:, : 2 * n]
        # Materialised: the step reads every column of it for every column it writes.
        return _materialized(x - w.net.inv_degree[:, None] * (w.loop.edges.sum_sent(d["live"], x) + held))

    def from_errors(self, z, d):
        """The state {q, p} of errors ``z``: one masked loop solve over the edges that are up."""
        w, n = self.wiring, self.wiring.net.n
        x = w.loop.masked(self._with_held(z, d), self._up_weights(d, z.dtype))
        return {"q": x[:, :n], "p": w.from_v(x[:, n:])}

    def packet_from_errors(self, t, z, d):
        """At a packet instant ``t``: the state {q, p} of errors ``z`` and what each edge then holds
        (S, 3n), from one masked loop solve of positions, sent momenta and their rates
        (``zP' = P' - (1/Q_i) sum over edges up of P'_j``, the held part being constant)."""
        w, n = self.wiring, self.wiring.net.n
        rate = self.error_rates(t, z, d)[:, n:]
        b = jnp.concatenate([self._with_held(z, d), rate], axis=1)
        x = w.loop.masked(b, self._up_weights(d, z.dtype))
        q, P, A = x[:, :n], x[:, n : 2 * n], x[:, 2 * n :]
        return {"q": q, "p": w.from_v(P)}, jnp.concatenate(self.drops.over_edges(d, q, P, A), axis=1)

    def error_step(self, t, h, z, d):
        """z after one RK4 sub-step from ``t`` of length ``h``.

        With shared gains and mass every agent's rates are one linear map, ``z' = A z + b_i(t)``
        (A of size 2n x 2n; b_i constant between packets except the leaders' reference terms), and
        the RK4 step is ``P z + (Q1 + Q2 + Q4) c_i + lead_i (Q1 g1 + Q2 g2 + Q4 g4)``: its
        polynomials in ``h A`` formed once, ``c_i`` the constant part of ``b_i`` (the rates at z = 0
        with the reference at rest), ``g`` the leaders' reference forcing at the stages' times.  The
        same step as RK4's four evaluations, to round-off.  Otherwise it is RK4 over `error_rates`."""
        w = self.wiring
        net, n = w.net, w.net.n
        if w.gains.per_agent or net.hetero_mass:
            return _rates.rk4(lambda s, z: (self.error_rates(s, z, d), None), t, h, z)[0]
        Mi, M, K, F = net.model.M_inv, net.model.M, w.K, w.F
        zero = jnp.zeros((n, n), z.dtype)
        A = jnp.block([[zero, Mi], [-K, F @ Mi]])
        m = 2 * n
        eye, o = jnp.eye(m, dtype=z.dtype), jnp.zeros((m, m), z.dtype)
        base = jnp.concatenate([eye, o, o, o], axis=1)  # coefficients of (z, b1, b2, b4)

        def unit(j):
            return jnp.concatenate([o] * j + [eye] + [o] * (3 - j), axis=1)

        k1 = A @ base + unit(1)
        k2 = A @ (base + (h / 2) * k1) + unit(2)
        k3 = A @ (base + (h / 2) * k2) + unit(2)
        k4 = A @ (base + h * k3) + unit(3)
        step = base + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        P, Q1, Q2, Q4 = (step[:, j * m : (j + 1) * m] for j in range(4))

        def g(s):  # the leaders' reference forcing (0; K q_r - F qdot_r + M qddot_r)
            qr, vr, ar = net.leader_state(s)
            return jnp.concatenate([jnp.zeros_like(qr), K @ qr - F @ vr + M @ ar])

        lead_part = Q1 @ g(t) + Q2 @ g(t + h / 2) + Q4 @ g(t + h)
        still = (jnp.zeros((n,), z.dtype),) * 3  # no reference motion: b_i's constant part
        c = self._rates(still, jnp.zeros_like(z), d)
        return _mv(P, z) + _mv(Q1 + Q2 + Q4, c) + jnp.where(w.lead, lead_part[None, :], 0.0)

    def error_rates(self, t, z, d):
        """dz/dt at ``t`` (every agent on its own)."""
        return self._rates(self.wiring.net.leader_state(t), z, d)

    def _rates(self, reference, z, d):
        """dz/dt with the leaders' reference (q_r, qdot_r, qddot_r) ``reference``."""
        w = self.wiring
        net, n = w.net, w.net.n
        qr, vr, ar = reference
        inv = net.inv_degree[:, None]
        hs = d["held_sum"]
        zq, zp = z[:, :n], z[:, n:]
        dq = self._sent_v(zp + inv * hs[:, n : 2 * n])
        fb = _rates.feedback(net, w.K, w.F, w.lead, qr, vr, ar, zq, self._sent_v(zp), 0.0)
        return jnp.concatenate([dq, w.to_v(fb) + inv * hs[:, 2 * n :]], axis=1)


def _lagrange(theta):
    """Weights of the 4-point Lagrange interpolant on nodes -1, 0, 1, 2 at ``theta``."""
    t = theta
    return jnp.stack(
        [
            -t * (t - 1) * (t - 2) / 6,
            (t + 1) * (t - 1) * (t - 2) / 2,
            -(t + 1) * t * (t - 2) / 2,
            (t + 1) * t * (t - 1) / 6,
        ]
    )


class Delayed(_Link):
    """Links delayed by H: a follower receives its neighbours' (q, p, pdot) as sent at t - H.

    The senders' signals are kept in a ring buffer of ``slots`` rows on the step grid (``dt``):
    without drops the received forcing itself (`Wiring.sent_forcing`, linear in the sent data, so
    it commutes with the interpolation in time), with drops each node's (q, v, a).  Reads are by
    4-point (cubic) Lagrange interpolation within one smooth piece of the signals (`read`)."""

    dt: float = eqx.field(static=True, default=0.0)
    slots: int = eqx.field(static=True, default=0)

    def piece(self, t):
        """The piece of the sent signals that reads from a (sub)step starting at ``t`` fall in:
        P with t - H in [P H, (P + 1) H).  P = -1 is what was "sent" before t = 0."""
        return (jnp.floor(t / self.comm.delay + 1e-9) - 1).astype(jnp.int32)

    def window(self, hist, d, t):
        """The 5 buffer rows the reads of a (sub)step from ``t`` use (delayed reads in
        [t - H, t + dt - H] of the piece ``piece(t)``, by cubics through 4 nodes, see `read`), with
        the index of the first and the piece.  The first node of a read moves by at most one row
        over a step, so 5 rows hold every read's 4 nodes.  Gathered once per step, so the RK4
        stages never hold the whole buffer (XLA then copied it twice per step to update it in
        place: 12.6 MB per step at 128x128).  A read in another piece (after the step's end
        crossed a multiple of H) needs a window of its own.

        With drops the rows are each node's (q, v, a), and the window adds, row by row, the part
        of the received forcing that the edges that are up carry (`Wiring.received_from_sums` of
        the edge layout's ``sum_sent``): linear in the rows, and the edges that are up change only
        at packets, where steps end, so the stages read that forcing like the forcing without
        drops instead of forming every edge's delayed values (5 rows per step instead of 4
        evaluations)."""
        base, P = self.window_start(t)
        idx = jnp.mod(base + jnp.arange(5), self.slots)
        rows = tuple(h[idx] for h in hist)
        if self.drops is not None:
            live, sums, w = d["live"], self.drops.edges.sum_sent, self.wiring
            net = w.net
            if not w.gains.per_agent and not net.hetero_mass:
                # Shared gains and mass commute with the sum: one sum of K q - F M^-1 p + a per row
                # instead of three (12.9 against 14.2 ms per step at 128x128, drops 0.1).
                inv = net.inv_degree[:, None]

                def up(q, p, a):
                    return inv * sums(live, _mv(w.K, q) - _mv(w.F, _mv(net.model.M_inv, p)) + a)

            else:

                def up(q, v, a):
                    return w.received_from_sums(sums(live, q), sums(live, v), sums(live, a))

            rows = rows + (jax.vmap(up)(*rows),)
        return base, P, rows

    def window_start(self, t):
        """(the first buffer row of `window`'s 5, the piece P) for a (sub)step from ``t``."""
        P = self.piece(t)
        return self._first_node(t - self.comm.delay, P), P

    def weights(self, base, P, s):
        """Where a read at ``s`` (in piece P) starts in the window from row ``base`` (0 or 1), and its
        4 Lagrange weights (`read`)."""
        node0 = self._first_node(s, P)
        return node0 - base, _lagrange(s / self.dt - node0 - 1)

    def _first_node(self, s, P):
        """The first of the 4 buffer nodes a read at ``s`` in piece ``P`` interpolates: the nodes
        nearest ``s`` within the piece [P H, (P + 1) H) (one-sided next to its ends)."""
        dt, H = self.dt, self.comm.delay
        J = jnp.floor(s / dt + 1e-9).astype(jnp.int32)
        lo = jnp.where(P >= 0, jnp.ceil(P * H / dt - 1e-9), -(2**30)).astype(jnp.int32)
        hi = (jnp.ceil((P + 1) * H / dt - 1e-9) - 1).astype(jnp.int32)  # the piece's last node
        return jnp.clip(J - 1, lo, hi - 3)

    def read(self, win, s):
        """The sent signals at ``s`` (in the window's piece P) by the cubic through 4 consecutive
        buffer nodes.

        The sent acceleration jumps at t = 0 (nothing was sent before) and, passed on from link to
        link, at every multiple of the delay H, so the signals are smooth only between multiples of H.
        The 4 nodes are the ones nearest the read that lie in its piece [P H, (P + 1) H) (the node on
        a multiple holds the value after the jump), one-sided next to its ends; with the steps split
        at the multiples (`formation_jax._discrete.rollout`) the run converges at RK4's fourth order.
        H >= 5 dt keeps the nodes on rows written before the step."""
        base, P, rows = win
        start, w = self.weights(base, P, s)  # start: 0 or 1 within the window's step (`window`)
        out = []
        for h in rows:  # a weighted sum of 4 slices, elementwise (a gather and a dot cost 2x)
            blk = jax.lax.dynamic_slice_in_dim(h, start, 4, axis=0)
            out.append(w[0] * blk[0] + w[1] * blk[1] + w[2] * blk[2] + w[3] * blk[3])
        return tuple(out)

    def init(self, qm0, pm0):
        d, _, _ = super().init(qm0, pm0)
        w = self.wiring
        zero = jnp.zeros_like(qm0)
        if self.drops is not None:
            sent = (qm0, w.to_v(pm0), zero)
        else:
            sent = (w.sent_forcing(qm0, pm0, zero),)
        return d, {}, tuple(jnp.broadcast_to(x[None], (self.slots,) + x.shape) for x in sent)

    def transmit(self, qm, pm, a):
        w = self.wiring
        if self.drops is not None:
            return (qm, w.to_v(pm), w.to_v(a))
        return (w.sent_forcing(qm, pm, a),)

    def receive(self, t, y, d, win, qm, pm):
        if self.drops is None:
            (f,) = self.read(win, t - self.comm.delay)
            return f, None, None
        # The forcing of the edges that are up (read from the window), plus the held edges' (constant
        # between packets); what each edge holds now is only read at packets.
        base, P, rows = win
        sent = self.read((base, P, rows[:3]), t - self.comm.delay)
        (f_up,) = self.read((base, P, rows[3:]), t - self.comm.delay)
        f = f_up + self.wiring.received_from_sums(*jnp.split(d["held_sum"], 3, axis=1))
        return f, None, jnp.concatenate(self.drops.over_edges(d, *sent), axis=1)


class Sampled(_Link):
    """Sampled links: every ``sample_period`` all agents send their (q, p, pdot(t_k^-)) and
    receivers hold it (zero-order hold) until the next sample.  State: the received forcing
    ``d["f"]`` (N, n), and with drops each edge's held sample ``d["held"]`` (S, 3n); both change
    at packets only."""

    def init(self, qm0, pm0):
        w = self.wiring
        if self.drops is not None:  # the first sample is taken at t = 0 on every edge
            return self._holding(self.drops.edges.send(w.sent0(qm0, pm0))), {}, None
        return {"f": w.sent_forcing(qm0, pm0, jnp.zeros_like(qm0))}, {}, None

    def _holding(self, held):
        """With drops, the state of edges holding ``held``: it and the forcing it gives."""
        sums = jnp.split(self.drops.edges.sum(held), 3, axis=1)
        return {"held": held, "f": self.wiring.received_from_sums(*sums)}

    def receive(self, t, y, d, win, qm, pm):
        return d["f"], None, None

    def on_packet(self, d, out, k):
        w = self.wiring
        if self.drops is None:
            return {**d, "f": w.sent_forcing(out["qm"], out["pm"], out["a"])}
        sample = jnp.concatenate([out["qm"], w.to_v(out["pm"]), w.to_v(out["a"])], axis=1)
        held = jnp.where(self.drops.arrivals(k)[:, None], self.drops.edges.send(sample), d["held"])
        return {**d, **self._holding(held)}


class Estimated(_Link):
    """Estimated accelerations: q and p arrive as with ideal links, the acceleration is the
    received velocity through the filter ``s / (tau s + 1)``, state ``y["w"]`` (per node, or per
    edge with drops; started at the initial velocities: the estimate starts at 0)."""

    def init(self, qm0, pm0):
        d, _, _ = super().init(qm0, pm0)
        vm0 = self.wiring.to_v(pm0)
        return d, {"w": vm0 if self.drops is None else self.drops.edges.send(vm0)}, None

    def receive(self, t, y, d, win, qm, pm):
        w = self.wiring
        tau = self.comm.filter_tau
        if self.drops is None:
            sp = w.to_v(pm)
            est = (sp - y["w"]) / tau
            return w.received_from_nodes(qm, sp, est, materialize=True), est, None
        drops, v = self.drops, w.to_v(pm)
        rq, rp, _ = drops.over_edges(d, qm, v)
        est = (rp - y["w"]) / tau  # per edge: each edge's filter
        f = w.received_from_sums(drops.sum_of(d, qm, 0), drops.sum_of(d, v, 1), drops.edges.sum(est))
        return f, est, jnp.concatenate([rq, rp, est], axis=1)


def make_link(wiring: Wiring, comm: Comm, plan, saturation: Saturation | None):
    """The link model of ``comm`` (with `Drops` when lossy) for a run of ``plan``; raises when the
    loop structures ``wiring.loop`` cannot serve it."""
    net, loop = wiring.net, wiring.loop
    drops = None
    if comm.lossy:
        if loop is None or loop.edges is None:
            raise ValueError("`loop` with the per-edge layout is needed for packet drops (`make_loop(net, comm)`)")
        drops = Drops(comm.drop_prob, jax.random.PRNGKey(comm.seed), loop.edges, int(net.dst.shape[0]), net.n)
    if comm.mode == "delayed":
        return Delayed(wiring, comm, drops, dt=plan.dt, slots=plan.slots)
    if comm.mode == "sampled":
        return Sampled(wiring, comm, drops)
    if comm.mode == "estimated":
        return Estimated(wiring, comm, drops)
    plain = drops is None and saturation is None
    if not plain and loop is None:
        raise ValueError("`loop` is needed for ideal communication with drops or saturation")
    if saturation is not None and not loop.forward_substitution:
        raise ValueError(
            "saturation with ideal communication needs an acyclic graph: on a directed cycle of followers "
            "the saturated acceleration loop has no forward substitution; use another `comm` mode"
        )
    if drops is not None and not loop.forward_substitution and loop.chain_into is None:
        raise ValueError("packet drops with ideal communication need an acyclic graph (the masked loop)")
    closed_form = plain and wiring.exact and net._closed_form(wiring.gains)
    return Ideal(wiring, comm, drops, closed_form=closed_form, plain=plain, sat=saturation)
