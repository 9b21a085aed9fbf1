"""Row-wise algebra over stacked agents: products with shared (n, n) or per-agent (N, n, n)
matrices, written so that XLA on CPU fuses them with their neighbours."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["mv", "gyro", "drift", "mass_maps"]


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


def mass_maps(net):
    """(M^-1 x, M x) with per-agent masses; identities when the mass is shared (docs/model.md)."""
    if not net.hetero_mass:
        return (lambda x: x), (lambda x: x)
    return (lambda x: mv(net.model.M_inv, x)), (lambda x: mv(net.model.M, x))
