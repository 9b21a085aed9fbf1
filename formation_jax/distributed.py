"""Several processes, one run: JAX's multi-controller runtime for the command-line tools.

A study that outgrows one machine runs the same command once per process (one per host, or one
per GPU), every process with the same arguments.  After `initialize` (JAX's
``jax.distributed.initialize``) ``jax.devices()`` lists the devices of every process, the batch
axis of a Monte Carlo study or a tuning batch is split over all of them, and the results are
gathered back on every process (``jax.experimental.multihost_utils``).  Process 0 writes the
outputs; the others write nothing.

How a run is started:

* explicitly, with ``--coordinator HOST:PORT --num-processes N --process-id K`` on every process
  (process 0 serves the coordinator on PORT of HOST);
* by a cluster launcher, with none of these flags: under ``srun`` (SLURM) or ``mpirun`` (Open MPI)
  with more than one task, and wherever ``JAX_COORDINATOR_ADDRESS`` is set, JAX's own cluster
  detection fills them in.  A plain single run, outside such a launcher, starts no runtime and is
  unchanged.

Failures end every process, never hang it: a process that cannot reach the coordinator (or a
coordinator whose peers never arrive) stops after ``--distributed-timeout`` seconds with one line
on stderr and exit status 1; when a process dies during the run, the others stop the same way at
their next collective, or once it has not answered for ``--distributed-timeout`` seconds.  Since
only process 0 writes, and it writes each file under a temporary name before renaming it, no output
is left looking complete.
"""

from __future__ import annotations

import argparse
import atexit
import os
import sys
import threading

__all__ = [
    "add_args",
    "initialize",
    "initialize_from_args",
    "is_active",
    "is_main",
    "process_index",
    "global_array",
    "gather",
    "abort",
    "guard",
    "exit",
]

#: Default seconds a process waits for the others (and the coordinator) before it gives up.
DEFAULT_TIMEOUT = 120.0

_active = False
_index = 0
_stopping = threading.Event()  # set when this process ends: the heartbeat stops before the runtime does


def add_args(ap: argparse.ArgumentParser):
    """The flags of a run over several processes (none of them: a single process, or a cluster launcher)."""
    g = ap.add_argument_group("several processes or hosts (JAX's distributed runtime; default: one process)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="address of process 0's coordinator")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the run")
    g.add_argument("--process-id", type=int, default=None, metavar="K", help="this process, 0 .. N-1")
    g.add_argument(
        "--distributed-timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        metavar="SECONDS",
        help=f"give up when the processes have not all connected after this long ({DEFAULT_TIMEOUT:g})",
    )


def _check(coordinator, num_processes, process_id, timeout):
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    missing = [k for k, v in given.items() if v is None]
    if missing and len(missing) < 3:
        have = ", ".join(k for k, v in given.items() if v is not None)
        raise ValueError(f"{', '.join(missing)} must be given with {have} (all three, or none)")
    if not (isinstance(timeout, (int, float)) and timeout > 0 and timeout < float("inf")):
        raise ValueError(f"--distributed-timeout must be a positive number of seconds, got {timeout!r}")
    if missing:
        return
    host, sep, port = str(coordinator).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator must be HOST:PORT with a port in 1..65535, got {coordinator!r}")
    if num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        last = num_processes - 1
        raise ValueError(f"--process-id must be in 0..{last} (--num-processes {num_processes}), got {process_id}")


def _launched_by_cluster() -> bool:
    """True under a multi-task SLURM step or Open MPI job, or with JAX_COORDINATOR_ADDRESS set:
    the environments whose variables JAX's ``initialize()`` reads by itself (cloud TPU and
    Kubernetes detection, which probe the network, are left to an explicit call)."""
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return True

    def count(name):
        try:
            return int(env.get(name, "1"))
        except ValueError:
            return 1

    slurm = all(k in env for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID"))
    if slurm and count("SLURM_NTASKS") > 1:
        return True
    return "OMPI_MCA_orte_hnp_uri" in env and count("OMPI_COMM_WORLD_SIZE") > 1


def initialize(coordinator=None, num_processes=None, process_id=None, timeout: float = DEFAULT_TIMEOUT) -> bool:
    """Start JAX's distributed runtime for this process, when the run has several; returns whether it did.

    With ``coordinator`` (``"HOST:PORT"``), ``num_processes`` and ``process_id`` all given, the
    runtime starts with them (a run of one process included).  With none, it starts only under a
    cluster launcher (see the module doc), with JAX's own detection; otherwise nothing happens.
    CPU collectives (gloo) are switched on, so CPU-only hosts can run the collectives of a sharded
    batch.  If the processes have not all connected after ``timeout`` seconds, the process
    prints one line and exits with status 1.  Call it before any JAX computation.
    """
    global _active
    _check(coordinator, num_processes, process_id, timeout)
    explicit = coordinator is not None
    if not explicit and not _launched_by_cluster():
        return False
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    where = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or "the cluster's coordinator"
    done = threading.Event()

    expected = f"all {num_processes} processes" if num_processes else "all the processes"

    def expire():
        if not done.is_set():
            abort(
                f"the distributed runtime did not start within {timeout:g} s: could not reach {where}, or not "
                f"{expected} connected (--distributed-timeout)"
            )

    timer = threading.Timer(timeout, expire)
    timer.daemon = True
    timer.start()
    try:
        # JAX's own timeouts (which abort the process with a stack dump) are set past ours.
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=int(timeout) + 60,
            heartbeat_timeout_seconds=int(timeout) + 60,
        )
        global _index
        _index = jax.process_index()  # brings the backend up (the processes exchange their devices)
    except Exception as exc:  # e.g. the coordinator's port is taken
        done.set()
        abort(f"the distributed runtime did not start: {_one_line(exc)}")
    done.set()
    timer.cancel()
    _active = True
    _watch(timeout)
    return True


_HEARTBEAT = "formation_jax/alive/"
_DONE = "formation_jax/done/"


def _watch(timeout: float):
    """Watch the other processes: each process bumps a counter in the coordinator's key-value
    store every second, and stops with one line (`abort`) when another process's counter has not
    moved for ``timeout`` seconds (it died or hangs) or the coordinator is gone.  A process that
    finished marks itself done first (`exit`), so the others do not wait for it.

    A collective notices a peer that died while it waits (gloo's connection closes), but a peer
    that hangs, or dies while the others compute without collectives, is noticed only here.
    JAX's own heartbeat, which would end the processes with a stack dump, is set past this one
    (`initialize`)."""
    import time

    import jax

    try:
        from jax._src.distributed import global_state

        client = global_state.client
    except (ImportError, AttributeError):  # a JAX without this client: JAX's own heartbeat only
        return
    me, count = _index, jax.process_count()
    if client is None or count < 2:
        return

    def loop():
        beat = 0
        seen = {p: (None, time.monotonic()) for p in range(count) if p != me}
        while not _stopping.is_set():
            beat += 1
            try:
                client.key_value_set(f"{_HEARTBEAT}{me}", str(beat), allow_overwrite=True)
                for p in list(seen):
                    if _try_get(client, f"{_DONE}{p}") is not None:
                        del seen[p]
                        continue
                    value = _try_get(client, f"{_HEARTBEAT}{p}")
                    now = time.monotonic()
                    if value != seen[p][0]:
                        seen[p] = (value, now)
                    elif now - seen[p][1] > timeout:
                        abort(f"process {p} stopped answering for {timeout:g} s (--distributed-timeout); stopping")
            except Exception as exc:
                if _stopping.is_set():  # this process is ending and JAX is shutting its client down
                    return
                abort(f"lost the coordinator of the distributed run: {_one_line(exc)}")
            _stopping.wait(1.0)

    # JAX shuts the runtime down at exit (an atexit hook registered by `initialize`); this hook,
    # registered later, runs before it.  Without it the heartbeat could call the client while it is
    # being shut down and end a process that had finished with "lost the coordinator".
    atexit.register(_stopping.set)
    threading.Thread(target=loop, name="formation_jax-heartbeat", daemon=True).start()


def _try_get(client, key):
    try:
        return client.key_value_try_get(key)
    except Exception as exc:  # NOT_FOUND until the key is first written
        if "NOT_FOUND" in str(exc) or "not found" in str(exc).lower():
            return None
        raise


def _mark_done():
    _stopping.set()  # no heartbeat after this: the others stop waiting for this process
    try:
        from jax._src.distributed import global_state

        global_state.client.key_value_set(f"{_DONE}{_index}", "1", allow_overwrite=True)
    except Exception:
        pass


def initialize_from_args(args) -> bool:
    """`initialize` from the flags of `add_args`."""
    return initialize(args.coordinator, args.num_processes, args.process_id, args.distributed_timeout)


def is_active() -> bool:
    """True after `initialize` started the runtime in this process."""
    return _active


def process_index() -> int:
    import jax

    return jax.process_index()


def is_main() -> bool:
    """True on the process that writes the outputs (process 0; the only one in a plain run)."""
    return process_index() == 0


def global_array(x, sharding):
    """The host array ``x``, the same on every process, as one ``jax.Array`` laid out by ``sharding``
    (which may span the devices of every process): each process places only its own shards."""
    import jax
    import numpy as np

    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def gather(tree):
    """Every leaf of ``tree`` as a NumPy array of its global value, on every process (a collective
    when a leaf spans devices of other processes: every process must call it)."""
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_leaves(tree)
    if all(getattr(x, "is_fully_addressable", True) or getattr(x, "is_fully_replicated", False) for x in leaves):
        return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))
    from jax.experimental import multihost_utils

    return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return (text[:300] + " ...") if len(text) > 300 else text


def abort(message: str, status: int = 1):
    """Print ``error: [process K: ]message`` on a line of its own and end the process at once.

    ``os._exit`` skips JAX's shutdown barrier, which would otherwise wait for the processes that
    are gone and then abort with a stack dump."""
    who = f"process {_index}: " if _active else ""  # no JAX call: the runtime may be failing
    sys.stdout.flush()
    sys.stderr.write(f"\nerror: {who}{message}\n")  # on a line of its own, after a progress bar
    sys.stderr.flush()
    os._exit(status)


def guard(run, *args, **kwargs) -> int:
    """Call ``run(*args, **kwargs)``; in a run of several processes, any exception (a collective
    that failed because another process died, or a bug) ends this process through `abort`
    instead of waiting for the others."""
    try:
        return run(*args, **kwargs)  # `run` itself starts the runtime (it parses the flags)
    except BaseException as exc:
        if not _active:
            raise
        if isinstance(exc, KeyboardInterrupt):
            abort("interrupted", 130)
        if isinstance(exc, SystemExit):
            if exc.code in (None, 0):
                raise
            abort(f"stopped with status {exc.code}", int(exc.code) if isinstance(exc.code, int) else 1)
        abort(f"the run failed (another process may have died): {type(exc).__name__}: {_one_line(exc)}")


def exit(status: int):
    """End a command with ``status``.  A failed process of a run of several ends at once (its error
    line is printed already): JAX's shutdown barrier would wait for the others and then abort."""
    if _active and status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(int(status))
    if _active:
        _mark_done()
    sys.exit(status)
