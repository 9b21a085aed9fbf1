"""Runs sized before they start: the memory and the steps of a run, against a limit.

Every command (simulate, Monte Carlo, sweep, tuner) and the Python entry points behind them
estimate what a run will hold in memory (the network, the state and its solver stages, the saved
trajectory, the delay buffers, a batch, the checkpoints of a gradient) and how many steps a
fixed-step run takes, before anything is compiled.  A run that cannot fit in the memory limit
(the memory available now, or ``memory_limit``) or cannot finish in the step budget
(``max_steps``) is refused with one ``ValueError`` line naming the argument that makes it big,
the estimate and the limit.

The estimates are upper bounds of the peak resident memory, calibrated against measured peaks
(``tests/test_budget.py`` checks that they bound and stay within 2x of what a run really
holds); they count float64 numbers.  ``Estimate.chunk_that_fits`` lets a batched run pick the
largest chunk that fits.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

__all__ = [
    "Estimate",
    "available_memory",
    "parse_memory",
    "format_bytes",
    "check",
    "check_steps",
    "memory_limit_of",
    "FIXED_MAX_STEPS",
]

#: Default step budget of a fixed-step run (about half a minute at 64 agents on this kind of CPU,
#: twenty minutes at N = 16384); ``max_steps`` raises it.
FIXED_MAX_STEPS = 1_000_000

#: Bytes per agent of the network and its graph while they are built (measured peak: 470-600 B at
#: N = 2^18..2^20), rounded up.
NETWORK_BYTES_PER_AGENT = 1024

#: State copies a solver step holds at once (the state, its stages, the error estimate and the
#: interpolation coefficients of Tsit5; RK4's stages and accumulators), rounded up.
STATE_COPIES = 24

#: (T, N, n) arrays of a saved trajectory alive at the peak of a run that saves q, p and u: the
#: scan's outputs and their concatenation, q_ref and p_ref, and the errors of c_N (one fewer
#: without u).  Measured 8.5 and 7.2 at 128x128 with 1001 saves.
SAVED_ARRAYS = 9

#: The compiler and the runtime of a compiled run (measured 150-320 MiB beyond the arrays).
RUNTIME_BYTES = 320 * 2**20

_UNITS = {"": 2**30, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def available_memory() -> int:
    """Bytes this process can still take: ``MemAvailable`` of /proc/meminfo, lowered to what a
    cgroup (container) limit leaves; ``os.sysconf`` where /proc is not there."""
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 2**62
    for limit_file, used_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            with open(limit_file) as fh:
                text = fh.read().strip()
            if text == "max":
                continue
            with open(used_file) as fh:
                used = int(fh.read().strip())
            avail = min(avail, max(int(text) - used, 0))
        except (OSError, ValueError):
            continue
    return int(avail)


def parse_memory(value, name: str = "memory_limit") -> int:
    """Bytes from ``8`` (GiB), ``"8GiB"``, ``"500MB"``, ``"2.5g"`` (binary units: k, M, G, T)."""
    if isinstance(value, bool):
        raise ValueError(f"`{name}` must be a size like 8 (GiB), '8GiB' or '500MiB', got {value!r}")
    if isinstance(value, (int, float)):
        number, unit = float(value), ""
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kKmMgGtT]?)(?:i?[bB])?\s*", str(value))
        if m is None:
            raise ValueError(f"`{name}` must be a size like 8 (GiB), '8GiB' or '500MiB', got {value!r}")
        number, unit = float(m.group(1)), m.group(2).lower()
        if unit == "" and re.search(r"[bB]\s*$", str(value)):
            unit = "b"
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"`{name}` must be a positive size, got {value!r}")
    return int(number * _UNITS[unit])


def format_bytes(b: float) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if b >= size:
            return f"{b / size:.4g} {unit}"
    return f"{int(b)} B"


@dataclasses.dataclass
class Estimate:
    """What a run holds, part by part, and its steps.

    ``parts`` maps a part ("saves", "network", ...) to ``(bytes, argument)``: the argument that
    makes that part big, named in a refusal.  ``steps`` is the fixed-step count (None for an
    adaptive run, bounded by its own ``max_steps``), ``steps_arg`` the argument that sets it.
    ``per_sample`` marks the parts that grow with a batch's chunk.
    """

    parts: dict = dataclasses.field(default_factory=lambda: {"runtime": (RUNTIME_BYTES, None)})
    steps: int | None = None
    steps_arg: str = "`dt`"
    per_sample: tuple = ()

    @property
    def total(self) -> int:
        return int(sum(b for b, _ in self.parts.values()))

    def add(self, part: str, nbytes: float, argument: str):
        old = self.parts.get(part, (0, argument))[0]
        self.parts[part] = (int(old + nbytes), argument)
        return self

    def batched(self, count: int, argument: str, *, network: bool = True) -> "Estimate":
        """This estimate of one sample for ``count`` of them: each part but the network and the
        runtime becomes "batch <part>", ``count`` times over, named by ``argument`` and marked
        ``per_sample``; the network is kept once (or dropped, ``network=False``)."""
        est = Estimate(steps=self.steps, steps_arg=self.steps_arg)
        for part, (b, arg) in self.parts.items():
            if part == "network":
                if network:
                    est.add(part, b, arg)
            elif part != "runtime":
                est.add("batch " + part, count * b, argument)
        est.per_sample = tuple(k for k in est.parts if k.startswith("batch "))
        return est

    def describe(self) -> str:
        big = sorted(self.parts.items(), key=lambda kv: -kv[1][0])
        return ", ".join(f"{k} {format_bytes(b)}" for k, (b, _) in big if b > 0)

    def culprit(self, limit: int) -> str:
        """The argument to name: the network's own (``net``: the mesh) when its parts alone do not
        fit, else the argument of the largest part."""
        own = sum(b for b, arg in self.parts.values() if arg == "`net`")
        if own > limit:
            return "`net`"
        named = {k: v for k, v in self.parts.items() if v[1] is not None}
        return max(named.items(), key=lambda kv: kv[1][0])[1][1]

    def chunk_that_fits(self, batch: int, limit: int) -> int:
        """The largest chunk of a batch of ``batch`` samples (the ``per_sample`` parts are given
        for one sample) whose total stays under ``limit``; 0 when not even one sample fits."""
        fixed = sum(b for k, (b, _) in self.parts.items() if k not in self.per_sample)
        each = sum(b for k, (b, _) in self.parts.items() if k in self.per_sample)
        if each <= 0:
            return batch
        return int(max(0, min(batch, (limit - fixed) // each)))


def check_steps(est: Estimate, max_steps: int | None = None):
    """Refuse a fixed-step run of more than ``max_steps`` steps (default `FIXED_MAX_STEPS`)."""
    if est.steps is None:
        return
    budget = FIXED_MAX_STEPS if max_steps is None else int(max_steps)
    if est.steps > budget:
        raise ValueError(
            f"{est.steps_arg}: this fixed-step run takes {est.steps:.3g} steps, more than the step "
            f"budget of {budget:.3g}; change {est.steps_arg}, or raise `max_steps` to run it anyway"
        )


def memory_limit_of(memory_limit=None) -> tuple[int, str]:
    """``(bytes, where)``: the limit (GiB or a size; default the memory available now) and how a
    refusal names it."""
    if memory_limit is None:
        return available_memory(), "available"
    return parse_memory(memory_limit), "of `memory_limit`"


def check(est: Estimate, memory_limit=None, max_steps: int | None = None) -> int:
    """Refuse a run that does not fit: one ``ValueError`` naming the argument, the estimate and
    the limit.  ``memory_limit`` (GiB, or a size for `parse_memory`; default: the memory
    available now); ``max_steps`` (default `FIXED_MAX_STEPS`) bounds ``est.steps``.  Returns the
    limit in bytes."""
    check_steps(est, max_steps)
    limit, where = memory_limit_of(memory_limit)
    if est.total > limit:
        arg = est.culprit(limit)
        raise ValueError(
            f"{arg}: the run needs about {format_bytes(est.total)} ({est.describe()}), more than "
            f"the {format_bytes(limit)} {where}; make {arg} smaller"
            + (", or set `memory_limit` if more memory can be used" if memory_limit is None else "")
        )
    return limit
