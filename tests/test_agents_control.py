import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj


def test_agent_validation_messages():
    with pytest.raises(ValueError, match="`M` must be positive definite"):
        fj.mechanical(2, M=np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="`M` must be symmetric"):
        fj.mechanical(2, M=np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="`R` must be positive semi-definite"):
        fj.mechanical(2, R=np.diag([0.0, -0.1]))
    with pytest.raises(ValueError, match="`G` must be skew-symmetric"):
        fj.mechanical(2, G=np.eye(2))
    with pytest.raises(ValueError, match=r"`R` must be 2 x 2"):
        fj.mechanical(2, R=np.eye(3))


def test_gains_validation_messages():
    g = fj.paper_gains()
    with pytest.raises(ValueError, match="`Rbar` must be positive definite"):
        fj.Gains(g.K, g.Jbar, np.diag([34.4, 0.0, 1.0]))
    with pytest.raises(ValueError, match="`K` must be positive definite"):
        fj.Gains(-g.K, g.Jbar, g.Rbar)
    with pytest.raises(ValueError, match="`Jbar` must be skew-symmetric"):
        fj.Gains(g.K, np.eye(3), g.Rbar)
    with pytest.raises(ValueError, match="must be 3 x 3"):
        fj.Gains(g.K, np.zeros((2, 2)), g.Rbar)


def test_paper_gains_checks():
    g = fj.paper_gains()
    assert fj.spectral_abscissa(g) < 0
    margin, eps = fj.contractivity_margin(g)
    assert 0 < margin < 1e-2 and eps > 0
    # docs/model.md: the margin vanishes for larger eps.
    assert fj.contractivity_margin(g, eps=[1.0])[0] == 0.0
    # A gain set with no contractivity margin (weak damping, stiff spring).
    weak = fj.Gains(np.diag([30.0, 30.0, 20.0]), g.Jbar, np.diag([0.5, 0.5, 0.5]))
    assert fj.spectral_abscissa(weak) < 0
    assert fj.contractivity_margin(weak)[0] == 0.0


def test_contractivity_margin_refinement_finds_the_maximum():
    from formation_jax.analysis import _golden_max

    x, fx = _golden_max(lambda s: -((s - 0.3217) ** 2) + 2.0, -1.0, 2.0, xatol=1e-6)
    assert abs(x - 0.3217) < 1e-6 and fx == pytest.approx(2.0)
    x, _ = _golden_max(lambda s: s, 0.0, 1.0, xatol=1e-4)  # maximum on the boundary
    assert x > 1 - 1e-4
    # The refined margin is the maximum over eps: no point of a dense grid beats it.
    g = fj.paper_gains()
    s = g.K * 1.7
    gains = fj.Gains(s, g.Jbar * 0.6, g.Rbar * 1.3)
    margin, eps = fj.contractivity_margin(gains)
    dense = max(fj.contractivity_margin(gains, eps=[e])[0] for e in np.logspace(-12, 2, 1401))
    assert margin > 0 and margin >= dense * (1 - 1e-4)
    assert fj.contractivity_margin(gains, eps=[eps])[0] == pytest.approx(margin, rel=1e-12)


def test_hill_models_agree_near_origin_and_textbook_cw():
    n0 = fj.N0
    nl, cw = fj.hill("nonlinear"), fj.hill("cw")
    q = jnp.array([[0.01, -0.02, 0.03]])
    p = jnp.array([[0.1, 0.2, -0.3]])
    # Nonlinear and CW differ at second order in |q| / r0.
    np.testing.assert_allclose(nl.drift(q, p), cw.drift(q, p), atol=1e-8)
    # CW: xdd = 2 n0 yd + 3 n0^2 x, ydd = -2 n0 xd, zdd = -n0^2 z (u = 0).
    x, y, z = q[0]
    xd, yd, zd = p[0]
    np.testing.assert_allclose(cw.drift(q, p)[0], [2 * n0 * yd + 3 * n0**2 * x, -2 * n0 * xd, -(n0**2) * z], rtol=1e-14)
    assert abs(fj.orbit_radius() - 26371) < 5 and abs(fj.orbit_period() - 11.84) < 0.01
    np.testing.assert_allclose(fj.N0**2 * fj.orbit_radius() ** 3, fj.MU, rtol=1e-12)


def test_hill_potential_gradient_is_autodiff_of_the_potential():
    """HillPotential.gradient (closed form, used by grad_potential) against autodiff of U."""
    pot = fj.HillPotential()
    q = jax.random.uniform(jax.random.PRNGKey(3), (500, 3), minval=-2000.0, maxval=2000.0)
    auto = jax.vmap(jax.grad(pot))(q)
    closed = pot.gradient(q)
    # The x entry is a difference of terms of size mu / r0^2 ~ 7400 km/h^2: compare on that scale.
    np.testing.assert_allclose(closed, auto, rtol=0, atol=1e-14 * fj.MU / fj.orbit_radius() ** 2)
    np.testing.assert_array_equal(fj.hill("nonlinear").grad_potential(q), closed)  # the path taken
    # Per-agent potential parameters (a scaled mu) keep autodiff.
    theta = jnp.linspace(0.9, 1.1, 500)
    scaled = fj.Agents(jnp.eye(3), jnp.zeros((3, 3)), jnp.zeros((3, 3)), pot, potential_params=theta)
    np.testing.assert_allclose(scaled.grad_potential(q), jax.vmap(jax.grad(pot))(q, theta), rtol=1e-15)


@pytest.mark.parametrize("model", ["nonlinear", "cw", "j2"])
def test_closed_form_gradients_of_the_linear_and_scaled_potentials(model):
    """CWPotential, SSPotential and ScaledPotential (per-agent masses) have closed-form gradients,
    used by grad_potential: equal to autodiff of the potentials themselves."""
    q = jax.random.uniform(jax.random.PRNGKey(4), (200, 3), minval=-2000.0, maxval=2000.0)
    plain = fj.hill(model)
    auto = jax.vmap(jax.grad(plain.potential))(q)
    scale = fj.MU / fj.orbit_radius() ** 2 if model == "nonlinear" else np.abs(auto).max()
    np.testing.assert_allclose(plain.grad_potential(q), auto, rtol=0, atol=1e-14 * scale)
    m = np.linspace(0.8, 1.2, 200)
    heavy = fj.hill(model, mass=m)
    auto = jax.vmap(jax.grad(heavy.potential))(q, jnp.asarray(m))
    np.testing.assert_allclose(heavy.grad_potential(q), auto, rtol=0, atol=1e-14 * scale)
    assert hasattr(heavy.potential, "gradient") and hasattr(plain.potential, "gradient")


def test_spd_inverse_is_the_inverse_and_its_derivative():
    """The elementwise SPD inverse of the mass matrices (shared and per agent) against LAPACK's,
    with its derivative, and it lowers without a LAPACK call."""
    from formation_jax.agents import spd_inverse

    rng = np.random.default_rng(4)
    for n in (1, 3, 6):
        A = rng.normal(size=(5, n, n))
        M = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(n)
        np.testing.assert_allclose(
            spd_inverse(M), np.linalg.inv(M), rtol=0, atol=1e-12 * np.abs(np.linalg.inv(M)).max()
        )
        np.testing.assert_allclose(spd_inverse(M[0]), np.linalg.inv(M[0]), rtol=1e-12, atol=1e-12)
    dM = rng.normal(size=(3, 3))
    M3 = M[0, :3, :3]
    f = lambda m: jnp.sum(jnp.sin(spd_inverse(m)))  # noqa: E731
    g = lambda m: jnp.sum(jnp.sin(jnp.linalg.inv(m)))  # noqa: E731
    np.testing.assert_allclose(jax.jvp(f, (M3,), (dM,))[1], jax.jvp(g, (M3,), (dM,))[1], rtol=1e-10)
    np.testing.assert_allclose(jax.grad(f)(M3), jax.grad(g)(M3), rtol=1e-10)
    hlo = jax.jit(spd_inverse).lower(jnp.asarray(M3)).as_text()
    assert "custom_call" not in hlo and "lapack" not in hlo.lower()
    assert "custom_call" in jax.jit(jnp.linalg.inv).lower(jnp.asarray(M3)).as_text()  # what it avoids
    np.testing.assert_array_equal(fj.hill("nonlinear").M_inv, np.eye(3))


def test_reference_derivatives_by_autodiff():
    ref = fj.gco()
    t = 1.3
    q, v, a = fj.reference_state(ref, t)
    n0, d = fj.N0, 5.0
    np.testing.assert_allclose(
        v,
        [-d / 2 * n0 * np.sin(n0 * t), -d * n0 * np.cos(n0 * t), -np.sqrt(3) / 2 * d * n0 * np.sin(n0 * t)],
        rtol=1e-13,
    )
    np.testing.assert_allclose(a, -(n0**2) * np.asarray(q), rtol=1e-13)


def test_cw_gco_thrust():
    """On the exact reference, the CW leader needs no thrust; x-offset followers need
    the constant -3 n0^2 Delta_x along x (y offsets are CW equilibria)."""
    sc = fj.paper_sff((3, 2), "cw")
    net = sc.network
    for t in (0.0, 2.7, 9.1):
        q_ref, p_ref = net.reference(jnp.asarray(t))
        u = np.asarray(net.control(jnp.asarray(t), q_ref, p_ref, sc.gains))
        expected = np.zeros_like(u)
        expected[:, 0] = -3 * fj.N0**2 * sc.graph.formation[:, 0]
        np.testing.assert_allclose(u, expected, atol=1e-10)
    assert np.allclose(u[0], 0.0, atol=1e-12)
    assert np.allclose(u[2], [-3 * fj.N0**2 * 10, 0, 0], atol=1e-10)


def test_network_rejects_mismatched_parts():
    g = fj.mesh((3, 2))
    with pytest.raises(ValueError, match="n=2 degrees of freedom"):
        fj.network(g, fj.mechanical(2), fj.gco())
    with pytest.raises(ValueError, match="per-agent entries"):
        fj.network(g, fj.mechanical(3, R=np.zeros((4, 3, 3))), fj.gco())
    with pytest.raises(ValueError, match=r"return shape \(3,\)"):
        fj.network(g, fj.hill(), lambda t: jnp.zeros(2) * t)


def test_gains_json_roundtrip(tmp_path):
    g = fj.paper_gains()
    path = tmp_path / "gains.json"
    fj.save_gains(path, g, note="x")
    back = fj.load_gains(path)
    for k in ("K", "Jbar", "Rbar"):
        np.testing.assert_array_equal(getattr(back, k), getattr(g, k))
    path.write_text('{"K": [[1, 0], [0, 1]], "Jbar": [[0, 0], [0, 0]]}')
    with pytest.raises(ValueError, match="missing key"):
        fj.load_gains(path)


def test_per_agent_gains_json_roundtrip(tmp_path):
    """Per-agent gains are written whole (``per_agent``) with their agent mean as K, Jbar, Rbar, and
    read back per agent; a reader that gives the network's size gets a one-line refusal on another."""
    g = fj.paper_gains()
    scale = np.array([0.8, 1.0, 1.3])[:, None, None]
    per = fj.Gains(K=scale * np.asarray(g.K), Jbar=g.Jbar, Rbar=scale[::-1] * np.asarray(g.Rbar))  # Jbar shared
    path = tmp_path / "gains.json"
    fj.save_gains(path, per, step=3)
    data = json.loads(path.read_text())
    assert data["step"] == 3 and np.shape(data["per_agent"]["Jbar"]) == (3, 3, 3)
    np.testing.assert_allclose(data["K"], np.asarray(per.K).mean(axis=0), rtol=1e-15)
    back = fj.load_gains(path, num_agents=3)
    assert back.per_agent
    for k in ("K", "Jbar", "Rbar"):
        np.testing.assert_array_equal(getattr(back, k), np.broadcast_to(getattr(per, k), (3, 3, 3)))
    with pytest.raises(ValueError, match=r"per-agent gains of 3 agents \(key `per_agent`\); the network has 4$"):
        fj.load_gains(path, num_agents=4)
    data["per_agent"]["K"] = data["K"]  # (n, n) where (N, n, n) belongs
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"`per_agent`: `K` must be an \(N, n, n\) array .*got shape \(3, 3\)"):
        fj.load_gains(path)


def test_control_is_jittable_and_vmappable():
    sc = fj.paper_sff((3, 2), "nonlinear")
    q, p = sc.initial_states(0, 2)
    f = jax.jit(jax.vmap(lambda qq, pp: sc.network.control(0.0, qq, pp, sc.gains)))
    assert f(q, p).shape == (2, 6, 3)


def test_pco_is_a_natural_cw_orbit():
    net = fj.network(fj.mesh((2,)), fj.hill("cw"), fj.pco(d=3.0))
    for t in (0.0, 4.2):
        q_ref, p_ref = net.reference(jnp.asarray(t))
        u = np.asarray(net.control(jnp.asarray(t), q_ref, p_ref, fj.paper_gains()))
        np.testing.assert_allclose(u[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(fj.pco(d=2.0)(0.0), [1.0, 0.0, 2.0])


@pytest.mark.parametrize("candidates", [32, 1])
def test_per_agent_margin_equals_the_search_over_every_agent(monkeypatch, candidates):
    """Per-agent gains: the candidate search returns the margin and eps of the search over every
    agent, with the peak at the first grid point, inside the grid, or no margin; with a single
    candidate the check against every agent has to bring the others in."""
    from formation_jax import analysis
    from formation_jax.analysis import _score

    monkeypatch.setattr(analysis, "CANDIDATES", candidates)
    calls = []
    at = analysis._Agents.at
    monkeypatch.setattr(analysis._Agents, "at", lambda self, e, idx=None: calls.append(idx is None) or at(self, e, idx))
    p = fj.paper_gains()
    spread = [fj.paper_sff((10, 10), gain_spread=0.05, hetero_seed=k).gains for k in (1, 2)]

    def stacked(g, count):
        return [np.broadcast_to(np.asarray(getattr(g, k)), (count, 3, 3)) for k in ("K", "Jbar", "Rbar")]

    parts = [stacked(spread[0], 100), stacked(spread[1], 100), stacked(p, 50)]
    mixed = fj.Gains(*(np.concatenate([part[k] for part in parts]) for k in range(3)))
    sets = [
        (spread[0], None),  # peak inside the grid
        (fj.paper_sff((10, 10), gain_spread=0.2).gains, None),  # peak at the first grid point
        (mixed, None),  # 250 agents, 201 distinct
        (fj.paper_sff((10, 10), gain_spread=0.5).gains, None),  # no margin
        (p, np.asarray(fj.paper_sff((10, 10), mass_spread=0.02).network.plant.M)),  # shared gains, per-agent mass
    ]
    peaks, rounds = [], []
    for gains, M in sets:
        want = analysis._margin_every_agent(gains, M)
        if not gains.per_agent:  # also as the same gains stacked per agent
            assert analysis._margin_every_agent(fj.Gains(*stacked(gains, 100)), M) == want
        calls.clear()
        got = fj.contractivity_margin(gains, M)
        assert got == want
        peaks.append(got[1])
        rounds.append(sum(calls))  # evaluations of every agent: the first grid point, one per round
    assert peaks[0] > 1e-6 and peaks[1] < 1e-10 and peaks[3] == 1e-12
    assert max(rounds) <= (2 if candidates == 32 else 6)  # not ~130 evaluations of every agent
    # Found at the grid's first point: that evaluation of every agent is also the final check.
    g1 = sets[1][0]
    every = analysis._Agents(g1, None)
    want = max((_score(*every.at(e)), e) for e in (1e-12, 1e-3))
    calls.clear()
    assert fj.contractivity_margin(g1, eps=[1e-12, 1e-3]) == want and want[1] == 1e-12
    assert sum(calls) == 1
    # The grid's matrices one eps at a time (past GRID_MATRICES) give the same margin.
    monkeypatch.setattr(analysis, "GRID_MATRICES", 0)
    assert fj.contractivity_margin(*sets[0]) == analysis._margin_every_agent(*sets[0])
    if candidates == 1:
        assert max(rounds) > 2  # a check against every agent brought others in
