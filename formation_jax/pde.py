"""The paper's PDE view of the network (Section "PDE-based model"), checked numerically.

The paper writes the mesh's tracking errors as samples of a field
qt(z, t) on [0, 1]^D, z^k = i^k delta^k with delta^k = 1 / (r^k - 1)
([definition3], zero-based i^k here), replaces the backward differences by
derivatives ([finitediffrence]) and obtains [PDE-model]

    sum_k delta^k d/dz^k ( qt_tt + F2 qt_t + F1 qt ) = 0,     F1 = M0^-1 K, F2 = -M0^-1 (Jb - Rb),

then separates qt = X_1(z^1) ... X_D(z^D) T(t), with T solving [eq:second-order]
``T'' + F2 T' + F1 T = 0``, i.e. ``y' = B y`` for y = (T, T') and B of
[eq:lyapanovEq], stable by the Lyapunov function V = 1/2 y1^T K y1 + 1/2 y2^T M0 y2
(V' = -y2^T Rb y2 <= 0, LaSalle).

What the numbers say (`continuum_study`, notebook 02):

* With ideal communication the network does not *approximate* the PDE, it
  satisfies its operator exactly for every N: w_i = (qt_tt + F2 qt_t + F1 qt)_i
  is 0 at every agent (the mesh recursion w_i = mean_j w_j starts from the
  leader's w_0 = 0), so qt_i(t) = Phi(t) qt_i(0) agent by agent and a smooth
  initial profile g(z) gives qt(z_i, t) = Phi(t) g(z_i) to solver tolerance on
  every mesh, coarse or fine.  Refining r^k only makes the backward difference
  (qt_j - qt_i) / delta converge to d qt / dz, at first order, and only for
  smooth initial data.
* For initial errors drawn independently per agent (docs/model.md's Monte Carlo
  states) there is no continuum field: the backward differences grow like
  1 / delta = r - 1, and the separable form X(z) T(t) does not hold (a
  product form needs qt(z, 0) and qt_t(z, 0) with one spatial profile).  The
  uniform bound of [eq:fbound3] still holds, but as
  |(qt_i, pt_i)(t)| <= sup_t ||expm(A t)|| |(qt_i, pt_i)(0)| agent by agent,
  not through X and T.
* The boundary conditions [eq:BC] are not implied by the network: qt(0, t) = 0
  needs the leader exactly on its reference (docs/model.md perturbs it too; then
  qt(0, t) = T_0(t) decays by the same B), and no agent enforces a Neumann
  condition d qt / dz = c_k at the far boundary.
* Off the ideal network (delay, hold, estimated acceleration) w_i is no longer 0:
  the PDE's operator does not describe the network, and w travels down the
  mesh (`operator_residual` measures it).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from .control import Gains

__all__ = [
    "pde_matrix",
    "time_factor",
    "lyapunov_check",
    "LyapunovCheck",
    "grid_coordinates",
    "field",
    "operator_residual",
    "backward_gradient",
    "continuum_study",
]


def _mats(gains: Gains, M=None):
    K = np.asarray(gains.K, dtype=float)
    F = np.asarray(gains.Jbar, dtype=float) - np.asarray(gains.Rbar, dtype=float)
    if K.ndim != 2 or F.ndim != 2:
        raise ValueError("the PDE view needs identical (shared, n x n) gains, as in the paper's Section 4.2")
    n = K.shape[0]
    M = np.eye(n) if M is None else np.asarray(M, dtype=float)
    if M.shape != (n, n):
        raise ValueError(f"`M` must be ({n}, {n}) (a shared M0), got {M.shape}")
    Mi = np.linalg.inv(M)
    return Mi @ K, -Mi @ F, M, K, F


def pde_matrix(gains: Gains, M=None) -> np.ndarray:
    """B = [[0, I], [-F1, -F2]] of [eq:lyapanovEq], F1 = M0^-1 K, F2 = -M0^-1 (Jb - Rb); (2n, 2n)."""
    F1, F2, *_ = _mats(gains, M)
    n = F1.shape[0]
    return np.block([[np.zeros((n, n)), np.eye(n)], [-F1, -F2]])


def time_factor(gains: Gains, T0, Tdot0, t, M=None) -> np.ndarray:
    """T(t) solving [eq:second-order] T'' + F2 T' + F1 T = 0 from T(0), T'(0); (len(t), n)."""
    B = pde_matrix(gains, M)
    y0 = np.concatenate([np.asarray(T0, float), np.asarray(Tdot0, float)])
    n = y0.size // 2
    from scipy.linalg import expm  # imported here: scipy.linalg costs 0.2 s at package import

    return np.stack([(expm(B * tk) @ y0)[:n] for tk in np.asarray(t, float)])


class LyapunovCheck(NamedTuple):
    eigenvalues: np.ndarray  # eig(B)
    abscissa: float  # max Re eig(B) (< 0: asymptotically stable)
    vdot_max: float  # max eig of sym(Jb - Rb): V' = y2^T (Jb - Rb) y2 = -y2^T Rb y2 <= vdot_max |y2|^2
    lasalle: bool  # Rb > 0, so V' = 0 only at y2 = 0 and the largest invariant set there is 0
    stable: bool  # vdot_max <= 0 and lasalle (the paper's argument) and abscissa < 0


def lyapunov_check(gains: Gains, M=None) -> LyapunovCheck:
    """The paper's Lyapunov argument for B, checked: V = 1/2 y1^T K y1 + 1/2 y2^T M0 y2."""
    B = pde_matrix(gains, M)
    F1, F2, M0, K, F = _mats(gains, M)
    eig = np.linalg.eigvals(B)
    sym = 0.5 * (F + F.T)
    vdot = float(np.linalg.eigvalsh(sym).max())
    lasalle = bool(np.linalg.eigvalsh(0.5 * (np.asarray(gains.Rbar) + np.asarray(gains.Rbar).T)).min() > 0)
    absc = float(eig.real.max())
    return LyapunovCheck(eig, absc, vdot, lasalle, bool(vdot <= 1e-12 and lasalle and absc < 0))


def grid_coordinates(shape) -> np.ndarray:
    """z of every agent, (N, D): z^k = i^k delta^k, delta^k = 1 / (r^k - 1) ([definition3]; 0 on singleton axes)."""
    shape = tuple(int(r) for r in shape)
    idx = np.stack(np.unravel_index(np.arange(int(np.prod(shape))), shape), axis=1).astype(float)
    delta = np.array([1.0 / (r - 1) if r > 1 else 0.0 for r in shape])
    return idx * delta[None, :]


def field(traj) -> np.ndarray:
    """The position-error field on the mesh: qt reshaped to (T, r^1, ..., r^D, n)."""
    if traj.shape is None:
        raise ValueError("`traj` is not on a mesh (shape is None): the PDE view needs a mesh")
    qe = np.asarray(traj.q_err)
    return qe.reshape((qe.shape[0],) + tuple(traj.shape) + (qe.shape[-1],))


@eqx.filter_jit
def _drift_and_reference_acceleration(net, t, q, p):
    """drift(q, p) at every saved time and agent (T, N, n) and the leader's reference
    acceleration (T, n), as one compiled program (op by op, a new mesh compiled ~15 small ones)."""
    return jax.vmap(net.plant.drift)(q, p), jax.vmap(lambda s: net.leader_state(s)[2])(t)


def operator_residual(net, gains: Gains, traj) -> np.ndarray:
    """w_i(t) = qt_tt + F2 qt_t + F1 qt at every saved time and agent, (T, N, n).

    qt_tt comes from the saved controls (qdd = M0^-1 (drift(q, p) + u)), so it is exact for
    any setting; with ideal communication and shared gains w = 0 to solver tolerance.
    """
    if traj.u is None:
        raise ValueError("`traj` has no controls (simulate with save_controls=True)")
    F1, F2, M0, *_ = _mats(gains, None if net.plant.M.ndim == 3 else np.asarray(net.plant.M))
    Mi = np.linalg.inv(M0)
    t, q, p = (np.asarray(x, dtype=float) for x in (traj.t, traj.q, traj.p))
    drift, acc_ref = (np.asarray(x) for x in _drift_and_reference_acceleration(net, t, q, p))
    pdot = drift + np.asarray(traj.u)
    qe, pe = np.asarray(traj.q_err), np.asarray(traj.p_err)
    qdd = pdot @ Mi.T - acc_ref[:, None, :]
    return qdd + (pe @ Mi.T) @ F2.T + qe @ F1.T


def backward_gradient(traj, axis: int = 0) -> np.ndarray:
    """(qt_i - qt_(i - e_k)) / delta^k along mesh axis k, the paper's [finitediffrence]; (T, ..., n)
    on the agents that have a predecessor along that axis."""
    f = field(traj)
    r = traj.shape[axis]
    if r < 2:
        raise ValueError(f"mesh axis {axis} has a single agent")
    return np.diff(f, axis=axis + 1) * (r - 1)


def continuum_study(
    sizes=(8, 32, 128, 512), gains: Gains | None = None, t_eval: float = 1.0, model: str = "cw", dims: int = 1
):
    """Meshes of r agents per axis (chains, or r x r for ``dims=2``) against the continuum solution
    qt(z, t) = Phi(t) g(z).

    Initial errors: a smooth separable profile g(z) = X(z^1) ... X(z^D) [1, 0.5, -0.5] km with
    X(s) = (1 - cos(pi s)) / 2 (zero at the leader, so [eq:BC]'s qt(0, t) = 0 holds), zero momentum
    error; and, for contrast, docs/model.md's independent draws.  Returns one dict per r: ``match``
    (max |qt_i(t) - Phi(t) g(z_i)|, relative; for this separable profile Phi(t) g(z) is exactly
    the paper's X_1 ... X_D T(t)), ``residual`` (max |w_i|, `operator_residual`),
    ``grad_error_pointwise`` (max |backward difference along z^1 - d/dz^1 (Phi(t) g)| at z_i and
    t_eval, as [finitediffrence] reads: O(delta)), ``grad_error`` (the same against the midpoint
    z_i - delta / 2 e_1: O(delta^2)) and ``grad_random`` (max |backward difference| for independent
    draws: grows like r).
    """
    from ._simulate import simulate
    from .agents import hill
    from .control import paper_gains
    from .graphs import mesh
    from .network import network
    from .references import gco
    from .scenarios import perturbed_states

    if dims not in (1, 2, 3):
        raise ValueError(f"`dims` must be 1, 2 or 3, got {dims!r}")
    gains = paper_gains() if gains is None else gains
    v = np.array([1.0, 0.5, -0.5])
    B = pde_matrix(gains)

    def X(s):
        return (1 - np.cos(np.pi * s)) / 2

    def dX(s):
        return np.pi / 2 * np.sin(np.pi * s)

    def profile(z, derivative=False):
        first = dX(z[:, 0]) if derivative else X(z[:, 0])
        return (first * np.prod(X(z[:, 1:]), axis=1))[:, None] * v[None, :]

    from scipy.linalg import expm

    out = []
    for r in sizes:
        shape = (int(r),) * dims
        net = network(mesh(shape), hill(model), gco())
        z = grid_coordinates(shape)
        q_ref, p_ref = (np.asarray(x) for x in net.reference(0.0))
        g = profile(z)
        ts = np.linspace(0.0, t_eval, 11)
        traj = simulate(net, (q_ref + g, p_ref), gains, ts=ts, rtol=1e-10, atol=1e-10)
        Phi = expm(B * ts[-1])

        def evolve(x, Phi=Phi, shape=shape):  # Phi(t_eval) [x; 0], positions, on the grid
            return (np.concatenate([x, np.zeros_like(x)], axis=1) @ Phi.T)[:, :3].reshape(shape + (3,))

        allt = np.stack([expm(B * t) for t in ts])
        cont = np.einsum("tij,nj->tni", allt, np.concatenate([g, np.zeros_like(g)], axis=1))[..., :3]
        zm = z.copy()
        zm[:, 0] -= 0.5 / (r - 1)  # the midpoints between an agent and its predecessor along z^1
        bg = backward_gradient(traj, axis=0)[-1]
        rnd_q, rnd_p = perturbed_states(q_ref, p_ref, 0)
        traj_r = simulate(net, (rnd_q, rnd_p), gains, ts=ts, rtol=1e-10, atol=1e-10)
        out.append(
            {
                "r": int(r),
                "N": int(np.prod(shape)),
                "delta": 1.0 / (r - 1),
                "match": float(np.abs(np.asarray(traj.q_err) - cont).max() / np.abs(cont).max()),
                "residual": float(np.abs(operator_residual(net, gains, traj)).max()),
                "grad_error": float(np.abs(bg - evolve(profile(zm, True))[1:]).max()),
                "grad_error_pointwise": float(np.abs(bg - evolve(profile(z, True))[1:]).max()),
                "grad_random": float(np.abs(backward_gradient(traj_r, axis=0)[-1]).max()),
            }
        )
    return out
