"""Progress with the time left, and Ctrl-C that ends a command at once.

A compiled run cannot be stopped from Python while it runs (the main thread waits inside XLA, and
Python's signal handlers only run between bytecodes), and it says nothing until it returns.  So:

* `Progress` is a one-line bar on stderr (done / total, elapsed, time left), fed between the
  blocks of a run computed in blocks (Monte Carlo chunks, sweep runs, tuner steps) and, inside
  one compiled simulation, by a host callback at about 50 of its save points (`report_at`; each
  callback costs 0.3-0.5 ms: benchmarks/RESULTS.md measures the bar's cost).
* `stop_on_signals` makes SIGINT (Ctrl-C) and SIGTERM end the process within milliseconds, even
  while XLA computes: the signal's byte reaches a watcher thread through
  ``signal.set_wakeup_fd`` (written by CPython's C-level handler, whatever the main thread is
  doing), which prints one line and exits with status 130 (143 for SIGTERM).  Outputs are
  written under a temporary name and renamed (`formation_jax.cli.atomic_write`) inside
  `writing`, which the watcher waits for: a file that is there is complete.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

__all__ = ["Progress", "stop_on_signals", "on_interrupt", "writing", "report", "report_at"]

_writing = threading.RLock()
_active = None  # the Progress fed by `report` (the callback of a compiled run)
_watchers: list = []  # the active stop_on_signals, innermost last
_line_open = [False]  # a bar of another kind (the tuner's) left its line open on stderr
_written: list = []  # the outputs completed by this process (`wrote`), named by an interrupt


def wrote(path: str):
    """Record a completed output file (`formation_jax.cli.atomic_write` calls it)."""
    _written.append(path)


def line_open(flag: bool):
    """Tell the interrupt line that a progress line without its newline is on stderr."""
    _line_open[0] = bool(flag)


@contextlib.contextmanager
def writing():
    """Hold while an output file is written: an interrupt waits until it is complete."""
    with _writing:
        yield


def _fmt_time(s: float) -> str:
    s = int(round(max(s, 0.0)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """A one-line progress bar on stderr (or ``stream``) with the time left, shown once a run has
    taken ``after`` seconds (short runs print nothing).

    ``update(done)`` with ``done`` in [0, total]; the time left is extrapolated from the rate
    since the first update (which comes after compilation)."""

    def __init__(self, total: float, what: str = "", *, stream=None, after: float = 2.0):
        self.total = float(total) if total > 0 else 1.0
        self.what = what
        self.stream = sys.stderr if stream is None else stream
        self.after = after
        self.t0 = time.perf_counter()
        self.first = None  # (time, done) of the first update
        self.done = 0.0
        self.shown = False
        self._last = 0.0

    def update(self, done: float):
        done = min(max(float(done), self.done), self.total)
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, done)
        self.done = done
        if now - self.t0 < self.after or (now - self._last < 0.2 and done < self.total):
            return
        self._last = now
        t1, d1 = self.first
        rate = (done - d1) / (now - t1) if now > t1 and done > d1 else 0.0
        left = (self.total - done) / rate if rate > 0 else float("nan")
        frac = done / self.total
        bar = "#" * int(frac * 20)
        eta = _fmt_time(left) if left == left else "?"
        self.stream.write(
            f"\r{self.what}[{bar:<20}] {100 * frac:5.1f} % {_fmt_time(now - self.t0)} elapsed, {eta} left   "
        )
        self.stream.flush()
        self.shown = True

    def print(self, line: str, file=None):
        """Print a line above the bar (the bar is cleared and drawn again under it)."""
        if self.shown:
            self.stream.write("\r\033[K")
            self.stream.flush()
        print(line, file=file or sys.stdout, flush=True)
        if self.shown:
            self._last = 0.0
            self.update(self.done)

    def close(self):
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()
            self.shown = False

    def __enter__(self):
        global _active
        self._previous, _active = _active, self
        return self

    def __exit__(self, exc_type, *exc):
        global _active
        _active = self._previous
        if exc_type is None and self.shown and self.done < self.total:
            self._last = 0.0
            self.update(self.total)
        self.close()
        return False


def report(fraction):
    """Host callback of a compiled run (``jax.debug.callback(report, fraction)``): feeds the
    active `Progress`, if any."""
    bar = _active
    if bar is not None:
        bar.update(float(fraction) * bar.total)


#: Reports per compiled run: a host callback costs 0.3-0.5 ms (the computation waits for it), so
#: a run with 1001 saves reports at every 20th.
REPORTS = 50


def report_at(index, count: int, fraction):
    """Inside a compiled run: `report` ``fraction`` when save ``index`` of ``count`` is one of
    about `REPORTS` evenly spaced ones (under ``lax.cond``, so the others cost nothing)."""
    import jax

    every = max(1, (int(count) - 1) // REPORTS)
    jax.lax.cond(index % every == 0, lambda f: jax.debug.callback(report, f), lambda f: None, fraction)


def on_interrupt(message: str):
    """Set the line the active `stop_on_signals` prints (e.g. how to resume, once it is known)."""
    if _watchers:
        _watchers[-1].message = message


class stop_on_signals:
    """Context manager of a command's ``run``: SIGINT and SIGTERM print ``message`` (one line;
    by default which complete outputs were written, if any) and end the process at once with
    status 130 (SIGINT) or 143 (SIGTERM), even while a compiled computation runs; a file being
    written (`writing`) is finished first.  Outside the main thread it does nothing."""

    def __init__(self, message: str | None = None):
        self.message = message  # None: say which complete outputs were written, if any
        self._on = False

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._old_fd = signal.set_wakeup_fd(self._w, warn_on_full_buffer=False)
        self._old = {s: signal.signal(s, lambda signum, frame: None) for s in (signal.SIGINT, signal.SIGTERM)}
        self._on = True
        _watchers.append(self)
        threading.Thread(target=self._watch, name="formation_jax-signals", daemon=True).start()
        return self

    def _watch(self):
        while True:
            try:
                data = os.read(self._r, 64)
            except OSError:
                return
            if not data:
                os.close(self._r)
                return
            for b in data:
                if b in (signal.SIGINT, signal.SIGTERM):
                    with _writing:  # an output being written is completed, then renamed
                        bar = _active
                        if (bar is not None and bar.shown) or _line_open[0]:
                            sys.stderr.write("\n")
                        sys.stdout.flush()
                        line = self.message
                        if line is None:
                            done = ", ".join(_written)
                            line = "interrupted: stopped before the end, " + (
                                f"wrote only {done} (complete)" if done else "nothing written"
                            )
                        sys.stderr.write(line + "\n")
                        sys.stderr.flush()
                        os._exit(130 if b == signal.SIGINT else 143)

    def __exit__(self, *exc):
        if self._on:
            signal.set_wakeup_fd(self._old_fd)
            for s, h in self._old.items():
                signal.signal(s, h)
            os.close(self._w)
            self._on = False
            _watchers.remove(self)
        return False
