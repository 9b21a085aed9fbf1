"""Command-line options shared by the simulators, the sweep and the tuner.

``add_setting_args`` adds the communication / actuator / sensor options,
``setting_from_args`` turns them into ``(comm, saturation, noise)`` with
errors that name the flag; ``add_plant_args`` / ``plant_kwargs`` do the same
for model mismatch and heterogeneity (``paper_sff`` keywords).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from .comm import MODES, Comm, Noise, Saturation

#: Environment variable naming the compilation cache of the command-line tools ("off" disables it).
CACHE_ENV = "FORMATION_JAX_CACHE_DIR"

__all__ = [
    "add_setting_args",
    "setting_from_args",
    "actuator_sensor_from_args",
    "add_plant_args",
    "plant_kwargs",
    "setting_to_json",
    "enable_compilation_cache",
    "use_elemental_codegen",
    "atomic_write",
    "add_resource_args",
    "check_fits",
    "progress_bar",
]


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "formation_jax", "xla")


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for a command-line run; returns its directory.

    A command's compiled programs are then read from disk on the next run with the same shapes
    and options instead of being compiled again (the compile of a 128x128 simulation is 1.5-2 s
    of its 5 s).  The cache key is XLA's own (the program, the compile options, the jax/jaxlib
    version and the devices), so a changed program or setting compiles afresh.  Only the
    command-line entry points call this; library users opt in with JAX's own
    ``JAX_COMPILATION_CACHE_DIR``.

    The directory is ``$FORMATION_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/formation_jax/xla``
    (``~/.cache/formation_jax/xla``).  ``FORMATION_JAX_CACHE_DIR=off`` turns it off, and a
    directory already set through JAX (``JAX_COMPILATION_CACHE_DIR``) is left as it is.  Must
    run before the first compilation.
    """
    import jax

    if jax.config.values.get("jax_compilation_cache_dir"):
        return jax.config.values["jax_compilation_cache_dir"]
    path = os.environ.get(CACHE_ENV)
    if path is not None and path.strip().lower() in ("", "off", "0", "none"):
        return None
    path = os.path.abspath(os.path.expanduser(path)) if path else default_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:  # a cache only saves time: run without it, and say so
        print(f"note: compilation cache off ({CACHE_ENV}={path!r} cannot be created: {exc})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    # Every program, however quick to compile: the small ones (reference, initial state) add up
    # to 0.3-0.5 s per run, and each entry is a few kB.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


#: The XLA CPU flag `use_elemental_codegen` sets (its older elemental code generator).
ELEMENTAL_FLAG = "--xla_cpu_use_fusion_emitters=false"
#: ... and the one that keeps dots in XLA's own code instead of YNNPACK's fusions.
NO_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
CODEGEN_FLAGS = (ELEMENTAL_FLAG, NO_YNN_FLAG)


def use_elemental_codegen() -> bool:
    """Have XLA's CPU backend generate code its own way for the commands that run only programs
    other than the closed form of the paper's setting (the SAS sweep; simulate, tuning and Monte
    Carlo in a non-ideal setting, the fixed-step simulator's programs; simulate with per-agent
    gains or masses or a plant that is not the model, the explicit loop's); returns whether a flag
    was set.

    Two XLA flags (`CODEGEN_FLAGS`), measured on 2 cores (benchmarks/RESULTS.md):

    - its elemental emitters instead of its fusion emitters (``--xla_cpu_use_fusion_emitters=false``):
      the default SAS sweep 121.1 -> 96.9 s whole process with every c_N equal to round-off
      (within 2.7e-16), its programs compiling about a third faster and running as fast or faster;
    - dots in XLA's own code instead of YNNPACK's fusions (``--xla_cpu_experimental_ynn_fusion_type=``):
      the thin dots these programs are full of (a (16384, 3) by (3, 3) product, the identity dot
      of `formation_jax._rows.materialized`) took 365 against 109 us; estimated links 1.36-1.41 ->
      1.06-1.12 ms per step at 128x128, saturation 2.68-2.71 -> 2.13-2.46 ms, the delayed tuning
      run 52-67 -> 45-60 s.

    With both, simulate's explicit runs at 128x128 also compile and run faster: the whole process
    with per-agent masses 7.5-9.2 -> 6.9-7.2 s, with the CW model on the nonlinear truth
    8.4-11.0 -> 7.1-8.2 s.

    The code generators compile the same program and round differently only in the last bit.  Not
    for the adaptive solve of the paper's setting, which they make about 20 % slower.

    They are XLA flags, read when JAX creates its CPU backend: this adds them to ``XLA_FLAGS``
    before that, and does nothing if the backend already exists; a flag ``XLA_FLAGS`` already
    gives a value (``--xla_cpu_use_fusion_emitters=true`` keeps XLA's default emitters) is kept.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    new = [f for f in CODEGEN_FLAGS if f.split("=")[0] not in flags]
    if not new:
        return False
    os.environ["XLA_FLAGS"] = " ".join([flags, *new]).strip()
    return True


def add_setting_args(ap: argparse.ArgumentParser, comm_default: str = "ideal"):
    g = ap.add_argument_group("communication, actuators and sensors (default: the paper's ideal network)")
    g.add_argument("--comm", default=comm_default, choices=MODES, help=f"communication mode (default {comm_default})")
    g.add_argument("--delay", type=float, default=None, help="hours, with --comm delayed")
    g.add_argument("--sample-period", type=float, default=None, help="hours, with --comm sampled")
    g.add_argument("--filter-tau", type=float, default=None, help="hours, with --comm estimated")
    g.add_argument("--drop-prob", type=float, default=0.0, help="probability that a packet on an edge is lost")
    g.add_argument("--packet-period", type=float, default=0.01, help="hours between packets (drops, noise)")
    g.add_argument("--comm-seed", type=int, default=0, help="seed of the packet losses")
    g.add_argument("--umax", type=float, default=None, help="actuator limit, km/h^2")
    g.add_argument("--saturation", default="axis", choices=("axis", "norm"), help="per axis or in norm")
    g.add_argument("--noise-q", type=float, default=0.0, help="position measurement noise std, km")
    g.add_argument("--noise-p", type=float, default=0.0, help="momentum measurement noise std, km/h")
    g.add_argument("--noise-seed", type=int, default=0)
    g.add_argument("--dt", type=float, default=None, help="largest fixed step of the non-ideal simulator, h")


def _flag(msg: str) -> str:
    """Name the CLI flag instead of the Python argument in a settings error."""
    for py, cli in (
        ("`delay`", "--delay"),
        ("`sample_period`", "--sample-period"),
        ("`filter_tau`", "--filter-tau"),
        ("`drop_prob`", "--drop-prob"),
        ("`packet_period`", "--packet-period"),
        ("`seed`", "--comm-seed/--noise-seed"),
        ("`umax`", "--umax"),
        ("`q_std`", "--noise-q"),
        ("`p_std`", "--noise-p"),
        ("mode=", "--comm "),
        ("`num_saves`", "--num-saves"),
        ("`net`", "--mesh"),
        ("`dt`", "--dt"),
        ("`max_steps`", "--max-steps"),
        ("`memory_limit`", "--memory-limit"),
    ):
        msg = msg.replace(py, cli)
    return msg


def add_resource_args(ap: argparse.ArgumentParser):
    """``--memory-limit`` and ``--progress/--no-progress`` (every long-running command)."""
    g = ap.add_argument_group("resources")
    g.add_argument(
        "--memory-limit",
        default=None,
        help="memory the run may take: 8 (GiB), 8GiB, 500MiB (default: the memory available now)",
    )
    g.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show progress with the time left on stderr (default: when stderr is a terminal)",
    )


def progress_bar(args, total, what=""):
    """The `formation_jax.resources.Progress` a command shows: with ``--progress`` from the start,
    by default (stderr a terminal) once the run has taken two seconds; None with ``--no-progress``
    or when stderr is not a terminal."""
    from ._progress import Progress

    if args.progress is False or (args.progress is None and not sys.stderr.isatty()):
        return None
    return Progress(total, what, after=0.0 if args.progress else 2.0)


def check_fits(est, args, max_steps=None):
    """`formation_jax.resources.check` of a command's estimate, the error naming the flags; returns
    the memory limit in bytes."""
    from ._budget import check

    try:
        return check(est, args.memory_limit, max_steps)
    except ValueError as exc:
        raise ValueError(_flag(str(exc))) from None


def setting_from_args(args):
    """``(comm, saturation, noise)`` from parsed options (ValueError naming the flag)."""
    try:
        comm = Comm(
            mode=args.comm,
            delay=args.delay,
            sample_period=args.sample_period,
            filter_tau=args.filter_tau,
            drop_prob=args.drop_prob,
            packet_period=args.packet_period,
            seed=args.comm_seed,
        )
    except ValueError as exc:
        raise ValueError(_flag(str(exc))) from None
    return (comm, *actuator_sensor_from_args(args))


def actuator_sensor_from_args(args):
    """``(saturation, noise)`` from ``--umax/--saturation`` and ``--noise-*`` (and check ``--dt``)."""
    try:
        saturation = None if args.umax is None else Saturation(args.umax, args.saturation)
        noise = Noise(args.noise_q, args.noise_p, args.noise_seed)
    except ValueError as exc:
        raise ValueError(_flag(str(exc))) from None
    if args.dt is not None and not args.dt > 0:
        raise ValueError(f"--dt must be a positive number of hours, got {args.dt}")
    return saturation, (noise if noise.active else None)


def setting_to_json(comm, saturation, noise) -> dict:
    return {
        "comm": comm.mode,
        "delay": comm.delay,
        "sample_period": comm.sample_period,
        "filter_tau": comm.filter_tau,
        "drop_prob": comm.drop_prob,
        "packet_period": comm.packet_period,
        "comm_seed": comm.seed,
        "umax": None if saturation is None else saturation.umax,
        "saturation": "axis" if saturation is None else saturation.kind,
        "noise_q": 0.0 if noise is None else noise.q_std,
        "noise_p": 0.0 if noise is None else noise.p_std,
        "noise_seed": 0 if noise is None else noise.seed,
    }


def add_plant_args(ap: argparse.ArgumentParser):
    g = ap.add_argument_group("plant realism")
    g.add_argument(
        "--model", default="nonlinear", choices=("nonlinear", "cw", "j2"), help="the controller's model of the agents"
    )
    g.add_argument("--truth", default=None, choices=("nonlinear", "cw", "j2"), help="the plant, if not --model")
    g.add_argument("--inclination", type=float, default=55.0, help="degrees, for the j2 model")
    g.add_argument("--mass-spread", type=float, default=0.0, help="per-agent masses U[1-s, 1+s]")
    g.add_argument("--gain-spread", type=float, default=0.0, help="per-agent K, Rbar scaled by U[1-s, 1+s]")
    g.add_argument("--hetero-seed", type=int, default=0, help="seed of the mass and gain spreads")


def plant_kwargs(args) -> dict:
    for name in ("mass_spread", "gain_spread"):
        v = getattr(args, name)
        if not 0.0 <= v < 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1), got {v}")
    return {
        "model": args.model,
        "truth": args.truth,
        "inclination": args.inclination,
        "mass_spread": args.mass_spread,
        "gain_spread": args.gain_spread,
        "hetero_seed": args.hetero_seed,
    }


def atomic_write(path: str, writer):
    """Write a file under a temporary name in its directory, then rename it to ``path``: a file
    that is there is complete.  ``writer(tmp_path)`` writes it; the temporary file is removed on
    any error."""
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise ValueError(f"output directory {d!r} does not exist")
    from ._progress import writing, wrote

    with writing():  # Ctrl-C waits for the file to be complete (formation_jax._progress)
        fd, tmp = tempfile.mkstemp(dir=d, suffix=os.path.splitext(path)[1])
        os.close(fd)
        try:
            writer(tmp)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files
            os.replace(tmp, path)
            wrote(path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
