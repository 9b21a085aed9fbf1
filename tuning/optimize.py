"""Command line: ``python -m tuning.optimize --agents 64``.

Tunes (K, Jbar, Rbar) of the paper's spacecraft formation by gradient descent
through the diffrax solve, guarded by the Hurwitz and contractivity checks,
and writes DIR/gains.json, DIR/history.csv and DIR/tuning.png.  Interrupted
(Ctrl-C or killed), ``--resume DIR`` continues from the last checkpoint and
ends with the same gains as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import numpy as np

import formation_jax as fj
from tuning._tune import (
    DEFAULT_WINDOW,
    METHODS,
    TRAIN_DT,
    VALIDATION_SEED_OFFSET,
    TuneConfig,
    most_square_mesh,
    tune,
)
from tuning.sharding import batch_sharding


def build_parser():
    d = TuneConfig()
    ap = argparse.ArgumentParser(prog="python -m tuning.optimize", description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=64, help="agents; the most square 2-D mesh is used (64 -> 8x8)")
    ap.add_argument("--mesh", default=None, help="mesh shape RxC (overrides --agents)")
    ap.add_argument("--model", default=d.model, choices=("nonlinear", "cw", "j2"), help="the controller's model")
    ap.add_argument("--truth", default=None, choices=("nonlinear", "cw", "j2"), help="the plant, if not --model")
    ap.add_argument("--steps", type=int, default=d.steps, help=f"at most this many optimiser steps (default {d.steps})")
    ap.add_argument(
        "--method",
        default=d.method,
        choices=METHODS,
        help="lbfgs: quasi-Newton steps with a line search (default); adam: Adam at --lr",
    )
    ap.add_argument(
        "--tol",
        type=float,
        default=d.tol,
        help=f"converged when the training loss falls by at most this, relative, over --window steps ({d.tol:g})",
    )
    ap.add_argument(
        "--window",
        type=int,
        default=None,
        help="steps of the convergence test (default "
        + ", ".join(f"{w} with {m}" for m, w in DEFAULT_WINDOW.items())
        + ")",
    )
    ap.add_argument("--batch", type=int, default=d.batch, help="Monte Carlo initial states per step")
    ap.add_argument("--val-batch", type=int, default=d.val_batch, help="validation initial states")
    ap.add_argument("--lr", type=float, default=d.lr, help="Adam's learning rate (--method adam)")
    ap.add_argument("--schedule", default=d.schedule, choices=("constant", "cosine"), help="Adam's schedule")
    ap.add_argument("--rho", type=float, default=d.rho, help="control weight of the loss")
    ap.add_argument("--horizon", type=float, default=None, help="loss horizon in hours (default one orbit)")
    ap.add_argument(
        "--seed", type=int, default=d.seed, help=f"training seed (validation: seed + {VALIDATION_SEED_OFFSET})"
    )
    ap.add_argument("--margin-floor", type=float, default=d.margin_floor, help="minimum contractivity margin")
    ap.add_argument(
        "--max-link-gain", type=float, default=None, help="hold every accepted iterate to a peak link gain <= this"
    )
    ap.add_argument(
        "--barrier",
        type=float,
        default=None,
        help="weight of the smooth contractivity barrier (default 1/60 of the starting training loss)",
    )
    ap.add_argument("--gains-kind", default=d.gains_kind, choices=("shared", "per_agent", "field"))
    ap.add_argument("--field-degree", type=int, default=d.field_degree, help="polynomial degree of gain fields")
    ap.add_argument("--val-every", type=int, default=d.val_every, help="validate every this many steps")
    ap.add_argument("--rtol", type=float, default=d.rtol)
    ap.add_argument("--atol", type=float, default=d.atol)
    ap.add_argument("--start", default=None, help="starting gains.json (default: the paper gains)")
    ap.add_argument("--out", default=None, help="output directory (default runs/<timestamp>)")
    ap.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    ap.add_argument("--no-plot", action="store_true", help="skip tuning.png")
    fj.cli.add_setting_args(ap)
    ap.add_argument(
        "--train-dt",
        type=float,
        default=None,
        help=f"largest step of a non-ideal training loss, h (default {TRAIN_DT:g}, or --dt if given); "
        "validation and the reported loss use --dt",
    )
    ap.add_argument(
        "--max-steps", type=int, default=None, help="step budget of a fixed-step loss, refused beforehand (1000000)"
    )
    fj.cli.add_resource_args(ap)
    fj.distributed.add_args(ap)
    return ap


class Progress:
    """A one-line progress bar on stderr: step, loss, margin, step time, time left."""

    def __init__(self, total, stream=sys.stderr, width=24):
        self.total, self.stream, self.width = max(total, 1), stream, width
        self.t0 = time.perf_counter()
        self.first = None  # (time, step) after the first step of this call (compiled by then)
        self.open = False  # a bar line without its newline is on the stream

    def __call__(self, k, total, row):
        frac = k / self.total
        bar = "#" * int(frac * self.width)
        acc = "" if row["accepted"] else " (rejected)"
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, k)
        t1, k1 = self.first
        left = f"{(now - t1) / (k - k1) * (total - k):.0f} s left" if k > k1 else "? s left"
        self.stream.write(
            f"\rstep {k:4d}/{total} [{bar:<{self.width}}] loss {row['loss']:.5g} "
            f"margin {row['margin']:.4g} {row['step_time']:.2f} s/step "
            f"{now - self.t0:.0f} s, {left}{acc}   "
        )
        if k == total:
            self.stream.write("\n")
        self.open = k != total
        fj.resources.line_open(self.open)
        self.stream.flush()

    def close(self):
        """End the bar's line if the run stopped before the step limit (converged)."""
        if self.open:
            self.stream.write("\n")
            self.open = False
            fj.resources.line_open(False)
            self.stream.flush()


_SETTING_FIELDS = (
    "comm",
    "delay",
    "sample_period",
    "filter_tau",
    "drop_prob",
    "packet_period",
    "comm_seed",
    "umax",
    "saturation",
    "noise_q",
    "noise_p",
    "noise_seed",
    "dt",
)


def _config_from_args(args, argv) -> TuneConfig:
    shape = fj.graphs.parse_mesh(args.mesh) if args.mesh else most_square_mesh(args.agents)
    if len(shape) != 2 and args.mesh is None:
        raise ValueError("--agents gives a 2-D mesh")
    return TuneConfig(
        mesh=tuple(shape),
        model=args.model,
        steps=args.steps,
        method=args.method,
        batch=args.batch,
        val_batch=args.val_batch,
        lr=args.lr,
        schedule=args.schedule,
        rho=args.rho,
        horizon=args.horizon,
        seed=args.seed,
        margin_floor=args.margin_floor,
        max_link_gain=args.max_link_gain,
        gains_kind=args.gains_kind,
        field_degree=args.field_degree,
        val_every=args.val_every,
        tol=args.tol,
        window=args.window,
        rtol=args.rtol,
        atol=args.atol,
        barrier=args.barrier,
        truth=args.truth,
        train_dt=args.train_dt,
        **{k: getattr(args, k) for k in _SETTING_FIELDS},
        command=" ".join(["python -m tuning.optimize", *map(shlex.quote, argv)]),
    )


def write_outputs(out_dir, result, plot=True):
    cfg = result.config
    g = result.gains
    meta = dict(
        loss_initial=result.loss_initial,
        loss_final=result.loss_final,
        hurwitz_abscissa=result.feasibility.abscissa,
        contractivity_margin=result.feasibility.margin,
        contractivity_eps=result.feasibility.eps,
        best_step=result.best_step,
        stopped=result.stopped,
        steps_run=result.steps_run,
        step_limit=cfg.steps,
        method=cfg.method,
        convergence={"tol": cfg.tol, "window": cfg.window},
        mesh=list(cfg.mesh),
        model=cfg.model,
        rho=cfg.rho,
        horizon=cfg.horizon if cfg.horizon is not None else result.scenario.t_final,
        seeds={"train": cfg.seed, "validation": cfg.seed + VALIDATION_SEED_OFFSET},
        batch=cfg.batch,
        val_batch=cfg.val_batch,
        margin_floor=cfg.margin_floor,
        barrier_weight=result.barrier_weight,
        max_link_gain=cfg.max_link_gain,
        link_peak_gain=None if cfg.max_link_gain is None else result.feasibility.link_gain,
        setting=fj.cli.setting_to_json(*cfg.setting()),
        truth=cfg.truth or cfg.model,
        command=cfg.command,
    )
    if result.expected is not None:
        meta["expected_loss"] = result.expected
    if cfg.robust:
        meta["c_N_start"] = result.c_n_start
        meta["c_N_final"] = result.c_n_final
        meta["train_dt"] = cfg.training_dt
    if plot:
        from tuning.plotting import tuning_figure

        fj.cli.atomic_write(os.path.join(out_dir, "tuning.png"), lambda path: tuning_figure(result, path))
    # gains.json last, under a temporary name until complete: it marks a finished run.
    fj.cli.atomic_write(os.path.join(out_dir, "gains.json"), lambda path: fj.save_gains(path, g, **meta))


def _start_gains(start, cfg):
    """The gains of ``--start`` (None: the paper's), read for the configuration's mesh and kind."""
    if not start:
        return None
    try:
        gains = fj.load_gains(start, int(np.prod(cfg.mesh)))
    except ValueError as exc:
        raise ValueError(f"--start: {exc}") from None
    if gains.per_agent and cfg.gains_kind != "per_agent":
        raise ValueError(
            f"--start: {start!r} holds per-agent gains (key `per_agent`); --gains-kind {cfg.gains_kind} "
            "starts from shared gains"
        )
    return gains


def size_up(cfg, args):
    """Refuse a run that cannot fit in memory or finish its fixed-step loss (one line naming the
    flag; `formation_jax.resources`)."""
    from tuning._tune import estimate

    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    try:
        fj.cli.check_fits(estimate(cfg), args, args.max_steps)
    except ValueError as exc:
        mesh = "--mesh" if args.mesh else "--agents"
        raise ValueError(str(exc).replace("`batch`", "--batch / --val-batch").replace("--mesh", mesh)) from None


def run(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        if args.resume:
            out_dir = args.resume
            cfg_path = os.path.join(out_dir, "config.json")
            if not os.path.exists(cfg_path):
                raise ValueError(f"--resume: {out_dir!r} has no config.json (not a tuning run)")
            with open(cfg_path) as fh:
                stored = json.load(fh)
            cfg = TuneConfig.from_json(stored["config"])
            start = stored.get("start")
        else:
            cfg = _config_from_args(args, argv)
            out_dir = args.out or os.path.join("runs", time.strftime("%Y%m%d-%H%M%S"))
            start = args.start
        if cfg.robust:  # the fixed-step simulator's programs compile and run faster (set before JAX starts)
            fj.cli.use_elemental_codegen()
        fj.distributed.initialize_from_args(args)
        main = fj.distributed.is_main()  # process 0 writes every file; the others only compute
        size_up(cfg, args)  # before anything is written
        start_gains = _start_gains(start, cfg)  # before anything is written
        if not args.resume:
            # Batches must divide over the devices (refused here, before anything is written).
            batch_sharding(cfg.batch, "batch (--batch)")
            batch_sharding(cfg.val_batch, "val_batch (--val-batch)")
            if main:
                os.makedirs(out_dir, exist_ok=True)
                with open(os.path.join(out_dir, "config.json"), "w") as fh:
                    json.dump({"config": cfg.to_json(), "start": start}, fh, indent=2)
        fj.resources.on_interrupt(f"interrupted; continue with: python -m tuning.optimize --resume {out_dir}")
        comm, saturation, noise = cfg.setting()
        where = comm.describe() + ("" if saturation is None else f", umax {saturation.umax}")
        where += "" if noise is None else f", noise q {noise.q_std} p {noise.p_std}"
        if cfg.robust:
            where += f", training step <= {cfg.training_dt:g} h"
        if main:
            print(
                f"tuning mesh {'x'.join(map(str, cfg.mesh))} ({cfg.model}), comm {where}, {cfg.steps} steps, "
                f"batch {cfg.batch}, output {out_dir}",
                file=sys.stderr,
            )
        bar = Progress(cfg.steps) if main and args.progress is not False else None
        result = tune(
            cfg,
            out_dir=out_dir,
            resume=bool(args.resume),
            start_gains=start_gains,
            progress=bar,
            memory_limit=args.memory_limit,
            max_steps=args.max_steps,
        )
        if bar is not None:
            bar.close()
        if not main:
            return 0
        write_outputs(out_dir, result, plot=not args.no_plot)
    except KeyboardInterrupt:
        print(f"\ninterrupted; continue with: python -m tuning.optimize --resume {out_dir}", file=sys.stderr)
        return 130
    except (ValueError, OSError, fj.SimulationError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    red = 1 - result.loss_final / result.loss_initial
    if result.stopped == "converged":
        print(
            f"converged after {result.steps_run} steps (training loss fell by <= {cfg.tol:g} relative over "
            f"the last {cfg.window})"
        )
    elif result.stopped == "stalled":
        print(
            f"stalled after {result.steps_run} steps, not converged: no feasible step along the line search "
            "lowered the training loss (the loss rises steeply there, as at the edge of the stable gains)"
        )
    else:
        print(f"stopped at the step limit ({cfg.steps} steps), not converged; more --steps may lower the loss")
    print(
        f"validation loss {result.loss_initial:.6g} -> {result.loss_final:.6g} ({100 * red:.1f} % lower), "
        f"best step {result.best_step}; contractivity margin {result.feasibility.margin:.4g}, "
        f"abscissa {result.feasibility.abscissa:.4g}; wrote {out_dir}/gains.json"
    )
    if result.expected is not None:
        e = result.expected
        if e["best"] is None:
            against = f"no optimum to compare: {e['best_note']}"
        else:
            gap = 100 * (e["final"] / e["best"] - 1)
            against = f"the best identical gains reach {e['best']:.6g}, so these are {gap:.2f} % above the optimum"
        print(f"expected loss (closed form) {e['start']:.6g} -> {e['final']:.6g}; {against}")
    if cfg.robust:
        print(f"in this setting c_N (validation states, worst) {result.c_n_start:.4g} -> {result.c_n_final:.4g}")
    return 0


def main():
    fj.cli.enable_compilation_cache()
    # Ctrl-C or SIGTERM ends the run at once, even inside a compiled step (the checkpoint being
    # written is completed first); --resume continues from the last one.
    with fj.resources.stop_on_signals():
        status = fj.distributed.guard(run)
    fj.distributed.exit(status)


class _CallableModule(type(sys)):
    """``import tuning.optimize`` must not shadow ``tuning.optimize`` the function."""

    def __call__(self, *args, **kwargs):
        from tuning._tune import tune as _tune

        return _tune(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule

if __name__ == "__main__":
    main()
