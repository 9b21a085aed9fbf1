"""The closed-form loop solution (``network(..., reduce=True)``, the default) against the
explicit forward substitution at every evaluation (``reduce=False``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj

from .helpers import scenario


def _pair(graph, agents, ref):
    return fj.network(graph, agents, ref), fj.network(graph, agents, ref, reduce=False)


def _consistent_offsets(edges, n, seed):
    X = np.random.default_rng(seed).normal(size=(1 + max(max(e) for e in edges), n)) * 20
    return np.array([X[i] - X[j] for i, j in edges])


GRAPHS = {
    "mesh 6x5": lambda: fj.mesh((6, 5), offsets=np.ones((2, 3))),
    "chain 40": lambda: fj.mesh((40,), offsets=np.ones((1, 3))),
    "mesh 3x4x2": lambda: fj.mesh((3, 4, 2), offsets=np.ones((3, 3))),
    "cyclic": lambda: fj.from_edges(4, e := [(1, 0), (2, 1), (1, 2), (3, 2), (3, 0)], _consistent_offsets(e, 3, 1)),
    "dag": lambda: fj.from_edges(
        5, e := [(1, 0), (2, 0), (3, 1), (3, 2), (4, 3), (4, 0)], _consistent_offsets(e, 3, 2)
    ),
    "two leaders": lambda: fj.from_edges(
        6, e := [(1, 0), (2, 5), (3, 1), (3, 2), (4, 3), (4, 5)], _consistent_offsets(e, 3, 3), leaders=(0, 5)
    ),
}


@pytest.mark.parametrize("kind", list(GRAPHS))
def test_reduced_accelerations_equal_explicit_loop(kind):
    graph = GRAPHS[kind]()
    sc = scenario((3, 2), "nonlinear")
    red, expl = _pair(graph, sc.network.plant, sc.network.ref)
    assert red.reduced and not expl.reduced
    # The constants are the loop's own solutions: the formation (offsets are consistent) and 1.
    scale = 1 + np.abs(graph.formation).max()
    np.testing.assert_allclose(red.loop_target, graph.formation, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(red.reach, 1.0, rtol=0, atol=1e-14)
    rng = np.random.default_rng(0)
    N = graph.num_agents
    q = jnp.asarray(graph.formation + 10 * rng.normal(size=(N, 3)))
    p = jnp.asarray(rng.normal(size=(N, 3)))
    for t in (0.0, 2.3):
        a1, u1 = red.accelerations(t, q, p, sc.gains)
        a0, u0 = expl.accelerations(t, q, p, sc.gains)
        np.testing.assert_allclose(a1, a0, rtol=0, atol=1e-13 * np.abs(a0).max())
        np.testing.assert_allclose(u1, u0, rtol=0, atol=1e-13 * np.abs(u0).max())
        dq1, dp1 = red.vector_field(t, (q, p), sc.gains)
        np.testing.assert_allclose(dp1, a0, rtol=0, atol=1e-13 * np.abs(a0).max())
        np.testing.assert_allclose(dq1, expl.plant.velocity(p), rtol=0, atol=1e-14 * np.abs(p).max())


def test_reduced_generic_agents_non_identity_mass():
    """n = 2, non-identity M0, damping, gyroscopic term, per-agent potentials (the nonlinear
    terms cancel for an exact model, so the closed form still holds)."""
    e = [(1, 0), (2, 1), (1, 2), (3, 2), (3, 0)]
    g = fj.from_edges(4, e, _consistent_offsets(e, 2, 4))
    M = np.array([[2.0, 0.3], [0.3, 1.0]])

    def U(q, k):
        return 0.5 * k[0] * jnp.sum(q**2) + 0.1 * q[0] ** 4

    agents = fj.mechanical(
        2,
        M=M,
        R=np.diag([0.2, 0.0]),
        G=np.array([[0.0, 0.4], [-0.4, 0.0]]),
        potential=U,
        potential_params=np.array([[1.0], [2.0], [0.5], [3.0]]),
    )
    ref = lambda t: jnp.stack([jnp.sin(t), 0.5 * jnp.cos(2 * t)])  # noqa: E731
    red, expl = _pair(g, agents, ref)
    gains = fj.Gains(np.diag([4.0, 3.0]), np.array([[0.0, 0.5], [-0.5, 0.0]]), np.diag([3.0, 2.5]))
    rng = np.random.default_rng(1)
    q, p = jnp.asarray(rng.normal(size=(4, 2))), jnp.asarray(rng.normal(size=(4, 2)))
    for t in (0.3, 1.9):
        (a1, u1), (a0, u0) = red.accelerations(t, q, p, gains), expl.accelerations(t, q, p, gains)
        np.testing.assert_allclose(a1, a0, rtol=0, atol=1e-13 * np.abs(a0).max())
        np.testing.assert_allclose(u1, u0, rtol=0, atol=1e-13 * np.abs(u0).max())
        np.testing.assert_allclose(red.vector_field(t, (q, p), gains)[0], expl.plant.velocity(p), atol=1e-14)


def test_reduced_only_where_it_is_exact():
    sc = scenario((3, 2), "nonlinear")
    graph, plant = sc.graph, sc.network.plant
    assert sc.network.reduced
    # A distinct controller model (even an equal one) keeps the explicit loop: the model's
    # grad U and G p no longer cancel the plant's symbolically.
    assert not fj.network(graph, plant, sc.network.ref, model=fj.hill("nonlinear")).reduced
    assert not fj.paper_sff((3, 2), model="cw", truth="nonlinear").network.reduced
    assert not fj.paper_sff((3, 2), mass_spread=0.2).network.reduced  # per-agent masses
    with pytest.raises(ValueError, match="`reduce` must be True or False"):
        fj.network(graph, plant, sc.network.ref, reduce="yes")
    # Per-agent gains do not commute with W: the reduced network takes the explicit path.
    expl = fj.network(graph, plant, sc.network.ref, reduce=False)
    g = sc.gains
    per = fj.Gains(np.stack([np.asarray(g.K) * (1 + 0.2 * i) for i in range(6)]), g.Jbar, g.Rbar)
    q, p = (jnp.asarray(a) for a in sc.initial_state(1))
    a1, _ = sc.network.accelerations(0.4, q, p, per)
    a0, _ = expl.accelerations(0.4, q, p, per)
    np.testing.assert_array_equal(a1, a0)


def test_reduced_trajectories_and_gradients_equal_explicit():
    sc = scenario((4, 4), "nonlinear")
    red = sc.network
    expl = fj.network(sc.graph, red.plant, red.ref, reduce=False)
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=2))
    ts = jnp.linspace(0.0, 1.5, 16)

    def loss(net, g):
        q, p, _, _ = fj.solve(net, g, q0, p0, ts, rtol=1e-10, atol=1e-10)
        q_ref, _ = jax.vmap(net.reference)(ts)
        return jnp.mean((q - q_ref) ** 2)

    v1, g1 = jax.jit(jax.value_and_grad(lambda g: loss(red, g)))(sc.gains)
    v0, g0 = jax.jit(jax.value_and_grad(lambda g: loss(expl, g)))(sc.gains)
    np.testing.assert_allclose(v1, v0, rtol=1e-9)
    for k in ("K", "Jbar", "Rbar"):
        np.testing.assert_allclose(getattr(g1, k), getattr(g0, k), rtol=1e-7, atol=1e-12)


def test_feedforward_and_reference_shared_matrices_equal_per_agent_definition():
    """u_ff = M0 pdot_r - drift(q_ref, p_ref) (docs/model.md): the shared-matrix shortcut of
    Network.feedforward / reference against the per-agent form, with non-identity M0, damping,
    a gyroscopic term and per-agent potentials (n = 2), and against stacked per-agent matrices."""
    e = [(1, 0), (2, 1), (1, 2), (3, 2), (3, 0)]
    g = fj.from_edges(4, e, _consistent_offsets(e, 2, 5))
    M, R, G = np.array([[2.0, 0.3], [0.3, 1.0]]), np.diag([0.2, 0.1]), np.array([[0.0, 0.4], [-0.4, 0.0]])

    def U(q, k):
        return 0.5 * k[0] * jnp.sum(q**2) + 0.1 * q[0] ** 4

    k = np.array([[1.0], [2.0], [0.5], [3.0]])
    shared = fj.mechanical(2, M=M, R=R, G=G, potential=U, potential_params=k)
    stack = lambda a: np.broadcast_to(a, (4, 2, 2)).copy()  # noqa: E731
    per_agent = fj.mechanical(2, M=stack(M), R=stack(R), G=stack(G), potential=U, potential_params=k)
    ref = lambda t: jnp.stack([jnp.sin(t), 0.5 * jnp.cos(2 * t)])  # noqa: E731
    net_s, net_p = fj.network(g, shared, ref), fj.network(g, per_agent, ref)
    for t in (0.3, 1.9):
        qr, vr, ar = fj.reference_state(ref, t)
        q_ref = np.asarray(qr)[None, :] + np.asarray(g.formation)
        p_ref = np.broadcast_to(M @ np.asarray(vr), (4, 2))
        want = M @ np.asarray(ar) - np.asarray(shared.drift(jnp.asarray(q_ref), jnp.asarray(p_ref)))
        for net in (net_s, net_p):
            np.testing.assert_allclose(net.reference(t)[0], q_ref, rtol=1e-15)
            np.testing.assert_allclose(net.reference(t)[1], p_ref, rtol=1e-15)
            np.testing.assert_allclose(net.feedforward(t), want, rtol=0, atol=1e-13 * np.abs(want).max())
