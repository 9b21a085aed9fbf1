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
