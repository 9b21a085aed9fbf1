"""The network: graph + agents + gains + offsets + reference -> one vector field.

State is stacked arrays ``y = (q, p)``, each (N, n).  Per-agent maths is
vmapped (`formation_jax.agents`, `formation_jax.control`);
neighbour means are gathers plus ``jax.ops.segment_sum`` over the edge index
arrays; the acceleration loop is solved exactly by `formation_jax._loop`.
The gains are an argument of the vector field, so ``jax.grad`` reaches K,
Jbar, Rbar (and the initial state through the solve).

Followers' references ([Frefrence]): q*_i = mean_j (q_j + Delta_ij),
p*_i = mean_j p_j, pdot*_i = mean_j pdot_j (neighbours' actual accelerations
at the same instant; with per-agent masses, velocities and accelerations are
matched instead, see `Network.received_momentum`); leaders track q_r + f_i, p_r = M0 qdot_r,
pdot_r = M0 qddot_r.  Each agent's momentum rate is

    pdot_i = drift_i(q_i, p_i) + u_i,    u_i = feedback_i + pdot*_i,

so ``pdot = b + W pdot`` with ``b = drift + feedback (+ pdot_r on leaders)``.

When the controller's model is the plant and the mass matrix and gains are
shared (the paper's setting), ``(I - W)^-1 b`` has a closed form (see
`Network._accelerations_reduced`): the exact loop solution costs O(N)
elementwise work per evaluation, with two constants solved once by the loop
solver.  ``network(..., reduce=False)`` runs the explicit forward substitution
at every evaluation instead; both are tested equal.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _loop
from ._checks import concrete, device_array
from .agents import Agents, _matvec
from .control import Gains, feedback
from .graphs import Graph
from .references import reference_state

__all__ = ["Network", "network"]


def mesh_shifts(x, shape):
    """Per non-singleton axis k of the mesh ``shape``, the agents' values ``x`` (N, ...) as their
    successors along k see them: the grid shifted by one along k, zero on the lower face (where
    no in-neighbour i - e_k exists), as (N, ...).  Zero-padded shifts are dense and fuse with
    their producer and consumer, where a gather over the edges does not."""
    grid = x.reshape(tuple(shape) + x.shape[1:])
    for k, r in enumerate(shape):
        if r == 1:
            continue
        pad = [(0, 0)] * grid.ndim
        pad[k] = (1, 0)
        yield jax.lax.slice_in_dim(jnp.pad(grid, pad), 0, r, axis=k).reshape(x.shape)


class Network(eqx.Module):
    """A controlled formation.  Build it with `network`.

    Array fields (traced, so one compiled function serves every network of
    the same shape): leader mask, edge index arrays, 1/Q_i, edge offsets,
    formation offsets f_i (``q_i^ref = q_r(t) + f_i``), the loop solver.
    ``plant`` is the true agents, ``model`` the controller's model of them
    (the plant unless given).
    """

    leaders: jax.Array  # (N,) bool
    dst: jax.Array  # (E,) int
    src: jax.Array  # (E,) int
    inv_degree: jax.Array  # (N,) 1 / Q_i, 0 for leaders
    mean_offsets: jax.Array  # (N, n) mean_j Delta_ij over in-neighbours, 0 for leaders
    formation: jax.Array  # (N, n)
    solver: eqx.Module
    plant: Agents
    model: Agents
    ref: Callable
    num_agents: int = eqx.field(static=True)
    shape: tuple[int, ...] | None = eqx.field(static=True)
    exact_model: bool = eqx.field(static=True, default=False)
    loop_target: jax.Array | None = None  # (N, n) (I - W)^-1 (mean offsets + leader offsets), see `reduced`
    reach: jax.Array | None = None  # (N,) (I - W)^-1 1_leaders (1 where a leader is reachable)
    reduce: bool = eqx.field(static=True, default=True)  # `network(..., reduce=)`: closed forms allowed
    # The controller's model has the plant's M, G and R (it may differ in the potential): see `decoupled`.
    same_inertia: bool = eqx.field(static=True, default=False)

    @property
    def n(self) -> int:
        return int(self.formation.shape[1])

    def with_mass_inverse(self) -> Network:
        """The same network with the agents' M^-1 computed once (`Agents.with_mass_inverse`)."""
        plant = self.plant.with_mass_inverse()
        model = plant if self.exact_model else self.model.with_mass_inverse()
        return eqx.tree_at(lambda net: (net.plant, net.model), self, (plant, model))

    def leader_state(self, t):
        """q_r(t), qdot_r(t), qddot_r(t), each (n,)."""
        return reference_state(self.ref, t)

    def reference(self, t):
        """q_i^ref(t) = q_r(t) + f_i and p_i^ref = M0 qdot_r(t), each (N, n)."""
        qr, vr, _ = self.leader_state(t)
        return self._reference(qr, vr)

    def _reference(self, qr, vr):
        """`reference` from the leader's q_r and qdot_r."""
        N = self.num_agents
        q_ref = qr[None, :] + self.formation
        if self.plant.M.ndim == 2:  # one M0 p_r for all agents, broadcast (not N products)
            p_ref = jnp.broadcast_to((self.plant.M @ vr)[None, :], (N, self.n))
        else:
            p_ref = _matvec(self.plant.M, jnp.broadcast_to(vr[None, :], (N, self.n)))
        return q_ref, p_ref

    def feedforward(self, t, leader=None):
        """u_i^ff(t) = pdot_i^ref - drift_i(q_i^ref, p_i^ref), (N, n): the gain-independent
        control that keeps every agent exactly on its reference (docs/model.md's tuning loss;
        for the spacecraft pdot_r + grad U_i(q_i^ref) + G p_r).  ``leader``: `leader_state` at
        ``t`` where the caller has it already."""
        plant = self.plant
        qr, vr, ar = self.leader_state(t) if leader is None else leader
        q_ref, p_ref = self._reference(qr, vr)
        if plant.M.ndim == 2 and plant.G.ndim == 2 and plant.R.ndim == 2:
            # Shared matrices: M0 pdot_r + (G + R) M0^-1 p_r = M0 pdot_r + (G + R) qdot_r is one
            # n-vector for every agent, so only grad U is per agent (the per-agent form costs four
            # (N, n) x (n, n) products per evaluation of the tuning loss).
            return (plant.M @ ar + (plant.G + plant.R) @ vr)[None, :] + plant.grad_potential(q_ref)
        pdot_ref = _matvec(plant.M, jnp.broadcast_to(ar[None, :], q_ref.shape))
        return pdot_ref - plant.drift(q_ref, p_ref)

    def neighbour_mean(self, x):
        """mean_j x_j over in-neighbours, (N, n); 0 for leaders.

        On a mesh the in-neighbours of agent i are i - e_k, so the sum is D
        zero-padded shifts of the grid (dense, fused); on other graphs a gather
        and a segment sum over the edges.
        """
        if self.shape is not None:
            s = jnp.zeros_like(x)
            for shifted in mesh_shifts(x, self.shape):
                s = s + shifted
        else:
            s = jax.ops.segment_sum(x[self.src], self.dst, num_segments=self.num_agents)
        return self.inv_degree[:, None] * s

    @property
    def hetero_mass(self) -> bool:
        """Per-agent mass matrices: followers then match velocities (see `received_momentum`)."""
        return self.model.M.ndim == 3

    def received_momentum(self, x):
        """p*_i from the neighbours' momenta (or pdot*_i from their momentum rates), (N, n).

        docs/model.md: the mean of the neighbours' values.  With per-agent masses M_i (beyond
        the paper, whose M0 is shared) following a neighbour's *momentum* would make the
        formation drift, so agents exchange velocities: M_i mean_j M_j^-1 x_j, which is the
        plain mean when the masses are equal.
        """
        if self.hetero_mass:
            return _matvec(self.model.M, self.neighbour_mean(self.model.velocity(x)))
        return self.neighbour_mean(x)

    def accelerations(self, t, q, p, gains: Gains, controls: bool = True):
        """Solve the closed loop at one instant: returns (pdot, u), each (N, n).

        ``pdot`` solves ``(I - W) pdot = b`` exactly (see module doc), ``u`` is
        the tIDA-PBC control [controller-2] with pdot*_i the neighbours' mean
        actual acceleration (``u = pdot - drift``; None unless ``controls``).

        When the controller's model is the plant itself (``exact_model``, the
        default), ``drift + feedback`` is formed with the cancellation done
        symbolically: ``b = -K (q - q*) + (Jb - Rb) M0^-1 (p - p*)`` (+ pdot_r on
        leaders), the same closed loop without evaluating grad U and (G + R) p
        twice only to subtract them.  With a separate model both are evaluated.
        """
        if self._closed_form(gains):
            return self._accelerations_reduced(t, q, p, gains, controls)
        qr, vr, ar = self.leader_state(t)
        N, n = self.num_agents, self.n
        lead = self.leaders[:, None]
        model = self.model
        p_r = _matvec(model.M, jnp.broadcast_to(vr[None, :], (N, n)))
        pdot_r = _matvec(model.M, jnp.broadcast_to(ar[None, :], (N, n)))
        q_star = jnp.where(lead, qr[None, :] + self.formation, self.neighbour_mean(q) + self.mean_offsets)
        p_star = jnp.where(lead, p_r, self.received_momentum(p))
        if self.exact_model:
            F = gains.F
            b = -_matvec(gains.K, q - q_star) + _matvec(F, model.velocity(p - p_star))
            drift = self.plant.drift(q, p) if controls else None
        else:
            drift = self.plant.drift(q, p)
            b = drift + feedback(model, gains, q, p, q_star, p_star)
        b = b + jnp.where(lead, pdot_r, 0.0)
        if self.hetero_mass:  # solve for accelerations qdd = M^-1 pdot: alpha = M^-1 b + W alpha
            pdot = _matvec(model.M, self.solver(model.velocity(b)))
        else:
            pdot = self.solver(b)
        return pdot, (pdot - drift if controls else None)

    @property
    def reduced(self) -> bool:
        """True when the loop is solved in closed form (see `_accelerations_reduced`)."""
        return self.loop_target is not None

    def _closed_form(self, gains: Gains) -> bool:
        """The closed form applies: built reduced, and shared gains (per-agent K_i do not commute with W)."""
        return self.reduced and not gains.per_agent

    def decoupled(self, gains: Gains) -> bool:
        """`formation_jax.solve` integrates the agents' errors (`error_state`) rather than the state:
        an exact model with per-agent gains or masses (every error on its own), or a model that
        differs from the plant in its potential only (the errors then feel the potentials'
        difference at positions that come back by one loop solve per evaluation)."""
        return self.reduce and self.same_inertia and not self._closed_form(gains)

    def error_residual(self, t, e):
        """``M^-1 (grad U_model - grad U_plant)(q)`` at the positions of errors ``e``, (N, n): what a
        model that differs from the plant in its potential only adds to d/dt e_v (zero for an exact
        model).  One loop solve for q."""
        cq, _ = self._error_targets(t)
        q = self.solver(e[:, : self.n] + cq)
        return self.model.velocity(self.model.grad_potential(q) - self.plant.grad_potential(q))

    def _error_targets(self, t):
        """``c_q(t) = mean offsets + 1_leaders (q_r(t) + f)`` and ``1_leaders qdot_r(t)``, each (N, n)."""
        qr, vr, _ = self.leader_state(t)
        lead = self.leaders[:, None]
        cq = self.mean_offsets + jnp.where(lead, qr[None, :] + self.formation, 0.0)
        cv = jnp.where(lead, vr[None, :], 0.0)
        return cq, cv

    def error_state(self, t, q, p):
        """Every agent's error against what it follows, (N, 2n): ``[q - q*, v - v*]``.

        ``e_q = (I - W) q - c_q(t)`` and ``e_v = (I - W) v - 1_leaders qdot_r(t)`` with
        ``v = M^-1 p``, ``c_q`` the mean offsets plus, on leaders, ``q_r(t) + f``.  With the
        controller's model equal to the plant the loop gives ``M_i (a_i - a*_i) = -K_i e_q,i +
        F_i e_v,i`` (the plant's grad U and (G + R) v cancel, and with per-agent masses agents
        exchange velocities and accelerations), and ``d/dt e_q = e_v``, so

            d/dt [e_q, e_v]_i = A_i [e_q, e_v]_i,   A_i = [[0, I], [-M_i^-1 K_i, M_i^-1 F_i]],

        one linear map per agent, whatever the gains and masses (`error_matrix`); the state
        comes back by two loop solves (`from_error`).  A controller model with the plant's M, G
        and R but another potential adds ``M_i^-1 (grad U_model - grad U_plant)(q_i)`` to d/dt e_v
        (`error_residual`)."""
        v = self.model.velocity(p)
        cq, cv = self._error_targets(t)
        return jnp.concatenate([q - self.neighbour_mean(q) - cq, v - self.neighbour_mean(v) - cv], axis=1)

    def from_error(self, t, e):
        """(q, p) from `error_state`'s ``e`` at ``t``: ``q = (I - W)^-1 (e_q + c_q)``,
        ``v = (I - W)^-1 (e_v + 1_leaders qdot_r)``, ``p = M v``; both solves in one call."""
        n = self.n
        cq, cv = self._error_targets(t)
        x = self.solver(jnp.concatenate([e[:, :n] + cq, e[:, n:] + cv], axis=1))
        return x[:, :n], _matvec(self.model.M, x[:, n:])

    def error_matrix(self, gains: Gains):
        """`error_state`'s ``A_i``: (N, 2n, 2n), or one (2n, 2n) when the gains and mass are shared."""
        n = self.n
        Minv = self.model.M_inv
        K, F = gains.K, gains.F
        # (n, n), or (N, n, n) when any of them is per agent
        bottom = jnp.concatenate(jnp.broadcast_arrays(-(Minv @ K), Minv @ F), axis=-1)
        top = jnp.broadcast_to(jnp.concatenate([jnp.zeros((n, n)), jnp.eye(n)], axis=1), bottom.shape)
        return jnp.concatenate([top, bottom], axis=-2)

    def _accelerations_reduced(self, t, q, p, gains: Gains, controls: bool):
        """The exact loop solution in closed form, for an exact model, one shared mass and gains.

        With ``e_q = (I - W) q - c_q(t)``, ``c_q = mean offsets + 1_leaders (q_r(t) + f)``, and
        ``e_p = (I - W) p - 1_leaders p_r(t)`` (that is q - q* and p - p* for every agent), the
        loop's right-hand side is ``b = -K e_q + F M0^-1 e_p + 1_leaders pdot_r`` (F = Jb - Rb).
        K, F and M0^-1 act on each agent's n coordinates and W on the agent index, so they
        commute, and ``(I - W)^-1 (I - W) = I`` leaves

            pdot = (I - W)^-1 b = -K (q - Z - r q_r) + F M0^-1 (p - r p_r) + r pdot_r,

        with the constants ``Z = (I - W)^-1 (mean offsets + 1_leaders f)`` (``loop_target``;
        the formation f itself when the offsets are consistent, as on a mesh) and
        ``r = (I - W)^-1 1_leaders`` (``reach``), both solved once by the exact loop solver
        when the network is built.  This is the same exact solution of the loop at every
        evaluation, with the algebra done once instead of a forward substitution per call:
        O(N) and parallel on any graph.  Tested equal (to round-off) to the explicit solve;
        ``network(..., reduce=False)`` keeps the explicit solve.
        """
        pdot, _ = self._reduced_rates(t, q, p, gains)
        return pdot, (pdot - self.plant.drift(q, p) if controls else None)

    def _reduced_matrix(self, gains: Gains):
        """``[[-K^T, 0], [(F M0^-1)^T, M0^-T]]``, (2n, 2n): ``[e_q, e_p] @ B = [pdot, qdot]`` (see below)."""
        n = self.n
        Minv = self.model.M_inv
        F = gains.F
        return jnp.block([[-gains.K.T, jnp.zeros((n, n), Minv.dtype)], [(F @ Minv).T, Minv.T]])

    def _reduced_rates(self, t, q, p, gains: Gains):
        """(pdot, qdot) of `_accelerations_reduced` from one (N, 2n) x (2n, 2n) product.

        ``[pdot - r pdot_r, qdot - r qdot_r] = [e_q, e_p] @ [[-K^T, 0], [(F M0^-1)^T, M0^-T]]``.
        One matrix product per evaluation: on CPU XLA materialises a dot's output, while an
        elementwise form of these small products gets fused into, and recomputed by, every
        Runge-Kutta stage that reads it (measured at 128 x 128: 9.8 ms per Tsit5 step with
        elementwise 3 x 3 products, 3.8 ms with three dots, 3.4 ms with this one).
        """
        qr, vr, ar = self.leader_state(t)
        model = self.model
        r = self.reach[:, None]
        n = self.n
        eq = q - (self.loop_target + r * qr[None, :])
        ep = p - r * (model.M @ vr)[None, :]
        out = jnp.concatenate([eq, ep], axis=1) @ self._reduced_matrix(gains)
        pdot = out[:, :n] + r * (model.M @ ar)[None, :]
        qdot = out[:, n:] + r * vr[None, :]
        return pdot, qdot

    def _row_linear(self, e, gains: Gains):
        """The linear part of the closed form's row map: (qdot, pdot) of rows e = (q - Z, p) with r = 0."""
        n = self.n
        out = jnp.concatenate(e, axis=1) @ self._reduced_matrix(gains)
        return out[:, n:], out[:, :n]

    def _row_forcing(self, t, gains: Gains):
        """The closed form's rates of a row with q - Z = 0, p = 0 and r = 1: (qdot, pdot), each (n,).

        With `_row_linear`, every agent's rates are ``linear(q_i - Z_i, p_i) + r_i forcing(t)``
        (equal to `_reduced_rates`, tested), the structure `formation_jax.AffineTsit5` steps.
        """
        qr, vr, ar = self.leader_state(t)
        M = self.model.M
        n = self.n
        out = -(jnp.concatenate([qr, M @ vr]) @ self._reduced_matrix(gains))
        return out[n:] + vr, out[:n] + M @ ar

    def vector_field(self, t, y, gains: Gains):
        """d/dt (q, p) = (M0^-1 p, pdot) of the whole network; y = (q, p) each (N, n)."""
        q, p = y
        if self._closed_form(gains):
            pdot, qdot = self._reduced_rates(t, q, p, gains)
            return qdot, pdot
        pdot, _ = self.accelerations(t, q, p, gains, controls=False)
        return self.plant.velocity(p), pdot

    def control(self, t, q, p, gains: Gains):
        """u_i(t) for every agent, (N, n)."""
        return self.accelerations(t, q, p, gains)[1]


def network(
    graph: Graph,
    agents: Agents,
    reference: Callable,
    model: Agents | None = None,
    loop: str = "auto",
    reduce: bool = True,
) -> Network:
    """Assemble a controlled formation.

    Args:
        graph: the communication graph (`formation_jax.graphs`).
        agents: the plant, shared over the network or per agent.
        reference: leader position ``t -> q_r(t)`` (n,), e.g. `formation_jax.gco`.
        model: the controller's model of the agents (default: the plant).
        loop: acceleration-loop solver, see `formation_jax._loop.make_solver`.
        reduce: when the controller's model is the plant and the mass matrix is shared, solve
            the loop in closed form (`Network._accelerations_reduced`, exact, O(N) per
            evaluation); with per-agent gains or masses `formation_jax.solve` integrates every
            agent's error on its own instead (`Network.error_state`, two loop solves per saved
            point); ``False`` runs the explicit forward substitution at every evaluation.
    """
    if not isinstance(graph, Graph):
        raise ValueError(f"`graph` must be a formation_jax Graph, got {type(graph).__name__}")
    if not isinstance(agents, Agents):
        raise ValueError(f"`agents` must be formation_jax Agents, got {type(agents).__name__}")
    model = agents if model is None else model  # `model is agents` enables the fused cancellation
    if not isinstance(model, Agents):
        raise ValueError(f"`model` must be formation_jax Agents, got {type(model).__name__}")
    if not callable(reference):
        raise ValueError(f"`reference` must be a callable t -> q_r(t), got {reference!r}")
    N, n = graph.num_agents, graph.n
    for name, ag in (("agents", agents), ("model", model)):
        if ag.n != n:
            raise ValueError(f"`{name}` have n={ag.n} degrees of freedom but the graph's offsets have length {n}")
        ag.check_size(N)
    q0 = np.asarray(jax.eval_shape(reference, jnp.zeros(())).shape)
    if tuple(q0) != (n,):
        raise ValueError(f"`reference` must return shape ({n},), got {tuple(q0)}")
    if not isinstance(reduce, (bool, np.bool_)):
        raise ValueError(f"`reduce` must be True or False, got {reduce!r}")
    inv = np.where(graph.in_degree > 0, 1.0 / np.maximum(graph.in_degree, 1), 0.0)
    mean_offsets = inv[:, None] * _segment_sum_np(graph.edge_offsets, graph.dst, N)
    solver = _loop.make_solver(graph, loop)
    target = reach = None
    if reduce and model is agents and agents.M.ndim == 2:
        lead = graph.leaders.astype(float)
        rhs = np.concatenate([mean_offsets + lead[:, None] * graph.formation, lead[:, None]], axis=1)
        sol = _loop.solve_numpy(graph, rhs)
        target, reach = device_array(sol[:, :n]), device_array(sol[:, n])
    return Network(
        leaders=device_array(graph.leaders),
        dst=device_array(graph.dst),
        src=device_array(graph.src),
        inv_degree=device_array(inv),
        mean_offsets=device_array(mean_offsets),
        formation=device_array(graph.formation),
        solver=solver,
        plant=agents,
        model=model,
        ref=reference,
        num_agents=N,
        shape=graph.shape,
        exact_model=model is agents,
        loop_target=target,
        reach=reach,
        reduce=bool(reduce),
        same_inertia=model is agents or _same_inertia(model, agents),
    )


def _same_inertia(a: Agents, b: Agents) -> bool:
    """Concrete M, G and R equal (a model that may differ from the plant in its potential only);
    False when any is traced."""
    for name in ("M", "G", "R"):
        x, y = concrete(getattr(a, name)), concrete(getattr(b, name))
        if x is None or y is None or x.shape != y.shape or not np.array_equal(x, y):
            return False
    return True


def _segment_sum_np(vals, idx, N):
    out = np.zeros((N,) + vals.shape[1:])
    np.add.at(out, idx, vals)
    return out
