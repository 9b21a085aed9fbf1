"""The paper's spacecraft formation (Section 5) and scaled versions of it."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .agents import N0, hill, orbit_period
from .control import Gains, paper_gains
from .graphs import Graph, mesh
from .network import Network, network
from .references import gco

__all__ = ["Scenario", "paper_sff", "perturbed_states"]

#: Half-widths of docs/model.md's initial perturbation: U[-1, 1]^3 km, U[-0.5, 0.5]^3 km/h.
Q_SPREAD = 1.0
P_SPREAD = 0.5


def perturbed_states(q_ref0, p_ref0, seed: int, batch: int | None = None, *, start: int = 0, count: int | None = None):
    """Seeded initial states of docs/model.md: reference plus independent uniform draws.

    ``rng = numpy.random.default_rng(seed)``; first the position draws
    ``U[-1, 1]`` of shape ([batch,] N, n), then the momentum draws ``U[-0.5, 0.5]``
    of the same shape.  Returns (q0, p0), absolute Hill-frame values.

    ``start`` and ``count`` draw only the samples ``[start, start + count)`` of the batch,
    the same numbers as slicing the whole batch (PCG64 is advanced past the others: each
    uniform draw takes one 64-bit output), so a large Monte Carlo batch is drawn chunk by chunk.
    """
    if batch is None:  # the same draws as a batch of one
        q0, p0 = perturbed_states(q_ref0, p_ref0, seed, 1)
        return q0[0], p0[0]
    one = tuple(np.shape(q_ref0))
    batch = int(batch)
    count = batch - int(start) if count is None else int(count)
    if not (0 <= start and count >= 0 and start + count <= batch):
        raise ValueError(f"`start`, `count` must select samples of the batch of {batch}, got {start}, {count}")
    per = int(np.prod(one))
    out = []
    for spread, skip in ((Q_SPREAD, 0), (P_SPREAD, batch * per)):
        bits = np.random.PCG64(int(seed))
        bits.advance(skip + int(start) * per)
        out.append(np.random.Generator(bits).uniform(-spread, spread, size=(count,) + one))
    return np.asarray(q_ref0) + out[0], np.asarray(p_ref0) + out[1]


@eqx.filter_jit
def _reference(net, t):
    # One compiled call: evaluated eagerly, the reference's nested jvps dispatch (and compile)
    # about ten one-operation programs, 0.25 s at start-up.
    return net.reference(t)


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A ready-to-run formation: graph, network, default gains and horizon."""

    graph: Graph
    network: Network
    gains: Gains
    t_final: float
    model: str

    def reference_state(self, t: float = 0.0):
        """(q_ref, p_ref) of every agent at time t, each (N, n)."""
        q, p = _reference(self.network, jnp.asarray(t, dtype=float))
        return np.asarray(q), np.asarray(p)

    def initial_state(self, seed: int = 0):
        """docs/model.md's seeded perturbation of the reference at t = 0: (q0, p0)."""
        return perturbed_states(*self.reference_state(0.0), seed)

    def initial_states(self, seed: int, batch: int, *, start: int = 0, count: int | None = None):
        """A Monte Carlo batch: (q0, p0) each (batch, N, n); ``start``/``count`` draw only the
        samples [start, start + count) of it (the same numbers)."""
        return perturbed_states(*self.reference_state(0.0), seed, batch, start=start, count=count)


def paper_sff(
    shape=(3, 2),
    model: str = "nonlinear",
    offsets=None,
    n0: float = N0,
    d: float = 5.0,
    *,
    truth: str | None = None,
    mass_spread: float = 0.0,
    gain_spread: float = 0.0,
    hetero_seed: int = 0,
    inclination: float = 55.0,
) -> Scenario:
    """The paper's example on any mesh: Hill-frame spacecraft, GCO leader reference
    (d = 5 km), docs/model.md's offsets, the paper gains, one orbit.

    Args:
        shape: mesh shape, e.g. (3, 2) (the paper), (64,), (8, 8), (4, 4, 3).
        model: the controller's model, ``"nonlinear"`` (default), ``"cw"`` or ``"j2"``.
        offsets: one offset vector per mesh axis, km (default [10, 0, 0], [0, 20, 0], [0, 0, 15]).
        n0: mean motion of the reference orbit, rad/h.
        d: size of the leader's GCO, km.
        truth: the plant when it differs from the controller's model (model mismatch), e.g.
            ``model="cw", truth="nonlinear"`` or ``truth="j2"`` (Schweighart-Sedwick, at ``inclination``).
        mass_spread: heterogeneous agents, masses m_i ~ U[1 - s, 1 + s], known to the controller.
        gain_spread: heterogeneous gains, K_i = k_i K0 and Rb_i = r_i Rb0 with k_i, r_i ~ U[1 - s, 1 + s].
        hetero_seed: seed of the mass and gain draws.
        inclination: degrees, for the J2 model.
    """
    graph = mesh(shape, offsets)
    if graph.n != 3:
        raise ValueError(f"`offsets` must be 3-vectors for spacecraft, got length {graph.n}")
    for name, v in (("mass_spread", mass_spread), ("gain_spread", gain_spread)):
        if not (0.0 <= v < 1.0):
            raise ValueError(f"`{name}` must be in [0, 1) (a relative spread), got {v!r}")
    N = graph.num_agents
    rng = np.random.default_rng(int(hetero_seed))
    mass = rng.uniform(1 - mass_spread, 1 + mass_spread, N) if mass_spread > 0 else None
    ctrl = hill(model, n0=n0, mass=mass, inclination=inclination)
    plant = ctrl if truth is None or truth == model else hill(truth, n0=n0, mass=mass, inclination=inclination)
    net = network(graph, plant, gco(d=d, n0=n0), model=None if plant is ctrl else ctrl)
    gains = paper_gains()
    if gain_spread > 0:
        k = rng.uniform(1 - gain_spread, 1 + gain_spread, N)[:, None, None]
        r = rng.uniform(1 - gain_spread, 1 + gain_spread, N)[:, None, None]
        gains = Gains(K=k * np.asarray(gains.K), Jbar=np.asarray(gains.Jbar), Rbar=r * np.asarray(gains.Rbar))
    return Scenario(graph=graph, network=net, gains=gains, t_final=orbit_period(n0), model=model)
