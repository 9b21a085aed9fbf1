"""Port-Hamiltonian mechanical agents ([open-loop-2]).

Agent i has position q_i in R^n and momentum p_i = M0 qdot_i and obeys

    d/dt [q; p] = [[0, I], [-I, -G_i - R_i]] grad H_i + [0; I] u_i,
    H_i(q, p)   = 1/2 p^T M0^-1 p + U_i(q),

so ``qdot = M0^-1 p`` and ``pdot = -grad U_i(q) - (G_i + R_i) M0^-1 p + u``.

`Agents` holds the whole network's agents as stacked arrays: every
matrix is either shared, shape (n, n), or per agent, shape (N, n, n).  The
potential ``U(q, theta)`` is one JAX function of one agent's position, with
optional per-agent parameters ``theta`` (a pytree whose leaves have a leading
axis N), so heterogeneous networks cost one vmapped evaluation.  The gradient
of U is taken by autodiff.

Units of the spacecraft instances (docs/model.md): km, h, km/h, km/h^2.
"""

from __future__ import annotations

from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks

__all__ = [
    "Agents",
    "mechanical",
    "hill",
    "HillPotential",
    "CWPotential",
    "SSPotential",
    "ScaledPotential",
    "ss_coefficient",
    "J2",
    "R_EARTH",
    "MU_KM3_S2",
    "MU",
    "N0",
    "orbit_radius",
    "orbit_period",
]

#: Earth's gravitational parameter, km^3/s^2 (docs/model.md).
MU_KM3_S2 = 398600.4418
#: The same in km^3/h^2.
MU = MU_KM3_S2 * 3600.0**2
#: Mean motion of the paper's reference orbit, rad/h.
N0 = 0.5307
#: Earth's second zonal harmonic and equatorial radius (km), for the J2 model.
J2 = 1.08262668e-3
R_EARTH = 6378.137


def orbit_radius(n0: float = N0, mu: float = MU) -> float:
    """r0 = (mu / n0^2)^(1/3), km: keeps n0^2 r0^3 = mu (about 26 371 km)."""
    return float((mu / n0**2) ** (1.0 / 3.0))


def orbit_period(n0: float = N0) -> float:
    """One orbit T = 2 pi / n0, hours (about 11.84 h)."""
    return float(2.0 * np.pi / n0)


def spd_inverse(M):
    """The inverse of symmetric positive definite matrices M (..., n, n), for n <= 8 by
    Gauss-Jordan elimination written out in elementwise operations (no pivoting: SPD
    pivots stay positive), else ``jnp.linalg.inv``.

    The mass matrices are small, and this keeps LAPACK out of every solve: the first
    LAPACK call lowered in a process imports SciPy (jaxlib looks its LAPACK kernels up
    there), 0.4 s of a command's start-up here.
    """
    M = jnp.asarray(M)
    n = M.shape[-1]
    if n > 8:
        return jnp.linalg.inv(M)
    one, zero = jnp.ones_like(M[..., 0, 0]), jnp.zeros_like(M[..., 0, 0])
    rows = [[M[..., i, j] for j in range(n)] + [one if k == i else zero for k in range(n)] for i in range(n)]
    for k in range(n):
        inv_pivot = 1.0 / rows[k][k]
        rows[k] = [x * inv_pivot for x in rows[k]]
        for i in range(n):
            if i != k:
                f = rows[i][k]
                rows[i] = [x - f * y for x, y in zip(rows[i], rows[k])]
    return jnp.stack([jnp.stack(r[n:], axis=-1) for r in rows], axis=-2)


def _matvec(mat, x):
    """Apply a shared (n, n) or per-agent (N, n, n) matrix to rows of x (N, n)."""
    if mat.ndim == 2:
        return x @ mat.T
    return jnp.einsum("nij,nj->ni", mat, x)


def _sq_rows(x):
    """|x_i|^2 for every row of x (..., n), as n column products (elementwise): XLA's CPU
    reduction over the short axis costs several times the arithmetic (benchmarks/RESULTS.md).
    Columns by `jnp.split`, whose transpose is one concatenate (a slice's is a pad each)."""
    xs = jnp.split(x, x.shape[-1], axis=-1)
    out = xs[0] * xs[0]
    for j in range(1, x.shape[-1]):
        out = out + xs[j] * xs[j]
    return out[..., 0]


class Agents(eqx.Module):
    """N port-Hamiltonian mechanical agents with n degrees of freedom each.

    Fields:
        M: mass matrix, (n, n) or (N, n, n), symmetric positive definite.
        R: damping, (n, n) or (N, n, n), symmetric positive semi-definite.
        G: gyroscopic matrix, (n, n) or (N, n, n), skew-symmetric.
        potential: ``U(q)`` or ``U(q, theta)`` -> scalar, for one agent; grad U is taken by
            autodiff, unless the potential also has a method ``gradient(q)`` for stacked
            positions (N, n) -> (N, n) (as `HillPotential`), which is used instead.
        potential_params: None, or a pytree of per-agent parameters theta with
            leading axis N (passed row by row to ``potential``).
        mass_inverse: None (M^-1 is computed from M where it is used), or M^-1 itself as
            set by `with_mass_inverse`; leave it None when building agents.
    """

    M: jax.Array
    R: jax.Array
    G: jax.Array
    potential: Callable[..., Any]
    potential_params: Any = None
    mass_inverse: Any = eqx.field(default=None, repr=False)

    def __post_init__(self):
        _checks.validate_fields(self, (("M", "pd"), ("R", "psd"), ("G", "skew")))

    @property
    def M_inv(self):
        """M0^-1, (n, n) or (N, n, n)."""
        if self.mass_inverse is not None:
            return self.mass_inverse
        return spd_inverse(self.M)

    def with_mass_inverse(self) -> Agents:
        """These agents with M^-1 computed once, now, from M.

        Inside a solve every use of ``M_inv`` would otherwise run `spd_inverse` again (at every
        stage of every step: XLA does not hoist it out of the solver's loop), and trace and lower
        it again (0.3 s of a 128x128 run's start-up when it was LAPACK's LU).  Call it inside the
        traced function, as `formation_jax.solve` does, so that a derivative with respect
        to M still reaches M through the inverse.
        """
        return eqx.tree_at(lambda a: a.mass_inverse, self, spd_inverse(self.M), is_leaf=lambda x: x is None)

    @property
    def n(self) -> int:
        return int(self.M.shape[-1])

    def check_size(self, num_agents: int):
        """Raise if a per-agent field does not have ``num_agents`` rows."""
        for name in ("M", "R", "G"):
            mat = getattr(self, name)
            if mat.ndim == 3 and mat.shape[0] != num_agents:
                raise ValueError(f"`{name}` has {mat.shape[0]} per-agent entries but the graph has {num_agents} agents")
        for leaf in jax.tree_util.tree_leaves(self.potential_params):
            if np.ndim(leaf) == 0 or np.shape(leaf)[0] != num_agents:
                raise ValueError(
                    f"`potential_params` leaves need a leading axis of {num_agents} agents, got shape {np.shape(leaf)}"
                )

    def velocity(self, p):
        """qdot = M0^-1 p, (N, n)."""
        return _matvec(self.M_inv, p)

    def potential_energy(self, q):
        """U_i(q_i) for every agent, (N,)."""
        if self.potential_params is None:
            return jax.vmap(self.potential)(q)
        return jax.vmap(self.potential)(q, self.potential_params)

    def grad_potential(self, q):
        """grad U_i(q_i) for every agent, (N, n): the potential's own ``gradient`` of the
        stacked (N, n) positions when it has one (`HillPotential`, `CWPotential`, `SSPotential`,
        and `ScaledPotential` of per-agent masses), else autodiff."""
        if self.potential_params is None:
            if hasattr(self.potential, "gradient"):
                return self.potential.gradient(q)
            return jax.vmap(jax.grad(self.potential))(q)
        if isinstance(self.potential, ScaledPotential):
            return self.potential.gradient(q, self.potential_params)
        return jax.vmap(jax.grad(self.potential))(q, self.potential_params)

    def gyro_damping(self, v):
        """(G_i + R_i) v_i for every agent, (N, n)."""
        G, R = self.G, self.R
        if G.ndim != R.ndim:  # one shared, one per agent: (1, n, n) + (N, n, n), no implicit rank promotion
            G, R = (G[None] if G.ndim == 2 else G), (R[None] if R.ndim == 2 else R)
        return _matvec(G + R, v)

    def drift(self, q, p):
        """Open-loop momentum rate -grad U(q) - (G + R) M0^-1 p, (N, n)."""
        return -self.grad_potential(q) - self.gyro_damping(self.velocity(p))

    def hamiltonian(self, q, p):
        """H_i = 1/2 p^T M0^-1 p + U_i(q) for every agent, (N,)."""
        return 0.5 * jnp.sum(p * self.velocity(p), axis=-1) + self.potential_energy(q)


def _zero_potential(q):
    return jnp.zeros((), q.dtype)


def mechanical(n: int, M=None, R=None, G=None, potential=None, potential_params=None) -> Agents:
    """A generic mechanical agent: defaults M = I, R = 0, G = 0, U = 0."""
    n = int(n)
    if n < 1:
        raise ValueError(f"`n` must be >= 1, got {n}")
    eye = np.eye(n)
    return Agents(
        M=eye if M is None else M,
        R=np.zeros((n, n)) if R is None else R,
        G=np.zeros((n, n)) if G is None else G,
        potential=_zero_potential if potential is None else potential,
        potential_params=potential_params,
    )


class HillPotential(eqx.Module):
    """Nonlinear relative-orbit potential in the Hill frame (docs/model.md):

    U(q) = -mu / |r0 e_x + q| - mu x / r0^2 - n0^2 (x^2 + y^2) / 2.

    Optional ``theta`` is a per-agent scale of the gravitational parameter
    (e.g. for mismatch studies); None means exactly mu.
    """

    n0: float = N0
    mu: float = MU

    def __call__(self, q, theta=None):
        mu = self.mu if theta is None else self.mu * theta
        r0 = orbit_radius(self.n0, self.mu)
        x, y = q[0], q[1]
        rvec = q.at[0].add(r0)
        return -mu / jnp.sqrt(jnp.sum(rvec**2)) - mu * x / r0**2 - 0.5 * self.n0**2 * (x**2 + y**2)

    def gradient(self, q):
        """grad U of stacked positions q (N, 3), in closed form and by columns:
        mu r / |r|^3 - (mu / r0^2) e_x - n0^2 (x, y, 0), r = r0 e_x + q.

        The same function as autodiff of ``__call__`` (tested to round-off), 2.5x faster at
        N = 16384: autodiff's per-agent form reduces over the length-3 axis and scatters, which
        XLA on CPU does not vectorise.  The tuning loss evaluates it twice per evaluation
        (u and u_ff of docs/model.md)."""
        r0 = orbit_radius(self.n0, self.mu)
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        rx = x + r0
        s = rx * rx + y * y + z * z
        k = self.mu / (s * jnp.sqrt(s))
        n2 = self.n0**2
        return jnp.stack([k * rx - self.mu / r0**2 - n2 * x, k * y - n2 * y, k * z], axis=-1)


class CWPotential(eqx.Module):
    """Clohessy-Wiltshire potential U(q) = -3/2 n0^2 x^2 + 1/2 n0^2 z^2 (docs/model.md)."""

    n0: float = N0

    def __call__(self, q):
        return -1.5 * self.n0**2 * q[0] ** 2 + 0.5 * self.n0**2 * q[2] ** 2

    def gradient(self, q):
        """grad U of stacked positions (N, 3): n0^2 (-3 x, 0, z) (elementwise, see `HillPotential.gradient`)."""
        k = self.n0**2 * jnp.asarray([-3.0, 0.0, 1.0], q.dtype)
        return q * k[(None,) * (q.ndim - 1)]


class SSPotential(eqx.Module):
    """Schweighart-Sedwick linearised J2 potential in the Hill frame:

    U(q) = -(5 c^2 - 2) n0^2 x^2 / 2 + (n0 c)^2 z^2 / 2,  with G = [[0, -2 n0 c, 0], [2 n0 c, 0, 0], 0],

    i.e. xdd - 2 n0 c yd - (5 c^2 - 2) n0^2 x = u_x, ydd + 2 n0 c xd = u_y, zdd + (n0 c)^2 z = u_z
    (Schweighart and Sedwick, J. Guid. Control Dyn. 25(6), 2002), c = `ss_coefficient`.
    The cross-track equation is the in-plane limit of theirs: the deputy shares the chief's
    inclination and node, so the differential forcing 2 l q cos(q t + phi) vanishes and q = n0 c.
    """

    n0: float = N0
    c: float = 1.0

    def __call__(self, q):
        return -0.5 * (5 * self.c**2 - 2) * self.n0**2 * q[0] ** 2 + 0.5 * (self.n0 * self.c) ** 2 * q[2] ** 2

    def gradient(self, q):
        """grad U of stacked positions (N, 3): (-(5 c^2 - 2) n0^2 x, 0, (n0 c)^2 z)."""
        k = jnp.asarray([-(5 * self.c**2 - 2) * self.n0**2, 0.0, (self.n0 * self.c) ** 2], q.dtype)
        return q * k[(None,) * (q.ndim - 1)]


def ss_coefficient(inclination_deg: float, n0: float = N0, mu: float = MU) -> float:
    """c = sqrt(1 + s), s = 3 J2 Re^2 / (8 r0^2) (1 + 3 cos 2i), of the Schweighart-Sedwick model."""
    r0 = orbit_radius(n0, mu)
    s = 3.0 * J2 * R_EARTH**2 / (8.0 * r0**2) * (1.0 + 3.0 * np.cos(2.0 * np.radians(inclination_deg)))
    return float(np.sqrt(1.0 + s))


class ScaledPotential(eqx.Module):
    """U_i(q) = theta_i U(q): the potential of an agent of mass theta_i (per-agent ``theta``)."""

    base: Callable[..., Any]

    def __call__(self, q, theta):
        return theta * self.base(q)

    def gradient(self, q, theta):
        """theta_i grad U(q_i) of stacked positions (N, n) and parameters (N,): the base
        potential's own ``gradient`` when it has one, else autodiff."""
        base = self.base.gradient(q) if hasattr(self.base, "gradient") else jax.vmap(jax.grad(self.base))(q)
        return theta[:, None] * base


def hill(model: str = "nonlinear", n0: float = N0, mu: float = MU, mass=None, inclination: float = 55.0) -> Agents:
    """Spacecraft in the Hill frame: n = 3, M0 = I, R = 0, G = [[0,-2n0,0],[2n0,0,0],[0,0,0]].

    Args:
        model: ``"nonlinear"`` (default), ``"cw"`` (linear Clohessy-Wiltshire) or ``"j2"``
            (Schweighart-Sedwick J2-linearised, `SSPotential`, at ``inclination`` degrees).
        n0: mean motion of the reference orbit, rad/h.
        mu: gravitational parameter, km^3/h^2.
        mass: optional per-agent masses (N,) > 0; then M_i = m_i I, G_i = m_i G and U_i = m_i U
            (momenta p_i = m_i qdot_i, every force per unit mass unchanged).
        inclination: degrees, for the J2 model.
    """
    if model not in ("nonlinear", "cw", "j2"):
        raise ValueError(f"`model` must be 'nonlinear', 'cw' or 'j2', got {model!r}")
    w = 2.0 * n0
    if model == "nonlinear":
        potential = HillPotential(n0=n0, mu=mu)
    elif model == "cw":
        potential = CWPotential(n0=n0)
    else:
        c = ss_coefficient(inclination, n0, mu)
        potential = SSPotential(n0=n0, c=c)
        w = 2.0 * n0 * c
    G = np.array([[0.0, -w, 0.0], [w, 0.0, 0.0], [0.0, 0.0, 0.0]])
    if mass is None:
        return Agents(M=np.eye(3), R=np.zeros((3, 3)), G=G, potential=potential)
    m = np.asarray(mass, dtype=float)
    if m.ndim != 1 or not np.all(np.isfinite(m)) or np.any(m <= 0):
        raise ValueError(f"`mass` must be a 1-D array of positive masses, got shape {m.shape} with min {m.min()!r}")
    return Agents(
        M=m[:, None, None] * np.eye(3),
        R=np.zeros((m.size, 3, 3)),
        G=m[:, None, None] * G,
        potential=ScaledPotential(potential),
        potential_params=jnp.asarray(m),
    )
