"""formation_jax's fixed-step simulator against the independent NumPy peer (benchmarks/peer.py).

The peer is written from docs/model.md alone (mesh shifts, its own RK4, ring buffer and tick
schedule, SuperLU and wavefront loops), so agreement to round-off on every deterministic
setting checks the semantics, not just self-consistency."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from benchmarks.peer import PeerFixedStep, PeerNetwork
from formation_jax import _discrete

from .helpers import scenario

MESH = (4, 3)
CASES = {
    "delayed": (dict(mode="delayed", delay=0.05), fj.Comm("delayed", delay=0.05), None),
    "sampled": (dict(mode="sampled", sample_period=0.03), fj.Comm("sampled", sample_period=0.03), None),
    "estimated": (dict(mode="estimated", filter_tau=0.05), fj.Comm("estimated", filter_tau=0.05), None),
    "saturated loop": (dict(mode="ideal", umax=2.0), fj.Comm(), fj.Saturation(2.0)),
    "delayed saturated": (
        dict(mode="delayed", delay=0.05, umax=2.0),
        fj.Comm("delayed", delay=0.05),
        fj.Saturation(2.0),
    ),
    # Packets every 0.02 h that (almost surely) all arrive: the masked loop and its schedule.
    "packets": (
        dict(mode="ideal", drop_prob=1e-12, packet_period=0.02),
        fj.Comm(drop_prob=1e-12, packet_period=0.02),
        None,
    ),
    # The same per-edge paths of the other modes (each edge holding its own values; a delayed
    # packet at a step's end reading the next piece of the signals).
    "delayed packets": (
        dict(mode="delayed", delay=0.05, drop_prob=1e-12, packet_period=0.03),
        fj.Comm("delayed", delay=0.05, drop_prob=1e-12, packet_period=0.03),
        None,
    ),
    "sampled packets": (
        dict(mode="sampled", sample_period=0.03, drop_prob=1e-12),
        fj.Comm("sampled", sample_period=0.03, drop_prob=1e-12),
        None,
    ),
    "estimated packets": (
        dict(mode="estimated", filter_tau=0.05, drop_prob=1e-12, packet_period=0.02),
        fj.Comm("estimated", filter_tau=0.05, drop_prob=1e-12, packet_period=0.02),
        None,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_fixed_step_matches_the_numpy_peer(name):
    peer_kw, comm, sat = CASES[name]
    sc = scenario(MESH, "nonlinear")
    q0, p0 = sc.initial_state(0)
    pq, pp, pu = PeerFixedStep(PeerNetwork(MESH), 2.0, 11, **peer_kw).run(np.asarray(q0), np.asarray(p0))
    tr = fj.simulate(sc.network, (q0, p0), sc.gains, t_final=2.0, num_saves=11, comm=comm, saturation=sat)
    assert np.abs(pq - np.asarray(tr.q_ref)).max() > 0.5  # a real transient, not the reference itself
    np.testing.assert_allclose(np.asarray(tr.q), pq, rtol=0, atol=1e-11 * np.abs(pq).max())
    np.testing.assert_allclose(np.asarray(tr.p), pp, rtol=0, atol=1e-11 * np.abs(pp).max())
    np.testing.assert_allclose(np.asarray(tr.u), pu, rtol=0, atol=1e-10 * np.abs(pu).max())


def test_packets_on_the_step_grid_give_consistent_gradients():
    """Samples every 6 steps fall exactly on step boundaries; whether k * dt + dt reaches the
    sample time depends on rounding, which differed between the forward program and the
    checkpointed backward pass (a gradient 5x off).  The schedule is now decided with a
    tolerance, so grad equals central differences."""
    sc = scenario(MESH, "nonlinear")
    q0, p0 = (jnp.asarray(x) for x in sc.initial_state(0))
    comm = fj.Comm("sampled", sample_period=0.03)
    plan = _discrete.make_plan(comm, 2.0, 2)
    assert abs(0.03 / plan.dt - round(0.03 / plan.dt)) < 1e-9  # on the grid

    def loss(scale):
        g = fj.Gains(K=sc.gains.K * scale, Jbar=sc.gains.Jbar, Rbar=sc.gains.Rbar)
        return _discrete.rollout(sc.network, g, q0, p0, comm, plan, None, save=False)["cost"]

    h = 1e-5
    grad = jax.jit(jax.grad(loss))(1.0)
    loss = jax.jit(loss)  # one program for both differences
    fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


@pytest.mark.parametrize(
    "kw",
    [
        dict(gain_spread=0.2),
        dict(mass_spread=0.3),
        dict(model="cw"),
        dict(gain_spread=0.2, mass_spread=0.3, model="cw"),
    ],
    ids=["gains", "masses", "cw model", "all three"],
)
def test_explicit_loop_accelerations_match_the_numpy_peer(kw):
    """The settings that need the explicit loop (per-agent gains or masses, a controller model that
    is not the plant): the network's accelerations and controls at a perturbed state equal the
    peer's (its own SuperLU solve of the loop, velocities matched when masses differ)."""
    model = kw.get("model", "nonlinear")
    spreads = {k: kw[k] for k in ("gain_spread", "mass_spread") if k in kw}
    truth = {"truth": "nonlinear", "model": "cw"} if model == "cw" else {}
    sc = fj.paper_sff(MESH, hetero_seed=3, **spreads, **truth)
    peer = PeerNetwork.hetero(MESH, seed=3, model=model, **spreads)
    q0, p0 = sc.initial_state(1)
    pq, pp = peer.initial_state(1)
    np.testing.assert_allclose(pp, p0, rtol=0, atol=1e-12)  # the same draws and reference momenta
    np.testing.assert_allclose(pq, q0, rtol=0, atol=1e-12)
    for t in (0.0, 1.3):
        pdot, u = sc.network.accelerations(jnp.asarray(t), jnp.asarray(q0), jnp.asarray(p0), sc.gains)
        ppdot, pu = peer.accelerations(t, q0, p0)
        np.testing.assert_allclose(pdot, ppdot, rtol=0, atol=1e-9 * np.abs(ppdot).max())
        np.testing.assert_allclose(u, pu, rtol=0, atol=1e-9 * np.abs(pu).max())
    assert not sc.network._closed_form(sc.gains)  # these settings use the explicit loop
