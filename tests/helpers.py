"""Shared, cached objects so the suite compiles few shapes."""

import functools

import numpy as np
import scipy.linalg

import formation_jax as fj


@functools.lru_cache(maxsize=None)
def scenario(shape, model):
    return fj.paper_sff(shape, model=model)


def error_oracle(gains, t, x0_err, M=None):
    """expm(A t) x0 for every time and agent: (T, N, 2n) from (N, 2n)."""
    A = fj.closed_loop_matrix(gains, M)
    return np.stack([x0_err @ scipy.linalg.expm(A * tk).T for tk in np.asarray(t)])


def rebuild_from_local_errors(graph, gains, t, qe0, pe0):
    """Closed form via the local errors e_i = x_i - mean_j x_j (MODEL.md oracle).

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
