"""Integrate a network with diffrax and return a `Trajectory`."""

from __future__ import annotations

import os

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from . import _budget, _discrete, _edges, _progress
from ._checks import concrete, device_array
from ._solvers import AffineTsit5, FusedTsit5, RowAffineTerm, pid_controller
from .comm import Comm, Noise, Saturation
from .control import Gains
from .network import Network

__all__ = ["Trajectory", "SimulationError", "simulate", "solve", "save_trajectory", "astype"]


#: Default step budget of the adaptive solver (`simulate`'s ``max_steps``).
ADAPTIVE_MAX_STEPS = 100_000


class SimulationError(RuntimeError):
    """The ODE solve failed (max steps hit, step size collapsed, or non-finite state)."""


class Trajectory(eqx.Module):
    """A simulated network on the save grid (T points, N agents, n dof).

    Fields: ``t`` (T,), ``q``, ``p``, ``u``, ``q_ref``, ``p_ref`` (T, N, n),
    ``leaders`` (N,) bool, ``shape`` (mesh shape or None), ``num_steps``
    (accepted solver steps).  ``u`` is None when controls were not saved.
    """

    t: jax.Array
    q: jax.Array
    p: jax.Array
    u: jax.Array | None
    q_ref: jax.Array
    p_ref: jax.Array
    leaders: jax.Array
    num_steps: jax.Array
    shape: tuple[int, ...] | None = eqx.field(static=True, default=None)

    @property
    def q_err(self):
        """Position errors qt_i = q_i - q_i^ref ([Error]), (T, N, n)."""
        return self.q - self.q_ref

    @property
    def p_err(self):
        """Momentum errors pt_i = p_i - p_i^ref, (T, N, n)."""
        return self.p - self.p_ref

    def save(self, path: str | os.PathLike):
        save_trajectory(path, self)


def save_trajectory(path, traj: Trajectory):
    """Write docs/model.md's out.npz: t, q, p, u, q_ref (T, N, n), leaders (N,), shape (D,)."""
    shape = np.asarray(traj.shape if traj.shape is not None else (traj.q.shape[1],), dtype=np.int64)
    u = traj.u if traj.u is not None else np.full(np.shape(traj.q), np.nan)
    with open(path, "wb") as fh:
        np.savez(
            fh,
            t=np.asarray(traj.t),
            q=np.asarray(traj.q),
            p=np.asarray(traj.p),
            u=np.asarray(u),
            q_ref=np.asarray(traj.q_ref),
            leaders=np.asarray(traj.leaders, dtype=bool),
            shape=shape,
        )


@eqx.filter_jit
def _vector_field(net, t, y, gains):
    return net.vector_field(t, y, gains)


@eqx.filter_jit
def _error_field(t, e, A):
    return e @ A.T if A.ndim == 2 else jnp.einsum("nij,nj->ni", A, e)


@eqx.filter_jit
def _error_field_residual(net, t, e, A):
    n = net.n
    rate = _error_field(t, e, A)
    return jnp.concatenate([rate[:, :n], rate[:, n:] + net.error_residual(t, e)], axis=1)


@eqx.filter_jit
def _row_linear(net, t, e, gains):
    return net._row_linear(e, gains)


@eqx.filter_jit
def _row_forcing(net, t, gains):
    return net._row_forcing(t, gains)


def _term(net: Network, gains: Gains):
    """The network's ODE term; a `RowAffineTerm` when the loop has its closed form.

    In closed form every agent's rates are ``linear(q_i - Z_i, p_i) + r_i forcing(t)`` with one
    shared linear map (`Network._row_linear`, `Network._row_forcing`), the structure
    `AffineTsit5` exploits.
    """
    # The vector field is its own jitted function: a solve traces it at every stage of every
    # trace of the step (7 stages, and diffrax traces the step several times, more under vmap and
    # grad); as one jitted call, later traces reuse its jaxpr and its batched and differentiated
    # forms.  XLA inlines the call, so the compiled program is the same.  Measured: tracing the
    # tuner's value_and_grad on 8x8 15.7 s -> 5.4 s.
    # The network enters the term as a pytree (`jax.tree_util.Partial`), not in closures: a
    # closure is a new static object at every call, so each eager `solve` compiled its program
    # afresh; the same functions over a network leaf find the compiled program again.
    net = net.with_mass_inverse()  # M0^-1 once per solve, not at every evaluation
    vf = Partial(_vector_field, net)
    if net._closed_form(gains):
        return RowAffineTerm(
            vf,
            linear=Partial(_row_linear, net),
            forcing=Partial(_row_forcing, net),
            offset=(net.loop_target, None),
            weight=net.reach,
        )
    return diffrax.ODETerm(vf)


def solve(
    net: Network,
    gains: Gains,
    q0,
    p0,
    ts,
    *,
    solver=None,
    rtol=1e-8,
    atol=1e-8,
    stepsize_controller=None,
    dt0=None,
    max_steps=100_000,
    adjoint=None,
    throw=False,
    progress=False,
):
    """The pure diffrax solve: returns ``(q, p, result, num_steps)`` on the grid ``ts``.

    Usable under ``jit``, ``grad`` and ``vmap``.  ``ts`` (T,) is the save grid,
    from ``ts[0]`` to ``ts[-1]``; ``solver`` defaults to Tsit5: `AffineTsit5` when the
    loop has its closed form (the paper's setting: exact model, shared mass and gains), where
    every agent follows one shared affine map and a step is one product over the agents,
    else `FusedTsit5` (diffrax's Tsit5 tableau with fused stages); ``stepsize_controller`` to
    ``diffrax.PIDController(rtol, atol, norm=formation_jax.rms_norm)``; for a fixed-step run pass
    ``diffrax.ConstantStepSize()`` and ``dt0``.

    With an exact model and per-agent gains or masses (`Network.decoupled`) the solve
    integrates every agent's error against what it follows, ``d/dt e_i = A_i e_i``
    (`Network.error_state`), instead of the state with a loop solve at every evaluation, and
    brings the saved points back by two loop solves each (`Network.from_error`); ``rtol`` and
    ``atol`` then apply to those errors.  A controller model that differs from the plant in its
    potential only adds the potentials' difference (`Network.error_residual`, one loop solve
    per evaluation); the reference's own motion stays out of the integration either way.
    """
    errors = net.decoupled(gains)
    if errors:
        net = net.with_mass_inverse()
        field = _error_field if net.exact_model else Partial(_error_field_residual, net)
        term, default = diffrax.ODETerm(field), FusedTsit5()
        y0, args = net.error_state(ts[0], q0, p0), net.error_matrix(gains)
    else:
        term = _term(net, gains)
        default = AffineTsit5() if isinstance(term, RowAffineTerm) else FusedTsit5()
        y0, args = (q0, p0), gains
    if stepsize_controller is None:
        stepsize_controller = pid_controller(rtol, atol)
    kwargs = {}
    if adjoint is not None:
        kwargs["adjoint"] = adjoint
    sol = diffrax.diffeqsolve(
        term,
        default if solver is None else solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=dt0,
        y0=y0,
        args=args,
        saveat=_saveat(ts, progress),
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        throw=throw,
        **kwargs,
    )
    if errors:
        # One saved point at a time (`lax.map`): vmapped, the wavefront solves of all points at once
        # held 0.6 GB more at 128x128 with 201 saves, and were no faster.
        q, p = jax.lax.map(lambda a: net.from_error(*a), (jnp.asarray(ts, sol.ys.dtype), sol.ys))
    else:
        q, p = sol.ys
    return q, p, sol.result, sol.stats["num_accepted_steps"]


def _saveat(ts, progress):
    """Only the endpoints when ``ts`` has two points: SaveAt(t0, t1) needs no dense output, so XLA
    drops the (stages, N, n) interpolation coefficients every step builds for SaveAt(ts) (measured
    14 % of a Tsit5 step at 128x128); the saved values are the same states (t1's is y1 itself)."""
    if progress:  # formation_jax._progress.report at about 50 save points: a progress bar

        def tell(t, y, args):
            frac = (t - ts[0]) / (ts[-1] - ts[0])
            count = np.shape(ts)[0]
            _progress.report_at(jnp.round(frac * (count - 1)).astype(int), count, frac)
            return y

        return diffrax.SaveAt(ts=ts, fn=tell)
    return diffrax.SaveAt(t0=True, t1=True) if np.shape(ts)[0] == 2 else diffrax.SaveAt(ts=ts)


@eqx.filter_jit
def _run(net, gains, q0, p0, ts, solver, controller, dt0, max_steps, save_controls, progress=False):
    q, p, result, steps = solve(
        net,
        gains,
        q0,
        p0,
        ts,
        solver=solver,
        stepsize_controller=controller,
        dt0=dt0,
        max_steps=max_steps,
        progress=progress,
    )
    q_ref, p_ref = jax.vmap(net.reference)(ts)
    u = jax.vmap(lambda t, qq, pp: net.control(t, qq, pp, gains))(ts, q, p) if save_controls else None
    return q, p, u, q_ref, p_ref, result, steps, result == diffrax.RESULTS.successful


def _as_state(net: Network, x0):
    if isinstance(x0, dict) or hasattr(x0, "files"):
        q0, p0 = x0["q"], x0["p"]
    else:
        try:
            q0, p0 = x0
        except (TypeError, ValueError):
            raise ValueError("`x0` must be a pair (q0, p0) or a mapping with 'q' and 'p'") from None
    # NumPy input goes by device_put: jnp.asarray would compile a conversion program per shape.
    q0, p0 = (
        jnp.asarray(a, dtype=float) if isinstance(a, jax.Array) else device_array(np.asarray(a, float))
        for a in (q0, p0)
    )
    want = (net.num_agents, net.n)
    for name, a in (("q0", q0), ("p0", p0)):
        if a.shape != want:
            raise ValueError(f"`x0` {name} must have shape {want} (N, n), got {a.shape}")
        val = concrete(a)
        if val is not None and not np.all(np.isfinite(val)):
            raise ValueError(f"`x0` {name} has non-finite entries (NaN or inf)")
    return q0, p0


def simulate(
    net: Network,
    x0,
    gains: Gains,
    *,
    t_final: float | None = None,
    num_saves: int = 1001,
    ts=None,
    solver=None,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    stepsize_controller=None,
    dt0=None,
    max_steps: int | None = None,
    save_controls: bool = True,
    comm: Comm | None = None,
    saturation: Saturation | None = None,
    noise: Noise | None = None,
    dt: float | None = None,
    dtype=None,
    memory_limit=None,
    progress=False,
) -> Trajectory:
    """Simulate the closed-loop network from ``x0 = (q0, p0)`` (absolute values, (N, n) each).

    Args:
        net: the formation, from `formation_jax.network` (or a scenario's ``network``).
        x0: initial state ``(q0, p0)``, absolute positions (km) and momenta, (N, n) each.
        gains: a `formation_jax.Gains`, shared (n, n) or per agent (N, n, n).
        t_final: horizon in hours (default one orbit, 2 pi / n0).
        num_saves: points of the save grid from 0 to ``t_final`` inclusive.
        ts: an explicit increasing save grid instead (first point is t0).
        solver: a diffrax solver (default Tsit5: `formation_jax.AffineTsit5` when the
            loop has its closed form, else `formation_jax.FusedTsit5`, see `solve`;
            ``diffrax.Tsit5()`` gives the same steps, slower on CPU).
        rtol: relative tolerance of the default ``PIDController``.
        atol: absolute tolerance of the default ``PIDController``.
        stepsize_controller: any diffrax step controller (overrides rtol/atol).
        max_steps: step budget: of the adaptive solver (default 100000; reaching it raises
            `SimulationError`), or of a fixed-step run, which is refused before it starts when
            its steps exceed it (default 1000000).
        save_controls: also evaluate u on the grid (memory T x N x n).
        comm: a `formation_jax.Comm` (default ideal: the paper).
        saturation: a `formation_jax.Saturation` of the controls (default none).
        noise: a `formation_jax.Noise` on the agents' own measurements (default none).
        dt: largest fixed step in hours of the non-ideal simulator (default 0.005).
        dtype: ``jnp.float32`` runs the whole solve in single precision (network, gains,
            state; about 7 significant digits: loosen rtol/atol to >= 1e-5).  Default: float64,
            which every check of the project uses.
        memory_limit: the memory the run may take, GiB (``8``) or a size (``"500MiB"``); default the
            memory available now.  A run whose estimate (saves, solver state, delay buffers; see
            `formation_jax.resources`) exceeds it is refused with a ``ValueError`` before it starts.
        progress: ``True`` shows a progress bar with the time left on stderr while the run
            computes (a host callback at about 50 save points; not under ``jit``/``vmap`` of this
            function).

    Any non-ideal ``comm``, a ``saturation`` or active ``noise`` runs the fixed-step RK4
    simulator of `formation_jax._discrete` on the save grid from 0 to ``t_final``
    (``ts``, ``solver``, tolerances and step controllers do not apply there).

    Raises:
        SimulationError: the solver did not reach ``t_final`` (max steps, step
            size collapse) or the state became non-finite; the message says
            what and the last time reached.
    """
    if not isinstance(net, Network):
        raise ValueError(f"`net` must be a formation_jax Network, got {type(net).__name__}")
    if not isinstance(gains, Gains):
        raise ValueError(f"`gains` must be formation_jax Gains, got {type(gains).__name__}")
    if gains.n != net.n:
        raise ValueError(f"`gains` are {gains.n} x {gains.n} but the agents have n={net.n}")
    for name in ("K", "Jbar", "Rbar"):
        g = getattr(gains, name)
        if g.ndim == 3 and g.shape[0] != net.num_agents:
            raise ValueError(f"`gains.{name}` has {g.shape[0]} per-agent entries, expected {net.num_agents}")
    q0, p0 = _as_state(net, x0)
    if dtype is not None:
        if jnp.dtype(dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
            raise ValueError(f"`dtype` must be float32 or float64, got {dtype!r}")
        net, gains, q0, p0 = astype((net, gains, q0, p0), dtype)
    for name, val, cls in (("comm", comm, Comm), ("saturation", saturation, Saturation), ("noise", noise, Noise)):
        if val is not None and not isinstance(val, cls):
            raise ValueError(f"`{name}` must be a formation_jax {cls.__name__}, got {type(val).__name__}")
    noise = noise if noise is not None and noise.active else None  # zero noise is no noise (one compile)
    if max_steps is not None and not (isinstance(max_steps, (int, np.integer)) and max_steps > 0):
        raise ValueError(f"`max_steps` must be a positive integer, got {max_steps!r}")
    if needs_discrete(comm, saturation, noise):
        if ts is not None:
            raise ValueError(
                "`ts` is not supported with non-ideal `comm`, `saturation` or `noise`; give "
                "`t_final` and `num_saves` (the fixed-step grid must contain the save grid)"
            )
        return _simulate_discrete(
            net,
            gains,
            q0,
            p0,
            comm or Comm(),
            saturation,
            noise,
            t_final,
            num_saves,
            dt,
            max_steps,
            memory_limit,
            progress,
        )
    if dt is not None:
        raise ValueError("`dt` is the step of the non-ideal simulator; with ideal communication use `dt0`")
    if ts is None:
        t_final = _discrete.horizon(net, t_final)
        if int(num_saves) < 2:
            raise ValueError(f"`num_saves` must be >= 2, got {num_saves!r}")
        ts = device_array(np.linspace(0.0, float(t_final), int(num_saves)).astype(q0.dtype))
    else:
        grid = concrete(ts)
        ts = jnp.asarray(ts, dtype=q0.dtype)
        if ts.ndim != 1 or ts.size < 2 or (grid is not None and not np.all(np.diff(grid) > 0)):
            raise ValueError("`ts` must be a strictly increasing 1-D grid with at least 2 points")
    max_steps = ADAPTIVE_MAX_STEPS if max_steps is None else max_steps
    _budget.check(estimate(net.num_agents, net.n, int(ts.shape[0]), save_controls, network=False), memory_limit)
    if stepsize_controller is None:
        stepsize_controller = pid_controller(rtol, atol)
    with _progress_bar(progress, "simulate "):
        q, p, u, q_ref, p_ref, result, steps, ok = _run(
            net,
            gains,
            q0,
            p0,
            ts,
            solver,
            stepsize_controller,
            dt0,
            int(max_steps),
            bool(save_controls),
            bool(progress),
        )
        if progress:  # the bar ends when the run does
            q = jax.block_until_ready(q)
    if isinstance(q, jax.core.Tracer):
        q = eqx.error_if(q, ~ok, "formation_jax.simulate: solve failed")
    else:
        _raise_on_failure(result, q, p, ts, steps, max_steps, ok)
    return Trajectory(
        t=ts, q=q, p=p, u=u, q_ref=q_ref, p_ref=p_ref, leaders=net.leaders, num_steps=steps, shape=net.shape
    )


def astype(tree, dtype):
    """Cast every floating-point array of a pytree (a Network, Gains, states) to ``dtype``."""

    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def needs_discrete(comm, saturation, noise) -> bool:
    """True when the setting leaves the paper's ideal, unsaturated, noise-free network."""
    return (comm is not None and not comm.is_ideal) or saturation is not None or (noise is not None and noise.active)


@eqx.filter_jit
def _run_discrete(net, gains, q0, p0, comm, plan, loop, saturation, noise, progress=False):
    """The saved trajectory only: the run's peak and final errors are then not computed."""
    r = _discrete.rollout(net, gains, q0, p0, comm, plan, loop, saturation, noise, save=True, progress=progress)
    return {k: r[k] for k in ("q", "p", "u")}


def estimate(num_agents: int, n: int, num_saves: int, save_controls: bool = True, *, network: bool = True):
    """`formation_jax.resources.Estimate` of an adaptive run: the network, the solver's working set,
    the saved trajectory (its steps are bounded by the solver's own ``max_steps``)."""
    N, f = int(num_agents), 8
    est = _budget.Estimate()
    if network:
        est.add("network", _budget.NETWORK_BYTES_PER_AGENT * N, "`net`")
    est.add("state", _budget.STATE_COPIES * 2 * N * n * f, "`net`")
    saved = _budget.SAVED_ARRAYS - (0 if save_controls else 1)
    est.add("saves", saved * int(num_saves) * N * n * f, "`num_saves`")
    return est


def _progress_bar(progress, what):
    """The context of a run's progress: a new `Progress` for ``progress=True``, the given one,
    or nothing."""
    import contextlib

    if not progress:
        return contextlib.nullcontext()
    return progress if isinstance(progress, _progress.Progress) else _progress.Progress(1.0, what)


def _simulate_discrete(
    net, gains, q0, p0, comm, saturation, noise, t_final, num_saves, dt, max_steps, memory_limit, progress
):
    t_final = _discrete.horizon(net, t_final)
    plan = _discrete.make_plan(comm, t_final, num_saves, dt, noise)
    est = _discrete.estimate(net.num_agents, net.n, plan, comm, noise, edges=_edges.edge_rows(net), network=False)
    _budget.check(est, memory_limit, max_steps)
    loop = _discrete.make_loop(net, comm, saturation)
    with _progress_bar(progress, "simulate "):
        res = _run_discrete(net, gains, q0, p0, comm, plan, loop, saturation, noise, bool(progress))
        if progress:
            res = jax.block_until_ready(res)
    ts = jnp.linspace(0.0, float(t_final), int(num_saves))
    q, p = res["q"], res["p"]
    finite = np.all(np.isfinite(np.asarray(q)), axis=(1, 2)) & np.all(np.isfinite(np.asarray(p)), axis=(1, 2))
    if not finite.all():
        last = int(np.nonzero(finite)[0][-1]) if finite.any() else 0
        raise SimulationError(
            f"simulation produced a non-finite state after t = {float(ts[last]):.6g} h (the network "
            f"diverged, or the fixed step dt = {plan.dt:.3g} h is too large for these gains: lower `dt`)"
        )
    q_ref, p_ref = jax.vmap(net.reference)(ts)
    return Trajectory(
        t=ts,
        q=q,
        p=p,
        u=res["u"],
        q_ref=q_ref,
        p_ref=p_ref,
        leaders=net.leaders,
        num_steps=jnp.asarray(plan.num_steps),
        shape=net.shape,
    )


def _raise_on_failure(result, q, p, ts, steps, max_steps, ok):
    finite = np.all(np.isfinite(np.asarray(q)), axis=(1, 2)) & np.all(np.isfinite(np.asarray(p)), axis=(1, 2))
    if bool(ok) and finite.all():
        return
    ts = np.asarray(ts)
    last = int(np.nonzero(finite)[0][-1]) if finite.any() else -1
    t_last = float(ts[last]) if last >= 0 else float(ts[0])
    if not bool(ok):
        if result == diffrax.RESULTS.max_steps_reached:
            what = f"max_steps={max_steps} reached ({int(steps)} accepted steps)"
        else:
            what = f"diffrax stopped: {result!r}"
        raise SimulationError(
            f"simulation failed before t_final = {float(ts[-1]):.6g} h: {what}; the last "
            f"saved finite state is at t = {t_last:.6g} h (raise `max_steps`, loosen the "
            "tolerances, or check the gains and initial state)"
        )
    raise SimulationError(
        f"simulation produced a non-finite state after t = {t_last:.6g} h (the network "
        "diverged or the gains are unstable)"
    )
