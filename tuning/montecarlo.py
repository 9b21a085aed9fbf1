"""Batched Monte Carlo rollouts: ``python -m tuning.montecarlo --agents 64 --samples 1024``.

Every sample is docs/model.md's seeded perturbation of the reference; every rollout
integrates the network together with its running cost (the tuning loss
integrand), and saves on a time grid only two numbers per time: the largest
agent error norm max_i |(qt_i, pt_i)| (for the SAS amplification c_N) and the
largest position error max_i |qt_i| (for the final error).  Batches are
vmapped and, when JAX sees several devices, sharded along the batch axis over
a 1-D device mesh (``jax.sharding``).  Writes DIR/summary.json and
DIR/montecarlo.png.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import formation_jax as fj
from formation_jax import resources as _res
from tuning.objective import _solve
from tuning.sharding import batch_sharding, pad_batch, shard_batch

__all__ = ["rollouts", "summarize", "batch_sharding"]  # batch_sharding re-exported


def _rollout(net, gains, q0, p0, t_final, rho, num_saves, rtol, atol, max_steps):
    ts = jnp.linspace(0.0, t_final, num_saves)

    def save(t, y, args):
        q, p, c = y
        q_ref, p_ref = net.reference(t)
        qe, pe = q - q_ref, p - p_ref
        x = jnp.sqrt(jnp.sum(qe**2, axis=-1) + jnp.sum(pe**2, axis=-1))
        return jnp.max(x), jnp.max(jnp.sqrt(jnp.sum(qe**2, axis=-1))), c

    sol = _solve(net, gains, q0, p0, t_final, rho, rtol, atol, max_steps, saveat=diffrax.SaveAt(ts=ts, fn=save))
    xmax, qmax, cost = sol.ys
    ok = sol.result == diffrax.RESULTS.successful
    return dict(
        loss=jnp.where(ok, cost[-1] / t_final, jnp.nan),
        c_n=jnp.where(ok, jnp.max(xmax) / xmax[0], jnp.nan),
        final_error=jnp.where(ok, qmax[-1], jnp.nan),
        steps=sol.stats["num_accepted_steps"],
    )


_cache: dict = {}


def rollouts(
    net: fj.Network,
    gains: fj.Gains,
    q0,
    p0,
    t_final: float,
    rho: float = 1e-2,
    num_saves: int = 201,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 8192,
    chunk: int | str | None = "auto",
    fixed_step: fj.FixedStep | None = None,
    *,
    draw=None,
    num_samples: int | None = None,
    memory_limit=None,
    progress=None,
    step_budget: int | None = None,
):
    """Per-sample loss, c_N, final max |q error| and solver steps for a batch (B, N, n).

    Args:
        net: the formation.
        gains: the gains.
        q0: initial positions (B, N, n), km (None with ``draw``).
        p0: initial momenta (B, N, n) (None with ``draw``).
        t_final: horizon, hours.
        rho: control weight of the loss.
        num_saves: grid on which c_N's sup is taken.
        rtol: relative tolerance of the adaptive solve.
        atol: absolute tolerance of the adaptive solve.
        max_steps: step budget of the adaptive solve.
        chunk: how many samples are integrated at once; ``"auto"`` (default): 256 (faster than
            1024 at 64 agents, 31 s against 35 s for the 1024-sample CLI run), or fewer when
            that many do not fit in ``memory_limit`` (`estimate`); None integrates all at once.
            Each chunk is sharded over the devices, padded to a multiple of their number.  The
            results do not depend on it.
        fixed_step: integrate with this `formation_jax.FixedStep` instead (RK4 on a fixed grid;
            any communication / saturation / noise setting; c_N's sup is then over the step grid
            and ``num_saves``, ``rtol``, ``atol``, ``max_steps`` do not apply).
        draw: ``draw(start, count) -> (q0, p0)``, the samples [start, start + count) of a batch of
            ``num_samples`` (e.g. ``Scenario.initial_states(seed, B, start=, count=)``): each chunk
            is drawn when it is integrated, so the batch never sits in memory whole.
        memory_limit: the memory the run may take (GiB, or a size such as ``"8GiB"``; default
            the memory available now): a chunk that does not fit is refused (``ValueError``).
        progress: a `formation_jax.resources.Progress` over the samples, updated after each chunk.
        step_budget: the most steps a ``fixed_step`` run may take (default
            `formation_jax.resources.FIXED_MAX_STEPS`); more is refused (``ValueError``) before it starts.
    """
    if draw is None:
        B = int(np.shape(q0)[0])
        draw = lambda s, c: (q0[s : s + c], p0[s : s + c])  # noqa: E731
    else:
        B = int(num_samples)
    est = estimate(net.num_agents, net.n, num_saves, fixed_step, network=False)
    _res.check_steps(est, step_budget)
    chunk = pick_chunk(est, B, chunk, memory_limit)
    key = (id(net), net.num_agents, float(t_final), float(rho), int(num_saves), float(rtol), float(atol), max_steps)
    key = key + (id(fixed_step),)
    fn = _cache.get(key)
    if fn is None and fixed_step is not None:
        steps = fixed_step.plan.num_steps

        def one(g, q, p):
            r = fixed_step(g, q, p)
            ok = jnp.isfinite(r["loss"])
            nan = jnp.nan
            return dict(
                loss=jnp.where(ok, r["loss"], nan),
                c_n=jnp.where(ok, r["c_N"], nan),
                final_error=jnp.where(ok, r["final_q"], nan),
                steps=jnp.asarray(steps),
            )

        fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
        _cache.clear()
        _cache[key] = fn
    if fn is None:
        fn = jax.jit(
            jax.vmap(
                lambda g, q, p: _rollout(net, g, q, p, t_final, rho, num_saves, rtol, atol, max_steps),
                in_axes=(None, 0, 0),
            )
        )
        _cache.clear()
        _cache[key] = fn
    outs = []
    for s in range(0, B, chunk):
        # A chunk that does not divide over the devices is padded with copies of its last sample,
        # and the padding is dropped from every result: the batch is always split over them all.
        qc, pc = draw(s, min(chunk, B - s))
        q, count = pad_batch(qc)
        p, _ = pad_batch(pc)
        out = fj.distributed.gather(fn(gains, shard_batch(q), shard_batch(p)))
        outs.append({k: v[:count] for k, v in out.items()})
        if progress is not None:
            progress.update(s + count)
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def estimate(
    num_agents: int,
    n: int,
    num_saves: int,
    fixed_step=None,
    *,
    network: bool = True,
    sample_arg: str = "`chunk`",
):
    """`formation_jax.resources.Estimate` of a Monte Carlo run, its ``per_sample`` parts given for one
    sample: the solver's working set and the sample's initial state (for a fixed-step run, what
    `formation_jax._discrete.estimate` counts without saves), its saved scalars.  ``sample_arg``
    is the argument a refusal names for the per-sample parts."""
    N, f = int(num_agents), 8
    if fixed_step is not None:
        one = _res.estimate_fixed_step(
            N,
            n,
            fixed_step.plan,
            fixed_step.comm,
            fixed_step.noise,
            edges=fixed_step.net.dst.shape[0],
            save=False,
        )
        est = one.batched(1, sample_arg, network=network)
    else:
        est = _res.Estimate()
        if network:
            est.add("network", _res.NETWORK_BYTES_PER_AGENT * N, "`net`")
        est.add("batch state", _res.STATE_COPIES * 2 * N * n * f, sample_arg)
        est.add("batch saves", 3 * int(num_saves) * f, sample_arg)
        est.per_sample = ("batch state", "batch saves")
    est.add("batch states", 2 * 2 * N * n * f, sample_arg)  # drawn, then laid on the devices
    est.per_sample = est.per_sample + ("batch states",)
    return est


#: The largest chunk "auto" takes (256 was faster than 1024 at 64 agents).
AUTO_CHUNK = 256


def pick_chunk(est, batch: int, chunk="auto", memory_limit=None) -> int:
    """The chunk of a batch: ``"auto"`` the largest up to `AUTO_CHUNK` that fits in the memory
    limit (in a run of several processes, the smallest of theirs), an int as given (refused when
    it does not fit), None the whole batch."""

    limit, where = _res.memory_limit_of(memory_limit)
    if chunk == "auto":
        fit = est.chunk_that_fits(min(batch, AUTO_CHUNK), limit)
        if jax.process_count() > 1:  # every process integrates the same chunks: the smallest fits all
            from jax.experimental import multihost_utils

            fit = int(np.min(multihost_utils.process_allgather(np.asarray(fit, np.int64))))
        if fit < 1:
            raise ValueError(
                f"`net`: one sample of this Monte Carlo run does not fit in the {_res.format_bytes(limit)} "
                f"{where} ({est.describe()} per sample); make `net` smaller"
            )
        return int(fit)
    chunk = batch if chunk is None else chunk
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"`chunk` must be a positive integer, 'auto' or None, got {chunk!r}")
    chunk = min(int(chunk), batch)
    fit = est.chunk_that_fits(chunk, limit)
    if fit < chunk:
        raise ValueError(
            f"`chunk`: {chunk} samples at once need more than the {_res.format_bytes(limit)} {where} "
            f"({est.describe()} per sample); use a chunk of at most {fit}, or 'auto'"
        )
    return chunk


def summarize(res: dict) -> dict:
    loss = res["loss"]
    pct = (5, 50, 95, 99)
    failed = int(np.sum(~np.isfinite(loss)))
    good = np.isfinite(loss)
    return dict(
        samples=int(loss.size),
        failed=failed,
        loss_mean=float(np.mean(loss[good])),
        loss_sem=float(np.std(loss[good], ddof=1) / np.sqrt(good.sum())) if good.sum() > 1 else float("nan"),
        final_error_percentiles={str(p): float(np.percentile(res["final_error"][good], p)) for p in pct},
        c_n_percentiles={str(p): float(np.percentile(res["c_n"][good], p)) for p in pct},
        c_n_max=float(np.max(res["c_n"][good])),
        steps_max=int(np.max(res["steps"])),
    )


def _figure(res, path, title):
    from formation_jax.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for ax, key, label in zip(
        axes, ("loss", "c_n", "final_error"), ("tuning loss", "amplification c_N", "final max |q error| [km]")
    ):
        v = res[key][np.isfinite(res[key])]
        ax.hist(v, bins=40, color="C0")
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(argv=None) -> int:
    from tuning._tune import most_square_mesh

    ap = argparse.ArgumentParser(prog="python -m tuning.montecarlo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--mesh", default=None, help="mesh shape, overrides --agents")
    ap.add_argument("--model", default="nonlinear", choices=("nonlinear", "cw", "j2"), help="the controller's model")
    ap.add_argument("--truth", default=None, choices=("nonlinear", "cw", "j2"), help="the plant, if not --model")
    ap.add_argument("--fixed-step", action="store_true", help="RK4 on a fixed grid (--dt) even when ideal")
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gains", default=None, help="gains.json (default: the paper gains)")
    ap.add_argument("--rho", type=float, default=1e-2)
    ap.add_argument("--t-final", type=float, default=None, help="hours (default one orbit)")
    ap.add_argument("--num-saves", type=int, default=201, help="grid on which c_N's sup is taken")
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--atol", type=float, default=1e-6)
    ap.add_argument(
        "--max-steps", type=int, default=None, help="step budget of a fixed-step run, refused beforehand (1000000)"
    )
    ap.add_argument(
        "--chunk", default="auto", help="samples integrated at once (auto: 256, or fewer when they do not fit)"
    )
    ap.add_argument("--out", default=None, help="output directory (default runs/mc-<timestamp>)")
    fj.cli.add_setting_args(ap)
    fj.cli.add_resource_args(ap)
    fj.distributed.add_args(ap)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    t0 = time.perf_counter()
    try:
        if args.samples < 2:
            raise ValueError(f"--samples must be >= 2, got {args.samples}")
        shape = fj.graphs.parse_mesh(args.mesh) if args.mesh else most_square_mesh(args.agents)
        comm, saturation, noise = fj.cli.setting_from_args(args)
        if fj.needs_discrete(comm, saturation, noise):  # fixed-step programs: set before JAX starts
            fj.cli.use_elemental_codegen()
        fj.distributed.initialize_from_args(args)
        chunk = _parse_chunk(args.chunk)
        if args.max_steps is not None and args.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
        if args.memory_limit is not None:
            try:
                _res.parse_memory(args.memory_limit)
            except ValueError as exc:
                raise ValueError(fj.cli._flag(str(exc))) from None
        # The network's own memory, before it is built (the batch is sized below, chunk by chunk).
        try:
            fj.cli.check_fits(estimate(int(np.prod(shape)), 3, args.num_saves, sample_arg="`net`"), args)
        except ValueError as exc:
            raise ValueError(str(exc) if args.mesh else str(exc).replace("--mesh", "--agents")) from None
        sc = fj.paper_sff(shape, model=args.model, truth=args.truth)
        gains = sc.gains if args.gains is None else fj.load_gains(args.gains, sc.graph.num_agents)
        fixed = None
        T = args.t_final or sc.t_final
        if args.fixed_step or fj.needs_discrete(comm, saturation, noise):
            try:
                fixed = fj.FixedStep(
                    sc.network,
                    comm,
                    T,
                    saturation=saturation,
                    noise=noise,
                    dt=args.dt,
                    rho=args.rho,
                    max_steps=args.max_steps,
                    memory_limit=args.memory_limit,
                )
            except ValueError as exc:
                raise ValueError(fj.cli._flag(str(exc))) from None
        elif args.dt is not None:
            raise ValueError("--dt is the step of the fixed-step simulator: add --fixed-step or a non-ideal setting")
        out = args.out or os.path.join("runs", time.strftime("mc-%Y%m%d-%H%M%S"))
        main = fj.distributed.is_main()  # process 0 writes; the others only compute their shards
        est = estimate(sc.graph.num_agents, 3, args.num_saves, fixed, network=False)
        try:
            chunk = pick_chunk(est, args.samples, chunk, args.memory_limit)
        except ValueError as exc:
            raise ValueError(fj.cli._flag(str(exc)).replace("`chunk`", "--chunk")) from None
        if main:  # once the run is sized: a refused run writes nothing
            os.makedirs(out, exist_ok=True)
        bar = fj.cli.progress_bar(args, args.samples, "samples ") if main else None
        with bar or contextlib.nullcontext():
            res = rollouts(
                sc.network,
                gains,
                None,
                None,
                T,
                args.rho,
                args.num_saves,
                args.rtol,
                args.atol,
                chunk=chunk,
                fixed_step=fixed,
                draw=lambda s, c: sc.initial_states(args.seed, args.samples, start=s, count=c),
                num_samples=args.samples,
                memory_limit=args.memory_limit,
                progress=bar,
                step_budget=args.max_steps,
            )
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(res)
    summary.update(
        mesh=list(shape),
        model=args.model,
        seed=args.seed,
        rho=args.rho,
        devices=len(jax.devices()),
        processes=jax.process_count(),
        seconds=time.perf_counter() - t0,
        chunk=chunk,
        gains=args.gains or "paper",
        truth=args.truth or args.model,
        setting=fj.cli.setting_to_json(comm, saturation, noise),
        integrator="fixed-step RK4, dt = %.4g h" % fixed.plan.dt if fixed is not None else "FusedTsit5 adaptive",
    )
    if not main:
        return 0

    def write_summary(path):
        with open(path, "w") as fh:
            json.dump(summary, fh, indent=2)

    title = f"{args.samples} samples, mesh {'x'.join(map(str, shape))}"
    fj.cli.atomic_write(os.path.join(out, "montecarlo.png"), lambda path: _figure(res, path, title))
    fj.cli.atomic_write(os.path.join(out, "summary.json"), write_summary)  # last: it marks a complete run
    print(
        f"{args.samples} samples on {summary['devices']} device(s): loss {summary['loss_mean']:.6g} "
        f"+- {summary['loss_sem']:.2g}, c_N median {summary['c_n_percentiles']['50']:.4f} "
        f"max {summary['c_n_max']:.4f}; {summary['seconds']:.1f} s; wrote {out}/summary.json"
    )
    return 0


def _parse_chunk(text):
    if str(text) == "auto":
        return "auto"
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise ValueError(f"--chunk must be a positive integer or 'auto', got {text!r}")
    return value


def main():
    fj.cli.enable_compilation_cache()
    with _res.stop_on_signals():
        status = fj.distributed.guard(run)
    fj.distributed.exit(status)


if __name__ == "__main__":
    main()
