"""The fixed-step run's clock: where each RK4 sub-step starts and ends.

Steps of the grid t_k = k dt are split at the run's events (packets, or in a delayed run without
packets the multiples of the delay; `formation_jax._discrete`), so the scan's iterations are
sub-steps.  `advance` is one iteration's bookkeeping, shared by the stepper and the reverse pass
of `formation_jax._adjoint` (which rebuilds the schedule with `schedule` instead of recording it:
it does not depend on the state, so under ``vmap`` it stays one schedule for the whole batch).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Tick", "advance", "schedule", "chunks"]


class Tick(NamedTuple):
    """One sub-step: start ``s`` and length ``h``; ``end`` (the event or step end, in steps from
    t_k); ``within`` (an event is reached), ``written`` (it starts at t_k, so it sends the buffer row
    of step k), ``reached`` (it ends at t_{k + 1}); and the clock after it (k, ei, off)."""

    s: jax.Array
    h: jax.Array
    end: jax.Array
    within: jax.Array
    written: jax.Array
    reached: jax.Array
    k: jax.Array
    ei: jax.Array
    off: jax.Array


def advance(k, ei, off, dt: float, period, num_steps: int) -> Tick:
    """The sub-step from t_k + off dt to the next event (``ei`` counts those passed; at ei * period)
    or to t_{k + 1}, whichever comes first, so no RK4 step straddles a jump of what the agents hold
    or receive.  An event within 1e-9 steps of a step's end is taken at that end (so a save there
    reports the control after a packet), decided the same way however XLA rounds k * dt and
    ei * period: events on the step grid are the common case.  Past the run's end a sub-step is
    idle: of length 0."""
    t = k * dt
    active = k < num_steps
    nxt = ei * (period / dt) - k  # the next event, in steps from t_k (> off: earlier ones counted)
    within = active & (nxt <= 1.0 + 1e-9)
    split = within & (nxt < 1.0 - 1e-9)
    end = jnp.where(split, jnp.clip(nxt, 0.0, 1.0), 1.0)
    reached = active & ~split
    return Tick(
        s=t + off * dt,
        h=jnp.where(active, (end - off) * dt, 0.0),
        end=end,
        within=within,
        written=off == 0.0,
        reached=reached,
        k=k + jnp.asarray(reached, k.dtype),
        ei=ei + within.astype(ei.dtype),
        off=jnp.where(split, end, 0.0),
    )


def schedule(dt: float, period, num_steps: int, num_substeps: int, dtype):
    """Every sub-step of a run, in order: (s, h, k, written), each (num_substeps,)."""

    def one(clock, _):
        k, ei, off = clock
        tick = advance(k, ei, off, dt, period, num_steps)
        return (tick.k, tick.ei, tick.off), (tick.s, tick.h, k, tick.written)

    clock = (jnp.zeros((), jnp.int32), jnp.ones((), jnp.int32), jnp.zeros((), dtype))
    _, out = jax.lax.scan(one, clock, None, length=num_substeps)
    return out


def chunks(xs, idle, size: int):
    """Per-sub-step arrays ``xs`` (each (num_substeps, ...)) as chunks of ``size`` sub-steps, each
    (num_chunks, size, ...), the last chunk filled up with the idle sub-step's values ``idle`` (one
    per array): how the reverse passes of `formation_jax._adjoint` take the sub-steps."""
    pad = -xs[0].shape[0] % size
    if pad:
        xs = tuple(
            jnp.concatenate([x, jnp.broadcast_to(jnp.asarray(v, x.dtype), (pad,) + x.shape[1:])])
            for x, v in zip(xs, idle)
        )
    return tuple(x.reshape((-1, size) + x.shape[1:]) for x in xs)
