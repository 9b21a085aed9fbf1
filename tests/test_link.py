"""One link's frequency response against simulation: a chain whose leader moves on a sinusoid."""

import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj

W, DEPTH = 9.875, 6  # about the estimated link's peak frequency (rad/h); followers 1 .. 6


def _chain_response(comm):
    """Amplitude and phase of every agent's cross-track motion over t in [8, 12] h, as the leader
    follows z_r(t) = sin(W t) from rest on its reference (x, y stay 0: no coupling reaches z)."""
    net = fj.network(fj.chain(DEPTH + 1), fj.hill("cw"), reference=lambda t: jnp.stack([0 * t, 0 * t, jnp.sin(W * t)]))
    tr = fj.simulate(net, net.reference(0.0), fj.paper_gains(), t_final=12.0, num_saves=2401, comm=comm)
    t, z = np.asarray(tr.t), np.asarray(tr.q)[:, :, 2]
    late = t >= 8.0  # transients (slowest z pole -2.2 /h) have decayed
    basis = np.stack([np.sin(W * t[late]), np.cos(W * t[late]), np.ones(late.sum())], axis=1)
    (s, c, _), *_ = np.linalg.lstsq(basis, z[late], rcond=None)
    return np.hypot(s, c), np.unwrap(np.arctan2(c, s))


@pytest.mark.parametrize(
    "comm",
    [fj.Comm("estimated", filter_tau=0.05), fj.Comm("delayed", delay=0.05), fj.Comm("sampled", sample_period=0.02)],
    ids=lambda c: c.mode,
)
def test_chain_follows_the_link_response_to_the_power_of_depth(comm):
    amp, phase = _chain_response(comm)
    T = fj.link_response(fj.paper_gains(), comm, w=[W]).T[0, 2, 2]
    d = np.arange(DEPTH + 1)
    if comm.mode == "sampled":
        # The first link is the hold's first harmonic, every further one exactly T = exp(-s Ts).
        h = comm.sample_period
        first = (1 - np.exp(-1j * W * h)) / (1j * W * h)
        pred = np.concatenate([[1.0], first * T ** (d[1:] - 1)])
    else:
        pred = T**d
    # Well inside 1 %: the fixed-step simulator agrees to about 1e-7 here.
    np.testing.assert_allclose(amp, np.abs(pred), rtol=1e-4)
    np.testing.assert_allclose(phase - phase[0], np.unwrap(np.angle(pred)), atol=1e-4)
    if comm.mode == "estimated":
        assert amp[-1] > 2.5  # 1.189^6 = 2.82: the chain amplifies, as the peak gain says


def test_link_response_peaks_lags_and_errors():
    g = fj.paper_gains()
    est = fj.link_response(g, fj.Comm("estimated", filter_tau=0.05))
    assert est.peak_gain == pytest.approx(1.1887, abs=1e-3) and est.peak_frequency == pytest.approx(9.9, abs=0.1)
    assert not est.string_stable and est.lag == 0.0
    assert est.gain.max() <= est.peak_gain + 1e-12 and est.T.shape == (est.w.size, 3, 3)
    for comm, lag in (
        (fj.Comm(), 0.0),
        (fj.Comm("delayed", delay=0.05), 0.05),
        (fj.Comm("sampled", sample_period=0.02), 0.02),
    ):
        r = fj.link_response(g, comm)
        assert r.string_stable and r.peak_gain == pytest.approx(1.0, abs=1e-12) and r.lag == pytest.approx(lag)
    with pytest.raises(ValueError, match="`comm.drop_prob`"):
        fj.link_response(g, fj.Comm("delayed", delay=0.05, drop_prob=0.1))
    with pytest.raises(ValueError, match="`gains` must be shared"):
        fj.link_response(fj.Gains(*(np.broadcast_to(getattr(g, k), (4, 3, 3)) for k in ("K", "Jbar", "Rbar"))))
    with pytest.raises(ValueError, match="`w` must be"):
        fj.link_response(g, w=[-1.0])


def test_tuner_holds_every_iterate_to_the_link_gain_limit():
    """A guarded optimiser pushed straight up the link's peak gain never accepts an iterate above
    the limit (a hard check like the contractivity margin), and does accept the steps below it."""
    import optax

    from tuning import params
    from tuning.optimizer import check_feasible, guarded

    comm, limit = fj.Comm("estimated", filter_tau=0.05), 1.195
    par = params.shared()
    theta0 = np.asarray(par.theta(fj.paper_gains()), float)

    def peak(th):
        return fj.link_response(par.gains(th), comm).peak_gain

    h = 1e-6
    up = np.array([(peak(theta0 + h * e) - peak(theta0 - h * e)) / (2 * h) for e in np.eye(theta0.size)])
    assert peak(theta0) < limit and np.linalg.norm(up) > 0

    def climb(th):  # the loss falls as the link gain rises
        return -float(np.dot(up, np.asarray(th))), jnp.asarray(-up)

    # Each step raises the gain by about 0.002: the limit is reached after three.
    tuner = guarded(climb, optax.sgd(2e-3 / np.dot(up, up)), par.gains, margin_floor=1e-4, link=(comm, limit))
    state = tuner.init(jnp.asarray(theta0))
    gains_seen, refused = [], 0
    for _ in range(12):
        state, info = tuner.update(state)
        refused += (not info.accepted) or info.shrinks > 0
        gains_seen.append(peak(state.theta))
        assert info.feasibility.link_gain <= limit
    assert max(gains_seen) <= limit and max(gains_seen) > peak(theta0)  # it climbed, up to the limit
    assert refused > 0  # and steps beyond it were cut or refused
    assert not check_feasible(par.gains(theta0), 1e-4, link=(comm, 1.1)).ok  # the paper gains: 1.189 > 1.1


def test_impossible_link_gain_limits_are_refused_at_the_start(tmp_path, capsys):
    from tuning import TuneConfig
    from tuning.optimize import run

    with pytest.raises(ValueError, match="cannot be met by any gains with estimated accelerations"):
        TuneConfig(comm="estimated", filter_tau=0.05, max_link_gain=1.0)
    with pytest.raises(ValueError, match="peak gain is >= 1"):
        TuneConfig(max_link_gain=0.9)
    TuneConfig(comm="delayed", delay=0.05, max_link_gain=1.0)  # a delay's gain is exactly 1: allowed
    out = tmp_path / "t"
    args = ["--mesh", "2x2", "--comm", "estimated", "--filter-tau", "0.05", "--max-link-gain", "1", "--out", str(out)]
    assert run(args) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "--max-link-gain" in err and "cannot be met" in err
    assert not out.exists()


def test_a_predictor_removes_the_lag_only_by_amplifying():
    g = fj.paper_gains()
    late = fj.Comm("delayed", delay=0.05)
    plain = fj.link_response(g, late)
    assert plain.lag == pytest.approx(0.05) and plain.peak_gain == pytest.approx(1.0)
    for k in (1, 2):
        r = fj.link_response(g, late, predictor=k)
        assert abs(r.lag) < 1e-6  # the low-frequency lag is gone
        assert r.peak_gain > 3.0  # ... and the link amplifies, towards |1 + Rbar H| = 3.115 at high frequency
    high = fj.link_response(g, late, w=[1e6], predictor=1)
    assert high.gain[0] == pytest.approx(1 + 42.3 * 0.05, rel=1e-3)
    with pytest.raises(ValueError, match="`predictor`"):
        fj.link_response(g, fj.Comm("estimated", filter_tau=0.05), predictor=1)
