"""Plant realism: model mismatch, J2 (Schweighart-Sedwick), heterogeneous gains, the CLI options."""

import numpy as np
import pytest
import scipy.integrate

import formation_jax as fj
from formation_jax.simulate import run

from .helpers import numpy_rhs


def test_cw_controller_on_nonlinear_truth_against_scipy():
    """The controller's model (CW) differs from the truth (nonlinear): against the independent
    NumPy model with the same mismatch, solved by SciPy."""
    sc = fj.paper_sff((3, 2), model="cw", truth="nonlinear")
    assert not sc.network.exact_model
    q0, p0 = sc.initial_state(seed=2)
    ts = np.linspace(0.0, 4.0, 21)
    traj = fj.simulate(sc.network, (q0, p0), sc.gains, ts=ts, rtol=1e-10, atol=1e-10)
    rhs = numpy_rhs(sc.graph, sc.gains, fj.N0, fj.MU, controller="cw")
    ref = scipy.integrate.solve_ivp(
        rhs, (0, 4.0), np.concatenate([q0.ravel(), p0.ravel()]), method="DOP853", t_eval=ts, rtol=1e-10, atol=1e-10
    )
    q_ref = ref.y[:18].T.reshape(-1, 6, 3)
    assert np.abs(np.asarray(traj.q) - q_ref).max() < 1e-6
    # The mismatch is real: the exact-model run differs.
    exact = fj.simulate(fj.paper_sff((3, 2)).network, (q0, p0), sc.gains, ts=ts)
    assert np.abs(np.asarray(exact.q) - np.asarray(traj.q)).max() > 1e-4  # ~5e-4 km after 4 h


def test_j2_agent_is_schweighart_sedwick():
    inc = 55.0
    c = fj.ss_coefficient(inc)
    r0 = fj.orbit_radius()
    s = 3 * 1.08262668e-3 * 6378.137**2 / (8 * r0**2) * (1 + 3 * np.cos(2 * np.radians(inc)))
    assert c == pytest.approx(np.sqrt(1 + s), rel=1e-14)
    assert c != 1.0
    ag = fj.hill("j2", inclination=inc)
    rng = np.random.default_rng(0)
    q, p = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    n = fj.N0
    x, z = q[:, 0], q[:, 2]
    xd, yd = p[:, 0], p[:, 1]
    want = np.stack(
        [2 * n * c * yd + (5 * c**2 - 2) * n**2 * x, -2 * n * c * xd, -((n * c) ** 2) * z], axis=1
    )  # xdd - 2nc yd - (5c^2 - 2) n^2 x = 0, ydd + 2nc xd = 0, zdd + (nc)^2 z = 0
    np.testing.assert_allclose(np.asarray(ag.drift(q, p)), want, rtol=1e-12, atol=1e-12)


def test_cw_controller_on_j2_truth_leaves_a_small_steady_error():
    sc = fj.paper_sff((3, 2), model="cw", truth="j2")
    tr = fj.simulate(sc.network, sc.initial_state(0), sc.gains, num_saves=101)
    e = np.abs(np.asarray(tr.q_err))
    assert 0 < e[-1].max() < 1e-2 * e[0].max()  # the CW controller still holds the J2 formation


def test_heterogeneous_gains():
    sc = fj.paper_sff((4, 3), gain_spread=0.3, hetero_seed=1)
    K = np.asarray(sc.gains.K)
    assert K.shape == (12, 3, 3)
    ratio = K[:, 0, 0] / 30.0
    assert ratio.min() >= 0.7 and ratio.max() <= 1.3 and ratio.std() > 0.05
    with pytest.raises(ValueError, match=r"`gain_spread` must be in \[0, 1\)"):
        fj.paper_sff((3, 2), gain_spread=1.5)


def test_simulate_cli_realism_options(tmp_path, capsys):
    out = tmp_path / "o.npz"
    argv = ["--mesh", "3x2", "--t-final", "1", "--num-saves", "11", "--out", str(out)]
    assert run([*argv, "--comm", "sampled", "--sample-period", "0.05", "--drop-prob", "0.2", "--umax", "40"]) == 0
    text = capsys.readouterr().out
    assert "comm sampled Ts=0.05 drop=0.2" in text and "umax 40.0" in text
    u = np.load(out)["u"]
    assert np.abs(u).max() <= 40.0 + 1e-12
    assert run([*argv, "--model", "cw", "--truth", "j2", "--mass-spread", "0.1"]) == 0
    assert "cw controller on j2 truth" in capsys.readouterr().out
    for bad, msg in [
        (["--comm", "estimated"], "--filter-tau must be a positive number of hours with --comm 'estimated'"),
        (["--sample-period", "0.1"], "--sample-period is only used with --comm 'sampled'"),
        (["--noise-q", "-1"], "--noise-q must be a number >= 0"),
        (["--umax", "0"], "--umax must be a positive number"),
        (["--gain-spread", "2"], "--gain-spread must be in [0, 1)"),
        (["--comm", "delayed", "--delay", "0.1", "--rtol", "1e-6"], "--rtol/--atol set the adaptive"),
    ]:
        assert run(["--out", str(tmp_path / "never.npz"), *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and err.count("\n") == 0, err
    assert not (tmp_path / "never.npz").exists()
