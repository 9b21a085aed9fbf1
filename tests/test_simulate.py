import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import formation_jax as fj

from .helpers import error_oracle, numpy_rhs, rebuild_from_local_errors, scenario


def _rel(sim, exact):
    return np.abs(sim - exact).max() / np.abs(exact).max()


@pytest.mark.parametrize("shape", [(3, 2), (4, 4, 3)])
@pytest.mark.parametrize("model", ["cw", "nonlinear"])
def test_closed_form_network_solution(shape, model):
    sc = scenario(shape, model)
    x0 = sc.initial_state(seed=3)
    traj = fj.simulate(sc.network, x0, sc.gains, num_saves=201)
    qe, pe = np.asarray(traj.q_err), np.asarray(traj.p_err)
    q_exact, p_exact = rebuild_from_local_errors(sc.graph, sc.gains, traj.t, qe[0], pe[0])
    assert _rel(qe, q_exact) < 1e-7
    assert _rel(pe, p_exact) < 1e-7
    # The same oracle applied agent by agent (docs/model.md): x_i(t) = expm(A t) x_i(0).
    direct = error_oracle(sc.gains, traj.t, np.concatenate([qe[0], pe[0]], axis=1))
    assert _rel(qe, direct[..., :3]) < 1e-7


def test_nonlinear_against_scipy():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = sc.initial_state(seed=5)
    ts = np.linspace(0.0, sc.t_final, 41)
    traj = fj.simulate(sc.network, (q0, p0), sc.gains, ts=ts, rtol=1e-9, atol=1e-9)
    rhs = numpy_rhs(sc.graph, sc.gains, fj.N0, fj.MU)
    ref = scipy.integrate.solve_ivp(
        rhs, (0, ts[-1]), np.concatenate([q0.ravel(), p0.ravel()]), method="DOP853", t_eval=ts, rtol=1e-9, atol=1e-9
    )
    assert ref.success
    N = sc.graph.num_agents
    q_ref = ref.y[: 3 * N].T.reshape(-1, N, 3)
    p_ref = ref.y[3 * N :].T.reshape(-1, N, 3)
    assert np.abs(np.asarray(traj.q) - q_ref).max() < 1e-6
    assert np.abs(np.asarray(traj.p) - p_ref).max() < 1e-6
    # The controls on the grid against the NumPy law.
    u_np = np.array(
        [
            rhs.parts(t, np.concatenate([q.ravel(), p.ravel()]))[1]
            for t, q, p in zip(ts, np.asarray(traj.q), np.asarray(traj.p))
        ]
    )
    np.testing.assert_allclose(np.asarray(traj.u), u_np, atol=1e-8)


@pytest.mark.parametrize("reduce", [True, False])
def test_long_chain_has_no_amplification(reduce):
    """c_N on a chain of 400 agents: the exact loop passes errors with gain 1, so every
    agent follows its own LTI error dynamics and c_N stays at the one-agent bound.  Both
    ways of solving the loop: in closed form (the default) and by the explicit forward
    substitution at every evaluation (``reduce=False``)."""
    sc = scenario((400,), "cw")
    net = sc.network if reduce else fj.network(sc.graph, sc.network.plant, sc.network.ref, reduce=False)
    assert net.reduced == reduce
    x0 = sc.initial_state(seed=11)
    traj = fj.simulate(net, x0, sc.gains, t_final=6.0, num_saves=301)
    qe, pe = np.asarray(traj.q_err), np.asarray(traj.p_err)
    x0e = np.concatenate([qe[0], pe[0]], axis=1)
    exact = error_oracle(sc.gains, traj.t, x0e)
    assert _rel(np.concatenate([qe, pe], axis=2), exact) < 1e-7
    A = fj.closed_loop_matrix(sc.gains)
    import scipy.linalg

    bound = max(np.linalg.norm(scipy.linalg.expm(A * t), 2) for t in np.asarray(traj.t))
    c_n = fj.amplification(traj)
    assert 1.0 <= c_n <= bound * (1 + 1e-6)
    # The far end of the chain behaves like the leader: no growth with the index.
    last = np.linalg.norm(np.concatenate([qe[:, -1], pe[:, -1]], axis=1), axis=1)
    assert last.max() <= bound * np.linalg.norm(x0e[-1]) * (1 + 1e-6)


def test_heterogeneous_generic_agents_follow_oracle():
    """A generic pH network (n = 2, non-identity M0, damping, per-agent potentials on a
    cyclic digraph): the controller cancels each agent's own model, so the oracle holds."""
    g = fj.from_edges(
        4, [(1, 0), (2, 1), (1, 2), (3, 2), (3, 0)], [[1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0], [2.0, 2.0]]
    )
    M = np.array([[2.0, 0.3], [0.3, 1.0]])
    stiff = np.array([[1.0], [2.0], [0.5], [3.0]])

    def U(q, k):
        return 0.5 * k[0] * jnp.sum(q**2) + 0.1 * q[0] ** 4

    agents = fj.mechanical(
        2, M=M, R=np.diag([0.2, 0.0]), G=np.array([[0.0, 0.4], [-0.4, 0.0]]), potential=U, potential_params=stiff
    )
    ref = lambda t: jnp.stack([jnp.sin(t), 0.5 * jnp.cos(2 * t)])  # noqa: E731
    net = fj.network(g, agents, ref)
    gains = fj.Gains(np.diag([4.0, 3.0]), np.array([[0.0, 0.5], [-0.5, 0.0]]), np.diag([3.0, 2.5]))
    q_ref, p_ref = net.reference(jnp.asarray(0.0))
    rng = np.random.default_rng(0)
    q0 = np.asarray(q_ref) + rng.normal(size=(4, 2))
    p0 = np.asarray(p_ref) + rng.normal(size=(4, 2))
    traj = fj.simulate(net, (q0, p0), gains, t_final=5.0, num_saves=51)
    x0e = np.concatenate([np.asarray(traj.q_err[0]), np.asarray(traj.p_err[0])], axis=1)
    exact = error_oracle(gains, traj.t, x0e, M=M)
    assert _rel(np.asarray(traj.q_err), exact[..., :2]) < 1e-7


def test_per_agent_gains_break_oracle_but_run():
    sc = scenario((3, 2), "cw")
    g = sc.gains
    K = np.stack([np.asarray(g.K) * (1 + 0.2 * i) for i in range(6)])
    per = fj.Gains(K, np.broadcast_to(g.Jbar, (6, 3, 3)), np.broadcast_to(g.Rbar, (6, 3, 3)))
    traj = fj.simulate(sc.network, sc.initial_state(0), per, t_final=3.0, num_saves=31)
    same = fj.simulate(sc.network, sc.initial_state(0), g, t_final=3.0, num_saves=31)
    assert np.abs(np.asarray(traj.q) - np.asarray(same.q)).max() > 1e-3
    with pytest.raises(ValueError, match="per-agent entries"):
        fj.simulate(sc.network, sc.initial_state(0), fj.Gains(K[:4], g.Jbar, g.Rbar))


def test_failed_solve_raises_clear_error():
    sc = scenario((3, 2), "nonlinear")
    with pytest.raises(fj.SimulationError, match=r"max_steps=20 reached.*last saved finite state"):
        fj.simulate(sc.network, sc.initial_state(0), sc.gains, num_saves=11, max_steps=20)


def test_bad_initial_state_rejected():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = sc.initial_state(0)
    with pytest.raises(ValueError, match=r"shape \(6, 3\)"):
        fj.simulate(sc.network, (q0[:5], p0), sc.gains)
    q0[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        fj.simulate(sc.network, (q0, p0), sc.gains)


def _loss(net, q0, p0, gains, ts):
    traj = fj.simulate(net, (q0, p0), gains, ts=ts, rtol=1e-11, atol=1e-11, save_controls=False)
    e = jnp.sum(traj.q_err**2, axis=(1, 2))
    return jnp.sum(0.5 * (e[1:] + e[:-1]) * jnp.diff(ts))


def test_gradients_against_finite_differences():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=2))
    ts = jnp.linspace(0.0, 1.5, 16)
    net, g0 = sc.network, sc.gains
    loss = jax.jit(lambda g, q, p: _loss(net, q, p, g, ts))
    val, (dg, dq, dp) = jax.jit(jax.value_and_grad(lambda g, q, p: _loss(net, q, p, g, ts), argnums=(0, 1, 2)))(
        g0, q0, p0
    )
    np.testing.assert_allclose(val, loss(g0, q0, p0), rtol=1e-12)
    rng = np.random.default_rng(0)
    S = rng.normal(size=(3, 3))
    dirs = fj.Gains(S @ S.T, S - S.T, np.diag(rng.uniform(0.5, 1.5, 3)))
    h = 1e-4
    plus = fj.Gains(*(getattr(g0, k) + h * getattr(dirs, k) for k in ("K", "Jbar", "Rbar")))
    minus = fj.Gains(*(getattr(g0, k) - h * getattr(dirs, k) for k in ("K", "Jbar", "Rbar")))
    fd = (loss(plus, q0, p0) - loss(minus, q0, p0)) / (2 * h)
    ad = sum(jnp.sum(getattr(dg, k) * getattr(dirs, k)) for k in ("K", "Jbar", "Rbar"))
    np.testing.assert_allclose(ad, fd, rtol=1e-5)
    vq, vp = rng.normal(size=q0.shape), rng.normal(size=p0.shape)
    fd_x = (loss(g0, q0 + h * vq, p0 + h * vp) - loss(g0, q0 - h * vq, p0 - h * vp)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(dq * vq) + jnp.sum(dp * vp), fd_x, rtol=1e-5)


def test_trajectory_file_format(tmp_path):
    sc = scenario((3, 2), "nonlinear")
    traj = fj.simulate(sc.network, sc.initial_state(0), sc.gains, t_final=1.0, num_saves=11)
    path = tmp_path / "out.npz"
    traj.save(path)
    data = np.load(path)
    assert set(data.files) == {"t", "q", "p", "u", "q_ref", "leaders", "shape"}
    assert data["q"].shape == data["u"].shape == data["q_ref"].shape == (11, 6, 3)
    assert data["t"].shape == (11,) and data["t"][-1] == 1.0
    assert data["leaders"].dtype == bool and data["leaders"].tolist() == [True] + [False] * 5
    assert data["shape"].tolist() == [3, 2]


def test_fused_cancellation_equals_separate_model():
    """With model = plant the vector field forms b without evaluating the cancelling
    grad U and G p terms; a distinct (equal) model object takes the general path."""
    sc = scenario((4, 4, 3), "nonlinear")
    sep = fj.network(sc.graph, fj.hill("nonlinear"), fj.gco(), model=fj.hill("nonlinear"))
    assert sc.network.exact_model and not sep.exact_model
    q, p = sc.initial_state(6)
    for t in (0.0, 1.7):
        a1, u1 = sc.network.accelerations(t, jnp.asarray(q), jnp.asarray(p), sc.gains)
        a2, u2 = sep.accelerations(t, jnp.asarray(q), jnp.asarray(p), sc.gains)
        np.testing.assert_allclose(a1, a2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(u1, u2, rtol=0, atol=1e-9)


def test_fused_tsit5_is_diffrax_tsit5():
    import diffrax

    sc = scenario((3, 2), "nonlinear")
    x0 = sc.initial_state(8)
    a = fj.simulate(sc.network, x0, sc.gains, num_saves=51, solver=diffrax.Tsit5())
    b = fj.simulate(sc.network, x0, sc.gains, num_saves=51, solver=fj.FusedTsit5())
    assert int(a.num_steps) == int(b.num_steps)
    np.testing.assert_allclose(np.asarray(b.q), np.asarray(a.q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=0, atol=1e-10)


def test_fused_tsit5_integrates_backwards_like_tsit5():
    """t1 < t0: diffrax passes negated times and a signed control; the fused stages move y by
    that signed step (they used t1 - t0 of the negated times, integrating the wrong way)."""
    import diffrax

    term = diffrax.ODETerm(lambda t, y, args: (y[1], -y[0] * (1.0 + 0.1 * jnp.sin(t))))
    out = []
    for solver in (diffrax.Tsit5(), fj.FusedTsit5()):
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=3.0,
            t1=0.0,
            dt0=None,
            y0=(jnp.asarray(1.0), jnp.asarray(0.5)),
            stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-9),
            saveat=diffrax.SaveAt(ts=jnp.linspace(3.0, 0.0, 7)),
        )
        out.append((np.asarray(sol.ys[0]), int(sol.stats["num_accepted_steps"])))
    assert out[0][1] == out[1][1]
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=0, atol=1e-12)


def test_rms_norm_is_diffraxs_norm_of_the_whole_state():
    """fj.rms_norm, the default controllers' norm: sqrt of the mean square over every element of
    the pytree (a scalar leaf too), with optimistix's zero derivative at 0; a solve with it takes
    the same steps as with diffrax's default norm."""
    import diffrax

    rng = np.random.default_rng(3)
    y = (rng.standard_normal((5, 3)), rng.standard_normal((5, 3)), np.float64(0.7))
    want = np.sqrt(np.mean(np.concatenate([np.ravel(a) for a in y]) ** 2))
    np.testing.assert_allclose(float(fj.rms_norm(jax.tree_util.tree_map(jnp.asarray, y))), want, rtol=1e-15)
    g = jax.grad(lambda a: fj.rms_norm((a, 2.0 * a)))(jnp.asarray(y[0]))
    np.testing.assert_allclose(g, y[0] * 5.0 / (30 * np.sqrt(np.mean(5.0 * y[0] ** 2 / 2))), rtol=1e-12)
    g0 = jax.grad(lambda a: fj.rms_norm((a,)))(jnp.zeros(4))
    assert np.all(np.asarray(g0) == 0.0)
    assert float(fj.rms_norm(())) == 0.0

    sc = scenario((3, 2), "nonlinear")
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=4))
    ts = jnp.asarray([0.0, 2.0])
    ours = fj.solve(sc.network, sc.gains, q0, p0, ts, solver=fj.FusedTsit5())
    default_norm = diffrax.PIDController(rtol=1e-8, atol=1e-8)
    theirs = fj.solve(sc.network, sc.gains, q0, p0, ts, solver=fj.FusedTsit5(), stepsize_controller=default_norm)
    assert int(ours[3]) == int(theirs[3])
    np.testing.assert_allclose(ours[0][-1], theirs[0][-1], rtol=0, atol=1e-11)


def test_float32_option():
    """dtype=float32 runs the solve in single precision (an option, never the default)."""
    sc = scenario((3, 2), "nonlinear")
    x0 = sc.initial_state(seed=1)
    ref = fj.simulate(sc.network, x0, sc.gains, t_final=2.0, num_saves=11, rtol=1e-9, atol=1e-9)
    single = fj.simulate(sc.network, x0, sc.gains, t_final=2.0, num_saves=11, rtol=1e-4, atol=1e-4, dtype=jnp.float32)
    assert single.q.dtype == jnp.float32 and single.u.dtype == jnp.float32
    assert np.abs(np.asarray(single.q_err) - np.asarray(ref.q_err)).max() < 5e-3
    with pytest.raises(ValueError, match="`dtype` must be float32 or float64"):
        fj.simulate(sc.network, x0, sc.gains, dtype=jnp.int32)


def test_two_point_save_grid_is_the_endpoints():
    """ts = [t0, t1] saves the endpoints without dense output (SaveAt(t0, t1)): the same
    steps and states as a finer grid's first and last points."""
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(seed=4))
    two = fj.solve(sc.network, sc.gains, q0, p0, jnp.asarray([0.0, 2.0]))
    five = fj.solve(sc.network, sc.gains, q0, p0, jnp.linspace(0.0, 2.0, 5))
    assert two[0].shape == (2, 6, 3) and int(two[3]) == int(five[3])
    for k in (0, 1):
        np.testing.assert_allclose(two[k][0], five[k][0], rtol=0, atol=0)
        np.testing.assert_allclose(two[k][-1], five[k][-1], rtol=1e-12, atol=1e-12)
