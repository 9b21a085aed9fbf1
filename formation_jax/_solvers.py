"""Fused Tsit5 solvers for diffrax, and the package's error norm.

diffrax's Runge-Kutta solvers run their stages in an inner while loop that
writes every stage increment into a (stages, *y) buffer and reads it back.
On CPU, for states of 10^4 and more agents, those buffer updates cost more
than the vector field itself (measured: 12 ms of a 15 ms Tsit5 step at
N = 16384).  ``FusedTsit5`` is the same method, stage for stage: the stages
are unrolled in Python, so each stage value ``y0 + dt * sum_j a_ij k_j`` is a
single fused elementwise expression.  Same tableau, same error estimate, same
FSAL, the same Tsit5 dense output; it plugs into ``diffrax.diffeqsolve`` like
any solver (step controllers, SaveAt, adjoints).

``AffineTsit5`` is the same method again for a vector field that acts on every
row (agent) of the state by one shared affine map, as the paper's closed-loop
network does when the loop is solved in closed form: one step is then a linear
function of each row's (offset-removed state, weight), so the stages run on a
basis of 2n + 1 rows and one (N, 2n + 1) x (2n + 1, 4n) product applies them to
all N agents (`RowAffineTerm` states the contract).
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from diffrax._solver.tsit5 import _tsit5_tableau, _Tsit5Interpolation
from diffrax._term import WrapTerm  # what diffeqsolve wraps every term in (not exported)

__all__ = ["FusedTsit5", "AffineTsit5", "RowAffineTerm", "rms_norm"]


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
    """The package's default step-size controller: diffrax's PID with `rms_norm`."""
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
        f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state)
        dt, fs, y1 = _stages(terms, t0, t1, y0, args, f0)  # FSAL: y1 is the last stage value
        zero = jax.tree_util.tree_map(jnp.zeros_like, y0)
        y_error = _combine(zero, dt, _tsit5_tableau.b_error, fs)
        k = jax.tree_util.tree_map(lambda *f: dt * jnp.stack(f), *fs)
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, fs[-1], diffrax.RESULTS.successful


def _stages(terms, t0, t1, y0, args, f0):
    """The signed step dt, Tsit5's seven stage rates [f0, ..., f(t1, y1)] and the last stage value y1."""
    tab = _tsit5_tableau
    # The signed step: diffrax integrates t1 < t0 in negated time (a WrapTerm whose contr is
    # -(t1 - t0)), so the stage times run from t0 by (t1 - t0) while y moves by dt * f.
    dt = terms.contr(t0, t1)
    fs = [f0]
    yi = y0
    for a_row, c in zip(tab.a_lower, tab.c):
        yi = _combine(y0, dt, a_row, fs)
        fs.append(terms.vf(t0 + float(c) * (t1 - t0), yi, args))
    return dt, fs, yi


class RowAffineTerm(diffrax.ODETerm):
    """An ODE term whose vector field is one affine map applied to every row of the state.

    ``y`` is a pytree of (R, d) arrays (row i is agent i).  Besides the full
    ``vector_field(t, y, args)`` the term gives its row form,

        vector_field(t, y, args)[i] = linear(t, y[i] - offset[i], args) + weight[i] * forcing(t, args),

    where ``linear(t, e, args)`` maps a pytree ``e`` of (m, d) rows to their rates and is
    *linear* in ``e`` (the same map for every row), and ``forcing(t, args)`` is a pytree of
    (d,) vectors.  ``offset`` is a pytree like ``y`` (a ``None`` leaf means zero) and
    ``weight`` is (R,).  `AffineTsit5` relies on this; any other solver uses
    ``vector_field`` alone.
    """

    linear: Callable[..., Any]
    forcing: Callable[..., Any]
    offset: Any
    weight: jax.Array


class _RowTsit5Interpolation(diffrax.AbstractLocalInterpolation):
    """Tsit5's dense output of an `AffineTsit5` step: ``y(t) = y0 + x @ sum_s b_s(t) kb_s``, with
    ``b_s`` Tsit5's interpolation weights (`_Tsit5Interpolation` applied to the basis rows)."""

    t0: Any
    t1: Any
    y0: Any
    x: jax.Array
    kb: Any

    def __init__(self, *, t0, t1, y0, y1, x, kb):
        del y1
        self.t0, self.t1, self.y0, self.x, self.kb = t0, t1, y0, x, kb

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return jax.tree_util.tree_map(lambda a, b: a - b, self.evaluate(t1), self.evaluate(t0))
        zero = jax.tree_util.tree_map(lambda k: jnp.zeros_like(k[0]), self.kb)
        basis = _Tsit5Interpolation(t0=self.t0, t1=self.t1, y0=zero, y1=zero, k=self.kb).evaluate(t0)
        return _add_columns(self.y0, self.x @ jnp.concatenate(jax.tree_util.tree_leaves(basis), axis=1))


def _add_columns(y, out):
    """``y`` (a pytree of (R, w) leaves) plus the matching column blocks of ``out`` (R, >= sum w)."""
    leaves, treedef = jax.tree_util.tree_flatten(y)
    cuts = np.cumsum([0] + [int(x.shape[1]) for x in leaves])
    return jax.tree_util.tree_unflatten(treedef, [x + out[:, a:b] for x, a, b in zip(leaves, cuts[:-1], cuts[1:])])


class AffineTsit5(FusedTsit5):
    """Tsit5 for a `RowAffineTerm`: the stages of one step on a basis, one product for all rows.

    A Runge-Kutta step of a row-affine field is linear in each row's ``x_i = (y0_i -
    offset_i, weight_i)``: every stage value and rate is ``x_i`` times a matrix that
    depends only on t0, the step and the shared map.  So the seven stages run on the
    m = D + 1 basis rows (the unit vectors of the D state columns with weight 0, and zero
    state with weight 1), the forcing at the seven stage times in one batched call, and the
    step's increment and error estimate reach all R rows by one (R, m) x (m, 2D) product.
    The same method, tableau, error estimate and dense output as `FusedTsit5` (equal
    to round-off, tested); at N = 16384 agents a step costs about 0.5 ms against 1.9 ms.
    """

    term_structure: ClassVar = RowAffineTerm
    interpolation_cls: ClassVar = _RowTsit5Interpolation

    def init(self, terms, t0, t1, y0, args):
        return None  # the basis stages are recomputed every step (cheaper than carrying rates)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tab = _tsit5_tableau
        wrapped = isinstance(terms, WrapTerm)  # diffeqsolve wraps terms; t1 < t0 runs in negated time
        inner = terms.term if wrapped else terms
        sign = terms.direction if wrapped else 1
        leaves, treedef = jax.tree_util.tree_flatten(y0)
        for x in leaves:
            if x.ndim != 2 or x.shape[0] != leaves[0].shape[0]:
                raise ValueError(
                    "AffineTsit5: every state leaf must be (rows, columns) with the same rows, got "
                    f"shapes {[tuple(x.shape) for x in leaves]}"
                )
        offsets = jax.tree_util.tree_leaves(inner.offset, is_leaf=lambda o: o is None)
        if len(offsets) != len(leaves):
            raise ValueError(
                f"AffineTsit5: `offset` must be a pytree like the state ({len(leaves)} leaves), got {len(offsets)}"
            )
        widths = [int(x.shape[1]) for x in leaves]
        D = sum(widths)
        cuts = np.cumsum([0] + widths)
        dtype = jnp.result_type(*leaves)
        dt = terms.contr(t0, t1)  # signed
        stages = affine_basis_stages(inner.linear, inner.forcing, args, t0, t1, dt, sign, treedef, widths, dtype)
        e_basis, _, fs = stages
        zero = jax.tree_util.tree_map(jnp.zeros_like, e_basis)
        inc = jax.tree_util.tree_leaves(_combine(zero, dt, tab.a_lower[-1], fs[:-1]))
        err = jax.tree_util.tree_leaves(_combine(zero, dt, tab.b_error, fs))
        x = jnp.concatenate(
            [y if o is None else y - o for y, o in zip(leaves, offsets)] + [inner.weight[:, None].astype(dtype)], axis=1
        )
        out = x @ jnp.concatenate(inc + err, axis=1)
        y1 = _add_columns(y0, out)
        y_error = jax.tree_util.tree_unflatten(treedef, [out[:, D + a : D + b] for a, b in zip(cuts[:-1], cuts[1:])])
        # Dense output on the basis too: the basis rows' dt * rates (7, m, w) and the rows x, so a
        # saved point is one (R, m) x (m, D) product instead of seven (R, D) stage increments built
        # at every step (at 128x128 with SaveAt(ts) the whole solve went 0.87 -> 0.42 s, 699 steps).
        kb = jax.tree_util.tree_map(lambda *f: dt * jnp.stack(f), *fs)
        dense_info = dict(y0=y0, y1=y1, x=x, kb=kb)
        return y1, y_error, dense_info, None, diffrax.RESULTS.successful


def affine_basis_stages(linear, forcing, args, t0, t1, dt, sign, treedef, widths, dtype):
    """Tsit5's seven stages of one step of a `RowAffineTerm` (its ``linear`` and ``forcing``)
    on the m = D + 1 basis rows.

    Returns ``(e_basis, zs, fs)``: the basis (a pytree like the state of (m, w) leaves: the unit
    rows of the D state columns, then the row of zero state and weight 1), the seven stage
    values ``zs`` (``zs[0]`` is the basis, ``zs[6]`` the step's result) and their rates ``fs``.
    A row x = (y - offset, weight) of the state has stage value ``x @ zs[i]`` (leaves joined).
    ``dt`` is the signed step ``terms.contr(t0, t1)`` and ``sign`` the direction of the times.
    """
    tab = _tsit5_tableau
    D = sum(widths)
    cuts = np.cumsum([0] + list(widths))
    eye = jnp.eye(D + 1, dtype=dtype)
    e_basis = jax.tree_util.tree_unflatten(treedef, [eye[:, a:b] for a, b in zip(cuts[:-1], cuts[1:])])
    w_basis = eye[:, D]
    times = sign * (t0 + jnp.asarray([0.0] + [float(c) for c in tab.c], dtype) * (t1 - t0))
    force = jax.vmap(lambda t: forcing(t, args))(times)  # every stage's forcing at once

    def rates(i, e):
        lin = linear(times[i], e, args)
        return jax.tree_util.tree_map(lambda a, f: a + w_basis[:, None] * f[i][None, :], lin, force)

    zs = [e_basis]
    fs = [rates(0, e_basis)]
    for i, a_row in enumerate(tab.a_lower, start=1):
        zs.append(_combine(e_basis, dt, a_row, fs))
        fs.append(rates(i, zs[-1]))
    return e_basis, zs, fs
