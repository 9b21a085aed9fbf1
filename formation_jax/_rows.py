"""Row-wise algebra over stacked agents: products with shared (n, n) or per-agent (N, n, n)
matrices, written so that XLA on CPU fuses them with their neighbours."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["mv", "gyro", "drift", "materialized"]


def mv(mat, x):
    """``mat x`` row by row, a shared (n, n) or per-agent (N, n, n) matrix on x (N, n).

    Written as n column updates (``sum_j mat[..., j] * x[:, j]``), elementwise, so that XLA
    fuses it with whatever produces ``x`` and consumes the result: on CPU at N = 16384 a
    (N, 3) x (3, 3) dot costs 0.065 ms, this 0.033 ms (a copy's time), and a chain of five
    products in one expression 0.71 against 0.076 ms (benchmarks/RESULTS.md).  The columns are
    taken by `jnp.split`: reverse mode transposes it into one concatenate, where a slice per
    column became a pad kernel each (the fixed-step gradient's largest group of kernels).
    """
    n = x.shape[1]
    xs = jnp.split(x, n, axis=1)
    ms = jnp.split(mat[None] if mat.ndim == 2 else mat, n, axis=2)
    out = xs[0] * ms[0][:, :, 0]
    for j in range(1, n):
        out = out + xs[j] * ms[j][:, :, 0]
    return out


def gyro(agents, v):
    """(G + R) v with shared or per-agent matrices."""
    return mv(agents.G, v) + mv(agents.R, v)


def drift(agents, q, v):
    """Open-loop momentum rate -grad U(q) - (G + R) v at velocities v = M^-1 p."""
    return -agents.grad_potential(q) - gyro(agents, v)


def materialized(x):
    """``x``, computed into a buffer of its own before a consumer that reads it at other rows (the
    wavefront layout's gather, a mesh's neighbour shifts).

    XLA on CPU fuses an elementwise producer into such a consumer and then recomputes it for
    every row it reads, element by element: laying out the saturated loop's arguments cost
    1.2 ms of a 128x128 evaluation, and the neighbour mean of the estimated links' forcing
    (each 3 x 3 product reading three columns) 0.38 ms.  A dot's output is always materialised,
    and against the identity it is ``x`` exactly (for finite ``x``): saturation 20-27 %, drops
    10 % and estimated links 15-25 % faster per step (benchmarks/RESULTS.md;
    `lax.optimization_barrier` is removed before fusion)."""
    flat = x.reshape(x.shape[0], -1)
    return jnp.dot(flat, jnp.eye(flat.shape[1], dtype=x.dtype)).reshape(x.shape)
