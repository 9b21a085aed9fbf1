"""Construction-time checks of matrices (plain NumPy, clear messages)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def concrete(x):
    """``np.asarray(x)`` or None when ``x`` is a tracer (checks are skipped under jit)."""
    try:
        return np.asarray(x, dtype=float)
    except Exception:  # jax.errors.TracerArrayConversionError and friends
        return None


def matrix_stack(x, name: str, n: int | None = None, num_agents: int | None = None):
    """Check ``x`` is (n, n) or (N, n, n); return the NumPy value (or None if traced)."""
    shape = tuple(np.shape(x))
    ok = (len(shape) == 2 and shape[0] == shape[1]) or (len(shape) == 3 and shape[1] == shape[2])
    if not ok:
        raise ValueError(f"`{name}` must have shape (n, n) or (N, n, n), got {shape}")
    if n is not None and shape[-1] != n:
        raise ValueError(f"`{name}` must be {n} x {n}, got shape {shape}")
    if len(shape) == 3 and num_agents is not None and shape[0] != num_agents:
        raise ValueError(f"`{name}` per-agent stack must have {num_agents} entries, got {shape[0]}")
    val = concrete(x)
    if val is not None and not np.all(np.isfinite(val)):
        raise ValueError(f"`{name}` must be finite, got {val.tolist()}")
    return val


def _scale(a):
    return 1.0 + float(np.abs(a).max()) if a.size else 1.0


def symmetric(a, name: str, tol: float = 1e-9):
    asym = np.abs(a - np.swapaxes(a, -1, -2)).max()
    if asym > tol * _scale(a):
        raise ValueError(f"`{name}` must be symmetric, got asymmetry {asym:.3g} in {a.tolist()}")


def positive_definite(a, name: str, semi: bool = False):
    """Symmetric and eigenvalues > 0 (>= -tol with ``semi``)."""
    if a is None:
        return
    symmetric(a, name)
    lam = np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2))).min()
    tol = 1e-12 * _scale(a)
    if (semi and lam < -tol) or (not semi and lam <= 0.0):
        what = "positive semi-definite" if semi else "positive definite"
        raise ValueError(f"`{name}` must be {what}, got smallest eigenvalue {lam:.6g}")


def skew(a, name: str, tol: float = 1e-9):
    if a is None:
        return
    err = np.abs(a + np.swapaxes(a, -1, -2)).max()
    if err > tol * _scale(a):
        raise ValueError(f"`{name}` must be skew-symmetric ({name} = -{name}^T), got |{name} + {name}^T| = {err:.3g}")


def validate_fields(obj, spec):
    """Check and convert matrix fields of a module during its ``__post_init__``.

    ``spec`` is a sequence of (field name, kind) with kind one of "pd", "psd",
    "skew"; the first field fixes n.  Each field must be (n, n) or (N, n, n)
    and is replaced by a JAX array.
    """
    n = None
    for name, kind in spec:
        val = matrix_stack(getattr(obj, name), name, n)
        n = int(np.shape(getattr(obj, name))[-1]) if n is None else n
        if kind == "skew":
            skew(val, name)
        else:
            positive_definite(val, name, semi=(kind == "psd"))
        setattr(obj, name, jnp.asarray(getattr(obj, name)))


def device_array(x) -> jax.Array:
    """``x`` (NumPy or nested lists) as a JAX array, by ``jax.device_put``.

    Same value and dtype as ``jnp.asarray(x)``, which in jax 0.10 compiles a one-operation
    program per new shape and dtype for a NumPy input (about 0.01 s each, a tenth of a second
    when a network is built).
    """
    return jax.device_put(np.asarray(x))
