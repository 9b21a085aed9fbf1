"""Communication as it really is, actuators and sensors: the settings.

The paper (and `formation_jax.simulate` by default) assumes ideal
communication: follower i sees its in-neighbours' q_j, p_j and *actual*
accelerations pdot_j at the same instant, which closes an algebraic loop that
is solved exactly.  The settings here break that assumption in the ways a
real network does; `formation_jax.simulate` routes any non-ideal
setting to the fixed-step simulator of `formation_jax._discrete`.

Modes (``Comm.mode``), for every quantity a follower receives (q_j, p_j, pdot_j):

* ``"ideal"``: the neighbour's value now (the paper).
* ``"delayed"``: the neighbour's value at ``t - delay``.  Before t = 0 nothing
  was sent: a receiver uses the neighbour's initial q_j(0), p_j(0) and zero
  acceleration (the constant initial function of a delay equation).
* ``"sampled"``: every ``sample_period`` all agents send their current q_j,
  p_j and acceleration pdot_j(t_k^-) (computed with the data they held just
  before the sample, so no loop closes); receivers hold it (zero-order hold)
  until the next sample.
* ``"estimated"``: q_j and p_j are received as in ``"ideal"`` but no
  acceleration is sent; the receiver differentiates the received momentum
  through a first-order filter, ``pdot_hat = s / (filter_tau s + 1) p_j``
  (started at rest: pdot_hat(0) = 0).

``drop_prob`` (with any mode): messages are packets, sent every
``sample_period`` (sampled) or every ``packet_period`` (the other modes); each
packet on each edge is lost with probability ``drop_prob`` (seeded, drawn
independently per edge and packet).  A receiver whose packet was lost keeps
the value it had just before (held constant) until a packet arrives again.
With ideal communication an arrived packet means the live value, so the
acceleration loop over the edges that are up is still solved exactly.

`Saturation` clips each agent's control (per axis or in norm),
`Noise` adds seeded zero-mean Gaussian errors to the q and p an agent
measures of itself (and therefore sends), redrawn every packet period.

Settings as traced values: the numbers (delay, sample period, filter tau, drop
probability, packet period, umax, noise levels) are array leaves of these modules,
not static fields, so a compiled run takes new values without compiling again, and a
sweep can vmap over them (`FixedStep` builds its schedule and delay buffer from the
smallest and largest values it is given).  What decides the program's structure stays
static: the mode, the seeds, the saturation kind, and whether links are lossy (a
``drop_prob`` that is an array, or a number > 0) or noise is present (an array
standard deviation, or a number > 0).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Comm", "Saturation", "Noise", "MODES"]

MODES = ("ideal", "delayed", "sampled", "estimated")


def _values(value):
    """The concrete values of a setting (a number or an array), or None when it is traced."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.ndarray, jax.Array, np.number)):
        return np.asarray([np.nan])
    try:
        out = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return np.asarray([np.nan])
    return out if out.size else np.asarray([np.nan])


def _positive(name, value, mode=None):
    v = None if value is None else _values(value)
    if value is None or (v is not None and not (np.all(np.isfinite(v)) and np.all(v > 0))):
        where = f" with mode={mode!r}" if mode else ""
        raise ValueError(f"`{name}` must be a positive number of hours{where}, got {value!r}")


def _is_zero(value) -> bool:
    """A setting given as the plain number 0 (structure off); arrays are always "on"."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value == 0


def _fmt(value) -> str:
    v = _values(value)
    if v is None:
        return "traced"
    return f"{float(v):g}" if v.size == 1 else f"{v.size} values {v.min():g}..{v.max():g}"


class Comm(eqx.Module):
    """How followers receive their neighbours' data (see the module doc).

    Attributes:
        mode: ``"ideal"`` (default), ``"delayed"``, ``"sampled"`` or ``"estimated"``.
        delay: H in hours (``"delayed"`` only).  This and the other numbers may be arrays
            (traced, vmapped: see the module doc).
        sample_period: hold period in hours (``"sampled"`` only).
        filter_tau: time constant of the differentiating filter, hours (``"estimated"`` only).
        drop_prob: probability in [0, 1) that one packet on one edge is lost.
        packet_period: hours between packets in the modes other than ``"sampled"``;
            used by ``drop_prob`` and by `Noise`.
        seed: seeds the packet losses.
    """

    mode: str = eqx.field(static=True, default="ideal")
    delay: float | jax.Array | None = None
    sample_period: float | jax.Array | None = None
    filter_tau: float | jax.Array | None = None
    drop_prob: float | jax.Array = 0.0
    packet_period: float | jax.Array = 0.01
    seed: int = eqx.field(static=True, default=0)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"`mode` must be one of {MODES}, got {self.mode!r}")
        own = {"delayed": "delay", "sampled": "sample_period", "estimated": "filter_tau"}
        for mode, name in own.items():
            value = getattr(self, name)
            if self.mode == mode:
                _positive(name, value, mode)
            elif value is not None:
                raise ValueError(f"`{name}` is only used with mode={mode!r}, but mode={self.mode!r}; remove it")
        p = _values(self.drop_prob)
        if p is not None and not (np.all(p >= 0.0) and np.all(p < 1.0)):
            raise ValueError(f"`drop_prob` must be a probability in [0, 1), got {self.drop_prob!r}")
        _positive("packet_period", self.packet_period)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"`seed` must be a non-negative int, got {self.seed!r}")

    @property
    def lossy(self) -> bool:
        """Packets can be lost: ``drop_prob`` is an array or a number > 0 (static structure)."""
        return not _is_zero(self.drop_prob)

    @property
    def is_ideal(self) -> bool:
        """True for the paper's setting (ideal and lossless)."""
        return self.mode == "ideal" and not self.lossy

    @property
    def tick(self):
        """Hours between packets (the sample period in ``"sampled"`` mode)."""
        return self.sample_period if self.mode == "sampled" else self.packet_period

    def describe(self) -> str:
        extra = {
            "delayed": f" H={_fmt(self.delay)}" if self.delay is not None else "",
            "sampled": f" Ts={_fmt(self.sample_period)}" if self.sample_period is not None else "",
            "estimated": f" tau={_fmt(self.filter_tau)}" if self.filter_tau is not None else "",
        }
        s = self.mode + extra.get(self.mode, "")
        return s + (f" drop={_fmt(self.drop_prob)}" if self.lossy else "")


class Saturation(eqx.Module):
    """Actuator limits: ``kind="axis"`` clips every component to [-umax, umax] (km/h^2),
    ``kind="norm"`` scales u down to |u| <= umax."""

    umax: float | jax.Array
    kind: str = eqx.field(static=True, default="axis")

    def __post_init__(self):
        v = _values(self.umax)
        if v is not None and not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise ValueError(f"`umax` must be a positive number (km/h^2), got {self.umax!r}")
        if self.kind not in ("axis", "norm"):
            raise ValueError(f"`kind` must be 'axis' or 'norm', got {self.kind!r}")

    def __call__(self, u):
        if self.kind == "axis":
            return jnp.clip(u, -self.umax, self.umax)
        sq = jnp.sum(u**2, axis=-1, keepdims=True)
        # sqrt of a safe value: at u = 0 the gradient of sqrt(|u|^2) is 0/0 (NaN in reverse mode,
        # even where the unsaturated branch is selected).
        norm = jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
        scale = jnp.where(sq > self.umax**2, self.umax / norm, 1.0)
        return u * scale


class Noise(eqx.Module):
    """Seeded zero-mean Gaussian measurement errors: standard deviations ``q_std`` (km) and
    ``p_std`` (km/h, on M0 qdot) per component, redrawn every packet period and held between."""

    q_std: float | jax.Array = 0.0
    p_std: float | jax.Array = 0.0
    seed: int = eqx.field(static=True, default=0)

    def __post_init__(self):
        for name in ("q_std", "p_std"):
            value = getattr(self, name)
            v = _values(value)
            if v is not None and not (np.all(np.isfinite(v)) and np.all(v >= 0)):
                raise ValueError(f"`{name}` must be a number >= 0, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"`seed` must be a non-negative int, got {self.seed!r}")

    @property
    def active(self) -> bool:
        """Noise is present: either level is an array or a number > 0 (static structure)."""
        return not (_is_zero(self.q_std) and _is_zero(self.p_std))
