"""A fused explicit Runge-Kutta solver for diffrax (Tsit5's tableau by default).

diffrax's Runge-Kutta solvers run their stages in an inner while loop that
writes every stage increment into a (stages, *y) buffer and reads it back.
On CPU, for states of 10^4 and more agents, those buffer updates cost more
than the vector field itself (measured: 12 ms of a 15 ms Tsit5 step at
N = 16384).  ``FusedTsit5`` is the same method, stage for stage: the stages
are unrolled in Python, so each stage value ``y0 + dt * sum_j a_ij k_j`` is a
single fused elementwise expression.  Same tableau, same error estimate, same
FSAL, the same Tsit5 dense output; it plugs into ``diffrax.diffeqsolve`` like
any solver (step controllers, SaveAt, adjoints).
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
from diffrax._solver.tsit5 import _tsit5_tableau, _Tsit5Interpolation

__all__ = ["FusedTsit5", "rms_norm"]


@jax.custom_jvp
def _rms(v):
    return jnp.sqrt(jnp.mean(jnp.square(v)))


@_rms.defjvp
def _rms_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    out = _rms(v)
    # d sqrt(mean v^2) = mean(v dv) / rms; zero at v = 0 (as optimistix.two_norm), not nan.
    safe = jnp.where(out == 0, 1.0, out)
    return out, jnp.where(out == 0, 0.0, jnp.mean(v * dv) / safe)


def rms_norm(y):
    """Root mean square of every element of the pytree ``y``: ``sqrt(mean(y**2))``.

    The same number as diffrax's default error norm (``optimistix.rms_norm``), which sums
    each leaf separately.  Here the leaves are joined into one vector first: for a state
    (q, p) XLA on CPU otherwise fuses each leaf's error scaling (a division by
    ``atol + rtol * max(|y0|, |y1|)``) into its own reduction kernel, which ran at 0.39 ms
    per leaf at N = 16384 against 0.27 ms for both leaves joined (one elementwise pass and
    one reduction); a FusedTsit5 step went from 2.6 to 1.9 ms.  Pass it as
    ``diffrax.PIDController(..., norm=formation_jax.rms_norm)``, as every default
    controller of the package does.
    """
    leaves = [jnp.ravel(x) for x in jax.tree_util.tree_leaves(y)]
    if not leaves:
        return jnp.zeros(())
    v = leaves[0] if len(leaves) == 1 else jnp.concatenate(leaves)
    if v.size == 0:
        return jnp.zeros((), v.dtype)
    return _rms(v)


def pid_controller(rtol, atol):
    """The package's default step-size controller: diffrax's PID with :func:`rms_norm`."""
    return diffrax.PIDController(rtol=rtol, atol=atol, norm=rms_norm)


def _combine(y0, dt, coeffs, ks):
    """y0 + dt * sum_j coeffs[j] * ks[j], leaf by leaf, skipping zero coefficients."""

    def leaf(y, *k):
        acc = None
        for a, kk in zip(coeffs, k):
            if a != 0.0:
                term = float(a) * kk
                acc = term if acc is None else acc + term
        return y if acc is None else y + dt * acc

    return jax.tree_util.tree_map(leaf, y0, *ks)


class FusedTsit5(diffrax.AbstractAdaptiveSolver):
    """Tsitouras' 5(4) method with unrolled, fused stages (ODETerm only)."""

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = _Tsit5Interpolation

    def order(self, terms):
        return 5

    def error_order(self, terms):
        return 5

    def init(self, terms, t0, t1, y0, args):
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tab = _tsit5_tableau
        # The signed step: diffrax integrates t1 < t0 in negated time (a WrapTerm whose contr is
        # -(t1 - t0)), so the stage times run from t0 by (t1 - t0) while y moves by dt * f.
        dt = terms.contr(t0, t1)
        f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state)
        fs = [f0]
        yi = y0
        for a_row, c in zip(tab.a_lower, tab.c):
            yi = _combine(y0, dt, a_row, fs)
            fs.append(terms.vf(t0 + float(c) * (t1 - t0), yi, args))
        y1 = yi  # Tsit5 is FSAL: the last stage row is b_sol, evaluated at t1
        zero = jax.tree_util.tree_map(jnp.zeros_like, y0)
        y_error = _combine(zero, dt, tab.b_error, fs)
        k = jax.tree_util.tree_map(lambda *f: dt * jnp.stack(f), *fs)
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, fs[-1], diffrax.RESULTS.successful
