"""Feasibility-guarded gradient descent on the gains, optax style (pure init / update).

Every accepted iterate satisfies docs/model.md's constraints: K > 0, Rbar > 0,
Jbar = -Jbar^T (by the parameterisation), F_d Hurwitz and a contractivity
margin at or above ``margin_floor``.  A proposed step that breaks them, or
whose loss is not finite, is halved (up to ``max_shrink`` times) and otherwise
rejected: the iterate stays where it is, so no infeasible point is ever
accepted.  Two tuners share that guard: `guarded` (a first-order optax
transformation such as Adam, whose steps may raise the loss) and
`guarded_lbfgs` (quasi-Newton directions with a backtracking line search that
accepts a step only if it lowers the loss enough).  The eigenvalue checks are
hard checks on concrete values (NumPy), never differentiated.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import formation_jax as fj

__all__ = [
    "TunerState",
    "StepInfo",
    "Feasibility",
    "Tuner",
    "check_feasible",
    "guarded",
    "guarded_lbfgs",
    "make_optimizer",
]


class Feasibility(NamedTuple):
    ok: bool
    abscissa: float
    margin: float
    eps: float
    link_gain: float = float("nan")  # peak gain of one link, when a limit is set


def check_feasible(gains: fj.Gains, margin_floor: float, M=None, link=None) -> Feasibility:
    """docs/model.md's constraints on concrete gains (structure is guaranteed by theta).

    Args:
        gains: concrete gains.
        margin_floor: the smallest contractivity margin accepted.
        M: the shared mass matrix (default I).
        link: optional ``(comm, max_gain)``: the peak gain of one link under ``comm``
            (`formation_jax.link_response`) must also be <= ``max_gain``.
    """
    absc = fj.spectral_abscissa(gains)
    margin, eps = fj.contractivity_margin(gains, M)
    ok = bool(np.isfinite(absc) and absc < 0 and margin >= margin_floor)
    link_gain = float("nan")
    if link is not None:
        comm, max_gain = link
        link_gain = fj.link_response(gains, comm, M=M).peak_gain
        ok = ok and link_gain <= max_gain
    return Feasibility(ok, absc, margin, eps, link_gain)


class TunerState(NamedTuple):
    """The optimiser's whole state (a pytree of arrays and scalars)."""

    theta: Any  # accepted parameters
    opt_state: Any  # optax state
    loss: Any  # training loss at theta
    grad: Any  # its gradient
    step: Any  # number of update calls made


class StepInfo(NamedTuple):
    accepted: bool
    shrinks: int
    loss: float  # training loss at the new accepted theta
    feasibility: Feasibility


def make_optimizer(lr: float = 0.05, schedule: str = "constant", steps: int = 100) -> optax.GradientTransformation:
    """Adam with a constant or cosine-decayed learning rate."""
    if not lr > 0:
        raise ValueError(f"`lr` must be > 0, got {lr}")
    if schedule == "constant":
        sched = lr
    elif schedule == "cosine":
        sched = optax.cosine_decay_schedule(lr, max(int(steps), 1), alpha=0.1)
    else:
        raise ValueError(f"`schedule` must be 'constant' or 'cosine', got {schedule!r}")
    return optax.adam(sched)


class Tuner(NamedTuple):
    """A pair of pure functions, as optax's GradientTransformation, and ``template(theta)``: a
    `TunerState` of the tuner's structure without evaluating the loss (to read a checkpoint into)."""

    init: Callable
    update: Callable
    template: Callable | None = None


def _template(opt_init):
    return lambda theta: TunerState(theta, opt_init(theta), jnp.zeros(()), theta, jnp.asarray(0))


def guarded(
    value_and_grad: Callable,
    optimizer: optax.GradientTransformation,
    gains_of: Callable,
    margin_floor: float = 1e-3,
    max_shrink: int = 6,
    M=None,
    link=None,
) -> Tuner:
    """Build ``init(theta) -> TunerState`` and ``update(state) -> (state, StepInfo)``.

    ``value_and_grad(theta) -> (loss, grad)`` is the (jitted) objective;
    ``gains_of(theta) -> Gains`` the parameterisation.  ``update`` computes
    the optax step from the stored gradient and tries ``theta + 2^-k delta``
    (k = 0..max_shrink) until a candidate is feasible with a finite loss and
    gradient; the optax state advances either way (its moments keep the
    gradient history), the parameters only on acceptance.  ``link = (comm, max_gain)`` adds the
    peak link gain to the feasibility checks (`check_feasible`).
    """
    opt_update = jax.jit(optimizer.update)

    def init_fn(theta) -> TunerState:
        theta, loss, grad = _start(theta, value_and_grad, gains_of, margin_floor, M, link)
        return TunerState(theta, optimizer.init(theta), loss, grad, jnp.asarray(0))

    def update_fn(state: TunerState):
        updates, opt_state = opt_update(state.grad, state.opt_state, state.theta)
        for k in range(max_shrink + 1):
            cand = state.theta + updates * (0.5**k)
            feas = check_feasible(gains_of(cand), margin_floor, M, link)
            if not feas.ok:
                continue
            loss, grad = value_and_grad(cand)
            if np.isfinite(float(loss)) and bool(jnp.all(jnp.isfinite(grad))):
                new = TunerState(cand, opt_state, loss, grad, state.step + 1)
                return new, StepInfo(True, k, float(loss), feas)
        feas = check_feasible(gains_of(state.theta), margin_floor, M, link)
        new = TunerState(state.theta, opt_state, state.loss, state.grad, state.step + 1)
        return new, StepInfo(False, max_shrink + 1, float(state.loss), feas)

    return Tuner(init_fn, update_fn, _template(optimizer.init))


def guarded_lbfgs(
    value_and_grad: Callable,
    gains_of: Callable,
    margin_floor: float = 1e-3,
    max_shrink: int = 6,
    M=None,
    link=None,
    memory: int = 10,
    c1: float = 1e-4,
    value: Callable | None = None,
) -> Tuner:
    """L-BFGS with a feasibility-guarded backtracking line search (same `Tuner` pair as `guarded`).

    The direction is optax's `optax.scale_by_lbfgs` (the two-loop recursion over the last
    ``memory`` pairs ``s = theta_{k+1} - theta_k``, ``y = g_{k+1} - g_k``), ``d = -P_k g_k``; its
    first step (and every restart) is the gradient scaled to length at most 1.  ``update`` tries
    ``theta + 2^-k d`` for k = 0..max_shrink and accepts the first candidate that is feasible
    (`check_feasible`), has a finite loss and gradient, and lowers the loss by Armijo's rule

        L(theta + a d) <= L(theta) + c1 a g^T d.

    So, unlike Adam's, every accepted step lowers the training loss.  A pair with ``s^T y <= 0``
    (the loss is not convex along the step) would make P_k indefinite: the memory restarts from
    the new point instead.  When no candidate is accepted the iterate stays, the memory restarts
    (steepest descent next), and ``StepInfo.accepted`` is False; a second refusal in a row means
    that no feasible step lowers the loss from here.  ``TunerState.opt_state`` is
    ``(lbfgs state, d)``.

    ``value(theta) -> loss``, if given, is the loss alone (equal to ``value_and_grad``'s loss):
    the line search then tries candidates by their loss and takes the gradient of the one it
    accepts only.  That pays where the gradient costs many forward solves (the fixed-step loss's
    five to seven) and the line search often backtracks.
    """
    if memory < 1:
        raise ValueError(f"`memory` must be >= 1, got {memory!r}")
    lbfgs = optax.scale_by_lbfgs(memory)
    direction = jax.jit(lbfgs.update)

    def restart(theta, grad):
        d, st = direction(grad, lbfgs.init(theta), theta)
        return st, -d

    def init_fn(theta) -> TunerState:
        theta, loss, grad = _start(theta, value_and_grad, gains_of, margin_floor, M, link)
        return TunerState(theta, restart(theta, grad), loss, grad, jnp.asarray(0))

    def update_fn(state: TunerState):
        (st, d), theta, loss0 = state.opt_state, state.theta, float(state.loss)
        slope = float(jnp.vdot(state.grad, d))
        if not (np.isfinite(slope) and slope < 0):  # not a descent direction: steepest descent
            st, d = restart(theta, state.grad)
            slope = float(jnp.vdot(state.grad, d))
        for k in range(max_shrink + 1):
            a = 0.5**k
            cand = theta + a * d
            feas = check_feasible(gains_of(cand), margin_floor, M, link)
            if not feas.ok:
                continue
            if value is not None:
                loss_f = float(value(cand))
                if not (np.isfinite(loss_f) and loss_f <= loss0 + c1 * a * slope):
                    continue
            loss, grad = value_and_grad(cand)
            loss_f = float(loss)
            if not (np.isfinite(loss_f) and bool(jnp.all(jnp.isfinite(grad)))):
                continue
            if loss_f <= loss0 + c1 * a * slope:
                curvature = float(jnp.vdot(cand - theta, grad - state.grad))
                if curvature > 0:
                    d_new, st = direction(grad, st, cand)
                    st_d = (st, -d_new)
                else:
                    st_d = restart(cand, grad)
                new = TunerState(cand, st_d, loss, grad, state.step + 1)
                return new, StepInfo(True, k, loss_f, feas)
        feas = check_feasible(gains_of(theta), margin_floor, M, link)
        new = TunerState(theta, restart(theta, state.grad), state.loss, state.grad, state.step + 1)
        return new, StepInfo(False, max_shrink + 1, loss0, feas)

    return Tuner(init_fn, update_fn, _template(lambda th: (lbfgs.init(th), jnp.zeros_like(th))))


def _start(theta, value_and_grad, gains_of, margin_floor, M, link):
    """``(theta, loss, grad)`` at a feasible start with a finite loss, else a ValueError."""
    theta = jnp.asarray(theta)
    feas = check_feasible(gains_of(theta), margin_floor, M, link)
    if not feas.ok:
        extra = "" if link is None else f", peak link gain {feas.link_gain:.4g} (must be <= {link[1]:g})"
        raise ValueError(
            f"the starting gains are infeasible: spectral abscissa {feas.abscissa:.4g} "
            f"(must be < 0), contractivity margin {feas.margin:.4g} (must be >= "
            f"margin_floor = {margin_floor:g}){extra}"
        )
    loss, grad = value_and_grad(theta)
    if not np.isfinite(float(loss)):
        raise ValueError("the starting gains give a non-finite loss (the solve failed)")
    return theta, loss, grad
