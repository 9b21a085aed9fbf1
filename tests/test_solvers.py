"""AffineTsit5: Tsit5 for row-affine vector fields, stepped on a basis and applied by one product."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from formation_jax._simulate import _term

from .helpers import compilations, scenario


def _solve(term, solver, y0, args, t0, t1, ts=None, rtol=1e-9):
    saveat = diffrax.SaveAt(ts=ts) if ts is not None else diffrax.SaveAt(t1=True)
    sol = diffrax.diffeqsolve(
        term,
        solver,
        t0=t0,
        t1=t1,
        dt0=None,
        y0=y0,
        args=args,
        saveat=saveat,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol, norm=fj.rms_norm),
        max_steps=4096,
    )
    return sol.ys, int(sol.stats["num_accepted_steps"])


def _toy():
    """Rows with two leaves of widths 2 and 1: f_i = a(t) A (y_i - o_i) + w_i c(t), A shared."""
    rng = np.random.default_rng(0)
    R = 5
    A = jnp.asarray(-np.eye(3) + 0.4 * rng.standard_normal((3, 3)))
    o = (jnp.asarray(rng.standard_normal((R, 2))), None)
    w = jnp.asarray(rng.standard_normal(R))

    def linear(t, e, args):
        x = jnp.concatenate(e, axis=1) @ A.T * (1.0 + 0.1 * jnp.sin(t))  # linear in e, varying in t
        return x[:, :2], x[:, 2:]

    def forcing(t, args):
        c = jnp.stack([jnp.sin(t), jnp.cos(2.0 * t), 0.5 * t]) * args
        return c[:2], c[2:]

    def vf(t, y, args):
        lin = linear(t, (y[0] - o[0], y[1]), args)
        return jax.tree_util.tree_map(lambda a, f: a + w[:, None] * f[None, :], lin, forcing(t, args))

    y0 = (jnp.asarray(rng.standard_normal((R, 2))), jnp.asarray(rng.standard_normal((R, 1))))
    return fj.RowAffineTerm(vf, linear=linear, forcing=forcing, offset=o, weight=w), y0


@pytest.mark.parametrize("t0, t1", [(0.0, 3.0), (3.0, 0.0)])
def test_affine_tsit5_is_tsit5_on_a_row_affine_field(t0, t1):
    """Forwards and backwards, with dense output on a save grid: the same steps and states as
    diffrax's Tsit5 on the full vector field."""
    term, y0 = _toy()
    ts = jnp.linspace(t0, t1, 9)
    ours, n_ours = _solve(term, fj.AffineTsit5(), y0, 1.3, t0, t1, ts)
    theirs, n_theirs = _solve(diffrax.ODETerm(term.vector_field), diffrax.Tsit5(), y0, 1.3, t0, t1, ts)
    assert n_ours == n_theirs > 5
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_affine_tsit5_needs_a_row_affine_term():
    _, y0 = _toy()
    with pytest.raises(Exception, match="expected:\\s*formation_jax._solvers.RowAffineTerm"):
        _solve(diffrax.ODETerm(lambda t, y, a: y), fj.AffineTsit5(), y0, None, 0.0, 1.0)


def test_network_default_solver_is_affine_in_closed_form_and_fused_otherwise():
    """The paper's network (closed form) solves with AffineTsit5 by default: the same steps and
    states (dense grid) as FusedTsit5, and the same gradient with respect to the gains; per-agent
    gains on the explicit loop (no closed form) keep FusedTsit5."""
    sc = scenario((3, 2), "nonlinear")
    net, gains = sc.network, sc.gains
    assert isinstance(_term(net, gains), fj.RowAffineTerm)
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=4))
    ts = jnp.linspace(0.0, 2.0, 6)
    default = fj.solve(net, gains, q0, p0, ts)
    with compilations() as compiled:  # the same solve again runs the compiled program
        again = fj.solve(net, gains, q0, p0, ts, solver=fj.AffineTsit5())
        np.testing.assert_array_equal(again[0], default[0])
    assert compiled == []
    with compilations() as compiled:  # (the capture sees a new program)
        jax.jit(lambda x: 3.0 * x + 1.0)(ts)
    assert len(compiled) == 1
    affine = fj.solve(net, gains, q0, p0, ts, solver=fj.AffineTsit5())
    fused = fj.solve(net, gains, q0, p0, ts, solver=fj.FusedTsit5())
    assert int(default[3]) == int(affine[3]) == int(fused[3])
    for k in (0, 1):
        np.testing.assert_array_equal(default[k], affine[k])
        np.testing.assert_allclose(affine[k], fused[k], rtol=0, atol=1e-10)

    def final_error(g, solver):
        q, _, _, _ = fj.solve(net, g, q0, p0, jnp.asarray([0.0, 2.0]), solver=solver)
        return jnp.sum((q[-1] - net.reference(2.0)[0]) ** 2)

    ga = jax.jit(jax.grad(final_error), static_argnums=1)(gains, fj.AffineTsit5())
    gf = jax.jit(jax.grad(final_error), static_argnums=1)(gains, fj.FusedTsit5())
    for name in ("K", "Jbar", "Rbar"):
        np.testing.assert_allclose(getattr(ga, name), getattr(gf, name), rtol=1e-6, atol=1e-12)

    N = net.num_agents
    per_agent = fj.Gains(*(jnp.broadcast_to(getattr(gains, k), (N, 3, 3)) for k in ("K", "Jbar", "Rbar")))
    assert not isinstance(_term(net, per_agent), fj.RowAffineTerm)
    # (With the exact model per-agent gains integrate the agents' errors, tests/test_decoupled.py;
    # the explicit loop steps the state.)
    expl = fj.network(sc.graph, net.plant, net.ref, reduce=False)
    pa = fj.solve(expl, per_agent, q0, p0, ts)
    pf = fj.solve(expl, per_agent, q0, p0, ts, solver=fj.FusedTsit5())
    np.testing.assert_array_equal(pa[0], pf[0])
    np.testing.assert_allclose(pa[0], fused[0], rtol=0, atol=1e-10)


def test_network_row_form_is_the_closed_form():
    """linear(q_i - Z_i, p_i) + r_i forcing(t) (AffineTsit5's row form) equals the closed-form rates."""
    sc = scenario((3, 2), "nonlinear")
    net = sc.network
    q, p = (jnp.asarray(a) for a in sc.initial_state(seed=5))
    for t in (0.0, 1.3):
        pdot, qdot = net._reduced_rates(t, q, p, sc.gains)
        lin = net._row_linear((q - net.loop_target, p), sc.gains)
        f = net._row_forcing(t, sc.gains)
        r = net.reach[:, None]
        np.testing.assert_allclose(lin[0] + r * f[0][None, :], qdot, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lin[1] + r * f[1][None, :], pdot, rtol=0, atol=1e-12)


def test_affine_tsit5_under_vmap():
    sc = scenario((3, 2), "nonlinear")
    states = [sc.initial_state(seed=s) for s in (1, 2)]
    q0 = jnp.stack([jnp.asarray(s[0]) for s in states])
    p0 = jnp.stack([jnp.asarray(s[1]) for s in states])
    ts = jnp.asarray([0.0, 1.0])
    batched = jax.vmap(lambda q, p: fj.solve(sc.network, sc.gains, q, p, ts)[0])(q0, p0)
    for b in range(2):
        one = fj.solve(sc.network, sc.gains, q0[b], p0[b], ts)[0]
        np.testing.assert_allclose(batched[b], one, rtol=0, atol=1e-11)


def test_mass_inverse_once_per_solve_keeps_the_mass_derivative():
    """solve() computes M0^-1 once inside the trace (Network.with_mass_inverse): a derivative
    with respect to the mass still reaches M through it (against central differences)."""
    import equinox as eqx

    sc = scenario((3, 2), "nonlinear")
    net = sc.network
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=6))
    ts = jnp.asarray([0.0, 1.0])

    def final(m):
        ag = eqx.tree_at(lambda a: a.M, net.plant, m * jnp.eye(3))
        heavy = eqx.tree_at(lambda n: (n.plant, n.model), net, (ag, ag))
        q, _, _, _ = fj.solve(heavy, sc.gains, q0, p0, ts, rtol=1e-10, atol=1e-10)
        return jnp.sum(q[-1] ** 2)

    assert net.with_mass_inverse().plant.mass_inverse is not None and net.plant.mass_inverse is None
    g = float(jax.jit(jax.grad(final))(1.0))
    h = 1e-4
    fd = (float(final(1.0 + h)) - float(final(1.0 - h))) / (2 * h)
    assert abs(g) > 1e-6
    np.testing.assert_allclose(g, fd, rtol=1e-4)
