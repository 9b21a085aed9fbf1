"""The hand-written reverse passes of the fixed-step loss, over delayed links (`formation_jax._adjoint`)
and estimated accelerations (`formation_jax._adjoint_estimated`), against JAX's reverse mode of the
same run (``adjoint="checkpoint"``)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from formation_jax import _adjoint, _adjoint_estimated, _discrete

from .helpers import scenario

MESH = (4, 3)


def _graph_network():
    """Not a mesh: two leaders, in-degrees 1 to 3 (neighbour means by gather and segment sum)."""
    edges = [(2, 0), (2, 1), (3, 2), (3, 0), (4, 3), (4, 1), (4, 2), (5, 4)]
    pos = np.random.default_rng(0).normal(size=(6, 3))
    offsets = np.array([pos[i] - pos[j] for i, j in edges])
    g = fj.from_edges(6, edges, offsets, leaders=(0, 1))
    sc = scenario(MESH, "nonlinear")
    return fj.network(g, sc.network.plant, sc.network.ref), sc.gains


CASES = {
    # delay off the step grid: 1 in 5 steps split at a multiple of the delay
    "mesh, shared gains": (lambda: (scenario(MESH, "nonlinear").network, scenario(MESH, "nonlinear").gains), 0.0523),
    # per-agent gains and masses, the CW model, the delay exactly 5 steps (on the grid, no splits)
    "per-agent gains and masses": (
        lambda: (lambda sc: (sc.network, sc.gains))(fj.paper_sff((5,), model="cw", gain_spread=0.2, mass_spread=0.3)),
        "5dt",
    ),
    "graph": (_graph_network, 0.05),
    # estimated accelerations: the nonlinear plant on the mesh, and on the edge list
    "estimated, mesh": (lambda: (scenario(MESH, "nonlinear").network, scenario(MESH, "nonlinear").gains), "tau"),
    "estimated, graph": (_graph_network, "tau"),
}


def _setup(case):
    make, delay = CASES[case]
    net, gains = make()
    if delay == "5dt":
        delay = 5 * _discrete.make_plan(fj.Comm("delayed", delay=0.05), 1.0, 2).dt
    comm = fj.Comm("estimated", filter_tau=0.05) if delay == "tau" else fj.Comm("delayed", delay=delay)
    rng = np.random.default_rng(1)
    N = net.num_agents
    q_ref, p_ref = net.reference(0.0)
    q0 = jnp.asarray(np.asarray(q_ref)[None] + rng.normal(size=(2, N, 3)))
    p0 = jnp.asarray(np.asarray(p_ref)[None] + 0.3 * rng.normal(size=(2, N, 3)))
    return net, gains, comm, q0, p0


@pytest.mark.parametrize(
    "case",
    # The edge list's neighbour mean is transposed by the same code as the mesh's (`jax.vjp`): slow only.
    [c if "graph" not in c else pytest.param(c, marks=pytest.mark.slow) for c in CASES],
)
def test_hand_written_gradient_equals_jax_reverse_mode(case):
    """Gains (K, Jbar, Rbar, shared or per agent) and both initial states, over a batch of two."""
    net, gains, comm, q0, p0 = _setup(case)
    plan = _discrete.make_plan(comm, 1.0, 2)
    want = _adjoint_estimated.reverse if comm.mode == "estimated" else _adjoint._reverse
    assert _adjoint.reverse_pass(net, gains, comm, plan, None, None) is want
    if case == "mesh, shared gains":
        assert plan.splits > 0
    if case == "per-agent gains and masses":
        assert plan.splits == 0 and gains.per_agent and net.hetero_mass
    loop = _discrete.make_loop(net, comm)

    def loss(diff, adjoint):
        g, q, p = diff

        def one(q, p):
            return _discrete.rollout(net, g, q, p, comm, plan, loop, save=False, adjoint=adjoint)["cost"]

        return jnp.mean(jax.vmap(one)(q, p))

    vg = {a: jax.jit(jax.value_and_grad(lambda d, a=a: loss(d, a))) for a in _discrete.ADJOINTS}
    (v_a, g_a), (v_c, g_c) = vg["auto"]((gains, q0, p0)), vg["checkpoint"]((gains, q0, p0))
    # The same rollout; recording its steps adds outputs, so XLA may round its arithmetic differently.
    np.testing.assert_allclose(float(v_a), float(v_c), rtol=1e-14)
    for a, c in zip(jax.tree_util.tree_leaves(g_a), jax.tree_util.tree_leaves(g_c)):
        scale = float(jnp.max(jnp.abs(c)))
        assert scale > 0
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=0, atol=1e-10 * scale)


def test_what_the_pass_does_not_cover_goes_to_jax_reverse_mode():
    """The peak's cotangent, or a traced delay being differentiated: the same gradients as
    ``adjoint="checkpoint"`` (JAX's pass, taken instead)."""
    net, gains, comm, q0, p0 = _setup("mesh, shared gains")
    q0, p0 = q0[0], p0[0]
    model = {a: fj.FixedStep(net, comm, 0.25, adjoint=a) for a in _discrete.ADJOINTS}

    def peak_and_cost(g, a):
        r = model[a](g, q0, p0)
        return r["cost"] + r["peak"]

    def by_delay(d, a):
        return model[a](gains, q0, p0, comm=fj.Comm("delayed", delay=d))["cost"]

    for f, x in ((peak_and_cost, gains), (by_delay, jnp.asarray(0.0523))):
        got, want = (eqx.filter_jit(eqx.filter_grad(lambda x, a=a, f=f: f(x, a)))(x) for a in _discrete.ADJOINTS)
        for a, c in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            assert float(jnp.max(jnp.abs(c))) > 0
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-12, atol=0)


def test_adjoint_validation():
    net = scenario(MESH, "nonlinear").network
    with pytest.raises(ValueError, match=r"`adjoint` must be one of \('auto', 'checkpoint'\), got 'exact'"):
        fj.FixedStep(net, fj.Comm("delayed", delay=0.05), 1.0, adjoint="exact")


def test_which_runs_the_hand_written_passes_serve():
    """Estimated accelerations with shared gains and mass, without drops, noise or saturation; delayed
    links without drops; JAX's pass for everything else."""
    sc = scenario(MESH, "nonlinear")
    net, gains = sc.network, sc.gains
    spread = fj.paper_sff((5,), gain_spread=0.2)
    est, late = fj.Comm("estimated", filter_tau=0.05), fj.Comm("delayed", delay=0.05)
    lossy = fj.Comm("estimated", filter_tau=0.05, drop_prob=0.2)
    noise = fj.Noise(q_std=1e-3)

    def pick(net, gains, comm, sat=None, noise=None):
        return _adjoint.reverse_pass(net, gains, comm, _discrete.make_plan(comm, 1.0, 2, None, noise), sat, noise)

    assert pick(net, gains, est) is _adjoint_estimated.reverse
    assert pick(net, gains, late) is _adjoint._reverse
    assert pick(spread.network, spread.gains, est) is None  # per-agent gains
    heavy = fj.paper_sff((5,), mass_spread=0.2)
    assert pick(heavy.network, heavy.gains, est) is None  # per-agent masses
    assert pick(heavy.network, heavy.gains, late) is _adjoint._reverse
    mismatch = fj.paper_sff((5,), model="cw", truth="nonlinear")
    assert pick(mismatch.network, mismatch.gains, est) is None and pick(mismatch.network, mismatch.gains, late) is None
    assert pick(net, gains, lossy) is None
    assert pick(net, gains, fj.Comm("delayed", delay=0.05, drop_prob=0.2)) is None
    assert pick(net, gains, est, noise=noise) is None
    assert pick(net, gains, est, sat=fj.Saturation(20.0)) is None
    assert pick(net, gains, fj.Comm()) is None
