"""The fixed-step simulator's link models, each alone against a known answer (no RK4 around it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from formation_jax import _channels, _discrete, _edges, _rates, _rows

from .helpers import scenario

MESH = (4, 3)


def _wiring(sc, comm, saturation=None):
    net = sc.network.with_mass_inverse()
    g = sc.gains
    loop = _discrete.make_loop(net, comm, saturation)
    return _channels.Wiring(net, g, g.K, g.F, net.leaders[:, None], loop, False)


def _state(sc, seed=3):
    """A perturbed (q, p) and an arbitrary acceleration a, (N, 3) each."""
    q, p = (np.asarray(x) for x in sc.initial_state(seed))
    a = np.random.default_rng(seed).normal(size=q.shape)
    return q, p, a


def _sent_forcing_numpy(sc, q, p, a):
    """f_i = mean_j (K q_j - F M^-1 p_j + M a_j) over in-neighbours j (0 for leaders), by the graph."""
    K, F = np.asarray(sc.gains.K), np.asarray(sc.gains.F)
    M = np.asarray(sc.network.model.M)
    per = q @ K.T - (p @ np.linalg.inv(M).T) @ F.T + a @ M.T
    f = np.zeros_like(q)
    for i in range(sc.graph.num_agents):
        preds = sc.graph.predecessors(i)
        if preds.size:
            f[i] = per[preds].mean(axis=0)
    return f


def test_delayed_reads_are_exact_for_cubics_within_a_piece_and_never_cross_a_jump():
    """The buffer holds a cubic on [H, 2H) and another one from 2H on (a jump at the multiple 2H):
    every read of piece 1 returns the first cubic exactly, up to the piece's last instant."""
    H, dt, slots = 0.05, 0.005, 40
    comm = fj.Comm("delayed", delay=H)
    link = _channels.Delayed(None, comm, None, dt=dt, slots=slots)
    tk = np.arange(slots) * dt
    first = lambda s: 2.0 - 3.0 * s + 40.0 * s**2 - 700.0 * s**3  # noqa: E731
    second = lambda s: -5.0 + s  # noqa: E731
    rows = np.where(tk < 2 * H - 1e-12, first(tk), second(tk))
    hist = (jnp.asarray(np.stack([rows, 2 * rows], axis=1)[:, None, :]),)  # (slots, 1, 2)
    for t in np.linspace(2 * H, 3 * H - 1e-3, 13):  # reads at t - H in piece P = 1
        P = link.piece(t)
        assert int(P) == 1
        step_start = dt * np.floor(t / dt + 1e-9)
        win = link.window(hist, {}, step_start)
        assert int(win[1]) == 1  # the window's piece: the step start's
        (got,) = link.read(win, t - H)
        np.testing.assert_allclose(np.asarray(got)[0], [first(t - H), 2 * first(t - H)], rtol=0, atol=1e-12)


def test_drops_hold_where_a_packet_is_lost_and_arrive_at_their_rate():
    sc = scenario(MESH, "nonlinear")
    net = sc.network
    E, n = net.dst.shape[0], net.n
    edges = _edges.make_edges(net)  # the mesh's slots; compared below edge by edge in the network's order
    pos = edges.positions()
    drops = _channels.Drops(0.3, jax.random.PRNGKey(7), edges, E, n)
    slots = np.asarray([drops.arrivals(k) for k in range(400)])
    assert slots.shape == (400, edges.size)
    live = slots[:, pos]
    assert not slots[:, np.setdiff1d(np.arange(edges.size), pos)].any()  # padding never arrives
    # 400 E Bernoulli(0.7) draws: the mean within 4 standard deviations.
    assert abs(live.mean() - 0.7) < 4 * np.sqrt(0.21 / live.size)
    np.testing.assert_array_equal(np.asarray(drops.arrivals(5)), slots[5])  # seeded per packet
    # The packets are drawn per network edge: the edge list sees the same ones.
    listed = _channels.Drops(0.3, jax.random.PRNGKey(7), _edges.EdgeList(net.src, None, None), E, n)
    np.testing.assert_array_equal(np.asarray(listed.arrivals(5)), live[5])
    rng = np.random.default_rng(0)
    sq, sp, sa = (rng.normal(size=(net.num_agents, n)) for _ in range(3))
    held = rng.normal(size=(E, 3 * n))
    d = drops.hold(edges.of_network(jnp.asarray(held)), jnp.asarray(slots[0]))
    per_edge = drops.over_edges(d, sq, sp, sa)
    rq, rp, ra = (np.asarray(x)[pos] for x in per_edge)
    src = np.asarray(net.src)
    up = live[0][:, None]
    np.testing.assert_array_equal(rq, np.where(up, sq[src], held[:, :n]))
    np.testing.assert_array_equal(rp, np.where(up, sp[src], held[:, n : 2 * n]))
    np.testing.assert_array_equal(ra, np.where(up, sa[src], held[:, 2 * n :]))
    np.testing.assert_array_equal(np.asarray(drops.on_packet(d, 9)["live"]), slots[9])
    # Each agent's sum of what its edges hold, from the edges that are up and the held sum of the
    # others (constant between packets): the sum over the per-edge values, exactly on a 2-D mesh.
    for j, x in enumerate((sq, sp, sa)):
        want = np.zeros_like(x)
        np.add.at(want, np.asarray(net.dst), (rq, rp, ra)[j])
        np.testing.assert_array_equal(np.asarray(drops.sum_of(d, jnp.asarray(x), j)), want)
        np.testing.assert_array_equal(np.asarray(edges.sum(per_edge[j])), want)


def test_sampled_links_hold_the_sample_until_the_next_packet():
    sc = scenario(MESH, "nonlinear")
    comm = fj.Comm("sampled", sample_period=0.03)
    link = _channels.make_link(_wiring(sc, comm), comm, None, None)
    assert isinstance(link, _channels.Sampled)
    q, p, a = _state(sc)
    d, y, hist = link.init(q, p)
    assert hist is None and y == {}
    np.testing.assert_allclose(np.asarray(d["f"]), _sent_forcing_numpy(sc, q, p, 0 * a), atol=1e-12)
    # Between packets what the agents receive does not depend on t or on their state.
    f1, dw, recv = link.receive(0.01, {"q": q + 1, "p": p}, d, None, q + 1, p)
    assert dw is None and recv is None
    np.testing.assert_array_equal(np.asarray(f1), np.asarray(d["f"]))
    d2 = link.on_packet(d, {"qm": q, "pm": p, "a": a}, 1)
    np.testing.assert_allclose(np.asarray(d2["f"]), _sent_forcing_numpy(sc, q, p, a), atol=1e-12)


def test_estimated_links_differentiate_the_received_velocity_through_the_filter():
    """With a constant received velocity v the filter state w relaxes to v: k explicit Euler steps of
    w' = (v - w) / tau leave the estimate (v - w) / tau = (v - w(0)) / tau (1 - h / tau)^k."""
    sc = scenario(MESH, "nonlinear")
    tau = 0.05
    comm = fj.Comm("estimated", filter_tau=tau)
    link = _channels.make_link(_wiring(sc, comm), comm, None, None)
    q, p, _ = _state(sc)
    d, y, _ = link.init(q, p)
    np.testing.assert_array_equal(np.asarray(y["w"]), p)  # M = I: the velocities; the estimate starts at 0
    w0 = np.zeros_like(p)
    h, steps = 1e-3, 100
    w = jnp.asarray(w0)
    for _ in range(steps):
        _, dw, _ = link.receive(0.0, {"w": w}, d, None, q, p)
        w = w + h * dw
    want = p / tau * (1 - h / tau) ** steps
    f, est, _ = link.receive(0.0, {"w": w}, d, None, q, p)
    np.testing.assert_allclose(np.asarray(est), want, rtol=1e-10)
    # What the followers receive: the neighbours' positions, velocities and estimated accelerations.
    np.testing.assert_allclose(np.asarray(f), _sent_forcing_numpy(sc, q, p, np.asarray(est)), atol=1e-9)


def test_ideal_links_with_every_packet_up_solve_the_full_loop_and_with_none_hold():
    """Masked loop with drops: every edge up is the network's own loop (`Network.accelerations`);
    every edge down gives each follower its own base term plus the mean held acceleration."""
    sc = scenario(MESH, "nonlinear")
    comm = fj.Comm("ideal", drop_prob=0.2)
    w = _wiring(sc, comm)
    link = _channels.make_link(w, comm, None, None)
    assert isinstance(link, _channels.Ideal) and link.drops is not None
    net = w.net
    E, n = net.dst.shape[0], net.n
    q, p, _ = _state(sc)
    t = 0.3
    qr, vr, ar = net.leader_state(t)
    edges = w.loop.edges  # the mesh's slots: per-edge values in and out through the network's order
    pos = edges.positions()
    held = np.random.default_rng(1).normal(size=(E, 3 * n))
    up = link.drops.hold(edges.of_network(jnp.asarray(held)), edges.of_network(jnp.ones((E,), bool)))
    a, u, recv = link.accelerations(t, q, p, q, p, p, qr, vr, ar, up)
    want, _ = net.accelerations(t, q, p, sc.gains, controls=False)
    np.testing.assert_allclose(np.asarray(a), np.asarray(want), atol=1e-9)
    np.testing.assert_allclose(np.asarray(recv)[pos, 2 * n :], np.asarray(want)[np.asarray(net.src)], atol=1e-9)
    # Every edge down: a follower's acceleration is its own part (from the held q and v) plus the
    # mean of the accelerations its edges hold.
    down = link.drops.hold(up["held"], jnp.zeros((edges.size,), bool))
    a0, _, _ = link.accelerations(t, q, p, q, p, p, qr, vr, ar, down)
    nothing = link.drops.hold(up["held"].at[:, 2 * n :].set(0.0), down["live"])
    a_none, _, _ = link.accelerations(t, q, p, q, p, p, qr, vr, ar, nothing)
    held_mean = np.zeros_like(q)
    dst = np.asarray(net.dst)
    for i in range(net.num_agents):
        if np.any(dst == i):
            held_mean[i] = held[dst == i, 2 * n :].mean(axis=0)
    np.testing.assert_allclose(np.asarray(a0), np.asarray(a_none) + held_mean, atol=1e-9)


@pytest.mark.parametrize("mode, kw", [("delayed", dict(delay=0.05)), ("estimated", dict(filter_tau=0.05))])
def test_every_mode_builds_its_own_link_model(mode, kw):
    sc = scenario(MESH, "nonlinear")
    comm = fj.Comm(mode, **kw)
    plan = _discrete.make_plan(comm, 0.2, 2)
    link = _channels.make_link(_wiring(sc, comm), comm, plan, None)
    assert type(link).__name__ == mode.capitalize() and link.drops is None
    lossy = fj.Comm(mode, drop_prob=0.1, **kw)
    with pytest.raises(ValueError, match="`loop` with the per-edge layout"):
        _channels.make_link(_wiring(sc, comm), lossy, plan, None)  # built without the drops' slots


def _lossy_state(sc, comm, seed=5):
    """An `Ideal` lossy link with a random packet state: random edges up, random held values."""
    w = _wiring(sc, comm)
    link = _channels.make_link(w, comm, None, None)
    edges, n = w.loop.edges, w.net.n
    rng = np.random.default_rng(seed)
    E = w.net.dst.shape[0]
    held = edges.of_network(jnp.asarray(rng.normal(size=(E, 3 * n))))
    d = link.drops.hold(held, edges.of_network(jnp.asarray(rng.random(E) < 0.6)))
    q, p, _ = _state(sc, seed)
    return w, link, d, {"q": jnp.asarray(q), "p": jnp.asarray(p)}


@pytest.mark.parametrize(
    "shape, spread", [(MESH, {}), (MESH, dict(gain_spread=0.2, mass_spread=0.3)), ((12,), {})], ids=str
)
def test_lossy_ideal_links_errors_map_the_states_and_their_rates(shape, spread):
    """Between packets each agent's error against what it holds (`Ideal.to_errors`) is a fixed
    linear map of the states: mapping back gives the states, `error_rates` is that map of the
    states' rates from the loop solve (`Ideal.accelerations`), a sub-step (`error_step`) is RK4 of
    those rates, and a packet's solve gives the loop's accelerations and what the edges hold."""
    sc = fj.paper_sff(shape, **spread)
    comm = fj.Comm("ideal", drop_prob=0.3)
    w, link, d, y = _lossy_state(sc, comm)
    assert link.errors_apply(True) and not link.errors_apply(False)
    t = 0.3
    z = link.to_errors(y, d)
    back = link.from_errors(z, d)
    for k in ("q", "p"):
        np.testing.assert_allclose(np.asarray(back[k]), np.asarray(y[k]), rtol=0, atol=1e-9)
    q, p = y["q"], y["p"]
    vm = _rows.mv(w.net.model.M_inv, p)
    a, _, recv = link.accelerations(t, q, p, q, p, vm, *w.net.leader_state(t), d)
    rates = {"q": vm, "p": a}  # the states' rates; the map without its held part is linear
    no_held = {**d, "held_sum": jnp.zeros_like(d["held_sum"])}
    want = link.to_errors(rates, no_held)
    np.testing.assert_allclose(np.asarray(link.error_rates(t, z, d)), np.asarray(want), rtol=1e-12, atol=1e-9)
    h = 0.004
    rk4 = _rates.rk4(lambda s, z: (link.error_rates(s, z, d), None), t, h, z)[0]
    np.testing.assert_allclose(np.asarray(link.error_step(t, h, z, d)), np.asarray(rk4), rtol=1e-13, atol=1e-10)
    x, recv_z = link.packet_from_errors(t, z, d)
    np.testing.assert_allclose(np.asarray(x["p"]), np.asarray(p), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(recv_z), np.asarray(recv), rtol=1e-12, atol=1e-9)


def test_lossy_ideal_runs_step_the_errors_like_the_states(monkeypatch):
    """A lossy run with ideal links stepped on the agents' errors (one loop solve per sub-step)
    gives the trajectory of the same run stepped on the states (a loop solve per evaluation),
    with shared and with per-agent gains and masses."""
    comm = fj.Comm("ideal", drop_prob=0.3, packet_period=0.02)
    runs = {}
    for errors in (True, False):
        if not errors:
            monkeypatch.setattr(_channels.Ideal, "errors_apply", lambda self, cancel: False)
        for spread in ({}, dict(gain_spread=0.2, mass_spread=0.3)):
            sc = fj.paper_sff(MESH, **spread)
            tr = fj.simulate(sc.network, sc.initial_state(2), sc.gains, t_final=0.4, num_saves=5, comm=comm)
            runs[errors, bool(spread)] = tr
    for spread in (False, True):
        new, old = runs[True, spread], runs[False, spread]
        for k in ("q", "p", "u"):
            a, b = np.asarray(getattr(new, k)), np.asarray(getattr(old, k))
            assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b)), (spread, k)
        assert not np.allclose(np.asarray(new.q), np.asarray(runs[True, not spread].q))


def test_measurement_errors_are_gaussian_with_the_given_deviations():
    """`Sensor.draw` (Box-Muller of the seeded uniforms): every column of a draw, and one agent's
    column over packets, is N(0, std^2) by Kolmogorov-Smirnov; q and p errors are uncorrelated;
    the draws of two packets differ and a packet's draw repeats."""
    import scipy.stats

    N, n = 4096, 3
    sensor = _channels.Sensor(fj.Noise(q_std=0.2, p_std=0.05, seed=4), jax.random.PRNGKey(4), (N, n), jnp.float64)
    draw = jax.jit(lambda k: sensor.draw(k))
    z = np.asarray(draw(7))
    std = np.array([0.2] * n + [0.05] * n)
    for j in range(2 * n):
        assert scipy.stats.kstest(z[:, j] / std[j], "norm").pvalue > 1e-3, j
    over_packets = np.stack([np.asarray(draw(k))[5] for k in range(400)]) / std
    for j in range(2 * n):
        assert scipy.stats.kstest(over_packets[:, j], "norm").pvalue > 1e-3, j
    corr = np.corrcoef(z[:, :n].ravel(), z[:, n:].ravel())[0, 1]
    assert abs(corr) < 4 / np.sqrt(N * n)
    assert np.array_equal(z, np.asarray(draw(7))) and not np.allclose(z, np.asarray(draw(8)))
    # docs/model.md's formula from the packet's 64-bit words, in NumPy (cos and sin in float64 here:
    # the single-precision angle and its cos and sin move a sample by up to about 3e-7 of its radius).
    b = np.asarray(jax.random.bits(jax.random.fold_in(jax.random.PRNGKey(4), 7), (N, n), jnp.uint64))
    r = np.sqrt(-2.0 * np.log(((b >> np.uint64(24)).astype(np.float64) + 0.5) * 2.0**-40))
    theta = 2.0 * np.pi * (b & np.uint64(2**24 - 1)).astype(np.float64) * 2.0**-24
    ref = np.concatenate([r * np.cos(theta), r * np.sin(theta)], axis=1)
    assert np.all(np.abs(z / std - ref) <= 5e-7 * np.concatenate([r, r], axis=1))  # theta to 2.4e-7 rad


def test_a_run_without_the_cost_steps_the_errors_and_keeps_the_peak(monkeypatch):
    """`FixedStep(cost=False)` (the SAS sweep's runs): with ideal links and drops it steps the
    agents' errors (`Ideal.error_step` is traced) and gives the peak, c_N and final errors of the
    run that integrates the cost on the states, with no cost or loss; with delayed links it is the
    same run without the cost."""
    traced = []
    step = _channels.Ideal.error_step
    monkeypatch.setattr(_channels.Ideal, "error_step", lambda self, *a: traced.append(1) or step(self, *a))
    sc = fj.paper_sff(MESH)
    q0, p0 = sc.initial_state(2)
    for comm in (fj.Comm("ideal", drop_prob=0.3, packet_period=0.02), fj.Comm("delayed", delay=0.05, drop_prob=0.3)):
        out = {}
        for cost in (True, False):
            traced.clear()
            out[cost] = fj.FixedStep(sc.network, comm, 0.4, cost=cost)(sc.gains, q0, p0)
            assert bool(traced) == (comm.mode == "ideal" and not cost), (comm, cost)
        assert "loss" not in out[False] and "cost" not in out[False] and float(out[True]["loss"]) > 0
        for k in ("peak", "peak0", "c_N", "final", "final_q"):
            np.testing.assert_allclose(float(out[False][k]), float(out[True][k]), rtol=1e-12, err_msg=k)
    with pytest.raises(ValueError, match="`cost` must be True or False, got 0"):
        fj.FixedStep(sc.network, None, 0.4, cost=0)
