"""Unconstrained parameters theta <-> gains (K, Jbar, Rbar), PD / skew by construction.

For one agent with n degrees of freedom, theta has ``n(n+1)/2`` entries for the
Cholesky factor of K, as many for Rbar, and ``n(n-1)/2`` for Jbar:

    K    = L_K L_K^T,   diag(L_K) = floor + softplus(raw), strictly lower part free,
    Rbar = L_R L_R^T,   likewise,
    Jbar = S - S^T,     S strictly upper triangular, free.

So K > 0 and Rbar > 0 (L nonsingular) and Jbar = -Jbar^T for every theta.

Three layouts (`Parameterization`):

* ``"shared"``: one theta (P,) for every agent (the default);
* ``"per_agent"``: theta (N, P);
* ``"field"``: the paper's gain fields K(z), Jbar(z), Rbar(z) over the mesh
  coordinate z in [0, 1]^D: theta(z) = sum_m c_m z^alpha_m, monomials of total
  degree <= ``degree``; the coefficients c (M, P) are the parameters.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import formation_jax as fj

__all__ = ["Parameterization", "shared", "per_agent", "field", "softplus_inverse"]


def softplus_inverse(y):
    """x with softplus(x) = y > 0 (numerically stable for large y)."""
    y = np.asarray(y, dtype=float)
    if np.any(y <= 0):
        raise ValueError(f"softplus_inverse needs y > 0, got {y}")
    return y + np.log(-np.expm1(-y))


class Parameterization(eqx.Module):
    """theta <-> Gains.  Build with `shared`, `per_agent` or `field`."""

    n: int = eqx.field(static=True)
    kind: str = eqx.field(static=True)
    floor: float = eqx.field(static=True)
    basis: jax.Array | None = None  # (N, M) monomials of z, for kind == "field"

    @property
    def size(self) -> int:
        """Entries of theta for one agent, P."""
        n = self.n
        return n * (n + 1) + n * (n - 1) // 2

    # -- one agent ------------------------------------------------------------------
    def _unpack_one(self, v):
        n = self.n
        t = n * (n + 1) // 2
        il = np.tril_indices(n)
        iu = np.triu_indices(n, 1)
        diag = il[0] == il[1]

        def chol(raw):
            vals = jnp.where(jnp.asarray(diag), self.floor + jax.nn.softplus(raw), raw)
            L = jnp.zeros((n, n), v.dtype).at[il].set(vals)
            return L @ L.T

        K = chol(v[:t])
        R = chol(v[t : 2 * t])
        S = jnp.zeros((n, n), v.dtype).at[iu].set(v[2 * t :])
        return K, S - S.T, R

    def _pack_one(self, K, J, R):
        n = self.n
        il = np.tril_indices(n)
        iu = np.triu_indices(n, 1)
        diag = il[0] == il[1]
        out = []
        for name, M in (("K", K), ("Rbar", R)):
            try:
                L = np.linalg.cholesky(np.asarray(M, dtype=float))
            except np.linalg.LinAlgError:
                raise ValueError(f"`{name}` is not positive definite: it has no Cholesky factor") from None
            vals = L[il].copy()
            d = vals[diag]
            if np.any(d <= self.floor):
                raise ValueError(
                    f"`{name}` has a Cholesky diagonal {d.min():.4g} at or below the floor "
                    f"{self.floor}: lower `floor` to represent it"
                )
            vals[diag] = softplus_inverse(d - self.floor)
            out.append(vals)
        out.append(np.asarray(J, dtype=float)[iu])
        return np.concatenate(out)

    # -- network ------------------------------------------------------------------
    def gains(self, theta) -> fj.Gains:
        """Gains for theta (differentiable): shared (n, n) or per agent (N, n, n)."""
        theta = jnp.asarray(theta)
        if self.kind == "shared":
            return fj.Gains(*self._unpack_one(theta))
        rows = theta if self.kind == "per_agent" else self.basis @ theta
        K, J, R = jax.vmap(self._unpack_one)(rows)
        return fj.Gains(K, J, R)

    def theta(self, gains: fj.Gains, num_agents: int | None = None) -> np.ndarray:
        """The theta of concrete ``gains`` (shared gains are tiled / made the constant term)."""
        K, J, R = (np.asarray(getattr(gains, k), dtype=float) for k in ("K", "Jbar", "Rbar"))
        if K.shape[-1] != self.n:
            raise ValueError(f"`gains` are {K.shape[-1]} x {K.shape[-1]}, expected n={self.n}")
        if self.kind == "shared":
            if gains.per_agent:
                raise ValueError("`gains` are per agent but the parameterisation is shared")
            return self._pack_one(K, J, R)
        if self.kind == "per_agent":
            N = self._num_agents(num_agents)
            Ks, Js, Rs = (np.broadcast_to(a, (N,) + a.shape[-2:]) for a in (K, J, R))
            return np.stack([self._pack_one(*m) for m in zip(Ks, Js, Rs)])
        if gains.per_agent:
            raise ValueError("a gain field starts from shared gains (its constant term)")
        coef = np.zeros((self.basis.shape[1], self.size))
        coef[0] = self._pack_one(K, J, R)
        return coef

    def _num_agents(self, num_agents):
        if num_agents is None:
            raise ValueError("`num_agents` is needed for per-agent gains")
        return int(num_agents)

    def shape(self, num_agents: int | None = None) -> tuple[int, ...]:
        if self.kind == "shared":
            return (self.size,)
        if self.kind == "per_agent":
            return (self._num_agents(num_agents), self.size)
        return (int(self.basis.shape[1]), self.size)


def shared(n: int = 3, floor: float = 1e-3) -> Parameterization:
    """One set of gains for every agent."""
    return Parameterization(n=int(n), kind="shared", floor=_floor(floor))


def per_agent(n: int = 3, floor: float = 1e-3) -> Parameterization:
    """Independent gains per agent, theta (N, P)."""
    return Parameterization(n=int(n), kind="per_agent", floor=_floor(floor))


def field(graph: fj.Graph, degree: int = 1, n: int = 3, floor: float = 1e-3) -> Parameterization:
    """Gain fields over the mesh coordinate z: polynomials of total degree <= ``degree``."""
    if not graph.is_mesh:
        raise ValueError("gain fields need a mesh graph (they live on its coordinate z)")
    if int(degree) < 0:
        raise ValueError(f"`degree` must be >= 0, got {degree}")
    z = graph.coordinates()
    D = z.shape[1]
    exps = [a for d in range(int(degree) + 1) for a in itertools.product(range(d + 1), repeat=D) if sum(a) == d]
    basis = np.stack([np.prod(z ** np.asarray(a)[None, :], axis=1) for a in exps], axis=1)
    return Parameterization(n=int(n), kind="field", floor=_floor(floor), basis=jnp.asarray(basis))


def _floor(floor):
    floor = float(floor)
    if not floor > 0:
        raise ValueError(f"`floor` must be > 0, got {floor}")
    return floor
