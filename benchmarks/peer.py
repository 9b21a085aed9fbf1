"""An independent NumPy/SciPy peer of the paper's network, for side-by-side timing.

Written from docs/model.md without formation_jax's code: a vectorised NumPy vector
field of the nonlinear Hill-frame spacecraft on a directed mesh (neighbour
means by grid shifts), the acceleration loop ``(I - W) pdot = b`` by a sparse
triangular solve (SuperLU with natural ordering on the lower-triangular
matrix, factored once), and SciPy's RK45 at the requested tolerance; per-agent gains and
masses and a CW controller on the nonlinear truth too (`PeerNetwork.hetero`).

`PeerFixedStep` is the same network off the paper's ideal links, as docs/model.md
defines them (delayed, sampled, estimated accelerations, packet drops, actuator
saturation, measurement noise): classical RK4 on the fixed grid formation_jax's
fixed-step simulator uses (steps split at packets, or at the multiples of the
delay without packets, the delay buffer read by cubic Lagrange interpolation within one smooth
piece), written with NumPy arrays the way a NumPy user would: mesh shifts for
neighbour means, per-axis arrays for per-edge data, SuperLU for the masked
acceleration loop, a wavefront loop for the saturated one.  Its draws (drops, noise)
come from NumPy's generator, so runs with drops or noise agree with formation_jax's
in distribution, not draw for draw.

``python -m benchmarks.peer --mesh 128x128`` is the peer's whole-process run
(``--gain-spread``, ``--mass-spread``, ``--model cw`` for the heterogeneous network;
``--comm delayed --delay 0.05`` and the other flags of `PeerFixedStep` for the
fixed-step peer).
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
    """The paper's network, adaptive RK45 (module doc).

    ``K`` and ``Rbar`` are (3, 3) or per agent (N, 3, 3); ``mass`` (N,) gives per-agent masses
    (M_i = m_i I, G_i = m_i G, U_i = m_i U; followers match their neighbours' velocities and
    accelerations, so the loop is solved for accelerations ``alpha = M^-1 b + W alpha``);
    ``model`` is the controller's model of the nonlinear spacecraft (``"nonlinear"`` or the
    linear ``"cw"``: then the controller cancels the CW drift, not the true one).
    """

    def __init__(self, shape, K=K0, Jbar=JB0, Rbar=RB0, n0=N0, mu=MU, d=5.0, rho=1e-2, mass=None, model="nonlinear"):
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
        self.K, self.F = np.asarray(K, float), np.asarray(Jbar, float) - np.asarray(Rbar, float)
        self.per_agent = self.K.ndim == 3 or self.F.ndim == 3
        self.m = np.ones((N, 1)) if mass is None else np.asarray(mass, float).reshape(N, 1)
        self.hetero_mass = mass is not None
        if model not in ("nonlinear", "cw"):
            raise ValueError(f"`model` must be 'nonlinear' or 'cw', got {model!r}")
        self.model = model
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

    def grad_u_cw(self, q):
        """The CW model's grad U: n0^2 (-3 x, 0, z)."""
        return self.n0**2 * q * np.array([-3.0, 0.0, 1.0])

    @staticmethod
    def hetero(shape, gain_spread=0.0, mass_spread=0.0, seed=0, model="nonlinear"):
        """docs/model.md's heterogeneous network: ``rng = default_rng(seed)`` draws the masses
        U[1 - s, 1 + s] (if any), then k_i and r_i (K_i = k_i K0, Rb_i = r_i Rb0)."""
        N = int(np.prod(shape))
        rng = np.random.default_rng(seed)
        mass = rng.uniform(1 - mass_spread, 1 + mass_spread, N) if mass_spread > 0 else None
        K, Rb = K0, RB0
        if gain_spread > 0:
            K = rng.uniform(1 - gain_spread, 1 + gain_spread, N)[:, None, None] * K0
            Rb = rng.uniform(1 - gain_spread, 1 + gain_spread, N)[:, None, None] * RB0
        return PeerNetwork(shape, K=K, Rbar=Rb, mass=mass, model=model)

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
        m = self.m
        qs = np.where(self.leader, qr + self.formation, self.invQ * self.neighbour_sum(q) + self.mean_off)
        ps = np.where(self.leader, m * vr, m * (self.invQ * self.neighbour_sum(p / m)))
        gu = m * self.grad_u(q)
        gp = p @ self.G.T  # G_i M_i^-1 p_i = G p_i
        drift = -gu - gp
        gu_model = gu if self.model == "nonlinear" else m * self.grad_u_cw(q)
        if self.per_agent:
            K = np.broadcast_to(self.K, (self.N, 3, 3))
            F = np.broadcast_to(self.F, (self.N, 3, 3))
            fb = -np.einsum("nij,nj->ni", K, q - qs) + np.einsum("nij,nj->ni", F, (p - ps) / m)
        else:
            fb = -(q - qs) @ self.K.T + ((p - ps) / m) @ self.F.T
        u0 = gu_model + gp + fb
        b = drift + u0 + np.where(self.leader, m * ar, 0.0)
        if self.hetero_mass:  # accelerations: alpha = M^-1 b + W alpha, pdot = M alpha
            pdot = m * self.lu.solve(b / m)
        else:
            pdot = self.lu.solve(b)
        return pdot, pdot - drift

    def rhs(self, t, y):
        N = self.N
        q = y[: 3 * N].reshape(N, 3)
        p = y[3 * N : 6 * N].reshape(N, 3)
        pdot, u = self.accelerations(t, q, p)
        out = np.empty_like(y)
        out[: 3 * N] = (p / self.m).ravel()
        out[3 * N : 6 * N] = pdot.ravel()
        if y.size > 6 * N:  # running cost of docs/model.md's loss
            qr, vr, ar = self.reference(t)
            qref = qr + self.formation
            m = self.m
            uff = m * ar + m * self.grad_u(qref) + (m * vr) @ self.G.T
            out[6 * N] = (np.sum((q - qref) ** 2) + self.rho * np.sum((u - uff) ** 2)) / N
        return out

    def initial_state(self, seed=0):
        rng = np.random.default_rng(seed)
        qr, vr, _ = self.reference(0.0)
        q = qr + self.formation + rng.uniform(-1, 1, (self.N, 3))
        p = self.m * vr + rng.uniform(-0.5, 0.5, (self.N, 3))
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


def _lagrange(th):
    return np.array(
        [
            -th * (th - 1) * (th - 2) / 6,
            (th + 1) * (th - 1) * (th - 2) / 2,
            -(th + 1) * th * (th - 2) / 2,
            (th + 1) * th * (th - 1) / 6,
        ]
    )


class PeerFixedStep:
    """RK4 on a fixed grid for one non-ideal setting of `PeerNetwork` (module doc).

    ``mode``: "ideal", "delayed" (``delay``), "sampled" (``sample_period``) or "estimated"
    (``filter_tau``); ``drop_prob`` with packets every ``packet_period`` (every sample when
    sampled); ``umax`` clips every control component; ``q_std``/``p_std`` measurement noise
    redrawn every packet.  ``run(q0, p0)`` returns q, p, u on the save grid (T, N, 3).
    """

    def __init__(
        self,
        net,
        t_final,
        num_saves,
        mode="ideal",
        delay=None,
        sample_period=None,
        filter_tau=None,
        drop_prob=0.0,
        packet_period=0.01,
        umax=None,
        q_std=0.0,
        p_std=0.0,
        dt_max=0.005,
        seed=0,
    ):
        if net.per_agent or net.hetero_mass or net.model != "nonlinear":
            raise ValueError("the fixed-step peer covers shared gains and masses and the exact model only")
        self.net, self.mode = net, mode
        self.H, self.tau, self.drop, self.umax = delay, filter_tau, drop_prob, umax
        self.q_std, self.p_std = q_std, p_std
        self.noisy = q_std > 0 or p_std > 0
        self.per_edge = drop_prob > 0
        self.tick = sample_period if mode == "sampled" else packet_period
        self.ticks = mode == "sampled" or self.per_edge or self.noisy
        self.breaks = mode == "delayed" and not self.ticks  # steps split at the multiples of the delay
        cap = dt_max
        if mode == "delayed":
            cap = min(cap, delay / 5)
        if mode == "estimated":
            cap = min(cap, filter_tau / 2)
        if self.ticks:
            cap = min(cap, self.tick)
        interval = t_final / (num_saves - 1)
        self.stride = max(1, int(np.ceil(interval / cap - 1e-9)))
        self.dt = interval / self.stride
        self.num_saves = num_saves
        self.slots = int(np.floor(delay / self.dt)) + 6 if mode == "delayed" else 0
        self.rng = np.random.default_rng(seed)
        D = len(net.shape)
        idx = np.stack(np.unravel_index(np.arange(net.N), net.shape), axis=1)
        self.has = (idx > 0).T.astype(float)[:, :, None]  # (D, N, 1): the edge along axis k exists
        self.strides = [int(np.prod(net.shape[k + 1 :])) for k in range(D)]
        if umax is not None and mode == "ideal":  # wavefronts for the saturated loop
            s = idx.sum(axis=1)
            self.fronts = [np.nonzero(s == w)[0] for w in range(int(s.max()) + 1)]

    def shift(self, x, k):
        """x of every agent's predecessor along axis k (zero where there is none)."""
        out = np.zeros_like(x)
        st = self.strides[k]
        grid_k = self.has[k, :, 0] > 0
        out[grid_k] = x[np.nonzero(grid_k)[0] - st]
        return out

    def edge_mean(self, per_axis):
        """Mean over in-edges of per-axis values (D, N, m)."""
        return self.net.invQ * np.sum(self.has * per_axis, axis=0)

    def arrivals(self):
        return (self.rng.random(self.has.shape[:2]) >= self.drop)[:, :, None].astype(float)

    def sat(self, u):
        return u if self.umax is None else np.clip(u, -self.umax, self.umax)

    def delayed(self, hist, s, P):
        """The sent (q, p, pdot) at ``s`` by the cubic through the 4 nodes nearest ``s`` within its
        smooth piece [P H, (P + 1) H) (the signals jump at the multiples of H; P = -1 before t = 0)."""
        u_ = s / self.dt
        J = int(np.floor(u_ + 1e-9))
        lo = int(np.ceil(P * self.H / self.dt - 1e-9)) if P >= 0 else -(2**30)
        hi = int(np.ceil((P + 1) * self.H / self.dt - 1e-9)) - 1
        node0 = min(max(J - 1, lo), hi - 3)
        w = _lagrange(u_ - node0 - 1)
        return np.tensordot(w, hist[np.mod(node0 + np.arange(4), self.slots)], axes=1)

    def piece(self, t):
        return int(np.floor(t / self.H + 1e-9)) - 1

    def evaluate(self, t, y, d, hist, P=None):
        net = self.net
        q, p = y["q"], y["p"]
        qm, pm = (q + d["nu"][:, :3], p + d["nu"][:, 3:]) if self.noisy else (q, p)
        qr, vr, ar = net.reference(t)
        gu = net.grad_u(q)
        drift = -gu - p @ net.G.T
        gum = net.grad_u(qm) if self.noisy else gu
        lead = net.leader
        out = {"qm": qm, "pm": pm}
        if self.mode == "delayed":
            P = self.piece(t) if P is None else P
            sig = self.delayed(hist, t - self.H, P)  # (N, 9) sent (q, p, pdot) at t - H
        elif self.mode in ("estimated", "ideal"):
            sig = np.concatenate([qm, pm, np.zeros_like(q)], axis=1)
        if self.mode == "sampled":
            recv = (
                d["held"] if self.per_edge else np.stack([self.shift(d["held"], k) for k in range(len(self.strides))])
            )
        elif self.per_edge:
            live = d["live"]
            recv = np.stack(
                [live[k] * self.shift(sig, k) + (1 - live[k]) * d["held"][k] for k in range(len(self.strides))]
            )
        else:
            recv = np.stack([self.shift(sig, k) for k in range(len(self.strides))])
        dw = None
        if self.mode == "estimated":
            est = (recv[:, :, 3:6] - y["w"]) / self.tau if self.per_edge else (pm - y["w"]) / self.tau
            dw = est
            if not self.per_edge:
                recv[:, :, 6:] = np.stack([self.shift(est, k) for k in range(len(self.strides))])
            else:
                recv[:, :, 6:] = est
        m = self.edge_mean(recv)
        qs = np.where(lead, qr + net.formation, m[:, :3] + net.mean_off)
        ps = np.where(lead, vr, m[:, 3:6])
        v = gum + pm @ net.G.T - (qm - qs) @ net.K.T + (pm - ps) @ net.F.T
        if self.mode != "ideal":
            if self.per_edge:
                out["recv"] = recv
            u = self.sat(v + np.where(lead, ar, m[:, 6:]))
            a = drift + u
        else:
            base = drift + v + np.where(lead, ar, 0.0)
            if self.umax is None:
                # a = base + mean over edges of (live a_src + (1 - live) held a): SuperLU of the masked loop.
                c = self.edge_mean((1 - d["live"]) * d["held"][:, :, 6:]) if self.per_edge else 0.0
                a = d["lu"].solve(base + c)
            else:
                a = np.zeros_like(q)
                vb = v + np.where(lead, ar, 0.0)
                for nodes in self.fronts:
                    acc = np.zeros((nodes.size, 3))
                    for k, st in enumerate(self.strides):
                        ok = self.has[k, nodes, 0] > 0
                        acc[ok] += a[nodes[ok] - st]
                    a[nodes] = drift[nodes] + self.sat(vb[nodes] + net.invQ[nodes] * acc)
            u = a - drift
            if self.per_edge:
                sig_a = np.concatenate([qm, pm, a], axis=1)
                out["recv"] = np.stack(
                    [
                        d["live"][k] * self.shift(sig_a, k) + (1 - d["live"][k]) * d["held"][k]
                        for k in range(len(self.strides))
                    ]
                )
        out.update(u=u, a=a)
        dy = {"q": p, "p": a}
        if dw is not None:
            dy["w"] = dw
        return dy, out

    def rk4(self, t, h, y, d, hist):
        P = self.piece(t) if self.mode == "delayed" else None  # the stages read the start's piece
        k1, aux = self.evaluate(t, y, d, hist, P)
        k2, _ = self.evaluate(t + h / 2, {k: y[k] + h / 2 * k1[k] for k in y}, d, hist, P)
        k3, _ = self.evaluate(t + h / 2, {k: y[k] + h / 2 * k2[k] for k in y}, d, hist, P)
        k4, _ = self.evaluate(t + h, {k: y[k] + h * k3[k] for k in y}, d, hist, P)
        return {k: y[k] + h / 6 * (k1[k] + 2 * k2[k] + 2 * k3[k] + k4[k]) for k in y}, aux

    def split_at_delay(self, k, y, d, hist):
        """RK4 over step k, split where it crosses the next multiple of the delay."""
        dt = self.dt
        t = k * dt
        m = 1.0
        fb = self.next_break * (self.H / dt) - k
        if fb <= 1.0 + 1e-9:
            self.next_break += 1
            if fb < 1.0 - 1e-9:
                m = min(max(fb, 0.0), 1.0)
        y1, aux = self.rk4(t, m * dt, y, d, hist)
        if m < 1.0:
            y1 = self.rk4(t + m * dt, (1.0 - m) * dt, y1, d, hist)[0]
        return y1, aux

    def masked_lu(self, live):
        net = self.net
        rows, cols, vals = [], [], []
        for k, st in enumerate(self.strides):
            i = np.nonzero((self.has[k, :, 0] > 0) & (live[k, :, 0] > 0))[0]
            rows.append(i)
            cols.append(i - st)
            vals.append(-net.invQ[i, 0])
        A = sp.identity(net.N, format="csc") + sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(net.N, net.N)
        )
        return spl.splu(A.tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0)

    def on_tick(self, d, out):
        d = dict(d)
        if self.mode == "sampled":
            sample = np.concatenate([out["qm"], out["pm"], out["a"]], axis=1)
            if self.per_edge:
                arr = self.arrivals()
                d["held"] = np.stack(
                    [arr[k] * self.shift(sample, k) + (1 - arr[k]) * d["held"][k] for k in range(len(self.strides))]
                )
            else:
                d["held"] = sample
        elif self.per_edge:
            d["held"] = out["recv"]
        if self.per_edge and self.mode != "sampled":
            d["live"] = self.arrivals()
            if self.mode == "ideal" and self.umax is None:
                d["lu"] = self.masked_lu(d["live"])
        if self.noisy:
            d["nu"] = self.noise()
        return d

    def noise(self):
        z = self.rng.standard_normal((self.net.N, 6))
        return z * np.array([self.q_std] * 3 + [self.p_std] * 3)

    def run(self, q0, p0):
        net, dt = self.net, self.dt
        d = {}
        if self.noisy:
            d["nu"] = self.noise()
        qm0, pm0 = (q0 + d["nu"][:, :3], p0 + d["nu"][:, 3:]) if self.noisy else (q0, p0)
        sig0 = np.concatenate([qm0, pm0, np.zeros_like(q0)], axis=1)
        D = len(self.strides)
        if self.per_edge:
            d["held"] = np.stack([self.shift(sig0, k) for k in range(D)])
            d["live"] = self.arrivals() if self.mode != "sampled" else np.ones(self.has.shape[:2] + (1,))
        elif self.mode == "sampled":
            d["held"] = sig0
        if self.mode == "ideal" and self.umax is None:
            d["lu"] = self.masked_lu(d["live"]) if self.per_edge else net.lu
        y = {"q": q0.copy(), "p": p0.copy()}
        if self.mode == "estimated":
            y["w"] = np.stack([self.shift(pm0, k) for k in range(D)]) if self.per_edge else pm0.copy()
        hist = np.broadcast_to(sig0, (self.slots,) + sig0.shape).copy() if self.mode == "delayed" else None
        qs, ps, us = [], [], []
        k, ti = 0, 1
        self.next_break = 1
        for _ in range(self.num_saves - 1):
            for j in range(self.stride):
                t = k * dt
                if self.ticks:
                    frac = ti * (self.tick / dt) - k
                    inside = frac <= 1.0 + 1e-9
                    f1 = 1.0 if frac >= 1.0 - 1e-9 else min(max(frac, 0.0), 1.0)
                    y2, aux = self.rk4(t, f1 * dt, y, d, hist)
                    if inside:
                        _, out = self.evaluate(t + f1 * dt, y2, d, hist)
                        d = self.on_tick(d, out)
                        ti += 1
                        if f1 < 1.0:
                            y2 = self.rk4(t + f1 * dt, (1.0 - f1) * dt, y2, d, hist)[0]
                elif self.breaks:
                    y2, aux = self.split_at_delay(k, y, d, hist)
                else:
                    y2, aux = self.rk4(t, dt, y, d, hist)
                if j == 0:
                    qs.append(y["q"])
                    ps.append(y["p"])
                    us.append(aux["u"])
                if hist is not None:
                    hist[k % self.slots] = np.concatenate([aux["qm"], aux["pm"], aux["a"]], axis=1)
                y = y2
                k += 1
        _, out = self.evaluate(k * dt, y, d, hist)
        qs.append(y["q"])
        ps.append(y["p"])
        us.append(out["u"])
        return np.stack(qs), np.stack(ps), np.stack(us)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.peer")
    ap.add_argument("--mesh", default="3x2")
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--atol", type=float, default=1e-6)
    ap.add_argument(
        "--comm",
        default=None,
        choices=["ideal", "delayed", "sampled", "estimated"],
        help="run the fixed-step peer in this mode (default: the adaptive ideal peer)",
    )
    ap.add_argument("--delay", type=float)
    ap.add_argument("--sample-period", type=float)
    ap.add_argument("--filter-tau", type=float)
    ap.add_argument("--drop-prob", type=float, default=0.0)
    ap.add_argument("--packet-period", type=float, default=0.01)
    ap.add_argument("--umax", type=float)
    ap.add_argument("--noise-q", type=float, default=0.0)
    ap.add_argument("--noise-p", type=float, default=0.0)
    ap.add_argument("--num-saves", type=int, default=201)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--gain-spread", type=float, default=0.0, help="per-agent K, Rbar (adaptive peer)")
    ap.add_argument("--mass-spread", type=float, default=0.0, help="per-agent masses (adaptive peer)")
    ap.add_argument("--hetero-seed", type=int, default=0)
    ap.add_argument("--model", default="nonlinear", choices=["nonlinear", "cw"], help="the controller's model")
    args = ap.parse_args(argv)
    shape = tuple(int(r) for r in args.mesh.split("x"))
    t0 = time.perf_counter()
    net = PeerNetwork.hetero(shape, args.gain_spread, args.mass_spread, args.hetero_seed, args.model)
    q0, p0 = net.initial_state(0)
    T = 2 * np.pi / N0
    if args.comm is None:
        y, steps, nfev = net.solve(q0, p0, T, args.rtol, args.atol)
        qf = y[: 3 * net.N].reshape(-1, 3)
        what = f"{steps} steps, {nfev} evaluations"
    else:
        fixed = PeerFixedStep(
            net,
            T,
            args.num_saves,
            mode=args.comm,
            delay=args.delay,
            sample_period=args.sample_period,
            filter_tau=args.filter_tau,
            drop_prob=args.drop_prob,
            packet_period=args.packet_period,
            umax=args.umax,
            q_std=args.noise_q,
            p_std=args.noise_p,
            dt_max=args.dt,
        )
        q, p, u = fixed.run(q0, p0)
        qf = q[-1]
        what = f"{(args.num_saves - 1) * fixed.stride} RK4 steps of {fixed.dt:.3g} h"
    qe = qf - (net.reference(T)[0] + net.formation)
    print(f"peer mesh {args.mesh}: {what}, max |q err| {np.abs(qe).max():.3g} km, {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
