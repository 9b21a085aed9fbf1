"""Per-agent gains and masses with the controller's model equal to the plant: `formation_jax.solve`
integrates every agent's error on its own (`Network.error_state`) instead of the state with a loop
solve per evaluation.  Against the explicit loop (``network(..., reduce=False)``), the matrix
exponential of each agent's error map, and the shared closed form on a long chain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import formation_jax as fj

from .test_reduced import GRAPHS


def _per_agent(gains, N, seed=0):
    """Gains with a different K_i and Rbar_i for every agent (a spread of +-30 %)."""
    k, r = np.random.default_rng(seed).uniform(0.7, 1.3, size=(2, N))
    K = k[:, None, None] * np.asarray(gains.K)[None]
    Rb = r[:, None, None] * np.asarray(gains.Rbar)[None]
    return fj.Gains(K, np.broadcast_to(gains.Jbar, (N, 3, 3)), Rb)


def _masses(N, seed=1):
    return np.random.default_rng(seed).uniform(0.8, 1.2, size=N)


@pytest.mark.parametrize("kind,hetero", [("mesh 6x5", "gains"), ("cyclic", "masses"), ("two leaders", "gains")])
def test_error_coordinates_follow_the_explicit_loop(kind, hetero):
    """The error map is the loop's own dynamics: d/dt error_state(t, q, p) along the explicit
    vector field is A_i e_i, and from_error inverts error_state (to round-off)."""
    graph = GRAPHS[kind]()
    N = graph.num_agents
    sc = fj.paper_sff((3, 2))
    gains = sc.gains
    if hetero == "gains":
        plant = sc.network.plant
        gains = _per_agent(gains, N)
    else:
        plant = fj.hill("nonlinear", mass=_masses(N))
    net = fj.network(graph, plant, sc.network.ref)
    expl = fj.network(graph, plant, sc.network.ref, reduce=False)
    assert net.decoupled(gains) and not expl.decoupled(gains)
    rng = np.random.default_rng(2)
    q = jnp.asarray(graph.formation + 10 * rng.normal(size=(N, 3)))
    p = jnp.asarray(rng.normal(size=(N, 3)))
    A = net.with_mass_inverse().error_matrix(gains)
    for t in (0.0, 2.3):
        t = jnp.asarray(t)
        qdot, pdot = expl.vector_field(t, (q, p), gains)
        e, de = jax.jvp(net.error_state, (t, q, p), (jnp.ones_like(t), qdot, pdot))
        want = jnp.einsum("nij,nj->ni", A, e)
        np.testing.assert_allclose(de, want, rtol=0, atol=1e-12 * np.abs(want).max())
        q1, p1 = net.from_error(t, e)
        np.testing.assert_allclose(q1, q, rtol=0, atol=1e-12 * np.abs(q).max())
        np.testing.assert_allclose(p1, p, rtol=0, atol=1e-12 * np.abs(p).max())


def _mesh_case():
    sc = fj.paper_sff((4, 3))
    net = sc.network
    expl = fj.network(sc.graph, net.plant, net.ref, reduce=False)
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(3))
    return net, expl, _per_agent(sc.gains, 12), q0, p0, jnp.linspace(0.0, 2.0, 9)


def test_decoupled_solve_equals_matrix_exponential_and_explicit_loop():
    net, expl, gains, q0, p0, ts = _mesh_case()
    q, p, _, _ = fj.solve(net, gains, q0, p0, ts, rtol=1e-11, atol=1e-11)
    # Every agent's error is expm(A_i t) e_i(0) (scipy, agent by agent).
    e = np.asarray(jax.vmap(net.error_state)(ts, q, p))
    A = np.asarray(net.with_mass_inverse().error_matrix(gains))
    e0 = e[0]
    exact = np.stack([np.stack([scipy.linalg.expm(A[i] * t) @ e0[i] for i in range(12)]) for t in np.asarray(ts)])
    np.testing.assert_allclose(e, exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    # The explicit loop's states (its own tolerance applies to the states, not the errors).
    q0_, p0_, _, _ = fj.solve(expl, gains, q0, p0, ts, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(q, q0_, rtol=0, atol=1e-8 * np.abs(q).max())
    np.testing.assert_allclose(p, p0_, rtol=0, atol=1e-8 * np.abs(p).max())


@pytest.mark.slow
def test_decoupled_gradients_equal_the_explicit_loop():
    net, expl, gains, q0, p0, ts = _mesh_case()
    q_ref, _ = jax.vmap(net.reference)(ts)

    def loss(nw, K):
        g = fj.Gains(K, gains.Jbar, gains.Rbar)
        q, _, _, _ = fj.solve(nw, g, q0, p0, ts, rtol=1e-10, atol=1e-10)
        return jnp.mean((q - q_ref) ** 2)

    v1, g1 = jax.jit(jax.value_and_grad(lambda K: loss(net, K)))(gains.K)
    v0, g0 = jax.jit(jax.value_and_grad(lambda K: loss(expl, K)))(gains.K)
    np.testing.assert_allclose(v1, v0, rtol=1e-8)
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-6 * np.abs(g0).max())


def test_identical_per_agent_gains_on_a_long_chain_keep_the_shared_amplification():
    """SAS is fragile: errors pass down a chain with gain 1, so a lossy back-transform would show
    as amplification.  Per-agent gains that are all the paper's give the shared closed form's
    trajectory and c_N on a chain of 300 agents."""
    sc = fj.paper_sff((300,))
    N = 300
    same = fj.Gains(*(np.broadcast_to(np.asarray(m), (N, 3, 3)) for m in (sc.gains.K, sc.gains.Jbar, sc.gains.Rbar)))
    assert sc.network.decoupled(same) and not sc.network.decoupled(sc.gains)
    x0 = sc.initial_state(0)
    a = fj.simulate(sc.network, x0, sc.gains, t_final=6.0, num_saves=61)
    b = fj.simulate(sc.network, x0, same, t_final=6.0, num_saves=61)
    scale = np.abs(np.asarray(a.q_err)).max()
    np.testing.assert_allclose(b.q_err, a.q_err, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(fj.amplification(b), fj.amplification(a), rtol=1e-7)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-7 * np.abs(np.asarray(a.u)).max())


@pytest.mark.parametrize("kind", ["mesh 6x5", "cyclic"])
def test_a_model_differing_in_its_potential_only_adds_the_potentials_difference(kind):
    """The CW controller on the nonlinear truth: the errors' rates along the explicit vector field
    are A_i e_i plus M_i^-1 (grad U_cw - grad U_nonlinear)(q_i), and the solve follows the explicit
    loop.  A model with other masses keeps the explicit loop."""
    graph = GRAPHS[kind]()
    N = graph.num_agents
    sc = fj.paper_sff((3, 2))
    gains = _per_agent(sc.gains, N) if kind == "cyclic" else sc.gains
    truth, cw = fj.hill("nonlinear"), fj.hill("cw")
    net = fj.network(graph, truth, sc.network.ref, model=cw)
    expl = fj.network(graph, truth, sc.network.ref, model=cw, reduce=False)
    assert net.decoupled(gains) and not expl.decoupled(gains)
    heavier = fj.hill("cw", mass=np.full(N, 1.1))
    assert not fj.network(graph, truth, sc.network.ref, model=heavier).decoupled(gains)
    rng = np.random.default_rng(4)
    q = jnp.asarray(graph.formation + 10 * rng.normal(size=(N, 3)))
    p = jnp.asarray(rng.normal(size=(N, 3)))
    A = net.with_mass_inverse().error_matrix(gains)
    t = jnp.asarray(1.7)
    qdot, pdot = expl.vector_field(t, (q, p), gains)
    e, de = jax.jvp(net.error_state, (t, q, p), (jnp.ones_like(t), qdot, pdot))
    want = (e @ A.T if A.ndim == 2 else jnp.einsum("nij,nj->ni", A, e)).at[:, 3:].add(net.error_residual(t, e))
    np.testing.assert_allclose(de, want, rtol=0, atol=1e-12 * np.abs(want).max())
    q0 = q - jnp.asarray(graph.formation) + net.reference(0.0)[0]
    ts = jnp.linspace(0.0, 2.0, 5)
    a = fj.solve(net, gains, q0, p, ts, rtol=1e-11, atol=1e-11)
    b = fj.solve(expl, gains, q0, p, ts, rtol=1e-11, atol=1e-11)
    for k in (0, 1):
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-8 * np.abs(b[k]).max())
