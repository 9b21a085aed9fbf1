"""docs/model.md's tuning loss over a Monte Carlo batch, differentiable through diffrax.

    loss = mean_b (1 / (N T)) int_0^T sum_i |q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2 dt,

with ``u_i^ff = pdot_i^ref - drift_i(q_i^ref, p_i^ref)`` (for the spacecraft
``pdot_r + grad U_i(q_i^ref) + G p_r``): the gain-independent control that
keeps agent i on its exact reference.  The integral is carried as an extra
state of the ODE, so it is exact to the solver tolerance (no quadrature grid
the tuner could exploit), and only the final time is saved.

Reverse mode has two implementations of the same gradient (the exact gradient
of the discrete solve on its accepted steps; diffrax does not differentiate the
step-size choice either):

* ``adjoint="checkpoint"``: ``diffrax.RecursiveCheckpointAdjoint`` with an
  explicit number of checkpoints (bounded memory).  Any network and gains.
* ``adjoint="closed-form"`` (the default where it applies: the loop in closed
  form and shared gains, the paper's setting): see `_closed_form_cost`.
  The forward solve also records its accepted step times; the reverse pass
  then never re-runs the solve.  In the closed form every agent's state after
  k steps is ``[q_i(0) - Z_i, p_i(0), r_i] @ A_k`` for one (2n + 1)-square
  matrix A_k, and every Runge-Kutta stage value and rate likewise, so the
  reverse pass rebuilds what the running cost needs at every stage of a block
  of steps (positions, and the control less its grad U(q) term) from the
  initial state by one product, differentiates the running cost on all of
  them at once, and carries only the (2n + 1)-square cotangent of A_k from
  block to block.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from diffrax._solver.tsit5 import _tsit5_tableau

import formation_jax as fj
from formation_jax._simulate import _term
from formation_jax._solvers import affine_basis_stages, pid_controller

__all__ = ["Objective", "RobustObjective", "running_cost"]


def running_cost(net: fj.Network, t, q, p, gains: fj.Gains, rho: float):
    """(1/N) sum_i |q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2 at one instant; also returns pdot."""
    pdot, u = net.accelerations(t, q, p, gains)
    return _cost(net, t, q, u, rho), pdot


def _cost(net: fj.Network, t, q, u, rho):
    """The running cost of positions q and controls u at time t (`running_cost`)."""
    q_ref, _ = net.reference(t)
    u_ff = net.feedforward(t)
    return (jnp.sum((q - q_ref) ** 2) + rho * jnp.sum((u - u_ff) ** 2)) / net.num_agents


def cost_term(net: fj.Network, gains: fj.Gains, rho: float) -> diffrax.ODETerm:
    """The network augmented with its running cost: y = (q, p, c), dc/dt = `running_cost`."""
    net = net.with_mass_inverse()  # M0^-1 once per solve, not at every evaluation

    # One jitted call per evaluation: the solve's many traces of it then reuse one jaxpr (see
    # formation_jax._simulate._term; tracing value_and_grad on 8x8 went from 15.7 s to 5.4 s).
    return diffrax.ODETerm(lambda t, y, args: _cost_rates(net, gains, rho, t, y))


@eqx.filter_jit
def _cost_rates(net, gains, rho, t, y):
    q, p, _ = y
    c, pdot = running_cost(net, t, q, p, gains, rho)
    return net.plant.velocity(p), pdot, c


class Objective(eqx.Module):
    """The loss of a batch of initial states as a pure function of the gains.

    ``objective(gains, q0, p0)`` with q0, p0 of shape (B, N, n) returns the mean
    loss (a scalar, +inf if any solve failed).  ``per_sample`` returns (B,).

    ``adjoint`` picks reverse mode (module doc): ``"auto"`` (the closed form where
    it applies and ``checkpoints`` is not given, else checkpoints),
    ``"closed-form"`` or ``"checkpoint"``.  The closed-form pass differentiates
    the gains and the initial states; it holds the network fixed and raises if
    the network's arrays are differentiated (use ``"checkpoint"`` for that).  Both
    are reverse mode only, as diffrax's ``RecursiveCheckpointAdjoint`` is (no
    ``jax.jvp`` or ``jax.jacfwd``).  ``checkpoints`` and ``memory_budget`` apply
    to ``"checkpoint"`` only.
    """

    net: fj.Network
    t_final: float
    rho: float = 1e-2
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = eqx.field(static=True, default=4096)
    checkpoints: int | None = eqx.field(static=True, default=None)
    memory_budget: float = eqx.field(static=True, default=1.0)  # GiB for reverse-mode checkpoints
    adjoint: str = eqx.field(static=True, default="auto")  # "auto", "closed-form" or "checkpoint"

    def num_checkpoints(self, state_size: int) -> int:
        """Checkpoints of the ``"checkpoint"`` reverse pass: ``checkpoints`` if given, else as
        many as fit in ``memory_budget`` GiB (8 state copies of 8 bytes per checkpoint), between
        16 and 1024 and at most ``max_steps``.  With at least as many checkpoints as steps no
        step is re-run from an earlier checkpoint, but each is still re-run once from its own
        (at N = 1024 the gradient costs about 4x the forward solve)."""
        if self.checkpoints is not None:
            return int(self.checkpoints)
        fit = int(self.memory_budget * 2**30 // (64 * max(int(state_size), 1)))
        return max(16, min(fit, 1024, self.max_steps))

    def __check_init__(self):
        if self.adjoint not in _ADJOINTS:
            raise ValueError(f"`adjoint` must be one of {_ADJOINTS}, got {self.adjoint!r}")
        if self.adjoint == "closed-form" and self.checkpoints is not None:
            raise ValueError(
                f"`checkpoints` ({self.checkpoints}) applies to adjoint='checkpoint' only; the closed-form "
                "pass stores no states"
            )

    def closed_form(self, gains) -> bool:
        """True when the reverse pass is `_closed_form_cost` (see ``adjoint``)."""
        fits = self.net._closed_form(gains)
        if self.adjoint == "closed-form" and not fits:
            raise ValueError(
                "`adjoint='closed-form'` needs the loop in closed form and shared gains (a network built "
                "with reduce=True, its model the plant, one mass matrix, gains without a per-agent axis); "
                "use adjoint='checkpoint'"
            )
        # An explicit number of checkpoints asks for the checkpointed pass.
        return fits and self.adjoint != "checkpoint" and self.checkpoints is None

    def _one(self, gains, q0, p0, checkpoints):
        opts = (self.t_final, self.rho, self.rtol, self.atol, self.max_steps)
        if self.closed_form(gains):
            c, ok = _closed_form_cost((gains, q0, p0, self.net), opts)
        else:
            sol = _solve(self.net, gains, q0, p0, *opts, diffrax.RecursiveCheckpointAdjoint(checkpoints))
            c, ok = sol.ys[2][-1], sol.result == diffrax.RESULTS.successful
        val = c / self.t_final
        ok = ok & jnp.isfinite(val)
        return jnp.where(ok, val, jnp.inf)

    def per_sample(self, gains, q0, p0):
        ck = self.num_checkpoints(2 * q0.size + q0.shape[0])  # the whole batch's state
        return jax.vmap(lambda g, q, p: self._one(g, q, p, ck), in_axes=(None, 0, 0))(gains, q0, p0)

    def __call__(self, gains, q0, p0):
        return jnp.mean(self.per_sample(gains, q0, p0))


_ADJOINTS = ("auto", "closed-form", "checkpoint")


def _solve(net, gains, q0, p0, t_final, rho, rtol, atol, max_steps, adjoint=None, saveat=None):
    """The loss's solve: state (q, p, running cost) with FusedTsit5 and the package's PID controller
    (also the Monte Carlo rollout's).  Saves the final state unless ``saveat`` is given."""
    return diffrax.diffeqsolve(
        cost_term(net, gains, rho),
        fj.FusedTsit5(),
        t0=0.0,
        t1=t_final,
        dt0=None,
        y0=(q0, p0, jnp.zeros((), q0.dtype)),
        saveat=diffrax.SaveAt(t1=True) if saveat is None else saveat,
        stepsize_controller=pid_controller(rtol, atol),
        max_steps=max_steps,
        adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
        throw=False,
    )


# The final state, and every accepted step's end time (``sol.ts[1]``, padded with inf to max_steps).
_STEP_TIMES = diffrax.SaveAt(
    subs=[diffrax.SubSaveAt(t1=True), diffrax.SubSaveAt(steps=True, fn=lambda t, y, args: jnp.zeros(()))]
)


@eqx.filter_custom_vjp
def _closed_form_cost(diff, opts):
    """(integral of the running cost over [0, T], solve succeeded) for diff = (gains, q0, p0, net)."""
    gains, q0, p0, net = diff
    sol = _solve(net, gains, q0, p0, *opts)
    return sol.ys[2][-1], sol.result == diffrax.RESULTS.successful


@_closed_form_cost.def_fwd
def _closed_form_cost_fwd(perturbed, diff, opts):
    if any(jax.tree_util.tree_leaves(perturbed[3])):
        raise ValueError(
            "Objective(adjoint='closed-form') differentiates the gains and the initial states and holds "
            "the network fixed, but the network's arrays are being differentiated: use adjoint='checkpoint'"
        )
    gains, q0, p0, net = diff
    sol = _solve(net, gains, q0, p0, *opts, saveat=_STEP_TIMES)
    out = (sol.ys[0][2][-1], sol.result == diffrax.RESULTS.successful)
    return out, sol.ts[1]


@_closed_form_cost.def_bwd
def _closed_form_cost_bwd(step_ends, grad_obj, perturbed, diff, opts):
    """The reverse pass: blocks of S accepted steps, last block first.

    Per block: the (m, m) composite maps A_k of its steps from the stored A of the block's first
    step (the basis-row stages of `formation_jax._solvers.affine_basis_stages`), the stage
    rows of all agents ``Y @ C`` (Y = [q0 - Z, p0, r], C from `_BlockCost.maps`) in one
    product, and one ``jax.vjp`` of the block's share of the cost wrt (A of its first step,
    gains, Y)."""
    gains, q0, p0, net = diff
    t_final, rho = opts[0], opts[1]
    cbar = grad_obj[0]
    net = net.with_mass_inverse()
    term = _term(net, gains)  # the row form AffineTsit5 steps: linear, forcing, offset Z, weight r
    N, n = q0.shape
    D, m = 2 * n, 2 * n + 1
    dtype = q0.dtype
    Y = jnp.concatenate([q0 - term.offset[0], p0, term.weight[:, None].astype(dtype)], axis=1)
    # Steps per block: about 2^18 stage values (2 MB), measured at N = 1024 (S = 7) against 2^20 (S = 28):
    # value+grad 2.6x against 3.7x the forward; larger blocks leave the cache.
    S = int(max(1, min(64, 2**18 // (6 * N * D))))
    ends = jnp.where(jnp.isfinite(step_ends), step_ends, t_final)
    starts = jnp.concatenate([jnp.zeros((1,), dtype), ends[:-1]])
    L = -(-ends.shape[0] // S) * S
    pad = L - ends.shape[0]
    starts = jnp.concatenate([starts, jnp.full((pad,), t_final, dtype)]).reshape(L // S, S)
    hs = jnp.concatenate([ends - starts.ravel()[: ends.shape[0]], jnp.zeros((pad,), dtype)]).reshape(L // S, S)
    blocks = (jnp.sum(jnp.isfinite(step_ends)) + S - 1) // S
    block = _BlockCost(net, term, rho, S)

    def forward(j, A):
        return A.at[j + 1].set(block.maps(A[j], gains, starts[j], hs[j])[0])

    A = jnp.zeros((L // S + 1, m, m), dtype).at[0].set(jnp.eye(m, dtype=dtype))
    A = jax.lax.fori_loop(0, blocks, forward, A)

    wrt_y = bool(perturbed[1] or perturbed[2])  # the tuner differentiates the gains only

    def backward(i, carry):
        j = blocks - 1 - i
        dA, dg, dY = carry
        if wrt_y:
            _, vjp = jax.vjp(lambda a, g, y: block(a, g, y, starts[j], hs[j]), A[j], gains, Y)
            dA, dg_j, dY_j = vjp((cbar, dA))
            dY = dY + dY_j
        else:
            _, vjp = jax.vjp(lambda a, g: block(a, g, Y, starts[j], hs[j]), A[j], gains)
            dA, dg_j = vjp((cbar, dA))
        return dA, jax.tree_util.tree_map(jnp.add, dg, dg_j), dY

    zero_g = jax.tree_util.tree_map(jnp.zeros_like, gains)
    carry = (jnp.zeros((m, m), dtype), zero_g, jnp.zeros_like(Y))
    _, dg, dY = jax.lax.fori_loop(0, blocks, backward, carry)
    dg = jax.tree_util.tree_map(lambda g, p: g if p else None, dg, perturbed[0])
    dq0 = dY[:, :n] if perturbed[1] else None
    dp0 = dY[:, n:D] if perturbed[2] else None
    return dg, dq0, dp0, jax.tree_util.tree_map(lambda _: None, net)


class _BlockCost(eqx.Module):
    """One block of S accepted steps of the closed-form loss (see `_closed_form_cost_bwd`)."""

    net: fj.Network
    term: fj.RowAffineTerm
    rho: float | jax.Array
    S: int = eqx.field(static=True)

    def maps(self, A0, gains, starts, hs):
        """A after the block, and the composite stage maps C (S, 6, m, w) of its steps.

        A row x = [q0_i - Z_i, p0_i, r_i] has at every stage ``x @ C = [q - Z, u - grad U(q)]``
        (w = 2n) when G and R are shared, and ``[q - Z, pdot, p]`` (w = 3n) when they are per
        agent: ``u = pdot - drift(q, p) = pdot + (G + R) M0^-1 p + grad U(q)`` (the plant's drift,
        `formation_jax.Agents.drift`), and with shared G and R its part linear in p is
        folded into C, so the only per-agent work left is grad U and the running cost itself."""
        net = self.net
        plant = net.plant
        n = net.n
        dtype = A0.dtype
        m = 2 * n + 1
        treedef = jax.tree_util.tree_structure((0, 0))
        linear, forcing = self.term.linear, self.term.forcing
        fold = self.folds_damping

        def step_maps(t0, h):
            _, zs, fs = affine_basis_stages(linear, forcing, gains, t0, t0 + h, h, 1, treedef, (n, n), dtype)
            phi = jnp.concatenate([zs[6][0], zs[6][1], jnp.eye(m, dtype=dtype)[:, -1:]], axis=1)  # r stays r
            if fold:
                cols = [[zs[i][0], fs[i][1] + plant.gyro_damping(plant.velocity(zs[i][1]))] for i in range(6)]
            else:
                cols = [[zs[i][0], fs[i][1], zs[i][1]] for i in range(6)]
            return phi, jnp.stack([jnp.concatenate(c, axis=1) for c in cols])

        phis, stages = jax.vmap(step_maps)(starts, hs)

        def compose(a, phi):
            return a @ phi, a

        A1, As = jax.lax.scan(compose, A0, phis)
        return A1, jnp.einsum("sab,sibd->siad", As, stages)

    @property
    def folds_damping(self) -> bool:
        """G and R shared by all agents: (G + R) M0^-1 p is one linear map of the row (see `maps`)."""
        return self.net.plant.G.ndim == 2 and self.net.plant.R.ndim == 2

    def __call__(self, A0, gains, Y, starts, hs):
        """(this block's share of the cost integral, A after the block)."""
        net = self.net
        plant = net.plant
        n = net.n
        A1, C = self.maps(A0, gains, starts, hs)
        X = jnp.einsum("na,siad->sind", Y, C).reshape(-1, Y.shape[0], C.shape[-1])
        tab = _tableau()
        times = (starts[:, None] + jnp.asarray(tab[0], Y.dtype)[None, :] * hs[:, None]).ravel()
        weights = (hs[:, None] * jnp.asarray(tab[1], Y.dtype)[None, :]).ravel()

        def cost(t, x):
            q = x[:, :n] + self.term.offset[0]
            if self.folds_damping:  # x = [q - Z, u - grad U(q)]
                u = x[:, n:] + plant.grad_potential(q)
            else:  # x = [q - Z, pdot, p]
                u = x[:, n : 2 * n] - plant.drift(q, x[:, 2 * n :])
            return _cost(net, t, q, u, self.rho)

        return jnp.sum(weights * jax.vmap(cost)(times, X)), A1


def _tableau():
    """Tsit5's first six stage times c_i and weights b_i (the seventh, at t1, has b = 0)."""
    tab = _tsit5_tableau
    c = [0.0] + [float(x) for x in tab.c[:5]]
    b = [float(x) for x in tab.a_lower[-1]]
    return c, b


class RobustObjective(eqx.Module):
    """The same loss measured in a non-ideal setting (delays, sampling, estimation, drops,
    saturation, noise): the fixed-step simulator `formation_jax.FixedStep`, whose
    running cost is an RK4 state on the step grid.  Same interface as `Objective`;
    reverse mode is the model's (`formation_jax.FixedStep`'s ``adjoint``: with delayed links
    its own pass, else JAX's through the scan of checkpointed steps; one state per step)."""

    model: fj.FixedStep

    def per_sample(self, gains, q0, p0):
        def one(q, p):
            val = self.model(gains, q, p)["loss"]
            return jnp.where(jnp.isfinite(val), val, jnp.inf)

        return jax.vmap(one)(q0, p0)

    def __call__(self, gains, q0, p0):
        return jnp.mean(self.per_sample(gains, q0, p0))
