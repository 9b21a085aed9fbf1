"""Command line: ``python -m formation_jax.simulate``.

Simulates a mesh formation of Hill-frame spacecraft (the paper's example by
default) and writes docs/model.md's ``out.npz`` and the paper's figures.  Bad input
exits non-zero with one line on stderr and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import numpy as np

import formation_jax as fj
from formation_jax import _progress
from formation_jax import cli as _cli


def parse_offsets(text: str, dims: int) -> np.ndarray:
    """``"10,0,0;0,20,0"`` -> (D, 3) array; D must match the mesh."""
    try:
        rows = [[float(v) for v in row.split(",")] for row in text.split(";") if row.strip()]
    except ValueError:
        raise ValueError(f"--offsets must look like '10,0,0;0,20,0' (numbers), got {text!r}") from None
    arr = np.asarray(rows, dtype=float) if rows and len({len(r) for r in rows}) == 1 else None
    if arr is None or arr.ndim != 2:
        raise ValueError(f"--offsets rows must all have the same length, got {text!r}")
    if arr.shape != (dims, 3):
        raise ValueError(f"--offsets must give {dims} vectors of length 3 (one per mesh axis), got shape {arr.shape}")
    return arr


def load_state(path: str, num_agents: int, n: int):
    """Read x0.npz (docs/model.md: q, p each (N, n), absolute values) with checks."""
    if not os.path.exists(path):
        raise ValueError(f"--x0 file {path!r} does not exist")
    try:
        data = np.load(path)
    except Exception as exc:
        raise ValueError(f"--x0 file {path!r} is not a readable .npz: {exc}") from None
    keys = getattr(data, "files", [])
    for k in ("q", "p"):
        if k not in keys:
            raise ValueError(f"--x0 file {path!r} has no array {k!r} (found {sorted(keys)})")
    q, p = np.asarray(data["q"], dtype=float), np.asarray(data["p"], dtype=float)
    for k, a in (("q", q), ("p", p)):
        if a.shape != (num_agents, n):
            raise ValueError(f"--x0 array {k!r} must have shape ({num_agents}, {n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"--x0 array {k!r} has non-finite entries (NaN or inf)")
    return q, p


def add_scenario_args(ap: argparse.ArgumentParser):
    """The scenario flags shared by this command and ``formation_jax.design``: mesh, offsets,
    horizon, gains and the plant (model, truth, spreads)."""
    ap.add_argument("--mesh", default="3x2", help="mesh shape: '16' (chain), '3x2', '4x4x3' (default 3x2)")
    ap.add_argument("--offsets", default=None, help="per-axis offsets 'x,y,z;x,y,z' (default docs/model.md's)")
    ap.add_argument("--t-final", type=float, default=None, help="horizon in hours (default one orbit)")
    ap.add_argument("--gains", default=None, help="gains.json (default: the paper's gains)")
    _cli.add_plant_args(ap)


def scenario_from_args(args):
    """``(scenario, gains)`` from the flags of `add_scenario_args` (ValueError naming the flag)."""
    shape = fj.graphs.parse_mesh(args.mesh)
    offsets = None if args.offsets is None else parse_offsets(args.offsets, len(shape))
    if args.t_final is not None and not (np.isfinite(args.t_final) and args.t_final > 0):
        raise ValueError(f"--t-final must be a positive number of hours, got {args.t_final}")
    if args.gains is not None and args.gain_spread > 0:
        raise ValueError("--gain-spread spreads the paper gains; it cannot be combined with --gains")
    sc = fj.paper_sff(shape, offsets=offsets, **_cli.plant_kwargs(args))
    gains = sc.gains if args.gains is None else fj.load_gains(args.gains, sc.graph.num_agents)
    if gains.n != 3:
        raise ValueError(f"gains must be 3 x 3 for spacecraft, got {gains.n} x {gains.n}")
    return sc, gains


def build_parser():
    ap = argparse.ArgumentParser(
        prog="python -m formation_jax.simulate",
        description="Simulate a tIDA-PBC spacecraft formation on a directed mesh (docs/model.md).",
    )
    add_scenario_args(ap)
    ap.add_argument("--num-saves", type=int, default=1001, help="save points from 0 to t-final inclusive")
    ap.add_argument("--x0", default=None, help="initial state .npz with q, p (N, 3)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the default initial perturbation")
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--atol", type=float, default=1e-8)
    ap.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="step budget: of the adaptive solver (100000), or of a fixed-step run, refused beforehand (1000000)",
    )
    ap.add_argument("--out", default=None, help="write the trajectory (docs/model.md out.npz)")
    ap.add_argument("--plot", default=None, help="write the paper's figures (PNG)")
    ap.add_argument("--animate", default=None, metavar="FILE", help="write an animation (.gif, or .mp4 with ffmpeg)")
    ap.add_argument("--frames", type=int, default=120, help="frames of the --animate animation (120)")
    _cli.add_setting_args(ap)
    _cli.add_resource_args(ap)
    return ap


def _check_animation_path(path: str):
    """--animate must name a .gif or an .mp4 (plotting.animate's check) in an existing directory."""
    from formation_jax.plotting import check_animation_path

    check_animation_path(path, "--animate")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise ValueError(f"--animate: output directory {d!r} does not exist")


def size_up(args, comm, noise, discrete):
    """Refuse a run that cannot fit in memory or finish in its step budget (one line naming the
    flag), from the flags alone: nothing is built yet."""
    from formation_jax import _discrete
    from formation_jax._simulate import estimate

    shape = fj.graphs.parse_mesh(args.mesh)
    N = int(np.prod(shape))
    saving = bool(args.out or args.plot)
    if discrete:
        T = args.t_final or fj.orbit_period(fj.N0)
        plan = _discrete.make_plan(comm, T, args.num_saves, args.dt, noise)
        est = _discrete.estimate(N, 3, plan, comm, noise, edges=len(shape) * N)
    else:
        est = estimate(N, 3, args.num_saves, saving)
    _cli.check_fits(est, args, args.max_steps if discrete else None)


def _without_closed_form(args) -> bool:
    """Whether the flags ask for a network without the loop's closed form (per-agent gains, from
    ``--gain-spread`` or a gains file, per-agent masses, a plant that is not the controller's
    model), before anything is built."""
    spread = args.gain_spread > 0 or args.mass_spread > 0 or args.truth not in (None, args.model)
    return spread or (args.gains is not None and _holds_per_agent_gains(args.gains))


def _holds_per_agent_gains(path) -> bool:
    """Whether the gains file at ``path`` holds per-agent gains (a file that cannot be read counts as
    not: `fj.load_gains` reports why when the run reads it)."""
    try:
        with open(path) as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "per_agent" in data


class _ArgError(Exception):
    pass


def parse_one_line(ap: argparse.ArgumentParser, argv):
    """``ap.parse_args(argv)``, or None after one ``error: ...`` line on stderr (no usage dump)."""
    ap.error = lambda msg: (_ for _ in ()).throw(_ArgError(msg))
    try:
        return ap.parse_args(argv)
    except _ArgError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def run(argv=None) -> int:
    args = parse_one_line(build_parser(), argv)
    if args is None:
        return 2
    try:
        fj.graphs.parse_mesh(args.mesh)  # the mesh's error first, as it is the first flag
        if args.num_saves < 2:
            raise ValueError(f"--num-saves must be >= 2, got {args.num_saves}")
        for name in ("rtol", "atol"):
            v = getattr(args, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"--{name} must be a positive number, got {v}")
        if args.out and not args.out.endswith(".npz"):
            raise ValueError(f"--out must end in .npz, got {args.out!r}")
        if args.animate:
            _check_animation_path(args.animate)
            if args.frames < 2:
                raise ValueError(f"--frames must be >= 2, got {args.frames}")
        elif args.frames != 120:
            raise ValueError("--frames sets the frames of --animate; add --animate FILE")
        comm, saturation, noise = _cli.setting_from_args(args)
        if args.max_steps is not None and args.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
        discrete = fj.needs_discrete(comm, saturation, noise)
        if discrete or _without_closed_form(args):
            # Programs other than the closed form of the paper's setting compile and run faster with
            # these XLA flags (set before JAX starts).
            _cli.use_elemental_codegen()
        size_up(args, comm, noise, discrete)  # before anything is built or compiled
        sc, gains = scenario_from_args(args)
        x0 = sc.initial_state(args.seed) if args.x0 is None else load_state(args.x0, sc.graph.num_agents, 3)
        absc = fj.spectral_abscissa(gains)
        margin, eps = fj.contractivity_margin(gains)
        if discrete and (args.rtol != 1e-8 or args.atol != 1e-8):
            raise ValueError(
                "--rtol/--atol set the adaptive solver of the ideal network; "
                "this setting runs fixed-step RK4 (use --dt)"
            )
        if args.dt is not None and not discrete:
            raise ValueError("--dt is the step of the non-ideal simulator; the ideal network is adaptive (use --rtol)")
        if absc >= 0:
            warnings.warn(f"F_d is not Hurwitz (spectral abscissa {absc:.3g}); running anyway", stacklevel=2)
        from formation_jax.design import design_report, warnings_of

        # The design report's checks (link gain and lag; with --umax, the actuator): warn, never refuse.
        report = design_report(
            sc, gains, comm, saturation, args.t_final, actuator=saturation is not None, checks=(absc, margin)
        )
        for line in warnings_of(report):
            warnings.warn(line, stacklevel=2)
        if margin <= 0:
            warnings.warn(
                f"the contractivity check fails (margin {margin:.3g} <= 0); it is sufficient, "
                "not necessary, so the simulation runs anyway",
                stacklevel=2,
            )
        traj = fj.simulate(
            sc.network,
            x0,
            gains,
            t_final=args.t_final or sc.t_final,
            num_saves=args.num_saves,
            rtol=args.rtol,
            atol=args.atol,
            max_steps=args.max_steps,
            comm=comm if discrete else None,
            saturation=saturation,
            noise=noise,
            dt=args.dt,
            save_controls=bool(args.out or args.plot),  # u is only written (out.npz, the figure)
            memory_limit=args.memory_limit,
            progress=_cli.progress_bar(args, 1.0, "simulate ") or False,
        )
        c_n = fj.amplification(traj)
        if args.out:
            _cli.atomic_write(args.out, lambda p: fj.save_trajectory(p, traj))
        if args.plot:
            from formation_jax.plotting import paper_figure

            title = f"mesh {args.mesh}, {args.model} model, {comm.describe()}, c_N = {c_n:.3f}"
            _cli.atomic_write(args.plot, lambda p: paper_figure(traj, p, title=title))
        if args.animate:
            from formation_jax.plotting import animate

            _cli.atomic_write(args.animate, lambda p: animate(traj, p, frames=args.frames))
    except (ValueError, OSError, fj.SimulationError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    qe = np.asarray(traj.q)[[0, -1]] - np.asarray(traj.q_ref)[[0, -1]]  # (2, N, n): no copy of the run
    t_end = float(np.asarray(traj.t)[-1])
    print(
        f"mesh {args.mesh} (N={sc.graph.num_agents}), {args.model}"
        f"{'' if args.truth in (None, args.model) else ' controller on ' + args.truth + ' truth'}, "
        f"comm {comm.describe()}{'' if saturation is None else f', umax {saturation.umax} ({saturation.kind})'}"
        f"{'' if noise is None else f', noise q {noise.q_std} p {noise.p_std}'}, t_final={t_end:.4g} h, "
        f"{int(traj.num_steps)} steps; abscissa(F_d)={absc:.4g}, contractivity margin={margin:.4g} "
        f"(eps={eps:.2g}); max |q err| at t0={np.abs(qe[0]).max():.4g} km, at t_final="
        f"{np.abs(qe[-1]).max():.3g} km; c_N={c_n:.4f}"
    )
    return 0


def main():
    _cli.enable_compilation_cache()
    warnings.formatwarning = lambda message, *args, **kwargs: f"warning: {message}\n"  # one line each
    with _progress.stop_on_signals():
        status = run()
    sys.exit(status)


class _CallableModule(type(sys)):
    """Importing this module must not shadow the function ``formation_jax.simulate``:
    Python binds the submodule to the package attribute of the same name, so the
    module forwards calls to the function."""

    def __call__(self, *args, **kwargs):
        from formation_jax._simulate import simulate

        return simulate(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    main()
