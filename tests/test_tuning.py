import json
import logging
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_jax as fj
from tuning import best_identical_gains, expected_loss, loss_matrix, params
from tuning._tune import TuneConfig, most_square_mesh, tune
from tuning.objective import _STEP_TIMES, Objective, _solve
from tuning.optimize import run as optimize_run
from tuning.surrogate import hinf_ratio

from .helpers import numpy_rhs, scenario

# One small configuration shared by the run-level tests (compiled once).
SMALL = dict(mesh=(3, 2), steps=4, batch=2, val_batch=2, horizon=2.0, val_every=2, lr=0.05)


def test_loss_matches_independent_scipy_trapezoid():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = sc.initial_states(7, 2)
    T = sc.t_final
    obj = Objective(sc.network, T, rho=1e-2, rtol=1e-10, atol=1e-10, max_steps=100_000)
    loss = float(jax.jit(lambda g, q, p: obj(g, q, p))(sc.gains, jnp.asarray(q0), jnp.asarray(p0)))
    rhs = numpy_rhs(sc.graph, sc.gains, fj.N0, fj.MU)
    # Simpson's rule on a fine grid where the fast modes live (rates up to ~83 /h in |u|^2), coarser
    # later; each piece has an even number of intervals.
    pieces = (np.linspace(0, 0.6, 6001), np.linspace(0.6, T, 1501))
    vals = []
    for b in range(2):
        sol = scipy.integrate.solve_ivp(
            rhs,
            (0, T),
            np.concatenate([q0[b].ravel(), p0[b].ravel()]),
            method="DOP853",
            rtol=1e-9,  # the loss to 3e-11 of itself (1e-11: 3e-15, twice the right-hand sides)
            atol=1e-9,
            dense_output=True,
        )
        assert sol.success
        total = 0.0
        for grid in pieces:
            ys = sol.sol(grid)
            f = np.empty(grid.size)
            for k, t in enumerate(grid):
                _, u, uff, qref = rhs.parts(t, ys[:, k])
                q = ys[:18, k].reshape(6, 3)
                f[k] = np.sum((q - qref) ** 2) + 1e-2 * np.sum((u - uff) ** 2)
            total += scipy.integrate.simpson(f, x=grid)
        vals.append(total / (6 * T))
    assert loss == pytest.approx(np.mean(vals), rel=1e-6)
    # The closed form of identical gains (tuning.loss_matrix): (1 / (N T)) sum_i x_i(0)^T W x_i(0),
    # exact for the CW model, 1e-6 off for the nonlinear one at 1 km.
    W = loss_matrix(sc.gains, T)
    x = np.concatenate([q0 - sc.reference_state(0.0)[0], p0 - sc.reference_state(0.0)[1]], axis=-1)
    assert loss == pytest.approx(np.einsum("bni,ij,bnj->", x, W, x) / (x.shape[0] * x.shape[1] * T), rel=1e-5)


@pytest.mark.slow  # ~10 s: one more compiled loss (the CW network)
def test_cw_loss_is_the_closed_form_exactly():
    sc = fj.paper_sff((3, 2), model="cw")
    q0, p0 = sc.initial_states(7, 2)
    obj = Objective(sc.network, sc.t_final, rtol=1e-10, atol=1e-10, max_steps=100_000)
    loss = float(jax.jit(lambda g, q, p: obj(g, q, p))(sc.gains, jnp.asarray(q0), jnp.asarray(p0)))
    W = loss_matrix(sc.gains, sc.t_final)
    x = np.concatenate([q0 - sc.reference_state(0.0)[0], p0 - sc.reference_state(0.0)[1]], axis=-1)
    assert loss == pytest.approx(np.einsum("bni,ij,bnj->", x, W, x) / (12 * sc.t_final), rel=1e-8)


def test_expected_loss_is_the_mean_over_the_initial_states():
    """tuning.expected_loss = tr(W Sigma) / T against the mean of the closed form over 25600
    agents' draws of docs/model.md (within 3 standard errors), for two gain sets."""
    sc = fj.paper_sff((8, 8))
    q0, p0 = sc.initial_states(1, 400)
    q_ref, p_ref = (np.asarray(a) for a in sc.reference_state(0.0))
    x = np.concatenate([q0 - q_ref, p0 - p_ref], axis=-1).reshape(-1, 6)
    g = sc.gains
    for gains in (g, fj.Gains(1.7 * np.asarray(g.K), 0.6 * np.asarray(g.Jbar), 1.3 * np.asarray(g.Rbar))):
        per = np.einsum("ki,ij,kj->k", x, loss_matrix(gains), x) / fj.orbit_period()
        assert abs(expected_loss(gains) - per.mean()) < 3 * per.std() / np.sqrt(per.size)
    assert expected_loss(g, alpha=2.0) == pytest.approx(4 * expected_loss(g), rel=1e-12)
    per_agent = fj.Gains(*(np.broadcast_to(getattr(g, k), (4, 3, 3)) for k in ("K", "Jbar", "Rbar")))
    with pytest.raises(ValueError, match="`gains` must be identical"):
        expected_loss(per_agent)
    with pytest.raises(ValueError, match="`horizon` must be a positive number of hours, got -1"):
        expected_loss(g, horizon=-1)


def test_loss_matrix_against_scipy_lyapunov_and_expm():
    """loss_matrix (JAX: the Lyapunov equation as a Kronecker system, jax.scipy's expm) against
    SciPy's Bartels-Stewart solver and expm on fj.closed_loop_matrix / control_deviation_matrix."""
    plant = fj.hill("cw")
    g = fj.paper_gains()
    other = fj.Gains(np.diag([3.0, 5.0, 8.0]), g.Jbar, 2 * g.Rbar)
    for gains, T, rho in ((g, fj.orbit_period(), 1e-2), (other, 2.0, 0.3)):
        A = fj.closed_loop_matrix(gains, plant.M)
        C = fj.control_deviation_matrix(gains, plant)
        Q = np.diag([1.0, 1, 1, 0, 0, 0]) + rho * C.T @ C
        W_inf = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
        E = scipy.linalg.expm(A * T)
        np.testing.assert_allclose(loss_matrix(gains, T, rho), W_inf - E.T @ W_inf @ E, rtol=1e-10, atol=1e-12)


def test_best_identical_gains_is_the_minimum():
    """tuning.best_identical_gains: a stationary point of expected_loss that no identical gains
    near it or far from it beat, the same from another start, and feasible."""
    best = best_identical_gains()
    assert best.grad_norm < 1e-8 and best.feasibility.ok
    assert best.loss == pytest.approx(expected_loss(best.gains), rel=1e-12)
    assert best.loss < 0.7 * expected_loss(fj.paper_gains())
    par = params.shared(3)
    theta = par.theta(best.gains)
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1e-1, 1.0):
        for _ in range(8):
            g = par.gains(theta + scale * rng.normal(size=theta.shape))
            other = expected_loss(fj.Gains(*(np.asarray(getattr(g, k)) for k in ("K", "Jbar", "Rbar"))))
            assert other > best.loss
    start = fj.Gains(2 * np.eye(3), np.zeros((3, 3)), 0.5 * np.eye(3))
    assert best_identical_gains(start=start).loss == pytest.approx(best.loss, rel=1e-10)
    with pytest.raises(ValueError, match="fail the checks .* < `margin_floor` 10.0"):
        best_identical_gains(margin_floor=10.0)
    with pytest.raises(ValueError, match="`steps` must be an integer >= 1, got 0"):
        best_identical_gains(steps=0)
    per_agent = fj.Gains(*(np.broadcast_to(getattr(start, k), (4, 3, 3)) for k in ("K", "Jbar", "Rbar")))
    with pytest.raises(ValueError, match="`start` must be identical 3 x 3 gains"):
        best_identical_gains(start=per_agent)


@pytest.mark.slow  # ~10 s: the default tuning run
def test_default_run_ends_within_one_percent_of_the_optimum():
    """The default run (`python -m tuning.optimize --agents 64`: mesh 8 x 8, 4 training draws)
    converges to identical gains whose expected loss is within 1 % of the best identical gains'."""
    res = tune(TuneConfig())
    assert res.stopped == "converged" and res.feasibility.ok
    assert res.expected["final"] <= 1.01 * res.expected["best"]
    assert res.expected["best"] == pytest.approx(best_identical_gains(model="nonlinear").loss, rel=1e-12)


def test_loss_gradient_against_finite_differences():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = (jnp.asarray(a) for a in sc.initial_states(1, 2))
    obj = Objective(sc.network, 1.5, rtol=1e-11, atol=1e-11, max_steps=20_000)
    par = params.shared()
    f = jax.jit(lambda th: obj(par.gains(th), q0, p0))
    th0 = jnp.asarray(par.theta(sc.gains))
    g = jax.jit(jax.grad(lambda th: obj(par.gains(th), q0, p0)))(th0)
    v = np.random.default_rng(3).normal(size=th0.shape)
    h = 1e-5
    fd = (f(th0 + h * v) - f(th0 - h * v)) / (2 * h)
    assert float(jnp.dot(g, v)) == pytest.approx(float(fd), rel=1e-5)


def _per_agent_damping(sc):
    """The paper's network with per-agent damping R_i and a per-agent scale of mu (closed form still)."""
    rng = np.random.default_rng(5)
    N = sc.graph.num_agents
    plant = sc.network.plant
    R = 0.05 * rng.uniform(0.5, 1.5, (N, 1, 1)) * np.eye(3)
    theta = jnp.asarray(rng.uniform(0.9, 1.1, N))
    plant = fj.Agents(M=plant.M, R=R, G=plant.G, potential=plant.potential, potential_params=theta)
    return fj.network(sc.graph, plant, sc.network.ref)


@pytest.mark.parametrize("case", ["paper", "per-agent damping"])
def test_closed_form_adjoint_equals_checkpoint_adjoint(case):
    """The closed-form reverse pass is the same gradient as diffrax's checkpointed one, wrt the
    gains and the initial states, over a batch (vmap) and several blocks of steps; with shared
    G and R (folded into the stage maps) and with per-agent R and potential parameters."""
    sc = scenario((3, 2), "nonlinear")
    net = sc.network if case == "paper" else _per_agent_damping(sc)
    q0, p0 = (jnp.asarray(a) for a in sc.initial_states(2, 2))
    objs = {a: Objective(net, 2.0, rtol=1e-8, atol=1e-8, adjoint=a) for a in ("closed-form", "checkpoint")}
    assert objs["closed-form"].closed_form(sc.gains) and not objs["checkpoint"].closed_form(sc.gains)
    assert Objective(net, 2.0).closed_form(sc.gains)  # the default where it applies
    sol = _solve(net, sc.gains, q0[0], p0[0], 2.0, 1e-2, 1e-8, 1e-8, 4096, saveat=_STEP_TIMES)
    steps = int(np.isfinite(np.asarray(sol.ts[1])).sum())
    assert steps > 2 * 64 and steps % 64  # blocks of 64 steps here: two full ones and a partial one
    out = {}
    for a, obj in objs.items():
        vg = jax.jit(jax.value_and_grad(lambda g, q, p, obj=obj: obj(g, q, p), argnums=(0, 1, 2)))
        out[a] = vg(sc.gains, q0, p0)
    (v1, g1), (v2, g2) = out["closed-form"], out["checkpoint"]
    assert float(v1) == pytest.approx(float(v2), rel=1e-14)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        assert np.abs(np.asarray(b)).max() > 0
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(np.asarray(b)).max())


def test_closed_form_adjoint_refuses_what_it_does_not_cover():
    sc = scenario((3, 2), "nonlinear")
    with pytest.raises(ValueError, match="`adjoint` must be one of"):
        Objective(sc.network, 1.0, adjoint="backsolve")
    per_agent = params.per_agent().gains(params.per_agent().theta(sc.gains, 6))
    with pytest.raises(ValueError, match="needs the loop in closed form"):
        Objective(sc.network, 1.0, adjoint="closed-form").closed_form(per_agent)
    assert not Objective(sc.network, 1.0).closed_form(per_agent)  # auto falls back to checkpoints
    assert not Objective(sc.network, 1.0, checkpoints=8).closed_form(sc.gains)  # as asked
    with pytest.raises(ValueError, match="`checkpoints` \\(8\\) applies to adjoint='checkpoint' only"):
        Objective(sc.network, 1.0, checkpoints=8, adjoint="closed-form")
    q0, p0 = (jnp.asarray(a) for a in sc.initial_states(2, 1))
    obj = Objective(sc.network, 0.2, rtol=1e-6, atol=1e-6)
    # The network's arrays differentiated (eqx.filter_grad differentiates every float array).
    with pytest.raises(ValueError, match="holds the network fixed"):
        eqx.filter_grad(lambda o: o(sc.gains, q0, p0))(obj)


def test_parameterisation_round_trip():
    par = params.shared()
    g = fj.paper_gains()
    back = par.gains(par.theta(g))
    for k in ("K", "Jbar", "Rbar"):
        np.testing.assert_allclose(getattr(back, k), getattr(g, k), atol=1e-12)
    field = params.field(fj.mesh((3, 4)), degree=2)
    th = field.theta(g)
    assert th.shape == (6, par.size)  # 1 + 2 + 3 monomials in 2-D, degree <= 2
    fg = field.gains(th)
    assert fg.K.shape == (12, 3, 3)
    np.testing.assert_allclose(fg.K, np.broadcast_to(g.K, (12, 3, 3)), atol=1e-12)
    pa = params.per_agent()
    assert pa.theta(g, 5).shape == (5, par.size)
    with pytest.raises(ValueError, match="at or below the floor"):
        params.shared(floor=10.0).theta(g)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-6, 6, allow_nan=False), min_size=15, max_size=15))
def test_parameterisation_is_pd_and_skew(values):
    par = params.shared()
    g = par.gains(np.asarray(values))
    K, J, R = (np.asarray(getattr(g, k)) for k in ("K", "Jbar", "Rbar"))
    assert np.linalg.eigvalsh(K).min() > 0 and np.linalg.eigvalsh(R).min() > 0
    np.testing.assert_allclose(K, K.T, atol=0)
    np.testing.assert_allclose(J, -J.T, atol=0)
    # Validating construction accepts it, and it round-trips.
    fj.Gains(K, J, R)
    np.testing.assert_allclose(par.gains(par.theta(g)).K, K, rtol=1e-9, atol=1e-9)


def test_surrogate_agrees_with_eigenvalue_margin():
    g = fj.paper_gains()
    assert 0.9 < float(hinf_ratio(g)) < 1.0  # paper gains: feasible, near the edge
    weak = fj.Gains(g.K, g.Jbar, np.diag([2.0, 2.0, 2.0]))
    assert float(hinf_ratio(weak)) > 1.0 and fj.contractivity_margin(weak)[0] == 0.0


def test_checkpoints_sized_to_memory():
    sc = scenario((3, 2), "nonlinear")
    obj = Objective(sc.network, 1.0, max_steps=4096)
    assert obj.num_checkpoints(100) == 1024  # small states: capped
    assert obj.num_checkpoints(2 * 1_000_000 * 3) == 16  # huge states: floor
    mid = obj.num_checkpoints(2 * 65536 * 3)
    assert 16 < mid < 1024 and mid * 64 * 2 * 65536 * 3 <= 2**30
    assert Objective(sc.network, 1.0, checkpoints=7).num_checkpoints(100) == 7
    assert Objective(sc.network, 1.0, max_steps=100).num_checkpoints(100) == 100


def test_most_square_mesh():
    assert most_square_mesh(64) == (8, 8)
    assert most_square_mesh(12) == (3, 4)
    assert most_square_mesh(7) == (1, 7)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    cfg = TuneConfig(**SMALL)
    return cfg, out, tune(cfg, out_dir=out)


def test_every_iterate_feasible_and_outputs(small_run):
    cfg, out, res = small_run
    assert cfg.method == "lbfgs" and len(res.history) == cfg.steps + 1
    for row in res.history:
        if row["accepted"]:
            assert row["margin"] >= cfg.margin_floor and row["abscissa"] < 0
    # L-BFGS's line search accepts a step only if it lowers the training loss.
    losses = [r["loss"] for r in res.history if r["accepted"]]
    assert all(b < a for a, b in zip(losses, losses[1:]))
    assert res.feasibility.ok
    assert res.loss_final <= res.loss_initial
    assert os.path.exists(os.path.join(out, "history.csv"))


def test_resume_equals_uninterrupted(small_run, tmp_path):
    cfg, _, full = small_run
    out = str(tmp_path)
    part = tune(cfg, out_dir=out, stop_after=2)
    assert len(part.history) == 3  # start + 2 steps: it stopped early
    resumed = tune(cfg, out_dir=out, resume=True)
    np.testing.assert_array_equal(resumed.theta, full.theta)
    assert resumed.loss_final == full.loss_final
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in full.history]


def test_adam_run_resumes_equal_to_uninterrupted(tmp_path):
    """``method="adam"``: its own checkpoint structure (optax's Adam state) resumes exactly too, and
    a stored configuration without a method (written before it was a setting) reads as Adam's."""
    cfg = TuneConfig(**SMALL, method="adam")
    assert cfg.window == 20 and TuneConfig(**SMALL).window == 5
    full = tune(cfg)
    part = tune(cfg, out_dir=str(tmp_path), stop_after=2)
    assert len(part.history) == 3
    resumed = tune(cfg, out_dir=str(tmp_path), resume=True)
    np.testing.assert_array_equal(resumed.theta, full.theta)
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in full.history]
    stored = cfg.to_json()
    del stored["method"]
    assert TuneConfig.from_json(stored) == cfg
    with pytest.raises(ValueError, match="`method` must be 'lbfgs' or 'adam', got 'sgd'"):
        TuneConfig(method="sgd")


def _quadratic(par, theta_star, cond=100.0):
    """A loss 0.5 (theta - theta*)^T A (theta - theta*) with A of condition number ``cond``."""
    P = theta_star.size
    Q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(P, P)))
    A = jnp.asarray(Q @ np.diag(np.geomspace(1.0, cond, P)) @ Q.T)
    return jax.jit(jax.value_and_grad(lambda th: 0.5 * (th - theta_star) @ A @ (th - theta_star)))


def test_lbfgs_finds_a_known_minimum_and_keeps_every_iterate_feasible():
    """guarded_lbfgs on a quadratic whose minimum (feasible gains) is known: it gets there to 1e-6
    in 60 steps;
    with the minimum outside the feasible set every accepted iterate stays feasible and the run
    stalls at the boundary instead of crossing it."""
    from tuning import stalled
    from tuning.optimizer import check_feasible, guarded_lbfgs

    par = params.shared(3)
    g = fj.paper_gains()
    start = jnp.asarray(par.theta(g))
    target = jnp.asarray(par.theta(fj.Gains(1.5 * g.K, g.Jbar, 1.3 * g.Rbar)))
    assert check_feasible(par.gains(target), 1e-3).ok
    tuner = guarded_lbfgs(_quadratic(par, target), par.gains, margin_floor=1e-3)
    state, history = tuner.init(start), []
    for _ in range(60):
        state, info = tuner.update(state)
        history.append(dict(step=int(state.step), loss=info.loss, accepted=int(info.accepted), shrinks=info.shrinks))
        assert info.accepted and (len(history) == 1 or info.loss < history[-2]["loss"])
    assert float(jnp.max(jnp.abs(state.theta - target))) < 1e-6, state.theta - target
    # The minimum where Rbar is too small for the contractivity margin: the guard holds the iterate.
    weak = jnp.asarray(par.theta(fj.Gains(g.K, g.Jbar, 0.3 * g.Rbar)))
    assert not check_feasible(par.gains(weak), 1e-3).ok
    tuner = guarded_lbfgs(_quadratic(par, weak), par.gains, margin_floor=1e-3)
    state, history = tuner.init(start), [dict(step=0, loss=float(tuner.init(start).loss), accepted=1, shrinks=0)]
    for _ in range(200):
        state, info = tuner.update(state)
        history.append(dict(step=int(state.step), loss=info.loss, accepted=int(info.accepted), shrinks=info.shrinks))
        assert info.feasibility.ok and info.feasibility.margin >= 1e-3
        if stalled(history):
            break
    assert stalled(history) and history[-1]["loss"] < 0.5 * history[0]["loss"]
    assert check_feasible(par.gains(state.theta), 1e-3).margin < 2e-3  # it went to the boundary


def test_lbfgs_line_search_by_loss_alone_takes_the_same_steps_with_one_gradient_each():
    """guarded_lbfgs(value=...): candidates tried by their loss alone give the same iterates as
    candidates tried with their gradient, and the gradient is taken once per accepted step."""
    from tuning.optimizer import guarded_lbfgs

    par = params.shared(3)
    g = fj.paper_gains()
    start = jnp.asarray(par.theta(g))
    target = jnp.asarray(par.theta(fj.Gains(1.5 * g.K, g.Jbar, 1.3 * g.Rbar)))
    steep = _quadratic(par, target, cond=1e3)  # unit steps overshoot: the line search backtracks

    def vg(th):
        v, grad = steep(th)
        return 50.0 * v, 50.0 * grad

    calls = {"vg": 0, "v": 0}

    def counted_vg(th):
        calls["vg"] += 1
        return vg(th)

    def value(th):
        calls["v"] += 1
        return vg(th)[0]

    runs = []
    for kw in ({}, {"value": value}):
        tuner = guarded_lbfgs(counted_vg, par.gains, margin_floor=1e-3, **kw)
        calls.update(vg=0, v=0)
        state, infos = tuner.init(start), []
        for _ in range(25):
            state, info = tuner.update(state)
            infos.append(info)
        runs.append((state.theta, [i.shrinks for i in infos], [i.accepted for i in infos], dict(calls)))
    (th0, sh0, acc0, c0), (th1, sh1, acc1, c1) = runs
    assert sh0 == sh1 and acc0 == acc1 and sum(sh0) > 0, sh0
    np.testing.assert_array_equal(np.asarray(th0), np.asarray(th1))
    assert c1["vg"] == 1 + sum(acc1) < c0["vg"] and c1["v"] > 0  # init + one per accepted step


def test_convergence_criterion():
    """converged(): the training loss fell by at most tol (relative) over the last window steps,
    each accepted at its full length."""
    from tuning import converged

    def hist(losses, shrinks=None, accepted=None):
        n = len(losses)
        shrinks = shrinks or [0] * n
        accepted = accepted or [1] * n
        return [
            dict(step=k, loss=v, accepted=a, shrinks=s) for k, (v, s, a) in enumerate(zip(losses, shrinks, accepted))
        ]

    flat = [1.0, 0.5, 0.4, 0.3999, 0.39985, 0.3998]
    assert converged(hist(flat), window=3, tol=1e-3)  # 0.4 -> 0.3998: 5.0e-4 of 0.3998
    assert not converged(hist(flat), window=3, tol=4e-4)
    assert not converged(hist(flat), window=4, tol=1e-3)  # 0.5 -> 0.3998: 0.2506
    assert converged(hist(flat), window=4, tol=0.26)
    assert not converged(hist(flat), window=6, tol=1.0)  # the window is longer than the run
    assert converged(hist([1.0, 0.5, 0.5001, 0.5002]), window=2, tol=0.0)  # a rise is no fall
    assert not converged(hist(flat, shrinks=[0, 0, 0, 1, 0, 0]), window=3, tol=1e-3)  # a guard shrank a step
    assert not converged(hist(flat, accepted=[1, 1, 1, 1, 0, 1]), window=3, tol=1e-3)  # one was refused
    assert converged(hist(flat, shrinks=[0, 0, 1, 0, 0, 0]), window=3, tol=1e-3)  # before the window
    # L-BFGS: its line search shortens steps as a matter of course.
    assert converged(hist(flat, shrinks=[0, 0, 0, 1, 0, 0]), window=3, tol=1e-3, full_steps=False)
    assert not converged(hist(flat, accepted=[1, 1, 1, 1, 0, 1]), window=3, tol=1e-3, full_steps=False)
    from tuning import stalled

    assert stalled(hist(flat, accepted=[1, 1, 1, 1, 0, 0]))  # two refusals in a row
    assert not stalled(hist(flat, accepted=[1, 1, 1, 0, 1, 0]))
    with pytest.raises(ValueError, match="`tol` must be >= 0"):
        TuneConfig(tol=-1.0)
    # A run that stops before its step limit ends the progress bar's line once.
    import io

    from tuning.optimize import Progress

    stream = io.StringIO()
    bar = Progress(4, stream=stream)
    bar(2, 4, dict(loss=0.5, margin=0.1, step_time=0.1, accepted=1))
    assert stream.getvalue().startswith("\rstep    2/4 [") and not stream.getvalue().endswith("\n")
    bar.close()
    bar.close()
    assert stream.getvalue().endswith("\n") and stream.getvalue().count("\n") == 1


def test_infeasible_start_rejected():
    g = fj.paper_gains()
    weak = fj.Gains(g.K, g.Jbar, np.diag([0.5, 0.5, 0.5]))
    with pytest.raises(ValueError, match="starting gains are infeasible.*contractivity margin 0"):
        tune(TuneConfig(**SMALL), start_gains=weak)


def test_step_compiles_once(small_run, caplog):
    from tuning._tune import _problem

    prob = _problem(TuneConfig(**SMALL))
    state = prob.tuner.init(prob.theta0())
    state, _ = prob.tuner.update(state)  # first step: may compile the optax update
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        caplog.clear()
        state, info = prob.tuner.update(state)
        jax.block_until_ready(state.theta)
    compiles = [r for r in caplog.records if "Compiling" in r.getMessage()]
    assert info.accepted and compiles == []
    # Positive control: the same capture does see a fresh compilation.
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        jax.jit(lambda x: x * 3.0 + 1.0)(jnp.ones(7)).block_until_ready()
    assert any("Compiling" in r.getMessage() for r in caplog.records)


def _small_cli(steps, val_every):
    """CLI arguments of a tiny tuning run (3x2 mesh, 2-hour horizon)."""
    return [
        "--mesh",
        "3x2",
        "--steps",
        str(steps),
        "--batch",
        "2",
        "--val-batch",
        "2",
        "--horizon",
        "2",
        "--val-every",
        str(val_every),
        "--lr",
        "0.05",
    ]


def test_cli_writes_gains_and_replays(tmp_path, capsys):
    out = tmp_path / "run"
    code = optimize_run([*_small_cli(steps=4, val_every=2), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    data = json.loads((out / "gains.json").read_text())
    for key in (
        "K",
        "Jbar",
        "Rbar",
        "loss_initial",
        "loss_final",
        "hurwitz_abscissa",
        "contractivity_margin",
        "mesh",
        "rho",
        "seeds",
        "command",
    ):
        assert key in data
    assert data["mesh"] == [3, 2] and data["loss_final"] <= data["loss_initial"]
    assert (out / "tuning.png").stat().st_size > 10_000
    rows = (out / "history.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 1 + 4
    assert data["stopped"] == "step limit" and data["steps_run"] == data["step_limit"] == 4
    assert data["convergence"] == {"tol": 1e-3, "window": 5} and data["method"] == "lbfgs"
    assert data["barrier_weight"] == pytest.approx(data["loss_initial"] / 60, rel=0.5)  # of the training loss
    printed = capsys.readouterr().out
    assert "stopped at the step limit (4 steps), not converged" in printed
    # Shared gains in the paper's setting: the closed-form expected loss against the optimum's.
    e = data["expected_loss"]
    best = best_identical_gains(horizon=2.0, model="nonlinear").loss
    assert e["best"] == pytest.approx(best, rel=1e-12) and e["start"] > e["final"] > best
    assert f"these are {100 * (e['final'] / best - 1):.2f} % above the optimum" in printed
    # A loose test stops the same run as soon as its window is full: 2 steps of the 4.
    done = tmp_path / "converged"
    args = [*_small_cli(steps=4, val_every=2), "--method", "adam", "--tol", "10", "--window", "2"]
    code = optimize_run([*args, "--out", str(done)])
    assert code == 0
    assert "converged after 2 steps" in capsys.readouterr().out
    data = json.loads((done / "gains.json").read_text())
    assert data["stopped"] == "converged" and data["steps_run"] == 2 and data["step_limit"] == 4
    assert data["method"] == "adam"
    assert len((done / "history.csv").read_text().strip().splitlines()) == 1 + 1 + 2
    assert optimize_run([*_small_cli(steps=4, val_every=2), "--window", "0"]) == 2
    assert "`window` must be >= 1, got 0" in capsys.readouterr().err
    from formation_jax.simulate import run as simulate_run

    assert simulate_run(["--gains", str(out / "gains.json"), "--t-final", "1", "--num-saves", "5"]) == 0
    assert optimize_run(["--resume", str(tmp_path / "nowhere")]) == 2
    assert "no config.json" in capsys.readouterr().err


@pytest.mark.slow  # ~100 s: two CLI processes; test_resume_equals_uninterrupted covers resume in process
def test_cli_killed_then_resumed_equals_uninterrupted(tmp_path):
    """SIGKILL mid-run (no cleanup at all), then --resume: same gains.json numbers."""
    import signal
    import subprocess
    import sys
    import time

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root)
    args = [*_small_cli(steps=6, val_every=3), "--no-plot"]
    base = [sys.executable, "-m", "tuning.optimize"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert (
        subprocess.run(
            [*base, *args, "--out", str(full)], env=env, cwd=root, capture_output=True, timeout=600
        ).returncode
        == 0
    )
    proc = subprocess.Popen(
        [*base, *args, "--out", str(part)], env=env, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    hist = part / "history.csv"
    deadline = time.time() + 300
    while time.time() < deadline and (not hist.exists() or len(hist.read_text().splitlines()) < 4):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(hist.read_text().splitlines()) - 2  # header and the start row
    assert 1 <= done < 6, "the run was not interrupted mid-way"
    assert not (part / "gains.json").exists()
    res = subprocess.run([*base, "--resume", str(part)], env=env, cwd=root, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    a = json.loads((full / "gains.json").read_text())
    b = json.loads((part / "gains.json").read_text())
    for k in ("K", "Jbar", "Rbar", "loss_final", "loss_initial", "best_step"):
        assert a[k] == b[k]


def test_cli_rejects_bad_numbers(capsys):
    assert optimize_run(["--batch", "0", "--out", "/nonexistent/never"]) == 2
    assert "`batch` must be >= 1, got 0" in capsys.readouterr().err


def test_gain_study_transfers_gains_to_a_bigger_mesh_without_retuning():
    """tuning.gain_study.transfer: a field is its polynomial at the big mesh's z, per-agent gains
    are the nearest small agent's, shared gains stay; where the two meshes share a point (z = a/7
    on 8 x 8 and 9a/63 on 64 x 64) the big agent has exactly the small agent's gains."""
    from types import SimpleNamespace

    from tuning.gain_study import transfer

    small, big = fj.paper_sff((8, 8)), fj.paper_sff((64, 64))
    rng = np.random.default_rng(3)
    zs, zb = small.graph.coordinates(), big.graph.coordinates()
    same = [int(np.flatnonzero(np.all(np.isclose(zb, z), axis=1))[0]) for z in zs]  # big agent at each small z
    for kind, par in (("field", params.field(small.graph, 1)), ("per_agent", params.per_agent())):
        theta = par.theta(small.gains, num_agents=64) + 0.1 * rng.normal(size=par.shape(64))
        res = SimpleNamespace(config=TuneConfig(gains_kind=kind), gains=par.gains(theta), theta=theta, scenario=small)
        out = transfer(res, big)
        for k in ("K", "Jbar", "Rbar"):
            b, s = np.asarray(getattr(out, k)), np.asarray(getattr(res.gains, k))
            assert b.shape == (4096, 3, 3)
            np.testing.assert_allclose(b[same], s, rtol=1e-12, atol=1e-12)
        if kind == "per_agent":  # every big agent carries some small agent's gains, the nearest
            K = np.asarray(out.K)[:, 0, 0]
            nearest = np.argmin(((zb[:, None] - zs[None]) ** 2).sum(-1), axis=1)
            assert np.array_equal(K, np.asarray(res.gains.K)[nearest, 0, 0])
    res = SimpleNamespace(config=TuneConfig(), gains=small.gains, theta=None, scenario=small)
    assert transfer(res, big) is small.gains


def test_gain_study_cli_rejects_bad_numbers(capsys):
    from tuning.gain_study import run as study_run

    assert study_run(["--eval-batch", "0"]) == 2
    assert "--eval-batch must be >= 1, got 0" in capsys.readouterr().err


def test_lag_loss_is_the_circle_s_closed_form():
    """tuning.gain_study.lag_loss against its closed form for the paper's reference, a circle of
    radius d = 5 km at the rate n0: at depth k the error is 2 d^2 (1 - cos(n0 k H)) for t >= k H and
    2 d^2 (1 - cos(n0 t)) before (the held q_r(0))."""
    from tuning.gain_study import lag_loss

    sc = fj.paper_sff((8, 8))
    T, H, d = sc.t_final, 0.05, 5.0
    n0 = 2 * np.pi / T
    s = np.asarray(sc.graph.levels) * H
    closed = np.mean(2 * d**2 * ((1 - np.cos(n0 * s)) * (T - s) + s - np.sin(n0 * s) / n0)) / T
    assert lag_loss(sc, H) == pytest.approx(closed, rel=1e-6)
    assert lag_loss(fj.paper_sff((16,)), H) > lag_loss(fj.paper_sff((4,)), H)  # deeper chains lag more
    with pytest.raises(ValueError, match="`delay` must be > 0 hours, got 0"):
        lag_loss(sc, 0.0)


def test_a_run_whose_best_identical_gains_are_infeasible_reports_without_the_comparison():
    """On a 1 h horizon the least expected loss is at gains that fail the checks: the run's report
    keeps its own expected losses and says why there is no optimum, instead of raising after the run."""
    from tuning._tune import _expected_losses

    sc = fj.paper_sff((2, 2))
    e = _expected_losses(TuneConfig(mesh=(2, 2), horizon=1.0), sc.gains, sc.gains, 1.0)
    assert e["best"] is None and "fail the checks" in e["best_note"]
    assert e["start"] == e["final"] > 0


def test_a_per_agent_gains_file_is_refused_where_it_does_not_fit(tmp_path, capsys):
    """A gains file of per-agent gains (4 agents) is read per agent: the tuner's `--start` refuses
    it for shared gains and for a mesh of another size, the sweep for sizes other than its own,
    each in one line naming the flag, before anything is written."""
    from formation_jax import scalability

    path = tmp_path / "per.json"
    fj.save_gains(path, fj.paper_sff((2, 2), gain_spread=0.2).gains)
    cases = [
        (optimize_run, ["--mesh", "2x2", "--start", str(path)], "--start: "),  # --gains-kind shared
        (optimize_run, ["--mesh", "3x2", "--gains-kind", "per_agent", "--start", str(path)], "the network has 6"),
        (scalability.run, ["--sizes", "4,16", "--gains", str(path)], "--sizes must then all be 4, got 4,16"),
    ]
    for cli, argv, msg in cases:
        out = tmp_path / "never"
        assert cli([*argv, "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert err.strip().count("\n") == 0 and msg in err, (argv, err)
        assert not out.exists() or not any(out.iterdir()), argv


@pytest.mark.slow  # two whole robust tuning runs at the command's defaults, about 70 s
@pytest.mark.parametrize("setting", [dict(comm="delayed", delay=0.05), dict(comm="estimated", filter_tau=0.05)])
def test_robust_tuning_converges_to_a_loss_that_holds_on_fresh_states(setting):
    """`python -m tuning.optimize --agents 64` in a robust setting (its defaults) converges, and the
    validation loss it reports is within 15 % of the same gains' loss on 8 fresh initial states
    (seeds neither of training nor of validation, `tuning.gain_study.evaluate`); the tuned gains
    beat the paper's there."""
    from tuning.gain_study import evaluate

    res = tune(TuneConfig(mesh=(8, 8), **setting))
    assert res.stopped == "converged"
    fresh = evaluate(res.scenario, res.gains, setting, batch=8)
    paper = evaluate(res.scenario, res.scenario.gains, setting, batch=8)
    assert abs(fresh["loss"] / res.loss_final - 1) <= 0.15, (fresh["loss"], res.loss_final)
    assert fresh["loss"] < 0.8 * paper["loss"]
