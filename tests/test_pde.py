"""The PDE view: B, T(t), the Lyapunov check, and the network against its continuum model."""

import numpy as np
import pytest
import scipy.integrate

import formation_jax as fj
from formation_jax import pde

from .helpers import scenario


def test_pde_matrix_is_the_error_dynamics():
    g = fj.paper_gains()
    B = pde.pde_matrix(g)
    np.testing.assert_allclose(B, fj.closed_loop_matrix(g), atol=1e-14)  # M0 = I: the oracle's A
    M = np.array([[2.0, 0.3, 0.0], [0.3, 1.5, 0.0], [0.0, 0.0, 1.0]])
    eb = np.sort_complex(np.linalg.eigvals(pde.pde_matrix(g, M)))
    ea = np.sort_complex(np.linalg.eigvals(fj.closed_loop_matrix(g, M)))
    np.testing.assert_allclose(eb, ea, rtol=1e-10)  # (T, T') and (qt, pt) coordinates: similar matrices


def test_time_factor_solves_second_order_equation():
    g = fj.paper_gains()
    K, F = np.asarray(g.K), np.asarray(g.Jbar - g.Rbar)
    T0, Td0 = np.array([1.0, -0.5, 0.2]), np.array([0.1, 0.3, -0.2])
    t = np.linspace(0, 3, 13)
    got = pde.time_factor(g, T0, Td0, t)

    def rhs(_, y):
        return np.concatenate([y[3:], -K @ y[:3] + F @ y[3:]])  # T'' = -F1 T - F2 T'

    ref = scipy.integrate.solve_ivp(rhs, (0, 3), np.concatenate([T0, Td0]), t_eval=t, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(got, ref.y[:3].T, atol=1e-8)


def test_lyapunov_check():
    chk = pde.lyapunov_check(fj.paper_gains())
    assert chk.stable and chk.lasalle
    np.testing.assert_allclose(chk.vdot_max, -10.59)  # V' = -y2^T Rb y2 <= -min eig(Rb) |y2|^2
    assert chk.abscissa < 0
    # Rb with a zero direction: V' = 0 on a subspace, LaSalle's condition of the proof fails.
    g = fj.Gains(K=np.diag([30.0, 30, 20]), Jbar=np.zeros((3, 3)), Rbar=np.diag([34.4, 42.3, 1e-9]))
    weak = pde.lyapunov_check(g)
    assert weak.vdot_max > -1e-8


def test_network_equals_continuum_solution_at_every_size():
    """Ideal network: qt_i(t) = Phi(t) g(z_i) to solver tolerance for every r (not O(delta));
    the operator residual is 0; the backward difference converges to d/dz at first order
    for a smooth profile and grows like r for independent draws."""
    rows = pde.continuum_study(sizes=(8, 32), t_eval=1.0)
    for r in rows:
        assert r["match"] < 1e-9
        assert r["residual"] < 1e-8
    d_ratio = rows[1]["delta"] / rows[0]["delta"]
    np.testing.assert_allclose(rows[1]["grad_error_pointwise"] / rows[0]["grad_error_pointwise"], d_ratio, rtol=0.15)
    assert rows[1]["grad_error"] / rows[0]["grad_error"] < 1.5 * d_ratio**2  # midpoint: second order
    assert rows[1]["grad_random"] / rows[0]["grad_random"] > 0.5 / d_ratio


def test_operator_residual_is_not_zero_off_the_ideal_network():
    sc = scenario((8,), "nonlinear")
    x0 = sc.initial_state(0)
    ideal = fj.simulate(sc.network, x0, sc.gains, t_final=2.0, num_saves=41)
    assert np.abs(pde.operator_residual(sc.network, sc.gains, ideal)).max() < 1e-5
    late = fj.simulate(sc.network, x0, sc.gains, t_final=2.0, num_saves=41, comm=fj.Comm("delayed", delay=0.05))
    assert np.abs(pde.operator_residual(sc.network, sc.gains, late)).max() > 1.0


def test_field_and_heatmap_shapes():
    sc = scenario((4, 3), "nonlinear")
    traj = fj.simulate(sc.network, sc.initial_state(0), sc.gains, t_final=1.0, num_saves=11)
    assert pde.field(traj).shape == (11, 4, 3, 3)
    z = pde.grid_coordinates((4, 3))
    np.testing.assert_allclose(z[-1], [1.0, 1.0])
    np.testing.assert_allclose(z[4], [1 / 3, 0.5])  # agent 4 = grid index (1, 1)
    from formation_jax.plotting import plot_heatmap, pyplot

    plt = pyplot()
    fig, ax = plt.subplots()
    im = plot_heatmap(ax, traj, axis=0)
    assert im.get_array().shape == (4, 11)
    np.testing.assert_allclose(im.get_array()[:, 0], np.linalg.norm(pde.field(traj)[0], axis=-1).max(axis=1))
    plt.close(fig)
    with pytest.raises(ValueError, match="needs identical"):
        pde.pde_matrix(fj.Gains(K=np.stack([np.eye(3)] * 2), Jbar=np.zeros((3, 3)), Rbar=np.eye(3)))


def test_two_dimensional_mesh_equals_separable_continuum_solution():
    """On r x r meshes the separable profile X(z^1) X(z^2) v evolves as X X T(t) at every agent,
    and the backward differences along z^1 converge at first order."""
    rows = pde.continuum_study(sizes=(4, 8), t_eval=1.0, dims=2)
    for r in rows:
        assert r["match"] < 1e-9 and r["residual"] < 1e-8
    d_ratio = rows[1]["delta"] / rows[0]["delta"]
    np.testing.assert_allclose(rows[1]["grad_error_pointwise"] / rows[0]["grad_error_pointwise"], d_ratio, rtol=0.2)
    with pytest.raises(ValueError, match="`dims` must be 1, 2 or 3"):
        pde.continuum_study(sizes=(4,), dims=4)
