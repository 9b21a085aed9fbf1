"""The SAS sweep: c_N against N for every communication mode.

``python -m formation_jax.scalability --out DIR`` runs the controller on
growing chains and 2-D meshes (up to 10^4 agents by default) from seeded
initial states bounded by ``alpha`` (q_i(0) - q_i^ref(0) ~ alpha U[-1, 1]^3 km,
p_i(0) - p_i^ref(0) ~ alpha U[-0.5, 0.5]^3 km/h, docs/model.md's draws scaled), and
writes ``DIR/scalability.csv`` and ``.json`` (one row per graph, N and mode)
and ``DIR/scalability.png`` (c_N against N, one curve per mode, log-log); ``seconds`` in
the table is the wall time of one run, its compilation included.

Every run, the ideal one included, uses the same fixed-step RK4 simulator
(`formation_jax._discrete`; ideal communication keeps its exact loop), so
c_N = sup_t max_i |(qt_i, pt_i)(t)| / max_i |(qt_i, pt_i)(0)| is the sup over
the same step grid for every mode.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import sys
import time

import equinox as eqx
import jax
import numpy as np

from . import _discrete, _progress, distributed
from . import cli as _cli
from .comm import Comm, Noise, Saturation
from .control import Gains, load_gains
from .scenarios import paper_sff, perturbed_states

__all__ = ["sweep", "mesh_shape", "mode_comm", "DEFAULT_SIZES", "DEFAULT_MODES"]

DEFAULT_SIZES = (16, 64, 256, 1024, 4096, 10000)
DEFAULT_MODES = ("ideal", "delayed", "sampled", "estimated")
FIELDS = ("graph", "N", "shape", "mode", "setting", "c_N", "peak", "peak0", "final", "seconds", "steps")


def mesh_shape(graph: str, num_agents: int) -> tuple[int, ...]:
    """``"chain"`` -> (N,); ``"mesh"`` -> the most square (r, c) with r * c = N, r <= c."""
    N = int(num_agents)
    if N < 2:
        raise ValueError(f"sizes must be >= 2 agents, got {num_agents}")
    if graph == "chain":
        return (N,)
    if graph == "mesh":
        r = max(d for d in range(1, int(np.sqrt(N)) + 1) if N % d == 0)
        if r == 1:
            raise ValueError(f"N = {N} is prime: no 2-D mesh; pick a composite size")
        return (r, N // r)
    raise ValueError(f"graphs must be 'chain' or 'mesh', got {graph!r}")


def mode_comm(mode: str, delay=0.05, sample_period=0.02, filter_tau=0.05, drop_prob=0.0, packet_period=0.01, seed=0):
    """The `Comm` of one sweep mode with the sweep's parameters."""
    kw = {
        "delayed": {"delay": delay},
        "sampled": {"sample_period": sample_period},
        "estimated": {"filter_tau": filter_tau},
    }
    return Comm(mode, drop_prob=drop_prob, packet_period=packet_period, seed=seed, **kw.get(mode, {}))


@eqx.filter_jit
def _run(model, gains, q0, p0):
    return model(gains, q0, p0)


def sweep(
    graphs=("chain", "mesh"),
    sizes=DEFAULT_SIZES,
    comms=None,
    *,
    alpha: float = 1.0,
    seed: int = 0,
    t_final: float | None = None,
    gains: Gains | None = None,
    saturation: Saturation | None = None,
    noise: Noise | None = None,
    dt: float | None = None,
    plant: dict | None = None,
    progress=None,
    max_steps: int | None = None,
    memory_limit=None,
    bar=None,
) -> list[dict]:
    """c_N for every graph kind, size and communication setting; one dict per run (FIELDS).

    Args:
        graphs: graph families, ``"chain"`` and / or ``"mesh"`` (the most square r x c).
        sizes: agent counts.
        comms: a list of `Comm` (default: `DEFAULT_MODES` via `mode_comm`).
        alpha: scale of the seeded initial perturbation.
        seed: seed of the initial states.
        t_final: horizon, hours (default one orbit).
        gains: the gains (default the paper's).
        saturation: an actuator limit for every run.
        noise: measurement noise for every run.
        dt: largest fixed step, hours.
        plant: keywords of `formation_jax.paper_sff` (model, truth, spreads).
        progress: called with each row this process computes.
        max_steps: step budget of each run (default `formation_jax.resources.FIXED_MAX_STEPS`).
        memory_limit: the memory a run may take (GiB or a size; default the memory available).
        bar: a `formation_jax.resources.Progress` (total 1) advanced by each run's agent-steps.

    Every run is sized before the first starts: one that would not fit in memory or exceeds the
    step budget is refused with a ``ValueError`` naming the argument.

    In a run of several processes (`formation_jax.distributed`) the runs are dealt out round
    robin, run k on process k mod P, each on that process's own devices, and every process
    returns all rows (gathered across processes).  ``progress(row)`` sees this process's rows.
    """
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"`alpha` must be > 0 (the bound of the initial errors), got {alpha!r}")
    comms = [mode_comm(m) for m in DEFAULT_MODES] if comms is None else list(comms)
    me, count = jax.process_index(), jax.process_count()
    work = size_up(graphs, sizes, comms, t_final, saturation, noise, dt, max_steps, memory_limit)
    done = 0.0
    rows = []
    for graph in graphs:
        for N in sizes:
            shape = mesh_shape(graph, N)
            sc = paper_sff(shape, **(plant or {}))
            g = sc.gains if gains is None else gains
            q_ref, p_ref = sc.reference_state(0.0)
            q0, p0 = perturbed_states(q_ref, p_ref, seed)
            q0 = q_ref + alpha * (q0 - q_ref)
            p0 = p_ref + alpha * (p0 - p_ref)
            T = sc.t_final if t_final is None else float(t_final)
            for comm in comms:
                model = _discrete.FixedStep(
                    sc.network, comm, T, saturation=saturation, noise=noise, dt=dt, max_steps=max_steps,
                    memory_limit=memory_limit, cost=False,
                )  # fmt: skip
                mine = len(rows) % count == me
                start = time.perf_counter()
                if mine:
                    res = _run(model, g, q0, p0)
                    peak, peak0, final = (float(res[k]) for k in ("peak", "peak0", "final"))
                else:  # another process's run: its numbers are gathered below
                    peak = peak0 = final = float("nan")
                row = {
                    "graph": graph,
                    "N": int(np.prod(shape)),
                    "shape": "x".join(map(str, shape)),
                    "mode": comm.mode,
                    "setting": comm.describe(),
                    "c_N": peak / peak0 if np.isfinite(peak) else float("inf"),
                    "peak": peak,
                    "peak0": peak0,
                    "final": final,
                    "seconds": time.perf_counter() - start,
                    "steps": model.plan.num_steps,
                }
                rows.append(row)
                if progress is not None and mine:
                    progress(row)
                done += row["N"] * row["steps"]
                if bar is not None:
                    bar.update(done / work)
    if count > 1:
        from jax.experimental import multihost_utils

        local = np.array([[r["peak"], r["peak0"], r["final"], r["seconds"]] for r in rows])
        every = np.asarray(multihost_utils.process_allgather(local))  # (processes, runs, 4)
        for k, r in enumerate(rows):
            r["peak"], r["peak0"], r["final"], r["seconds"] = (float(v) for v in every[k % count, k])
            r["c_N"] = r["peak"] / r["peak0"] if np.isfinite(r["peak"]) else float("inf")
    return rows


def size_up(graphs, sizes, comms, t_final, saturation, noise, dt, max_steps=None, memory_limit=None) -> float:
    """Refuse a sweep with a run that cannot fit or finish (`formation_jax.resources.check`); returns
    the sweep's agent-steps (its work, for the progress bar)."""
    from . import _budget
    from .agents import N0, orbit_period

    T = orbit_period(N0) if t_final is None else float(t_final)
    work = 0.0
    for graph in graphs:
        for N in sizes:
            shape = mesh_shape(graph, N)
            for comm in comms:
                plan = _discrete.make_plan(comm, T, 2, dt, noise)
                est = _discrete.estimate(N, 3, plan, comm, noise, edges=len(shape) * N, save=False)
                _budget.check(est, memory_limit, max_steps)
                work += N * plan.num_steps
    return work


def plot_sweep(rows, path, title=None):
    from .plotting import pyplot

    plt = pyplot()
    graphs = list(dict.fromkeys(r["graph"] for r in rows))
    fig, axes = plt.subplots(1, len(graphs), figsize=(5.5 * len(graphs), 4.2), squeeze=False)
    for ax, graph in zip(axes[0], graphs):
        for setting in dict.fromkeys(r["setting"] for r in rows):
            sel = [r for r in rows if r["graph"] == graph and r["setting"] == setting]
            ax.plot([r["N"] for r in sel], [r["c_N"] for r in sel], "o-", label=setting)
        ax.set_xscale("log")
        ax.set_yscale("log")  # c_N spans decades once a mode breaks the exact cancellation
        ax.set_xlabel("N (agents)")
        ax.set_ylabel("c_N")
        ax.set_title({"chain": "chains", "mesh": "2-D meshes"}.get(graph, graph))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_parser():
    ap = argparse.ArgumentParser(
        prog="python -m formation_jax.scalability",
        description="c_N against N on chains and 2-D meshes for each communication mode (SAS sweep).",
    )
    ap.add_argument("--out", required=True, help="output directory (created)")
    ap.add_argument("--graphs", default="chain,mesh", help="comma list of chain, mesh")
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="comma list of agent counts")
    ap.add_argument("--modes", default=",".join(DEFAULT_MODES), help="comma list of communication modes")
    ap.add_argument("--delay", type=float, default=0.05, help="hours (delayed mode)")
    ap.add_argument("--sample-period", type=float, default=0.02, help="hours (sampled mode)")
    ap.add_argument("--filter-tau", type=float, default=0.05, help="hours (estimated mode)")
    ap.add_argument("--drop-prob", type=float, default=0.0, help="packet loss probability, every mode")
    ap.add_argument("--packet-period", type=float, default=0.01, help="hours between packets")
    ap.add_argument("--comm-seed", type=int, default=0)
    ap.add_argument("--umax", type=float, default=None, help="actuator limit, km/h^2")
    ap.add_argument("--saturation", default="axis", choices=("axis", "norm"))
    ap.add_argument("--noise-q", type=float, default=0.0)
    ap.add_argument("--noise-p", type=float, default=0.0)
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--alpha", type=float, default=1.0, help="scale of docs/model.md's initial perturbation")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    ap.add_argument("--t-final", type=float, default=None, help="hours (default one orbit)")
    ap.add_argument("--dt", type=float, default=None, help="largest RK4 step, hours (default 0.005)")
    ap.add_argument("--gains", default=None, help="gains.json (default the paper's)")
    ap.add_argument("--max-steps", type=int, default=None, help="step budget of each run (1000000)")
    _cli.add_plant_args(ap)
    _cli.add_resource_args(ap)
    distributed.add_args(ap)
    return ap


def _parse_list(text, cast, name):
    try:
        vals = [cast(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--{name} must be a comma-separated list, got {text!r}") from None
    if not vals:
        raise ValueError(f"--{name} is empty")
    return vals


def run(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        distributed.initialize_from_args(args)
        graphs = _parse_list(args.graphs, str, "graphs")
        sizes = _parse_list(args.sizes, int, "sizes")
        modes = _parse_list(args.modes, str, "modes")
        for g in graphs:
            if g not in ("chain", "mesh"):
                raise ValueError(f"--graphs entries must be chain or mesh, got {g!r}")
        for N in sizes:
            for g in graphs:
                mesh_shape(g, N)
        saturation, noise = _cli.actuator_sensor_from_args(args)
        comms = []
        for m in modes:
            try:
                comms.append(
                    mode_comm(
                        m,
                        args.delay,
                        args.sample_period,
                        args.filter_tau,
                        args.drop_prob,
                        args.packet_period,
                        args.comm_seed,
                    )
                )
            except ValueError as exc:
                raise ValueError(_cli._flag(str(exc))) from None
        gains = None if args.gains is None else load_gains(args.gains)
        if gains is not None and gains.per_agent:
            N = int(gains.K.shape[0])
            if any(int(s) != N for s in sizes):
                raise ValueError(
                    f"--gains: {args.gains!r} holds per-agent gains of {N} agents; --sizes must then all be {N}, "
                    f"got {','.join(map(str, sizes))}"
                )
        plant = _cli.plant_kwargs(args)
        if not (np.isfinite(args.alpha) and args.alpha > 0):
            raise ValueError(f"--alpha must be > 0, got {args.alpha}")
        if args.max_steps is not None and args.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
        try:
            size_up(graphs, sizes, comms, args.t_final, saturation, noise, args.dt, args.max_steps, args.memory_limit)
        except ValueError as exc:
            raise ValueError(_cli._flag(str(exc).replace("`net`", "--sizes"))) from None
        if distributed.is_main():
            os.makedirs(args.out, exist_ok=True)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    bar = _cli.progress_bar(args, 1.0, "sweep ") if distributed.is_main() else None

    def progress(r):
        line = (
            f"{r['graph']:5s} N={r['N']:6d} {r['setting']:28s} c_N={r['c_N']:.4f}  final={r['final']:.3g}  "
            f"{r['seconds']:.1f} s"
        )
        bar.print(line) if bar is not None else print(line, flush=True)

    with bar or contextlib.nullcontext():
        rows = sweep(
            graphs,
            sizes,
            comms,
            alpha=args.alpha,
            seed=args.seed,
            t_final=args.t_final,
            gains=gains,
            saturation=saturation,
            noise=noise,
            dt=args.dt,
            plant=plant,
            progress=progress,
            max_steps=args.max_steps,
            memory_limit=args.memory_limit,
            bar=bar,
        )
    if not distributed.is_main():  # process 0 writes the outputs
        return 0
    return _write(args, rows, plant)


def _write(args, rows, plant) -> int:
    def write_csv(path):
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)

    meta = {
        "rows": rows,
        "alpha": args.alpha,
        "seed": args.seed,
        "command": " ".join(sys.argv),
        "setting": {"umax": args.umax, "noise_q": args.noise_q, "noise_p": args.noise_p, **plant},
    }

    def write_json(path):
        with open(path, "w") as fh:
            json.dump(meta, fh, indent=1)

    title = f"SAS sweep, alpha = {args.alpha}"
    _cli.atomic_write(os.path.join(args.out, "scalability.png"), lambda path: plot_sweep(rows, path, title=title))
    _cli.atomic_write(os.path.join(args.out, "scalability.json"), write_json)
    _cli.atomic_write(os.path.join(args.out, "scalability.csv"), write_csv)
    print(f"wrote {args.out}/scalability.csv, scalability.json, scalability.png")
    return 0


def main():
    _cli.enable_compilation_cache()
    _cli.use_elemental_codegen()  # every run of the sweep is the fixed-step simulator's
    with _progress.stop_on_signals():
        status = distributed.guard(run)
    distributed.exit(status)


if __name__ == "__main__":
    main()
