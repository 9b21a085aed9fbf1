"""An independent NumPy/SciPy peer of the paper's network, for side-by-side timing.

Written from docs/model.md without formation_jax's code: a vectorised NumPy vector
field of the nonlinear Hill-frame spacecraft on a directed mesh (neighbour
means by grid shifts), the acceleration loop ``(I - W) pdot = b`` by a sparse
triangular solve (SuperLU with natural ordering on the lower-triangular
matrix, factored once), and SciPy's RK45 at the requested tolerance.

``python -m benchmarks.peer --mesh 128x128`` is the peer's whole-process run.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from scipy.integrate import RK45

MU = 398600.4418 * 3600.0**2
N0 = 0.5307
OFFSETS = np.array([[10.0, 0, 0], [0, 20.0, 0], [0, 0, 15.0]])
K0 = np.diag([30.0, 30.0, 20.0])
RB0 = np.diag([34.4, 42.3, 10.59])
JB0 = np.array([[0, 1.0615, 0], [-1.0615, 0, 0], [0, 0, 0]])


class PeerNetwork:
    def __init__(self, shape, K=K0, Jbar=JB0, Rbar=RB0, n0=N0, mu=MU, d=5.0, rho=1e-2):
        self.shape = tuple(shape)
        D = len(self.shape)
        self.N = N = int(np.prod(self.shape))
        idx = np.stack(np.unravel_index(np.arange(N), self.shape), axis=1)
        self.formation = idx @ OFFSETS[:D]
        has = idx > 0  # (N, D): predecessor along axis k exists
        self.Q = has.sum(axis=1)
        self.invQ = np.where(self.Q > 0, 1.0 / np.maximum(self.Q, 1), 0.0)[:, None]
        self.mean_off = self.invQ * (has.astype(float) @ OFFSETS[:D])
        self.leader = np.zeros((N, 1), bool)
        self.leader[0] = True
        strides = [int(np.prod(self.shape[k + 1 :])) for k in range(D)]
        rows, cols = [], []
        for k in range(D):
            i = np.nonzero(has[:, k])[0]
            rows.append(i)
            cols.append(i - strides[k])
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        W = sp.csc_matrix((self.invQ[rows, 0], (rows, cols)), shape=(N, N))
        A = (sp.identity(N, format="csc") - W).tocsc()
        self.lu = spl.splu(A, permc_spec="NATURAL", diag_pivot_thresh=0.0)
        self.K, self.F = np.asarray(K), np.asarray(Jbar) - np.asarray(Rbar)
        self.n0, self.mu, self.d, self.rho = n0, mu, d, rho
        self.r0 = (mu / n0**2) ** (1 / 3)
        self.G = np.array([[0, -2 * n0, 0], [2 * n0, 0, 0], [0, 0, 0]])

    def reference(self, t):
        n0, d = self.n0, self.d
        c, s = np.cos(n0 * t), np.sin(n0 * t)
        q = np.array([d / 2 * c, -d * s, np.sqrt(3) / 2 * d * c])
        v = n0 * np.array([-d / 2 * s, -d * c, -np.sqrt(3) / 2 * d * s])
        return q, v, -(n0**2) * q

    def grad_u(self, q):
        r = q.copy()
        r[:, 0] += self.r0
        inv3 = np.sum(r * r, axis=1) ** -1.5
        g = self.mu * r * inv3[:, None]
        g[:, 0] -= self.mu / self.r0**2
        g[:, :2] -= self.n0**2 * q[:, :2]
        return g

    def neighbour_sum(self, x):
        grid = x.reshape(self.shape + (3,))
        out = np.zeros_like(grid)
        for k, r in enumerate(self.shape):
            if r > 1:
                sl_out = [slice(None)] * grid.ndim
                sl_in = [slice(None)] * grid.ndim
                sl_out[k], sl_in[k] = slice(1, None), slice(0, -1)
                out[tuple(sl_out)] += grid[tuple(sl_in)]
        return out.reshape(x.shape)

    def accelerations(self, t, q, p):
        qr, vr, ar = self.reference(t)
        qs = np.where(self.leader, qr + self.formation, self.invQ * self.neighbour_sum(q) + self.mean_off)
        ps = np.where(self.leader, vr, self.invQ * self.neighbour_sum(p))
        gu = self.grad_u(q)
        gp = p @ self.G.T
        drift = -gu - gp
        u0 = gu + gp - (q - qs) @ self.K.T + (p - ps) @ self.F.T
        b = drift + u0 + np.where(self.leader, ar, 0.0)
        pdot = self.lu.solve(b)
        return pdot, pdot - drift

    def rhs(self, t, y):
        N = self.N
        q = y[: 3 * N].reshape(N, 3)
        p = y[3 * N : 6 * N].reshape(N, 3)
        pdot, u = self.accelerations(t, q, p)
        out = np.empty_like(y)
        out[: 3 * N] = p.ravel()
        out[3 * N : 6 * N] = pdot.ravel()
        if y.size > 6 * N:  # running cost of docs/model.md's loss
            qr, vr, ar = self.reference(t)
            qref = qr + self.formation
            uff = ar + self.grad_u(qref) + vr @ self.G.T
            out[6 * N] = (np.sum((q - qref) ** 2) + self.rho * np.sum((u - uff) ** 2)) / N
        return out

    def initial_state(self, seed=0):
        rng = np.random.default_rng(seed)
        qr, vr, _ = self.reference(0.0)
        q = qr + self.formation + rng.uniform(-1, 1, (self.N, 3))
        p = np.broadcast_to(vr, (self.N, 3)) + rng.uniform(-0.5, 0.5, (self.N, 3))
        return q, p

    def solve(self, q0, p0, t_final, rtol=1e-6, atol=1e-6, with_cost=False):
        """RK45 from 0 to t_final; returns (y_final, accepted steps, rhs evaluations)."""
        y0 = np.concatenate([q0.ravel(), p0.ravel()] + ([np.zeros(1)] if with_cost else []))
        solver = RK45(self.rhs, 0.0, y0, t_final, rtol=rtol, atol=atol)
        steps = 0
        while solver.status == "running":
            solver.step()
            steps += 1
        if solver.status != "finished":
            raise RuntimeError(f"peer solve failed: {solver.status}")
        return solver.y, steps, solver.nfev

    def loss(self, q0, p0, t_final, rtol=1e-6, atol=1e-6):
        y, _, _ = self.solve(q0, p0, t_final, rtol, atol, with_cost=True)
        return y[-1] / t_final


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.peer")
    ap.add_argument("--mesh", default="3x2")
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--atol", type=float, default=1e-6)
    args = ap.parse_args(argv)
    shape = tuple(int(r) for r in args.mesh.split("x"))
    t0 = time.perf_counter()
    net = PeerNetwork(shape)
    q0, p0 = net.initial_state(0)
    y, steps, nfev = net.solve(q0, p0, 2 * np.pi / N0, args.rtol, args.atol)
    qe = y[: 3 * net.N].reshape(-1, 3) - (net.reference(2 * np.pi / N0)[0] + net.formation)
    print(
        f"peer mesh {args.mesh}: {steps} steps, {nfev} evaluations, max |q err| {np.abs(qe).max():.3g} km, "
        f"{time.perf_counter() - t0:.2f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
