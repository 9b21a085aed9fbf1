"""Gains and the timed IDA-PBC law ([closed-loop-2], [Hd-2], [Lgain-2], [controller-2]).

Design matrices per agent: K (positive definite), Jbar (skew), Rbar (positive
definite), shared (n, n) or per agent (N, n, n).  With

    L_i = q*_i - K^-1 ((Jb - Rb) M0^-1 p*_i - pdot*_i)

the control law is

    u_i = grad U_i(q_i) + (G_i + R_i) M0^-1 p_i - K (q_i - L_i) + (Jb - Rb) M0^-1 p_i
        = grad U_i(q_i) + (G_i + R_i) M0^-1 p_i
          - K (q_i - q*_i) + (Jb - Rb) M0^-1 (p_i - p*_i) + pdot*_i,

the second form being the first with L_i substituted (no K^-1 needed).  The
part that does not depend on pdot* is `feedback`; the network adds the
reference acceleration pdot* after solving the acceleration loop.
"""

from __future__ import annotations

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .agents import Agents, _matvec

__all__ = ["Gains", "paper_gains", "feedback", "load_gains", "save_gains", "gains_from_dict"]


class Gains(eqx.Module):
    """tIDA-PBC design matrices: K > 0, Jbar = -Jbar^T, Rbar > 0.

    Each is (n, n) (shared by every agent) or (N, n, n) (per agent).  Values
    are checked when concrete; under ``jit`` (traced) they are taken as given.
    """

    K: jax.Array
    Jbar: jax.Array
    Rbar: jax.Array

    def __post_init__(self):
        _checks.validate_fields(self, (("K", "pd"), ("Jbar", "skew"), ("Rbar", "pd")))

    @property
    def n(self) -> int:
        return int(self.K.shape[-1])

    @property
    def per_agent(self) -> bool:
        return self.K.ndim == 3 or self.Jbar.ndim == 3 or self.Rbar.ndim == 3

    @property
    def F(self) -> jax.Array:
        """F = Jbar - Rbar, (n, n), or (N, n, n) when either is per agent (the other broadcast)."""
        J, R = jnp.asarray(self.Jbar), jnp.asarray(self.Rbar)
        if J.ndim != R.ndim:
            J, R = jnp.broadcast_arrays(J, R)
        return J - R

    def to_dict(self) -> dict:
        if self.per_agent:
            raise ValueError("`to_dict` writes the shared (n x n) gains of gains.json; these are per agent")
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("K", "Jbar", "Rbar")}


def paper_gains() -> Gains:
    """The paper's gains (docs/model.md): K0 = diag(30, 30, 20), Rb0 = diag(34.4, 42.3, 10.59),
    Jb0 = [[0, 1.0615, 0], [-1.0615, 0, 0], [0, 0, 0]] (1.0615 ~ 2 n0, as printed).
    """
    j = 1.0615
    return Gains(
        K=np.diag([30.0, 30.0, 20.0]),
        Jbar=np.array([[0.0, j, 0.0], [-j, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        Rbar=np.diag([34.4, 42.3, 10.59]),
    )


def feedback(model: Agents, gains: Gains, q, p, q_star, p_star):
    """u_i - pdot*_i: the tIDA-PBC control without the reference acceleration, (N, n).

    ``model`` is the controller's model of the agents (the plant by default).
    """
    F = gains.F
    v = model.velocity(p)
    return (
        model.grad_potential(q)
        + model.gyro_damping(v)
        - _matvec(gains.K, q - q_star)
        + _matvec(F, v - model.velocity(p_star))
    )


def _matrices(data: dict, source: str, ndim: int, what: str) -> dict:
    """K, Jbar, Rbar of ``data`` as float arrays of ``ndim`` dimensions whose last two are square."""
    missing = [k for k in ("K", "Jbar", "Rbar") if k not in data]
    if missing:
        raise ValueError(f"{source}: missing key(s) {missing}; expected 'K', 'Jbar', 'Rbar'")
    mats = {}
    for k in ("K", "Jbar", "Rbar"):
        try:
            a = np.asarray(data[k], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: `{k}` must be {what} of numbers") from None
        if a.ndim != ndim or a.shape[-1] != a.shape[-2]:
            raise ValueError(f"{source}: `{k}` must be {what}, got shape {a.shape}")
        mats[k] = a
    shapes = {a.shape for a in mats.values()}
    if len(shapes) != 1:
        raise ValueError(f"{source}: K, Jbar, Rbar must have the same shape, got {sorted(shapes)}")
    return mats


def gains_from_dict(data: dict, source: str = "gains", num_agents: int | None = None) -> Gains:
    """Gains from docs/model.md's JSON layout {"K": [[...]], "Jbar": [[...]], "Rbar": [[...]]}.

    With a ``per_agent`` key (the tuner's per-agent and field gains: {"K": [[[...]]], ...}, each
    (N, n, n); ``K``, ``Jbar``, ``Rbar`` are then their agent mean) the per-agent gains are returned,
    and ``num_agents``, when given, must equal their N.
    """
    mats = _matrices(data, source, 2, "a square n x n matrix")
    per = data.get("per_agent")
    if per is not None:
        where = f"{source}: `per_agent`"
        if not isinstance(per, dict):
            raise ValueError(f"{where} must be an object with 'K', 'Jbar', 'Rbar', got {type(per).__name__}")
        mats = _matrices(per, where, 3, "an (N, n, n) array of per-agent matrices")
        N = mats["K"].shape[0]
        if num_agents is not None and N != int(num_agents):
            raise ValueError(
                f"{source} holds per-agent gains of {N} agents (key `per_agent`); the network has {num_agents}"
            )
    try:
        return Gains(**mats)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_gains(path: str | os.PathLike, num_agents: int | None = None) -> Gains:
    """Read gains.json (docs/model.md format; metadata keys other than ``per_agent`` are ignored).

    A file with ``per_agent`` arrays gives those per-agent gains (`gains_from_dict`); with
    ``num_agents`` given, their number of agents must equal it.
    """
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise ValueError(f"gains file {str(path)!r} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"gains file {str(path)!r} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"gains file {str(path)!r} must hold a JSON object")
    return gains_from_dict(data, f"gains file {str(path)!r}", num_agents)


def save_gains(path: str | os.PathLike, gains: Gains, **metadata):
    """Write gains.json: K, Jbar, Rbar (n x n lists) plus metadata keys.

    Per-agent gains are written whole under ``per_agent`` (each (N, n, n)), with their agent mean as
    K, Jbar, Rbar (and a ``note`` saying so) for readers of shared gains; `load_gains` reads them
    back per agent.
    """
    out = dict(metadata)
    if gains.per_agent:
        names = ("K", "Jbar", "Rbar")
        shape = np.broadcast_shapes(*(np.shape(getattr(gains, k)) for k in names))
        arrays = [np.broadcast_to(np.asarray(getattr(gains, k), dtype=float), shape) for k in names]
        out["per_agent"] = {k: a.tolist() for k, a in zip(names, arrays)}
        out["note"] = "K/Jbar/Rbar: agent mean"
        gains = Gains(*(a.mean(axis=0) for a in arrays))
    out = {**gains.to_dict(), **out}
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)
