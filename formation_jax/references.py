"""Leader reference trajectories q_r(t); derivatives by forward-mode autodiff.

A reference is any callable ``t -> q_r(t)`` of shape (n,).  ``reference_state``
returns ``(q_r, qdot_r, qddot_r)`` by two nested ``jax.jvp``, so users only
write the position.  Units: km and hours for the spacecraft examples.
"""

from __future__ import annotations

from typing import Callable, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .agents import N0

__all__ = ["GCO", "PCO", "FunctionReference", "gco", "pco", "reference_state"]


class GCO(eqx.Module):
    """General circular orbit (docs/model.md):

    q_r(t) = [d/2 cos(n0 t + phase), -d sin(n0 t + phase), sqrt(3)/2 d cos(n0 t + phase)].

    A natural (force-free) relative orbit of the CW equations.
    """

    d: float = 5.0
    n0: float = N0
    phase: float = 0.0
    z_scale: ClassVar[float] = 0.5 * 3.0**0.5

    def __call__(self, t):
        th = self.n0 * t + self.phase
        c, s = jnp.cos(th), jnp.sin(th)
        return jnp.stack([0.5 * self.d * c, -self.d * s, self.z_scale * self.d * c])


class PCO(GCO):
    """Projected circular orbit: q_r(t) = [d/2 cos th, -d sin th, d cos th], th = n0 t + phase; natural for CW."""

    z_scale: ClassVar[float] = 1.0


class FunctionReference(eqx.Module):
    """Wrap a user function ``t -> q_r(t)`` (it must be JAX-traceable)."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, t):
        return jnp.asarray(self.fn(t))


def gco(d: float = 5.0, n0: float = N0, phase: float = 0.0) -> GCO:
    return GCO(d=float(d), n0=float(n0), phase=float(phase))


def pco(d: float = 5.0, n0: float = N0, phase: float = 0.0) -> PCO:
    return PCO(d=float(d), n0=float(n0), phase=float(phase))


def reference_state(ref: Callable, t):
    """(q_r(t), qdot_r(t), qddot_r(t)), each (n,), by nested jax.jvp."""
    t = jnp.asarray(t)
    if not jnp.issubdtype(t.dtype, jnp.floating):  # keep float32 times float32 (dtype option)
        t = t.astype(jnp.result_type(float))

    def vel(s):
        return jax.jvp(ref, (s,), (jnp.ones_like(s),))

    (q, v), (_, a) = jax.jvp(vel, (t,), (jnp.ones_like(t),))
    return q, v, a
