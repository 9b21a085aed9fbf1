"""Shared, cached objects so the suite compiles few shapes."""

import contextlib
import functools
import logging

import jax
import numpy as np
import scipy.linalg

import formation_jax as fj


@functools.lru_cache(maxsize=None)
def scenario(shape, model):
    return fj.paper_sff(shape, model=model)


@contextlib.contextmanager
def compilations():
    """Collects the names of the programs JAX compiles inside the block (`jax.log_compiles`)."""
    names = []

    class Catch(logging.Handler):
        def emit(self, record):
            if "Compiling" in record.getMessage():
                names.append(record.getMessage().split(" ")[1])

    handler, log = Catch(logging.WARNING), logging.getLogger("jax")
    log.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        log.removeHandler(handler)


def error_oracle(gains, t, x0_err, M=None):
    """expm(A t) x0 for every time and agent: (T, N, 2n) from (N, 2n)."""
    A = fj.closed_loop_matrix(gains, M)
    return np.stack([x0_err @ scipy.linalg.expm(A * tk).T for tk in np.asarray(t)])


def rebuild_from_local_errors(graph, gains, t, qe0, pe0):
    """Closed form via the local errors e_i = x_i - mean_j x_j (docs/model.md oracle).

    Every e_i obeys the same LTI system; the tracking errors are rebuilt
    along the graph in topological order: x_i = e_i + mean_j x_j.
    """
    x0 = np.concatenate([qe0, pe0], axis=1)
    N = graph.num_agents
    mean0 = np.zeros_like(x0)
    for i in range(N):
        preds = graph.predecessors(i)
        if preds.size:
            mean0[i] = x0[preds].mean(axis=0)
    e = error_oracle(gains, t, x0 - mean0)  # (T, N, 2n)
    x = np.zeros_like(e)
    for i in np.argsort(graph.levels, kind="stable"):
        preds = graph.predecessors(i)
        x[:, i] = e[:, i] + (x[:, preds].mean(axis=1) if preds.size else 0.0)
    n = qe0.shape[1]
    return x[..., :n], x[..., n:]


def numpy_rhs(graph, gains, n0, mu, d=5.0, controller="nonlinear"):
    """An independent NumPy model of the nonlinear Hill network (docs/model.md).

    ``controller="cw"``: the control law uses the Clohessy-Wiltshire model while the
    plant stays nonlinear (model mismatch).

    Returns ``rhs(t, y)`` for solve_ivp (y = [q.ravel(), p.ravel()]); the
    attribute ``rhs.parts(t, y)`` gives (pdot, u, u_ff, q_ref), each (N, 3).
    """
    K, J, R = (np.asarray(getattr(gains, k)) for k in ("K", "Jbar", "Rbar"))
    F = J - R
    r0 = (mu / n0**2) ** (1 / 3)
    G = np.array([[0, -2 * n0, 0], [2 * n0, 0, 0], [0, 0, 0]])
    N = graph.num_agents
    preds = [graph.predecessors(i) for i in range(N)]
    offs = [graph.formation[i] - graph.formation[preds[i]] for i in range(N)]
    off_mean = [o.mean(axis=0) if len(o) else None for o in offs]
    weights = [1.0 / len(j) if len(j) else None for j in preds]

    def grad_u(q):  # rows of q: one agent each
        r = q + np.array([r0, 0, 0])
        return (
            mu * r / np.linalg.norm(r, axis=-1, keepdims=True) ** 3
            - np.array([mu / r0**2, 0, 0])
            - n0**2 * q * np.array([1.0, 1.0, 0.0])
        )

    def grad_u_cw(q):
        return n0**2 * q * np.array([-3.0, 0.0, 1.0])

    grad_model = grad_u if controller == "nonlinear" else grad_u_cw
    qref_offsets = graph.formation

    def parts(t, y):
        q = y[: 3 * N].reshape(N, 3)
        p = y[3 * N :].reshape(N, 3)
        c, s = np.cos(n0 * t), np.sin(n0 * t)
        qr = np.array([d / 2 * c, -d * s, np.sqrt(3) / 2 * d * c])
        vr = n0 * np.array([-d / 2 * s, -d * c, -np.sqrt(3) / 2 * d * s])
        ar = -(n0**2) * qr
        qref = qr[None, :] + qref_offsets
        # The agent-wise terms for all agents at once; the loop over agents keeps the law's own
        # order (a follower uses its predecessors' pdot, so it runs after them).
        Gp = p @ G.T
        own = grad_model(q) + Gp  # u without the coupling
        fall = -grad_u(q) - Gp  # pdot without u
        uff = ar + grad_u(qref) + vr @ G.T
        pdot = np.zeros((N, 3))
        u = np.zeros((N, 3))
        for i in range(N):  # C order is a topological order of the mesh
            if len(preds[i]) == 0:
                qs, ps, pds = qr, vr, ar
            else:
                j, w = preds[i], weights[i]
                qs = w * q[j].sum(axis=0) + off_mean[i]
                ps = w * p[j].sum(axis=0)
                pds = w * pdot[j].sum(axis=0)
            u[i] = own[i] - K @ (q[i] - qs) + F @ (p[i] - ps) + pds
            pdot[i] = fall[i] + u[i]
        return pdot, u, uff, qref

    def rhs(t, y):
        pdot = parts(t, y)[0]
        return np.concatenate([y[3 * N :], pdot.ravel()])

    rhs.parts = parts
    return rhs
