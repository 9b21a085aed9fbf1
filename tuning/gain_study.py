"""Where the network matters: shared, per-agent and field gains tuned off the ideal network.

``python -m tuning.gain_study [--settings delayed estimated] [--kinds shared per_agent field]``

Each gain kind is tuned with `tuning.tune` (the defaults of ``python -m tuning.optimize --agents
64``: 8 x 8 mesh, until converged) in one setting, then evaluated without retuning in the same
setting on fresh initial states, at 64 agents and at 4096 (64 x 64):

* shared gains as they are;
* a gain field (``field``, degree 1) by its polynomial evaluated at the big mesh's coordinates z;
* per-agent gains by the agent of the 8 x 8 mesh nearest in z (every big agent takes the gains of
  the small agent nearest to it in the mesh coordinate).

The paper's gains are the baseline.  Writes one CSV row per (setting, gains) to ``--out``
(``docs/gain_study.csv``): the tuner's validation loss, the loss at 64 and 4096 agents on fresh
states (mean over ``--eval-batch`` states), the worst c_N there, the loss of a run that starts
exactly on the reference (``lag_loss``: what the link alone costs, with no initial error to
remove), and the tuning run's steps and seconds.  With ``--gains-dir DIR`` each tuned run's
gains.json is kept in ``DIR/<setting>-<kind>/``.  Takes about 22 minutes on two cores.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import jax
import numpy as np

import formation_jax as fj

from . import params
from ._tune import TuneConfig, tune
from .optimize import write_outputs

__all__ = ["SETTINGS", "KINDS", "transfer", "evaluate", "lag_loss", "study"]

#: The settings studied: TuneConfig fields by name.
SETTINGS = {
    "delayed": dict(comm="delayed", delay=0.05),
    "estimated": dict(comm="estimated", filter_tau=0.05),
}
#: The gain kinds tuned (``--gains-kind``).
KINDS = ("shared", "per_agent", "field")
FIELDS = (
    "setting",
    "gains",
    "stopped",
    "steps",
    "tune_s",
    "val_loss_64",
    "loss_64",
    "c_N_64",
    "loss_4096",
    "c_N_4096",
    "lag_loss_64",
    "lag_loss_4096",
)
EVAL_SEED = 777  # fresh initial states: neither the tuner's training (0) nor validation (10000) seeds


def transfer(result, big: fj.Scenario) -> fj.Gains:
    """The gains of a tuning ``result`` on the (larger) mesh of ``big``, without retuning."""
    cfg = result.config
    g = result.gains
    if cfg.gains_kind == "shared":
        return g
    if cfg.gains_kind == "field":
        return params.field(big.graph, cfg.field_degree, big.network.n).gains(result.theta)
    z_small = result.scenario.graph.coordinates()
    z_big = big.graph.coordinates()
    nearest = np.argmin(((z_big[:, None, :] - z_small[None, :, :]) ** 2).sum(-1), axis=1)
    return fj.Gains(*(np.asarray(getattr(g, k))[nearest] for k in ("K", "Jbar", "Rbar")))


def evaluate(scenario: fj.Scenario, gains: fj.Gains, setting: dict, batch: int) -> dict:
    """``gains`` on ``scenario`` in ``setting`` (the fixed-step simulator, `formation_jax.FixedStep`):
    the mean loss and worst c_N over ``batch`` fresh states, and the loss from the reference itself
    (no initial perturbation), keys ``loss``, ``c_N``, ``lag_loss``."""
    comm, saturation, noise = TuneConfig(**setting).setting()
    model = fj.FixedStep(scenario.network, comm, scenario.t_final, saturation=saturation, noise=noise)
    q0, p0 = scenario.initial_states(EVAL_SEED, batch)
    q_ref, p_ref = scenario.reference_state(0.0)
    run = jax.jit(jax.vmap(lambda q, p: model(gains, q, p), in_axes=(0, 0)))
    out = run(np.concatenate([q0, q_ref[None]]), np.concatenate([p0, p_ref[None]]))
    loss, c_n = np.asarray(out["loss"]), np.asarray(out["c_N"])
    return dict(loss=float(loss[:-1].mean()), c_N=float(c_n[:-1].max()), lag_loss=float(loss[-1]))


def lag_loss(scenario: fj.Scenario, delay: float, num: int = 4001) -> float:
    """The position part of the loss of the lagged reference itself, which no gains remove.

    With delayed links (``delay`` H) a follower's desired position is the mean of what its
    predecessors sent H ago, so an agent at depth d (`formation_jax.Graph.levels`) whose
    predecessors all hold their own lagged references is at q_r(t - d H) + f_i, and at
    q_r(0) + f_i while t < d H (before t = 0 nothing was sent).  Its position error is then
    q_r(max(t - d H, 0)) - q_r(t), whatever the gains, and this returns

        (1 / (N T)) int_0^T sum_i |q_r(max(t - d_i H, 0)) - q_r(t)|^2 dt

    (trapezoid on ``num`` points, the horizon T of ``scenario``).  It needs every follower's
    predecessors one level above it (chains and directed meshes: every path from the leader has
    the same length); the control part of the loss (rho |u - u_ff|^2) is not included.
    """
    g = scenario.graph
    levels = np.asarray(g.levels)
    if int(g.leaders.sum()) != 1 or np.any(levels[g.src] != levels[g.dst] - 1):
        raise ValueError("`scenario` must have one leader and every follower's predecessors one level above it")
    if not delay > 0:
        raise ValueError(f"`delay` must be > 0 hours, got {delay!r}")
    T = scenario.t_final
    t = np.linspace(0.0, T, int(num))
    q_r = jax.jit(jax.vmap(lambda s: scenario.network.leader_state(s)[0]))
    now = np.asarray(q_r(t))
    total = 0.0
    for d, count in zip(*np.unique(levels, return_counts=True)):
        lagged = np.asarray(q_r(np.maximum(t - d * float(delay), 0.0)))
        total += count * np.trapezoid(np.sum((lagged - now) ** 2, axis=-1), t)
    return float(total / (levels.size * T))


def study(settings=tuple(SETTINGS), kinds=KINDS, eval_batch=4, gains_dir=None, log=print) -> list[dict]:
    """The rows of the study (FIELDS), the paper's gains first in each setting."""
    rows = []
    small, big = fj.paper_sff((8, 8)), fj.paper_sff((64, 64))
    for name in settings:
        setting = SETTINGS[name]
        runs = [("paper", small.gains, big.gains, float("nan"), 0, "-", 0.0)]
        for kind in kinds:
            cfg = TuneConfig(gains_kind=kind, **setting)
            t = time.perf_counter()
            out_dir = None if gains_dir is None else os.path.join(gains_dir, f"{name}-{kind}")
            if out_dir is not None:
                os.makedirs(out_dir, exist_ok=True)
            res = tune(cfg, out_dir=out_dir)
            tune_s = time.perf_counter() - t
            if out_dir is not None:
                write_outputs(out_dir, res, plot=False)
            runs.append((kind, res.gains, transfer(res, big), res.loss_final, res.steps_run, res.stopped, tune_s))
            log(f"{name} {kind}: {res.stopped} after {res.steps_run} steps, {tune_s:.0f} s")
        for kind, g_small, g_big, val, steps, stopped, tune_s in runs:
            a, b = evaluate(small, g_small, setting, eval_batch), evaluate(big, g_big, setting, eval_batch)
            row = dict(setting=name, gains=kind, stopped=stopped, steps=steps, tune_s=round(tune_s, 1),
                       val_loss_64=val, loss_64=a["loss"], c_N_64=a["c_N"], loss_4096=b["loss"], c_N_4096=b["c_N"],
                       lag_loss_64=a["lag_loss"], lag_loss_4096=b["lag_loss"])  # fmt: skip
            log(", ".join(f"{k} {v}" for k, v in row.items()))
            rows.append(row)
    return rows


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tuning.gain_study", description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    ap.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS))
    ap.add_argument("--eval-batch", type=int, default=4, help="fresh initial states per evaluation")
    ap.add_argument("--out", default=os.path.join("docs", "gain_study.csv"))
    ap.add_argument("--gains-dir", help="keep each tuned run's gains.json in DIR/<setting>-<kind>/")
    return ap


def run(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.eval_batch < 1:
        print(f"error: --eval-batch must be >= 1, got {args.eval_batch}", file=sys.stderr)
        return 2
    rows = study(
        args.settings,
        args.kinds,
        eval_batch=args.eval_batch,
        gains_dir=args.gains_dir,
        log=lambda s: print(s, file=sys.stderr),
    )
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {args.out}")
    return 0


def main():
    fj.cli.use_elemental_codegen()  # every setting studied runs on the fixed-step simulator
    fj.cli.enable_compilation_cache()
    sys.exit(run())


if __name__ == "__main__":
    main()
