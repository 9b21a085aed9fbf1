"""Fixed-step simulator for non-ideal communication, saturation and noise.

The settings of `formation_jax.comm` make the network a hybrid system:
delay equations (``"delayed"``), held packets (``"sampled"``, drops), a filter
state (``"estimated"``), piecewise-constant noise.  Adaptive ODE solvers are
the wrong tool for that, so these runs use classical RK4 on a fixed grid
inside one ``lax.scan`` (differentiable, vmappable, jit-compiled once per shape):

* the step ``dt`` divides the save interval and is at most ``dt_max``,
  ``delay / 5``, ``filter_tau / 2`` and the packet period;
* packets ("ticks") fall at k * tick, independent of ``dt``: a step that
  contains a tick is split there into two RK4 sub-steps, so the integration
  never crosses a jump of the held data (the result converges at RK4 order
  as ``dt -> 0``; the tick schedule does not move with ``dt``); without saves
  the sub-steps are the iterations of one flat scan (`Plan.splits` counts the
  split steps);
* delayed signals are read from a ring buffer of the senders' transmitted
  (q, p, pdot) at the step grid by 4-point (cubic) Lagrange interpolation
  within one smooth piece (the signals jump at the multiples of the delay),
  and without packets the steps are split at those multiples too, so those
  runs converge at RK4 order as well;
* with ideal communication the acceleration loop is still solved exactly:
  its closed form in the paper's setting (exact model, shared mass and gains, no noise), the
  network's loop solver when nothing else changes, a masked forward
  substitution over the edges that are up when packets drop, and a nonlinear
  forward substitution ``pdot_i = drift_i + sat(v_i + mean_j pdot_j)`` under
  saturation (both by the wavefronts on a mesh, by topological levels otherwise);
* the running cost of docs/model.md's loss is an extra RK4 state, and the sup of
  max_i |(qt_i, pt_i)| over the step grid is carried for c_N.

What each setting sends, holds and receives is a link model of `formation_jax._channels`
(delay buffer and its reads, held samples, the filter, drops, noise; the ideal links' exact loop,
with the structures of `formation_jax._masked`); this module has the schedule (`make_plan`), the
stepper (`rollout`) and `FixedStep`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _adjoint, _budget, _channels, _clock, _edges, _progress, _rates
from ._masked import Loop, make_loop
from ._rows import drift as _drift
from ._rows import gyro as _gyro
from ._rows import mv as _mv
from .agents import N0, _sq_rows, orbit_period
from .comm import Comm, Noise, Saturation, _values
from .control import Gains
from .network import Network

__all__ = ["Plan", "make_plan", "rollout", "FixedStep", "estimate"]


class Plan(eqx.Module):
    """The static schedule of one discrete run."""

    dt: float = eqx.field(static=True)
    num_saves: int = eqx.field(static=True)  # save points including t = 0
    stride: int = eqx.field(static=True)  # steps between saves
    slots: int = eqx.field(static=True)  # delay-buffer slots (0: no delay)
    limited_by: str = eqx.field(static=True, default="`dt`")  # the setting that caps the step
    # The steps split at a packet or (delayed runs without packets) a multiple of the delay: a run
    # without saves (`FixedStep`) takes ``num_steps + splits`` RK4 sub-steps.
    splits: int = eqx.field(static=True, default=0)

    @property
    def num_steps(self) -> int:
        return (self.num_saves - 1) * self.stride

    @property
    def num_substeps(self) -> int:
        """RK4 steps the run takes, the splits included."""
        return self.num_steps + self.splits

    @property
    def t_final(self) -> float:
        return self.num_steps * self.dt


def horizon(net: Network, t_final=None) -> float:
    """``t_final`` checked (a positive number of hours), or one orbit of the reference by default."""
    if t_final is None:
        return orbit_period(getattr(net.ref, "n0", None) or N0)
    try:
        value = float(t_final)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"`t_final` must be a positive number of hours, got {t_final!r}")
    return value


def _has_packets(comm: Comm, noise: Noise | None) -> bool:
    """Packets fall on a schedule (sampling, drops or noise), so steps are split at them."""
    return comm.mode == "sampled" or comm.lossy or (noise is not None and noise.active)


def _bound(name, value, pick):
    """The smallest or largest concrete value of a setting (``pick`` is min or max)."""
    v = _values(value)
    if v is None:
        raise ValueError(
            f"`{name}` is traced: the fixed-step schedule needs concrete values; build the FixedStep (or "
            "plan) with the values, or the range of values, it will run with"
        )
    return float(pick(v))


def make_plan(
    comm: Comm, t_final: float, num_saves: int, dt_max: float | None = None, noise: Noise | None = None
) -> Plan:
    """Choose ``dt``: the largest step <= ``dt_max`` (default 0.005 h), ``delay / 5``, ``filter_tau / 2`` and (with
    packets: drops, sampling or noise) the packet period that divides ``t_final / (num_saves - 1)``,
    so at most one packet falls in a step.  With settings given as arrays (a sweep), the smallest
    delay and packet period set the step and the largest delay the delay buffer."""
    dt_max = 0.005 if dt_max is None else dt_max
    if not (isinstance(dt_max, (int, float)) and math.isfinite(dt_max) and dt_max > 0):
        raise ValueError(f"`dt` must be a positive number of hours, got {dt_max!r}")
    if int(num_saves) < 2:
        raise ValueError(f"`num_saves` must be >= 2, got {num_saves!r}")
    caps = [(float(dt_max), "`dt`")]
    if comm.mode == "delayed":
        caps.append((_bound("delay", comm.delay, np.min) / MIN_DELAY_STEPS, "`delay`"))
    if comm.mode == "estimated":  # the filter's pole -1 / tau: RK4 is unstable beyond |lambda dt| = 2.79
        caps.append((_bound("filter_tau", comm.filter_tau, np.min) / 2.0, "`filter_tau`"))
    if _has_packets(comm, noise):
        tick = "`sample_period`" if comm.mode == "sampled" else "`packet_period`"
        caps.append((_bound("packet period", comm.tick, np.min), tick))
    cap, limited_by = min(caps, key=lambda c: c[0])
    interval = float(t_final) / (int(num_saves) - 1)
    stride = max(1, math.ceil(interval / cap - 1e-9))
    dt = interval / stride
    slots = int(math.floor(_bound("delay", comm.delay, np.max) / dt)) + 6 if comm.mode == "delayed" else 0
    splits = _splits(comm, noise, dt, stride * (int(num_saves) - 1))
    return Plan(dt=dt, num_saves=int(num_saves), stride=stride, slots=slots, limited_by=limited_by, splits=splits)


def _events(comm: Comm, noise: Noise | None):
    """(name, period) of the instants a run's steps are split at, or None: the packets (sampling,
    drops or noise), else in a delayed run the multiples of the delay (`rollout`)."""
    if _has_packets(comm, noise):
        return ("sample_period" if comm.mode == "sampled" else "packet_period"), comm.tick
    if comm.mode == "delayed":
        return "delay", comm.delay
    return None


def _splits(comm: Comm, noise: Noise | None, dt: float, num_steps: int) -> int:
    """How many of the run's steps contain one of its events (`_events`) strictly inside (`Plan.splits`).

    A single period T is counted exactly: the event b T falls at x = b T / dt steps, and the step
    floor(x) is split unless x is within 1e-12 of the grid (the run itself takes 1e-9, so an event
    in between is counted here and not split there: one idle sub-step, never one missing).  Several
    periods (a sweep), or more than a million events, are bounded for any period in their range:
    ceil(num_steps dt / min T) + 1."""
    events = _events(comm, noise)
    if events is None:
        return 0
    values = np.unique(_values(events[1]))
    h = float(values.min())
    count = math.ceil(num_steps * dt / h - 1e-9) + 1
    if values.size > 1 or count > 10**6:
        return min(num_steps, count)
    x = np.arange(1, count + 1) * (h / dt)
    return int(np.count_nonzero((np.abs(x - np.round(x)) > 1e-12) & (x < num_steps)))


def estimate(
    num_agents: int,
    n: int,
    plan: Plan,
    comm: Comm,
    noise: Noise | None = None,
    *,
    edges: int | None = None,
    save: bool = True,
    gradient: bool = False,
    network: bool = True,
) -> _budget.Estimate:
    """`formation_jax.resources.Estimate` of one fixed-step run of ``plan``: the network, the RK4
    working set, what each edge holds under drops, the delay buffer, the saved trajectory
    (``save``) and, for reverse mode (``gradient``), the carry kept at every step."""
    N, f = int(num_agents), 8
    E = int(edges) if edges is not None else N * 3
    est = _budget.Estimate(steps=plan.num_steps, steps_arg=plan.limited_by)
    state = 2 * N * n * f
    if network:
        est.add("network", _budget.NETWORK_BYTES_PER_AGENT * N, "`net`")
    est.add("state", _budget.STATE_COPIES * state, "`net`")
    carry = state
    if comm.lossy:
        est.add("edges", 8 * E * 3 * n * f, "`net`")
        carry += E * 3 * n * f
    if plan.slots:
        buf = plan.slots * N * n * f * (3 if comm.lossy else 1)
        est.add("delay buffer", 2 * buf, "`delay` / `dt`")  # the scan's carry in and out
        carry += buf
    if save:
        est.add("saves", _budget.SAVED_ARRAYS * plan.num_saves * N * n * f, "`num_saves`")
    if gradient:
        est.add("gradient checkpoints", plan.num_substeps * carry, "`dt`")
    return est


def check_settings(comm: Comm, plan: Plan, noise: Noise | None = None):
    """Raise (concrete values) or attach a runtime error (traced values) when settings leave what
    ``plan`` was built for: a delay outside [5 dt, the delay buffer], a filter time constant below
    2 dt, packets closer than dt, or more packets (or multiples of the delay) off the step grid than
    the plan's ``splits``.
    Returns a function that wraps a result with the traced checks."""
    checks = []
    if comm.mode == "delayed":
        hi = (plan.slots - 5) * plan.dt
        checks.append(("delay", comm.delay, MIN_DELAY_STEPS * plan.dt * (1 - 1e-9), hi, "the step and delay buffer"))
    if comm.mode == "estimated":
        checks.append(
            ("filter_tau", comm.filter_tau, 2.0 * plan.dt * (1 - 1e-9), math.inf, "the step (RK4's stability)")
        )
    if _has_packets(comm, noise):
        name = "sample_period" if comm.mode == "sampled" else "packet_period"
        checks.append((name, comm.tick, plan.dt * (1 - 1e-9), math.inf, "the step (one packet per step)"))
    traced = []
    for name, value, lo, hi, what in checks:
        v = _values(value)
        if v is None:
            traced.append((name, value, lo, hi, what))
        elif not (np.all(v >= lo) and np.all(v < hi)):
            raise ValueError(
                f"`{name}` {value!r} is outside [{lo:.6g}, {hi:.6g}) h, the range {what} of this run were built "
                f"for (dt = {plan.dt:.6g} h); build the FixedStep with this value or range"
            )
    events = _events(comm, noise)
    if events is not None and _values(events[1]) is not None:
        need = _splits(comm, noise, plan.dt, plan.num_steps)
        if need > plan.splits:
            raise ValueError(
                f"`{events[0]}` {events[1]!r} splits {need} steps at its multiples, more than the {plan.splits} "
                f"this run was built for (dt = {plan.dt:.6g} h); build the FixedStep with this value or range"
            )

    def wrap(x):
        for name, value, lo, hi, what in traced:
            bad = jnp.any(jnp.asarray(value) < lo) | jnp.any(jnp.asarray(value) >= hi)
            x = eqx.error_if(x, bad, f"`{name}` is outside the range {what} were built for")
        return x

    return wrap


#: Reverse modes of `rollout` without saves: ``"auto"`` (`formation_jax._adjoint`'s hand-written pass
#: where it applies, else JAX's) or ``"checkpoint"`` (JAX's reverse mode through the scan of
#: checkpointed steps, always).
ADJOINTS = ("auto", "checkpoint")


def _check_adjoint(adjoint):
    if adjoint not in ADJOINTS:
        raise ValueError(f"`adjoint` must be one of {ADJOINTS}, got {adjoint!r}")
    return adjoint


#: The delay spans at least this many steps, so that a cubic through 4 nodes of one smooth piece of
#: the sent signals (between two multiples of the delay) is always on rows already written.
MIN_DELAY_STEPS = 5


def rollout(
    net: Network,
    gains: Gains,
    q0,
    p0,
    comm: Comm,
    plan: Plan,
    loop: Loop | None = None,
    saturation: Saturation | None = None,
    noise: Noise | None = None,
    rho: float = 1e-2,
    save: bool = True,
    progress: bool = False,
    adjoint: str = "auto",
    record: bool = False,
    cost: bool = True,
):
    """One fixed-step run (pure; jit/grad/vmap it).

    Returns a dict of scalars: ``final`` (max_i |(qt_i, pt_i)(t_final)|), ``final_q``
    (max_i |qt_i(t_final)|), ``cost`` (the integral over [0, t_final] of
    (1/N) sum_i |qt_i|^2 + rho |u_i - u_i^ff|^2; only without ``save`` and with ``cost``), ``peak`` (sup over
    the step grid of max_i |(qt_i, pt_i)|), ``peak0`` (max_i |(qt_i, pt_i)(0)|); and when
    ``save``: ``q``, ``p``, ``u`` on the save grid (T, N, n).  ``progress`` (with ``save``) feeds
    `formation_jax._progress.report` at about 50 save points (a host callback; not under vmap).
    ``adjoint`` picks reverse mode without saves (`ADJOINTS`); ``record`` (internal, for that
    pass) adds ``record``: every sub-step's start state, what it sent and the link's own state.

    How a follower's control is formed (docs/model.md, "Controller"): with
    ``q*, v*, a*`` the means of what it received (positions, velocities, accelerations),

        u_i = grad U_i(q_i) + (G_i + R_i) v_i - K_i q_i + F_i v_i + f_i,
        f_i = K_i (q*_i + mean offsets_i) - F_i v*_i + M_i a*_i,

    F = Jbar - Rbar, and for leaders ``f_i = K_i (q_r + f_i) - F_i qdot_r + M_i qddot_r``.  What
    the followers receive is the link model's (`formation_jax._channels`: ideal, delayed, sampled,
    estimated, each with or without drops; with ideal links the loop is solved exactly); the
    received forcing ``f`` is linear in the received data, so it is formed where the data changes
    rather than at every evaluation: once per step into the delay buffer (delayed), once per
    sample (sampled).  With the controller's model equal to the plant, exact measurements and no
    saturation, ``pdot = drift + u = -K q + F v + f`` (the plant's grad U and (G + R) v cancel
    symbolically, as in `Network.accelerations`); with ideal links and drops a run with saves
    then steps the agents' errors between packets instead (`Ideal.error_step`: one loop solve
    per sub-step, the same trajectory to round-off), and so does a run without saves that does
    not integrate the cost (``cost=False``: the peak and final errors only, as the SAS sweep
    needs; the cost's rate needs the agents' states at every stage).
    """
    _check_adjoint(adjoint)
    hand = not save and cost and adjoint == "auto"
    reverse = _adjoint.reverse_pass(net, gains, comm, plan, saturation, noise) if hand else None
    if reverse is not None:
        # The same run, with a hand-written reverse pass (`formation_jax._adjoint`).
        return _adjoint.fixed_step((gains, q0, p0, net, comm), plan, loop, rho, rollout, reverse)
    net = net.with_mass_inverse()  # once per run, not at every evaluation
    N, n = net.num_agents, net.n
    dt = plan.dt
    noisy = noise is not None and noise.active
    guard = check_settings(comm, plan, noise)
    ticks = _has_packets(comm, noise)
    # Steps are split at the packets, and in a delayed run without packets at the multiples of the
    # delay, where what the agents receive jumps (see `Delayed.read` and `step`).  Not at both: with
    # packets the held data's jumps reach the receivers at packet instants plus multiples of the
    # delay, so such runs stay first order anyway.
    events = _events(comm, noise)
    period = None if events is None else events[1]
    lead = net.leaders[:, None]
    sat = saturation
    model, plant = net.model, net.plant
    K, F = gains.K, gains.F
    wiring = _channels.Wiring(net, gains, K, F, lead, loop, noisy)
    link = _channels.make_link(wiring, comm, plan, sat)
    key_noise = jax.random.PRNGKey(noise.seed) if noisy else None
    sensor = _channels.Sensor(noise if noisy else None, key_noise, (N, n), q0.dtype)
    # pdot = -K q + F v + f exactly (see the doc) when nothing breaks the cancellation.
    cancel = wiring.exact and sat is None
    want_cost = not save and cost
    # Ideal links with drops and a linear loop: the sub-steps run on the agents' errors (no cost:
    # its rate needs the agents' states at every stage).
    errors = link.solves_loop and not want_cost and not record and link.errors_apply(cancel)

    def evaluate(t, y, d, win):
        """Right-hand side and what the packets need, at one instant (delayed reads through the
        window ``win`` of the step, in its piece of the signals)."""
        q, p = y["q"], y["p"]
        qm, pm = sensor.measured(q, p, d)
        vm = _mv(model.M_inv, pm)
        qr, vr, ar = net.leader_state(t)
        dw = None
        if link.solves_loop:
            a, u, recv = link.accelerations(t, q, p, qm, pm, vm, qr, vr, ar, d)
        else:
            f, dw, recv = link.receive(t, y, d, win, qm, pm)
            lin = _rates.feedback(net, K, F, lead, qr, vr, ar, qm, vm, f)
            if cancel:
                a = lin
                u = None
            else:
                u = model.grad_potential(qm) + _gyro(model, vm) + lin
                u = u if sat is None else sat(u)
                a = _drift(plant, q, wiring.v_true(p, vm)) + u
            if u is None and (want_cost or save):
                u = a - _drift(plant, q, wiring.v_true(p, vm))
        dy = {"q": wiring.v_true(p, vm), "p": a}
        if dw is not None:
            dy["w"] = dw
        if "c" in y:
            dy["c"] = _rates.cost_rate(net, t, (qr, vr, ar), q, u, rho)
        out = {"u": u, "a": a, "qm": qm, "pm": pm}
        if recv is not None:
            out["recv"] = recv
        return dy, out

    def rk4(t, h, y, d, win):
        """One classical RK4 step; returns (y(t + h), the first stage's aux)."""
        return _rates.rk4(lambda s, y: evaluate(s, y, d, win), t, h, y)

    def on_tick(d, out, k):
        return sensor.on_packet(link.on_packet(d, out, k), k)

    def err_sq(t, y):
        """|(qt_i, pt_i)|^2 per agent, (N,)."""
        q_ref, p_ref = net.reference(t)
        return _sq_rows(y["q"] - q_ref) + _sq_rows(y["p"] - p_ref)

    def err_norm(t, y):
        return jnp.sqrt(jnp.max(err_sq(t, y)))

    # Initial state: packet 0 at t = 0; before it nothing was sent (q(0), p(0), 0).
    d0 = sensor.init()
    qm0, pm0 = sensor.measured(q0, p0, d0)
    d_link, y_link, hist0 = link.init(qm0, pm0)
    d0.update(d_link)
    y0 = {"q": guard(q0), "p": p0}  # every result depends on the traced settings' check
    if want_cost:
        y0["c"] = jnp.zeros((N,), q0.dtype)
    y0.update(y_link)
    if errors:
        y0["z"] = link.to_errors(y0, d0)

    def step(carry, _):
        y, d, hist, k, ei, peak, off = carry
        t = k * dt
        written = reached = True  # the buffer row of t_k is written; the step reaches t_{k + 1}
        if period is not None:
            # One sub-step (`formation_jax._clock.advance`); a split step takes two calls (see
            # `grid_step` and the scans below).
            tick = _clock.advance(k, ei, off, dt, period, plan.num_steps)
            s, h, end, within = tick.s, tick.h, tick.end, tick.within
            if errors:
                # The sub-step on the agents' errors ``y["z"]`` (`Ideal.error_step`), mapped back by
                # one loop solve; after a packet the errors against what the edges now hold.
                z2 = link.error_step(s, h, y["z"], d)

                def packet(d):
                    x, recv = link.packet_from_errors(t + end * dt, z2, d)
                    d = on_tick(d, {"recv": recv}, ei)
                    return {**x, "z": link.to_errors(x, d)}, d

                y2, d = jax.lax.cond(within, packet, lambda d: ({**link.from_errors(z2, d), "z": z2}, d), d)
            else:
                y2, aux = rk4(s, h, y, d, link.window(hist, d, s))
            if ticks and not errors:  # the packet under `lax.cond`: one evaluation more in a step that has one

                def packet(d):
                    # Its own window: at the step's end the reads may lie in the next piece.
                    _, out = evaluate(t + end * dt, y2, d, link.window(hist, d, t + end * dt))
                    return on_tick(d, out, ei)

                d = jax.lax.cond(within, packet, lambda d: d, d)
            written, reached, ei, off = tick.written, tick.reached, tick.ei, tick.off
        else:
            s, h = t, dt
            y2, aux = rk4(s, h, y, d, link.window(hist, d, s))
        transmitted = None
        if hist is not None:
            slot = jnp.mod(k, plan.slots)
            sent = transmitted = link.transmit(aux["qm"], aux["pm"], aux["a"])
            if period is not None:  # only a sub-step from t_k has what was sent at t_k
                sent = tuple(jnp.where(written, x, b[slot]) for b, x in zip(hist, sent))
            hist = tuple(b.at[slot].set(x) for b, x in zip(hist, sent))
        # Each agent's own running max (elementwise, fused into the step): one reduction over the
        # agents at the end instead of one per step.
        peak = jnp.where(reached, jnp.maximum(peak, err_sq(t + dt, y2)), peak)
        # What a run recorded for its reverse pass keeps of the sub-step: its state, what it sent
        # (the buffer row of step k when it starts at t_k; `formation_jax._clock.schedule`) and the
        # estimator's filter state.
        out = (y["q"], y["p"], transmitted, y.get("w")) if record else None
        return (y2, d, hist, k + jnp.asarray(reached, k.dtype), ei, peak, off), out

    def grid_step(carry, _):
        """One step of the grid: `step`, and where it stopped at an event, the rest of the step
        under `lax.cond` (so the scan between saves has a fixed length)."""
        carry, _ = step(carry, None)
        if period is not None:
            carry = jax.lax.cond(carry[6] > 0.0, lambda c: step(c, None)[0], lambda c: c, carry)
        return carry, None

    def completed(carry):
        """The final carry of the flat scan, checked to have reached the end (a traced delay or
        packet period off the grid more often than the plan counted would leave it short; between
        saves `grid_step` always finishes its step)."""
        if period is None:
            return carry
        short = carry[3] != plan.num_steps
        msg = f"`{events[0]}` has more multiples off the step grid than the run was built for"
        y = eqx.error_if(carry[0], short, msg)
        return (y,) + carry[1:]

    sq0 = err_sq(0.0, y0)
    peak0 = jnp.sqrt(jnp.max(sq0))
    one = jnp.ones((), jnp.int32)  # the first event ahead (packet 0 is at t = 0)
    carry = (y0, d0, hist0, jnp.zeros((), jnp.int32), one, sq0, jnp.zeros((), q0.dtype))
    result = {"peak0": peak0}
    if save:

        def block(carry, _):
            y, d, hist, k = carry[:4]
            if progress:
                _progress.report_at(k // plan.stride, plan.num_saves, k / plan.num_steps)
            _, out = evaluate(k * dt, y, d, link.window(hist, d, k * dt))
            carry, _ = jax.lax.scan(grid_step, carry, None, length=plan.stride)
            return carry, (y["q"], y["p"], out["u"])

        carry, (qs, ps, us) = jax.lax.scan(block, carry, None, length=plan.num_saves - 1)
        y, d, hist = carry[0], carry[1], carry[2]
        _, out = evaluate(carry[3] * dt, y, d, link.window(hist, d, carry[3] * dt))
        result.update(
            q=jnp.concatenate([qs, y["q"][None]]),
            p=jnp.concatenate([ps, y["p"][None]]),
            u=jnp.concatenate([us, out["u"][None]]),
        )
    else:
        # Reverse mode keeps only the carry per step and recomputes the stages (memory O(steps * N)).
        # The split steps' second parts are iterations of their own (`Plan.splits` of them), not a
        # `lax.cond`: an RK4 step under `cond` doubled the gradient's compile time.
        # ``record`` (`formation_jax._adjoint`'s forward pass, not differentiated by JAX) keeps every
        # step's start and what it sent instead.
        body = step if record else jax.checkpoint(step)
        carry, steps = jax.lax.scan(body, carry, None, length=plan.num_substeps)
        carry = completed(carry)
        if record:
            result["record"] = steps
        if want_cost:
            result["cost"] = jnp.sum(carry[0]["c"])
    result["peak"] = jnp.sqrt(jnp.max(carry[5]))
    result["final"] = err_norm(plan.t_final, carry[0])
    q_ref_T, _ = net.reference(plan.t_final)
    result["final_q"] = jnp.sqrt(jnp.max(jnp.sum((carry[0]["q"] - q_ref_T) ** 2, axis=-1)))
    return result


class FixedStep(eqx.Module):
    """A network under a (non-ideal) setting as a pure function of gains and initial state.

    ``FixedStep(net, comm, t_final)(gains, q0, p0)`` returns `rollout`'s summary
    (``cost``, ``loss`` = cost / t_final, ``peak``, ``peak0``, ``c_N``, ``final``) of one run; jit,
    grad and vmap it (the tuner's robust loss and the SAS sweep use it).  The schedule and
    the loop structures are built once here, from the concrete network.

    The settings' numbers are traced: ``model(gains, q0, p0, comm=..., saturation=...,
    noise=...)`` runs the same compiled program with other values of the same structure (mode,
    lossy or not, seeds, saturation kind, noise present or not), inside the range the model was
    built with.  A sweep builds the model with the whole range and vmaps over the values::

        delays = jnp.linspace(0.02, 0.09, 8)
        model = FixedStep(net, Comm("delayed", delay=delays), t_final)
        losses = eqx.filter_vmap(lambda c: model(gains, q0, p0, comm=c)["loss"])(model.comm)

    Reverse mode (``adjoint``): ``"auto"`` takes a hand-written pass where one applies (delayed
    links, `formation_jax._adjoint`, or estimated accelerations with shared gains and mass,
    `formation_jax._adjoint_estimated`; without drops, the controller's model the plant, no
    saturation or noise; the gains and initial states differentiated) and JAX's otherwise;
    ``"checkpoint"`` always JAX's, through the scan of checkpointed steps (also the one that
    supports forward mode, ``jax.jvp``).  Both give the same gradient.

    ``cost=False`` leaves the cost out (no ``cost`` or ``loss``: the peak, ``c_N`` and the final
    errors, what the SAS sweep reads); with ideal links and drops such a run then steps the
    agents' errors between packets, one loop solve per sub-step instead of one per evaluation
    (`rollout`).

    A model whose run takes more than ``max_steps`` steps (default 1000000) or whose forward run
    does not fit in ``memory_limit`` (GiB or a size; default the memory available) is refused
    with a ``ValueError`` (`formation_jax.resources`).
    """

    net: Network
    comm: Comm
    plan: Plan
    loop: Loop
    saturation: Saturation | None = None
    noise: Noise | None = None
    rho: float = eqx.field(static=True, default=1e-2)
    adjoint: str = eqx.field(static=True, default="auto")
    cost: bool = eqx.field(static=True, default=True)

    def __init__(
        self,
        net,
        comm=None,
        t_final=None,
        *,
        saturation=None,
        noise=None,
        dt=None,
        rho=1e-2,
        max_steps=None,
        memory_limit=None,
        adjoint="auto",
        cost=True,
    ):
        self.adjoint = _check_adjoint(adjoint)
        if not isinstance(cost, bool):
            raise ValueError(f"`cost` must be True or False, got {cost!r}")
        self.cost = cost
        self.net = net
        self.comm = Comm() if comm is None else comm
        t_final = horizon(net, t_final)
        self.plan = make_plan(self.comm, t_final, 2, dt, noise)
        # Sized before anything is built: a run over the step budget or the memory is refused.
        est = estimate(net.num_agents, net.n, self.plan, self.comm, noise, edges=_edges.edge_rows(net), save=False)
        _budget.check(est, memory_limit, max_steps)
        self.loop = make_loop(net, self.comm, saturation)
        self.saturation = saturation
        self.noise = noise if noise is not None and noise.active else None
        self.rho = float(rho)

    @eqx.filter_jit
    def __call__(self, gains, q0, p0, *, comm=None, saturation=None, noise=None):
        # Jitted, so calling a model again (or an equal one) runs its compiled program instead of
        # tracing the rollout's scan again; inside a caller's jit this is inlined.
        comm = self.comm if comm is None else _same_structure("comm", comm, self.comm)
        saturation = (
            self.saturation if saturation is None else _same_structure("saturation", saturation, self.saturation)
        )
        noise = self.noise if noise is None else _same_structure("noise", noise, self.noise)
        r = rollout(
            self.net,
            gains,
            q0,
            p0,
            comm,
            self.plan,
            self.loop,
            saturation,
            noise,
            self.rho,
            save=False,
            adjoint=self.adjoint,
            cost=self.cost,
        )
        if self.cost:
            r["loss"] = r["cost"] / self.plan.t_final
        r["c_N"] = r["peak"] / r["peak0"]
        return r


def _same_structure(name, new, old):
    """``new`` if it only changes the numbers of ``old`` (the compiled program's structure stays)."""
    cls = type(old) if old is not None else None
    if old is None or not isinstance(new, cls):
        want = "None" if old is None else f"a {cls.__name__}"
        raise ValueError(
            f"`{name}` must be {want} like the model's own (build another FixedStep to change it), got {new!r}"
        )
    static = {
        "comm": lambda c: (c.mode, c.lossy, c.seed),
        "saturation": lambda s: (s.kind,),
        "noise": lambda z: (z.active, z.seed),
    }[name]
    if static(new) != static(old):
        raise ValueError(
            f"`{name}` changes the run's structure ({static(old)} -> {static(new)}: mode, lossy, seed, kind); "
            "only its numbers can change in a built FixedStep"
        )
    return new
