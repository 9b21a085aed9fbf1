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
import json
import os
import sys
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import formation_jax as fj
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
    chunk: int | None = 256,
    fixed_step: fj.FixedStep | None = None,
):
    """Per-sample loss, c_N, final max |q error| and solver steps for a batch (B, N, n).

    Args:
        net: the formation.
        gains: the gains.
        q0: initial positions (B, N, n), km.
        p0: initial momenta (B, N, n).
        t_final: horizon, hours.
        rho: control weight of the loss.
        num_saves: grid on which c_N's sup is taken.
        rtol: relative tolerance of the adaptive solve.
        atol: absolute tolerance of the adaptive solve.
        max_steps: step budget of the adaptive solve.
        chunk: how many samples are integrated at once (memory; 256 was faster than 1024 at 64
            agents, 31 s against 35 s for the 1024-sample CLI run); None integrates all at once.
            Each chunk is sharded over the devices, padded to a multiple of their number.
        fixed_step: integrate with this `formation_jax.FixedStep` instead (RK4 on a fixed grid;
            any communication / saturation / noise setting; c_N's sup is then over the step grid
            and ``num_saves``, ``rtol``, ``atol``, ``max_steps`` do not apply).
    """
    B = int(np.shape(q0)[0])
    chunk = B if chunk is None else int(chunk)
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
        q, count = pad_batch(q0[s : s + chunk])
        p, _ = pad_batch(p0[s : s + chunk])
        out = fj.distributed.gather(fn(gains, shard_batch(q), shard_batch(p)))
        outs.append({k: v[:count] for k, v in out.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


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
    ap.add_argument("--chunk", type=int, default=256, help="samples integrated at once (256)")
    ap.add_argument("--out", default=None, help="output directory (default runs/mc-<timestamp>)")
    fj.cli.add_setting_args(ap)
    fj.distributed.add_args(ap)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    t0 = time.perf_counter()
    try:
        fj.distributed.initialize_from_args(args)
        if args.samples < 2:
            raise ValueError(f"--samples must be >= 2, got {args.samples}")
        shape = fj.graphs.parse_mesh(args.mesh) if args.mesh else most_square_mesh(args.agents)
        comm, saturation, noise = fj.cli.setting_from_args(args)
        sc = fj.paper_sff(shape, model=args.model, truth=args.truth)
        gains = sc.gains if args.gains is None else fj.load_gains(args.gains)
        fixed = None
        T = args.t_final or sc.t_final
        if args.fixed_step or fj.needs_discrete(comm, saturation, noise):
            fixed = fj.FixedStep(sc.network, comm, T, saturation=saturation, noise=noise, dt=args.dt, rho=args.rho)
        elif args.dt is not None:
            raise ValueError("--dt is the step of the fixed-step simulator: add --fixed-step or a non-ideal setting")
        out = args.out or os.path.join("runs", time.strftime("mc-%Y%m%d-%H%M%S"))
        main = fj.distributed.is_main()  # process 0 writes; the others only compute their shards
        if main:
            os.makedirs(out, exist_ok=True)
        q0, p0 = sc.initial_states(args.seed, args.samples)
        res = rollouts(
            sc.network,
            gains,
            q0,
            p0,
            T,
            args.rho,
            args.num_saves,
            args.rtol,
            args.atol,
            chunk=args.chunk,
            fixed_step=fixed,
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


def main():
    fj.cli.enable_compilation_cache()
    fj.distributed.exit(fj.distributed.guard(run))


if __name__ == "__main__":
    main()
