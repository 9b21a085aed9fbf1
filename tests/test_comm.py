"""Non-ideal communication, saturation and noise: cases with known answers."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_jax as fj
from formation_jax import _discrete, _edges, _loop

from .helpers import compilations, scenario

CHAIN = (8,)
MESH = (4, 3)


def _qr(sc, t):
    return np.asarray(jax.vmap(sc.network.ref)(jnp.asarray(t)))


def _gco_phasor(d=5.0):
    """q_r(t) = Re(c exp(j n0 t)) for docs/model.md's GCO."""
    return np.array([d / 2, 1j * d, np.sqrt(3) / 2 * d])


def test_gco_phasor_matches_reference():
    sc = scenario(CHAIN, "nonlinear")
    t = np.linspace(0, 10, 7)
    np.testing.assert_allclose(np.real(_gco_phasor()[None] * np.exp(1j * fj.N0 * t[:, None])), _qr(sc, t), atol=1e-12)


def _chain_over_two_orbits(comm):
    """(scenario, t, position errors, mask of the second half of the second orbit) of CHAIN."""
    sc = scenario(CHAIN, "nonlinear")
    traj = fj.simulate(sc.network, sc.initial_state(0), sc.gains, t_final=2 * sc.t_final, num_saves=201, comm=comm)
    t = np.asarray(traj.t)
    return sc, t, np.asarray(traj.q_err), t > 1.5 * sc.t_final


def test_delayed_chain_follows_the_delayed_link_response():
    """One delayed link passes its neighbour's trajectory as exp(-s H): gain 1, phase lag.
    In steady state agent i (depth i) therefore sits at q_r(t - i H) + i Delta, and its
    tracking error is q_r(t - i H) - q_r(t), growing with depth though no disturbance grows."""
    H = 0.05
    sc, t, err, late = _chain_over_two_orbits(fj.Comm("delayed", delay=H))
    pred = np.stack([_qr(sc, t - i * H) - _qr(sc, t) for i in range(CHAIN[0])], axis=1)
    assert np.abs(pred).max() > 0.5  # the lag is a real error of the last agents
    assert np.abs(err - pred)[late].max() < 2e-4 * np.abs(pred).max()
    # The amplitude of agent i's steady error is |exp(-j n0 i H) - 1| |c| per axis.
    amp = np.abs(err[late]).max(axis=0)[:, 1]
    want = np.abs(np.exp(-1j * fj.N0 * H * np.arange(CHAIN[0])) - 1) * 5.0
    np.testing.assert_allclose(amp[1:], want[1:], rtol=2e-2)


def test_delayed_runs_converge_at_fourth_order():
    """What the agents receive jumps at every multiple of the delay (the sent acceleration at t = 0,
    passed on from link to link).  Steps split there and cubics within one smooth piece make the
    delayed run converge at RK4's order: halving dt divides the change of the final state by about
    16 (by 2 when the interpolation and the steps crossed the jumps).  The horizon is not a multiple
    of the delay, so the step grid does not line up with the jumps by chance."""
    comm = fj.Comm("delayed", delay=0.05)
    sc = scenario(MESH, "nonlinear")
    x0 = sc.initial_state(0)
    finals = []
    for dt in (0.01, 0.005, 0.0025):
        traj = fj.simulate(sc.network, x0, sc.gains, t_final=1.9737, num_saves=2, comm=comm, dt=dt)
        finals.append(np.concatenate([np.asarray(traj.q[-1]), np.asarray(traj.p[-1])]))
    d1, d2 = (float(np.abs(b - a).max()) for a, b in zip(finals, finals[1:]))
    assert d2 < 1e-7 and d1 / d2 > 12, (d1, d2)  # the old scheme: 5e-4, ratio 2


def test_a_fast_filter_caps_the_step():
    """The estimate's filter has its pole at -1 / tau: with tau = 0.001 h and the default step
    (0.005 h) RK4 diverged (|q err| 1e228 km after 1 h).  The step is capped at tau / 2, where the
    run agrees with one on a 4x finer grid; a model built for a slower filter refuses a faster one."""
    sc = scenario((3, 2), "nonlinear")
    x0 = sc.initial_state(0)
    comm = fj.Comm("estimated", filter_tau=0.001)
    runs = [fj.simulate(sc.network, x0, sc.gains, t_final=0.5, num_saves=3, comm=comm, dt=d) for d in (None, 1.25e-4)]
    a, b = (np.asarray(r.q_err[-1]) for r in runs)
    assert np.all(np.isfinite(a)) and np.abs(a).max() < 2.0
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)
    q0, p0 = (jnp.asarray(x) for x in x0)
    model = fj.FixedStep(sc.network, fj.Comm("estimated", filter_tau=0.05), 0.5)
    with pytest.raises(ValueError, match=r"`filter_tau` 0.001 is outside \[0.01, inf\) h"):
        model(sc.gains, q0, p0, comm=comm)


def test_estimated_chain_follows_the_filter_link_response():
    """No acceleration sent; the receiver filters s / (tau s + 1) p_j.  Then one link maps
    its neighbour's trajectory through T(s) = (s^2 I - F s + K)^-1 (s^2/(tau s + 1) I - F s + K),
    so in steady state agent i's error is Re((T(j n0)^i - I) c exp(j n0 t))."""
    tau = 0.05
    sc, t, err, late = _chain_over_two_orbits(fj.Comm("estimated", filter_tau=tau))
    K = np.asarray(sc.gains.K)
    F = np.asarray(sc.gains.Jbar - sc.gains.Rbar)
    s = 1j * fj.N0
    link = np.linalg.solve(s * s * np.eye(3) - F * s + K, s * s / (tau * s + 1) * np.eye(3) - F * s + K)
    c = _gco_phasor()
    pred = np.stack(
        [
            np.real((np.linalg.matrix_power(link, i) - np.eye(3)) @ c * np.exp(1j * fj.N0 * t[:, None]))
            for i in range(8)
        ],
        axis=1,
    )
    assert np.abs(pred).max() > 5e-3
    assert np.abs(err - pred)[late].max() < 2e-2 * np.abs(pred).max()


def test_zero_order_hold_tends_to_ideal():
    sc = scenario(CHAIN, "nonlinear")
    x0 = sc.initial_state(1)
    T = sc.t_final / 4
    ideal = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41)
    gaps = []
    for Ts in (0.04, 0.02, 0.01):
        tr = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41, comm=fj.Comm("sampled", sample_period=Ts))
        gaps.append(float(np.abs(np.asarray(tr.q) - np.asarray(ideal.q)).max()))
    assert gaps[0] > 0.1  # holding 0.04 h is visibly not ideal
    np.testing.assert_allclose(gaps[1] / gaps[0], 0.5, rtol=0.05)  # first order in Ts
    np.testing.assert_allclose(gaps[2] / gaps[1], 0.5, rtol=0.05)


def test_fixed_step_ideal_matches_adaptive():
    """The discrete simulator with its drop machinery on but (almost surely) no drops is the
    ideal network: RK4 at dt = 0.005 h against diffrax at 1e-8."""
    sc = scenario(MESH, "nonlinear")
    x0 = sc.initial_state(2)
    ideal = fj.simulate(sc.network, x0, sc.gains, num_saves=41)
    tr = fj.simulate(sc.network, x0, sc.gains, num_saves=41, comm=fj.Comm(drop_prob=1e-12))
    assert np.abs(np.asarray(tr.q) - np.asarray(ideal.q)).max() < 1e-6
    assert np.abs(np.asarray(tr.u) - np.asarray(ideal.u)).max() < 1e-4


def test_fixed_step_ideal_closed_form_equals_the_explicit_loop_on_a_long_chain():
    """In the paper's setting the fixed-step ideal run takes the loop's closed form
    (`Network.accelerations`); on a 300-agent chain, where an inexact loop would show as false
    amplification, c_N, the loss and the final error equal those of the explicit forward
    substitution to round-off."""
    net = scenario((300,), "nonlinear").network
    assert net.reduced
    explicit = eqx.tree_at(lambda n: n.loop_target, net, None, is_leaf=lambda x: x is None)
    assert not explicit.reduced
    sc = scenario((300,), "nonlinear")
    q0, p0 = (jnp.asarray(x) for x in sc.initial_state(0))
    got, want = (_discrete.FixedStep(n, fj.Comm())(sc.gains, q0, p0) for n in (net, explicit))
    for key in ("c_N", "loss", "final"):
        np.testing.assert_allclose(float(got[key]), float(want[key]), rtol=1e-10)
    assert 1.0 < float(got["c_N"]) < 2.0


@pytest.mark.parametrize("mode,kw", [("sampled", {"sample_period": 0.02}), ("delayed", {"delay": 0.05})])
def test_drop_probability_zero_equals_no_drops(mode, kw):
    sc = scenario(CHAIN, "nonlinear")
    x0 = sc.initial_state(3)
    T = 2.0  # dt = 0.005 h divides the packet period: the same steps with and without packets
    plain = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41, comm=fj.Comm(mode, **kw))
    lossless = fj.simulate(
        sc.network, x0, sc.gains, t_final=T, num_saves=41, comm=fj.Comm(mode, drop_prob=1e-12, packet_period=0.02, **kw)
    )
    # Per-edge held packets that always arrive reproduce the per-node channel.
    assert np.abs(np.asarray(lossless.q) - np.asarray(plain.q)).max() < 1e-9
    lossy = fj.simulate(
        sc.network, x0, sc.gains, t_final=T, num_saves=41, comm=fj.Comm(mode, drop_prob=0.5, packet_period=0.02, **kw)
    )
    assert np.abs(np.asarray(lossy.q) - np.asarray(plain.q)).max() > 1e-3


def test_a_delayed_packet_on_a_multiple_of_the_delay_reads_after_the_jump():
    """Delayed links with drops: at t = m H the delayed signals jump (at H: nothing was sent
    before t = 0), and a packet there holds what the edges carry after the jump, read through a
    window of its own (the step it ends reads the piece before).  So packets on the multiples and
    packets a moment before them give clearly different runs: 33 % of the largest momentum here,
    against 0.9 % when the packet reads through its step's window (the piece before the jump)."""
    sc = scenario(MESH, "nonlinear")
    x0 = sc.initial_state(2)

    def final(period):
        comm = fj.Comm("delayed", delay=0.05, drop_prob=0.5, packet_period=period)
        return np.asarray(fj.simulate(sc.network, x0, sc.gains, t_final=0.3, num_saves=2, comm=comm).p[-1])

    on, before = final(0.025), final(0.025 * (1 - 4e-8))
    assert np.abs(on - before).max() > 0.1 * np.abs(on).max()


def test_seeded_runs_are_reproducible_bit_for_bit():
    sc = scenario(CHAIN, "nonlinear")
    x0 = sc.initial_state(4)
    T = sc.t_final / 4
    kw = dict(t_final=T, num_saves=21, noise=fj.Noise(q_std=0.01, p_std=0.005, seed=3))
    a = fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("sampled", sample_period=0.02, drop_prob=0.3, seed=7), **kw)
    b = fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("sampled", sample_period=0.02, drop_prob=0.3, seed=7), **kw)
    c = fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("sampled", sample_period=0.02, drop_prob=0.3, seed=8), **kw)
    assert np.array_equal(np.asarray(a.q), np.asarray(b.q)) and np.array_equal(np.asarray(a.u), np.asarray(b.u))
    assert not np.array_equal(np.asarray(a.q), np.asarray(c.q))


def test_noise_zero_is_noise_free_and_noise_scales():
    sc = scenario(CHAIN, "nonlinear")
    x0 = sc.initial_state(4)
    T = sc.t_final / 4
    comm = fj.Comm("sampled", sample_period=0.02)
    base = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=21, comm=comm)
    quiet = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=21, comm=comm, noise=fj.Noise(0.0, 0.0, 1))
    assert np.array_equal(np.asarray(base.q), np.asarray(quiet.q))
    d1, d2 = (
        np.abs(
            np.asarray(
                fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=21, comm=comm, noise=fj.Noise(s, 0.0, 1)).q
            )
            - np.asarray(base.q)
        ).max()
        for s in (1e-3, 2e-3)
    )
    assert d1 > 1e-5
    np.testing.assert_allclose(d2 / d1, 2.0, rtol=1e-6)  # the closed loop is linear in the noise


@pytest.mark.parametrize("kind", ["axis", "norm"])
def test_saturation_limits_and_large_limit_is_unsaturated(kind):
    sc = scenario(MESH, "nonlinear")
    x0 = sc.initial_state(5)
    T = sc.t_final / 4
    ideal = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41)
    free = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41, saturation=fj.Saturation(1e6, kind))
    assert np.abs(np.asarray(free.q) - np.asarray(ideal.q)).max() < 1e-6
    umax = 0.5 * float(np.abs(np.asarray(ideal.u)).max())
    tight = fj.simulate(sc.network, x0, sc.gains, t_final=T, num_saves=41, saturation=fj.Saturation(umax, kind))
    u = np.asarray(tight.u)
    size = np.abs(u).max(axis=-1) if kind == "axis" else np.linalg.norm(u, axis=-1)
    assert size.max() <= umax * (1 + 1e-12)
    assert size.max() >= umax * (1 - 1e-9)  # it binds


def _dense_masked(dst, src, inv_deg, b, w):
    N = b.shape[0]
    W = np.zeros((N, N))
    np.add.at(W, (dst, src), w)
    return np.linalg.solve(np.eye(N) - W, b)


@pytest.mark.parametrize("shape", [CHAIN, MESH])
def test_masked_loop_is_exact(shape):
    net = scenario(shape, "nonlinear").network
    loop = _discrete.make_loop(net)
    rng = np.random.default_rng(0)
    b = rng.normal(size=(net.num_agents, 3))
    live = rng.random(net.dst.shape[0]) < 0.6
    w = live * np.asarray(net.inv_degree)[np.asarray(net.dst)]
    want = _dense_masked(np.asarray(net.dst), np.asarray(net.src), None, b, w)
    # The solvers take the weights in the per-edge layout (a mesh's slots).
    w_slots = loop.edges.of_network(jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(loop.masked(jnp.asarray(b), w_slots)), want, atol=1e-12)
    # The generic level scan agrees with the chain's associative scan and the mesh's wavefronts.
    lv = _loop.level_solver(net.num_agents, net.dst, net.src)
    np.testing.assert_allclose(np.asarray(lv.solve(jnp.asarray(b), jnp.asarray(w))), want, atol=1e-12)
    np.testing.assert_allclose(np.asarray(loop.levels.solve(jnp.asarray(b), w_slots)), want, atol=1e-12)
    assert (loop.wave is not None) == (shape == MESH)
    assert isinstance(loop.edges, _edges.MeshSlots)


@pytest.mark.parametrize("shape", [CHAIN, MESH, (2, 2, 3), (3, 1, 4), "graph"])
def test_edge_layouts_send_and_sum_like_the_edge_list(shape):
    """Both per-edge layouts (a mesh's slots, the edge list of any digraph) against the
    network's edges: sends are ``x[src]``, sums the scatter over ``dst``, padding slots zero."""
    if shape == "graph":  # not a mesh: two leaders, in-degrees 1 to 3
        edges = [(2, 0), (2, 1), (3, 2), (3, 0), (4, 3), (4, 1), (4, 2), (5, 4)]
        g = fj.from_edges(6, edges, np.zeros((len(edges), 3)), leaders=(0, 1))
        sc = scenario(MESH, "nonlinear")
        net = fj.network(g, sc.network.plant, sc.network.ref)
    else:
        net = scenario(shape, "nonlinear").network
    edges = _edges.make_edges(net)
    assert isinstance(edges, _edges.EdgeList if shape == "graph" else _edges.MeshSlots)
    rng = np.random.default_rng(3)
    dst, src = np.asarray(net.dst), np.asarray(net.src)
    R = rng.normal(size=(dst.size, 9))
    want = jax.ops.segment_sum(jnp.asarray(R), net.dst, num_segments=net.num_agents)
    laid = edges.of_network(jnp.asarray(R))
    assert laid.shape == (edges.size, 9)
    np.testing.assert_allclose(np.asarray(edges.sum(laid)), np.asarray(want), rtol=0, atol=1e-14)
    x = rng.normal(size=(net.num_agents, 4))
    sent = np.asarray(edges.send(jnp.asarray(x)))
    pos = edges.positions()
    np.testing.assert_array_equal(sent[pos], x[src])
    pad = np.setdiff1d(np.arange(edges.size), pos)
    np.testing.assert_array_equal(sent[pad], 0.0)
    np.testing.assert_array_equal(np.asarray(laid)[pad], 0.0)
    np.testing.assert_array_equal(np.asarray(edges.weight)[pos], np.asarray(net.inv_degree)[dst])
    np.testing.assert_array_equal(np.asarray(edges.weight)[pad], 0.0)


@pytest.mark.parametrize("kind", ["axis", "norm"])
def test_saturated_loop_is_solved_by_forward_substitution(kind):
    """pdot_i = drift_i + sat(v_i + sum_e w_e pdot_src(e)), with some links down: the mesh's
    wavefronts and the generic level scan against a NumPy sweep in agent order."""
    net = scenario(MESH, "nonlinear").network
    loop = _discrete.make_loop(net)
    assert loop.wave is not None
    rng = np.random.default_rng(1)
    N = net.num_agents
    drift, v = rng.normal(size=(N, 3)), 3 * rng.normal(size=(N, 3))
    sat = fj.Saturation(1.5, kind)
    live = rng.random(net.dst.shape[0]) < 0.7
    w = live * np.asarray(net.inv_degree)[np.asarray(net.dst)]
    want = np.zeros((N, 3))
    dst, src = np.asarray(net.dst), np.asarray(net.src)
    for i in range(N):  # C order is topological on a mesh
        m = sum(w[e] * want[src[e]] for e in np.nonzero(dst == i)[0])
        want[i] = drift[i] + np.asarray(sat(jnp.asarray(v[i] + m)))
    assert np.abs(want - drift).max() < np.abs(v).max() - 0.5  # saturation is active
    post = lambda m, dr, vv: dr + sat(vv + m)  # noqa: E731
    args = (jnp.asarray(drift), jnp.asarray(v))
    w = loop.edges.of_network(jnp.asarray(w))  # the weights in the mesh's slots
    for solve in (loop.nonlinear, lambda *a: loop.levels.solve(a[0], a[1], post=a[2], args=a[3])):
        got = np.asarray(solve(args[0], w, post, args))
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_saturated_loop_gradient_is_finite_and_matches_differences():
    """Reverse mode through the wavefronts' padding cells (zero arguments, where the norm's
    gradient is 0/0 unless guarded) gives finite gradients equal to central differences."""
    net = scenario(MESH, "nonlinear").network
    loop = _discrete.make_loop(net)
    rng = np.random.default_rng(2)
    N = net.num_agents
    drift, v = jnp.asarray(rng.normal(size=(N, 3))), jnp.asarray(2 * rng.normal(size=(N, 3)))
    sat = fj.Saturation(1.5, "norm")
    w = loop.edges.weight

    def f(scale):
        a = loop.nonlinear(drift, w, lambda m, dr, vv: dr + sat(vv + m), (drift, scale * v))
        return jnp.sum(a**2)

    g = float(jax.grad(f)(1.0))
    h = 1e-6
    assert np.isfinite(g)
    np.testing.assert_allclose(g, (f(1.0 + h) - f(1.0 - h)) / (2 * h), rtol=1e-6)


def test_gradients_through_the_discrete_simulator():
    sc = scenario(CHAIN, "nonlinear")
    q0, p0 = (jnp.asarray(x) for x in sc.initial_state(6))
    comm = fj.Comm("delayed", delay=0.05)
    plan = _discrete.make_plan(comm, 2.0, 2)
    loop = _discrete.make_loop(sc.network)

    def loss(scale):
        g = fj.Gains(K=sc.gains.K * scale, Jbar=sc.gains.Jbar, Rbar=sc.gains.Rbar)
        return _discrete.rollout(sc.network, g, q0, p0, comm, plan, loop, save=False)["cost"]

    grad = jax.jit(jax.grad(loss))(1.0)
    loss = jax.jit(loss)  # one program for both differences
    h = 1e-5
    fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"mode": "radio"}, "`mode` must be one of"),
        ({"mode": "delayed"}, "`delay` must be a positive number of hours with mode='delayed', got None"),
        ({"mode": "delayed", "delay": -1.0}, "`delay` must be a positive"),
        ({"mode": "ideal", "delay": 0.1}, "`delay` is only used with mode='delayed'"),
        ({"mode": "sampled"}, "`sample_period` must be a positive"),
        ({"mode": "estimated", "filter_tau": 0.0}, "`filter_tau` must be a positive"),
        ({"drop_prob": 1.0}, r"`drop_prob` must be a probability in \[0, 1\), got 1.0"),
        ({"packet_period": 0.0}, "`packet_period` must be a positive"),
        ({"seed": -1}, "`seed` must be a non-negative int"),
    ],
)
def test_comm_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fj.Comm(**kwargs)


def test_other_setting_validation():
    with pytest.raises(ValueError, match="`umax` must be a positive number"):
        fj.Saturation(0.0)
    with pytest.raises(ValueError, match="`kind` must be 'axis' or 'norm', got 'box'"):
        fj.Saturation(1.0, "box")
    with pytest.raises(ValueError, match="`q_std` must be a number >= 0"):
        fj.Noise(q_std=-1.0)
    sc = scenario(CHAIN, "nonlinear")
    x0 = sc.initial_state(0)
    with pytest.raises(ValueError, match="`comm` must be a formation_jax Comm, got str"):
        fj.simulate(sc.network, x0, sc.gains, comm="delayed")
    with pytest.raises(ValueError, match="`ts` is not supported with non-ideal"):
        fj.simulate(sc.network, x0, sc.gains, ts=np.linspace(0, 1, 5), comm=fj.Comm("delayed", delay=0.1))
    with pytest.raises(ValueError, match="`dt` must be a positive number of hours"):
        fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("delayed", delay=0.1), dt=-1.0)


def test_heterogeneous_masses_match_velocities():
    """Per-agent masses M_i = m_i I: followers match their neighbours' velocities, so each
    follower's local error e_i = qt_i - qt_(i-1) obeys its own LTI system
    M_i e'' = -K e + F e' (A_i below), and the discrete simulator agrees with the adaptive one."""
    import scipy.linalg

    sc = fj.paper_sff(CHAIN, mass_spread=0.3, hetero_seed=2)
    m = np.asarray(sc.network.plant.M)[:, 0, 0]
    assert m.std() > 0.05
    x0 = sc.initial_state(7)
    traj = fj.simulate(sc.network, x0, sc.gains, t_final=4.0, num_saves=41)
    qe = np.asarray(traj.q_err)
    ve = np.asarray(traj.p_err) / m[None, :, None]  # velocity errors
    K = np.asarray(sc.gains.K)
    F = np.asarray(sc.gains.Jbar - sc.gains.Rbar)
    for i in range(1, CHAIN[0]):
        A = np.block([[np.zeros((3, 3)), np.eye(3)], [-K / m[i], F / m[i]]])
        e0 = np.concatenate([qe[0, i] - qe[0, i - 1], ve[0, i] - ve[0, i - 1]])
        want = np.stack([scipy.linalg.expm(A * t) @ e0 for t in np.asarray(traj.t)])
        got = np.concatenate([qe[:, i] - qe[:, i - 1], ve[:, i] - ve[:, i - 1]], axis=1)
        assert np.abs(got - want).max() < 1e-6 * np.abs(want).max()
    disc = fj.simulate(sc.network, x0, sc.gains, t_final=4.0, num_saves=41, comm=fj.Comm(drop_prob=1e-12))
    assert np.abs(np.asarray(disc.q) - np.asarray(traj.q)).max() < 1e-6


@settings(max_examples=50, deadline=None)
@given(k=st.floats(1.0, 100.0), r=st.floats(0.5, 100.0), tau=st.floats(1e-3, 0.5), w=st.floats(1e-3, 2e-2))
def test_estimated_link_gain_exceeds_one_for_every_gain(k, r, tau, w):
    """One estimated link on one axis: T(s) = (s^2/(tau s + 1) + r s + k) / (s^2 + r s + k) has
    |T(jw)|^2 = 1 + 2 (tau / k) (r / k + tau) w^4 + O(w^6) > 1 at low frequency, whatever k, r > 0
    (README, notebook 02): no tuning of K, Rbar removes the growth down a chain."""
    w = w * min(1.0, np.sqrt(k) / (r + 1.0), 1.0 / (10 * tau))  # stay in the low-frequency regime
    s = 1j * w
    D = s * s + r * s + k
    E = -tau * s**3 / (tau * s + 1)  # numerator - denominator, formed exactly
    excess = (2 * (np.conj(D) * E).real + abs(E) ** 2) / abs(D) ** 2  # |T|^2 - 1 without cancellation
    lead = 2 * (tau / k) * (r / k + tau) * w**4
    assert excess > 0
    np.testing.assert_allclose(excess, lead, rtol=0.1)


def test_a_sweep_of_delays_compiles_once_and_matches_separate_runs():
    """Settings are array leaves: 8 delays vmapped through one FixedStep trace (and compile)
    one program and give the numbers of 8 separately built runs on the same step."""
    sc = scenario(MESH, "nonlinear")
    q0, p0 = (jnp.asarray(x) for x in sc.initial_state(1))
    delays = np.linspace(0.025, 0.09, 8)
    model = fj.FixedStep(sc.network, fj.Comm("delayed", delay=jnp.asarray(delays)), 1.0, dt=0.005)
    traces = []

    @eqx.filter_jit
    def sweep(model, comm):
        traces.append(1)
        return eqx.filter_vmap(lambda c: model(sc.gains, q0, p0, comm=c)["loss"])(comm)

    got = np.asarray(sweep(model, model.comm))
    got2 = np.asarray(sweep(model, fj.Comm("delayed", delay=jnp.asarray(delays[::-1]))))  # new values, same program
    assert len(traces) == 1
    want = [
        float(fj.FixedStep(sc.network, fj.Comm("delayed", delay=float(h)), 1.0, dt=0.005)(sc.gains, q0, p0)["loss"])
        for h in delays
    ]
    with compilations() as compiled:  # a model built again with the same settings is not compiled again
        again = fj.FixedStep(sc.network, fj.Comm("delayed", delay=float(delays[3])), 1.0, dt=0.005)
        assert float(again(sc.gains, q0, p0)["loss"]) == want[3]
    assert compiled == []
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_allclose(got2, want[::-1], rtol=1e-12)
    assert np.ptp(got) > 1e-3 * got.mean()  # the delays matter
    # Outside the range the model was built for: a one-line error, concrete or traced.
    with pytest.raises(ValueError, match=r"`delay` 0.2 is outside \[0.025, 0.095\) h"):
        model(sc.gains, q0, p0, comm=fj.Comm("delayed", delay=0.2))
    with pytest.raises(ValueError, match="changes the run's structure"):
        model(sc.gains, q0, p0, comm=fj.Comm("delayed", delay=0.05, drop_prob=0.1))
    with pytest.raises(Exception, match="`delay` is outside the range"):
        jax.block_until_ready(sweep(model, fj.Comm("delayed", delay=jnp.full(8, 0.01))))
    # The steps split at a multiple of the delay are extra scan iterations, counted when the model
    # is built: exactly for one delay (0.0525 h = 10.5 steps: the odd multiples, 10 in 1 h), bounded
    # for a range.  A delay with more of them is refused, concrete or traced.
    assert fj.FixedStep(sc.network, fj.Comm("delayed", delay=0.0525), 1.0, dt=0.005).plan.splits == 10
    assert model.plan.splits == 41  # ceil(1 h / 0.025 h) + 1
    on_grid = fj.FixedStep(sc.network, fj.Comm("delayed", delay=0.05), 1.0, dt=0.005)
    assert on_grid.plan.splits == 0
    with pytest.raises(ValueError, match=r"`delay` 0.0525 splits 10 steps at its multiples, more than the 0"):
        on_grid(sc.gains, q0, p0, comm=fj.Comm("delayed", delay=0.0525))
    with pytest.raises(Exception, match="more multiples off the step grid"):
        jax.block_until_ready(sweep(on_grid, fj.Comm("delayed", delay=jnp.full(8, 0.0525))))
    # Packets likewise: 0.0075 h = 1.5 steps, the odd ones of 133 in 1 h.
    sampled = fj.FixedStep(sc.network, fj.Comm("sampled", sample_period=0.01), 1.0, dt=0.005)
    assert sampled.plan.splits == 0
    assert fj.FixedStep(sc.network, fj.Comm("sampled", sample_period=0.0075), 1.0, dt=0.005).plan.splits == 67
    with pytest.raises(ValueError, match=r"`sample_period` 0.0075 splits 67 steps at its multiples, more than the 0"):
        sampled(sc.gains, q0, p0, comm=fj.Comm("sampled", sample_period=0.0075))
