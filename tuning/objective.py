"""MODEL.md's tuning loss over a Monte Carlo batch, differentiable through diffrax.

    loss = mean_b (1 / (N T)) int_0^T sum_i |q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2 dt,

with ``u_i^ff = pdot_i^ref - drift_i(q_i^ref, p_i^ref)`` (for the spacecraft
``pdot_r + grad U_i(q_i^ref) + G p_r``): the gain-independent control that
keeps agent i on its exact reference.  The integral is carried as an extra
state of the ODE, so it is exact to the solver tolerance (no quadrature grid
the tuner could exploit), and only the final time is saved.  Reverse mode
uses ``diffrax.RecursiveCheckpointAdjoint`` with an explicit number of
checkpoints, which bounds memory.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

import formation_jax as fj

__all__ = ["Objective", "RobustObjective", "running_cost"]


def running_cost(net: fj.Network, t, q, p, gains: fj.Gains, rho: float):
    """(1/N) sum_i |q_i - q_i^ref|^2 + rho |u_i - u_i^ff|^2 at one instant; also returns pdot."""
    pdot, u = net.accelerations(t, q, p, gains)
    q_ref, _ = net.reference(t)
    u_ff = net.feedforward(t)
    cost = jnp.sum((q - q_ref) ** 2) + rho * jnp.sum((u - u_ff) ** 2)
    return cost / net.num_agents, pdot


def cost_term(net: fj.Network, gains: fj.Gains, rho: float) -> diffrax.ODETerm:
    """The network augmented with its running cost: y = (q, p, c), dc/dt = :func:`running_cost`."""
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
    """

    net: fj.Network
    t_final: float
    rho: float = 1e-2
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = eqx.field(static=True, default=4096)
    checkpoints: int | None = eqx.field(static=True, default=None)
    memory_budget: float = eqx.field(static=True, default=1.0)  # GiB for reverse-mode checkpoints

    def num_checkpoints(self, state_size: int) -> int:
        """Checkpoints of the reverse pass: ``checkpoints`` if given, else as many as fit in
        ``memory_budget`` GiB (8 state copies of 8 bytes per checkpoint), between 16 and 1024
        and at most ``max_steps``.  With at least as many checkpoints as steps nothing is
        recomputed (at N = 1024 the gradient costs 3.7x the forward solve with 320
        checkpoints, 4.3x with 64)."""
        if self.checkpoints is not None:
            return int(self.checkpoints)
        fit = int(self.memory_budget * 2**30 // (64 * max(int(state_size), 1)))
        return max(16, min(fit, 1024, self.max_steps))

    def _one(self, gains, q0, p0, checkpoints):
        sol = diffrax.diffeqsolve(
            cost_term(self.net, gains, self.rho),
            fj.FusedTsit5(),
            t0=0.0,
            t1=self.t_final,
            dt0=None,
            y0=(q0, p0, jnp.zeros((), q0.dtype)),
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=diffrax.PIDController(rtol=self.rtol, atol=self.atol, norm=fj.rms_norm),
            max_steps=self.max_steps,
            adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints),
            throw=False,
        )
        val = sol.ys[2][-1] / self.t_final
        ok = (sol.result == diffrax.RESULTS.successful) & jnp.isfinite(val)
        return jnp.where(ok, val, jnp.inf)

    def per_sample(self, gains, q0, p0):
        ck = self.num_checkpoints(2 * q0.size + q0.shape[0])  # the whole batch's state
        return jax.vmap(lambda g, q, p: self._one(g, q, p, ck), in_axes=(None, 0, 0))(gains, q0, p0)

    def __call__(self, gains, q0, p0):
        return jnp.mean(self.per_sample(gains, q0, p0))


class RobustObjective(eqx.Module):
    """The same loss measured in a non-ideal setting (delays, sampling, estimation, drops,
    saturation, noise): the fixed-step simulator :class:`formation_jax.FixedStep`, whose
    running cost is an RK4 state on the step grid.  Same interface as :class:`Objective`;
    reverse mode stores one state per step (``jax.checkpoint`` on the step)."""

    model: fj.FixedStep

    def per_sample(self, gains, q0, p0):
        def one(q, p):
            val = self.model(gains, q, p)["loss"]
            return jnp.where(jnp.isfinite(val), val, jnp.inf)

        return jax.vmap(one)(q0, p0)

    def __call__(self, gains, q0, p0):
        return jnp.mean(self.per_sample(gains, q0, p0))
