"""The SAS sweep CLI and robust tuning in a non-ideal setting."""

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import formation_jax as fj
from formation_jax import scalability
from tuning._tune import BARRIER_FRACTION, TRAIN_DT, TuneConfig, _problem, tune
from tuning.optimize import run as optimize_run


def _one_agent_bound(gains, horizon):
    A = fj.closed_loop_matrix(gains)
    return max(np.linalg.norm(scipy.linalg.expm(A * t), 2) for t in np.linspace(0, horizon, 400))


def test_sweep_cli_writes_table_and_plot(tmp_path, capsys):
    out = str(tmp_path / "sas")
    argv = ["--out", out, "--sizes", "16,64", "--modes", "ideal,delayed", "--t-final", "3.0", "--delay", "0.1"]
    assert scalability.run(argv) == 0
    for f in ("scalability.csv", "scalability.json", "scalability.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    with open(os.path.join(out, "scalability.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 2  # graphs x sizes x modes
    assert {r["shape"] for r in rows} == {"16", "64", "4x4", "8x8"}
    bound = _one_agent_bound(fj.paper_gains(), 3.0)
    ideal = [float(r["c_N"]) for r in rows if r["mode"] == "ideal"]
    late = {(r["graph"], int(r["N"])): float(r["c_N"]) for r in rows if r["mode"] == "delayed"}
    assert max(ideal) <= bound * (1 + 1e-6)  # flat in N: never above the one-agent bound
    assert late[("chain", 64)] > 1.5 * late[("chain", 16)] > 2 * bound  # the lag grows with depth
    meta = json.load(open(os.path.join(out, "scalability.json")))
    assert len(meta["rows"]) == 8 and meta["alpha"] == 1.0
    assert "c_N=" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--sizes", "7", "--graphs", "mesh"], "N = 7 is prime"),
        (["--modes", "radio"], "`mode` must be one of"),
        (["--delay", "-1"], "--delay must be a positive number of hours"),
        (["--sizes", "8,x"], "--sizes must be a comma-separated list"),
        (["--alpha", "0"], "--alpha must be > 0"),
        (["--graphs", "ring"], "--graphs entries must be chain or mesh"),
    ],
)
def test_sweep_cli_rejects_bad_input(tmp_path, capsys, argv, msg):
    out = str(tmp_path / "never")
    assert scalability.run(["--out", out, *argv]) == 2
    assert msg in capsys.readouterr().err
    assert not os.path.exists(out)


def test_alpha_scales_the_initial_errors():
    comm = fj.Comm("delayed", delay=0.05)
    a, b = (scalability.sweep(("chain",), (16,), [comm], alpha=s, t_final=0.5)[0] for s in (1.0, 0.5))
    np.testing.assert_allclose(b["peak0"], 0.5 * a["peak0"], rtol=1e-12)


ROBUST = dict(
    mesh=(3, 2), steps=3, batch=2, val_batch=2, horizon=2.0, val_every=3, lr=0.05, comm="estimated", filter_tau=0.05
)


def test_robust_tuning_uses_the_setting():
    cfg = TuneConfig(**ROBUST)
    assert cfg.robust
    prob = _problem(cfg)
    # The robust validation loss is the fixed-step simulator's loss in that setting.
    sc = prob.scenario
    model = fj.FixedStep(sc.network, fj.Comm("estimated", filter_tau=0.05), 2.0)
    q, p = prob.val
    direct = float(jnp.mean(jax.vmap(lambda a, b: model(sc.gains, a, b)["loss"])(q, p)))
    np.testing.assert_allclose(prob.validation_loss(prob.theta0()), direct, rtol=1e-12)
    ideal = _problem(TuneConfig(**{**ROBUST, "comm": "ideal", "filter_tau": None}))
    assert abs(ideal.validation_loss(ideal.theta0()) - direct) > 1e-4  # the setting changes the loss
    # Training runs on the coarser grid (TRAIN_DT), validation on the simulator's.
    assert cfg.training_dt == TRAIN_DT == 0.01
    assert prob.objective.model.plan.dt <= 0.005 < 0.0099 < prob.train_objective.model.plan.dt <= 0.01
    coarse = fj.FixedStep(sc.network, fj.Comm("estimated", filter_tau=0.05), 2.0, dt=TRAIN_DT)
    q, p = prob.train
    train = float(jnp.mean(jax.vmap(lambda a, b: coarse(sc.gains, a, b)["loss"])(q, p)))
    np.testing.assert_allclose(float(prob._v(prob.theta0(), q, p)), train, rtol=1e-12)
    # The barrier's weight: 1/60 of the starting training loss unless given.
    start = float(prob._v(prob.theta0(), q, p))
    assert prob.barrier_weight == pytest.approx(BARRIER_FRACTION * start, rel=1e-12) and 1e-3 < start / 60
    assert _problem(TuneConfig(**ROBUST, barrier=2e-3)).barrier_weight == 2e-3
    assert TuneConfig(**ROBUST, dt=0.002).training_dt == 0.002  # a given --dt is used for both
    assert TuneConfig(**ROBUST, dt=0.002, train_dt=0.004).training_dt == 0.004
    res = tune(cfg)
    assert res.feasibility.ok and res.loss_final <= res.loss_initial
    assert res.c_n_start is not None and res.c_n_final is not None


def test_robust_gradient_reuses_the_line_search_trials_forward_solve(monkeypatch):
    """A robust loss's `value` keeps the forward solve's pullback: `value_and_grad` at the same
    point runs the reverse pass alone and gives one value-and-gradient program's loss and gradient;
    at another point it runs its own forward solve."""
    prob = _problem(TuneConfig(**ROBUST))
    forward = prob._fwd
    calls = []
    monkeypatch.setattr(prob, "_fwd", lambda *a: calls.append(1) or forward(*a))
    th0 = prob.theta0()
    th1 = th0 * 1.01
    value = prob.value(th1)
    loss, grad = prob.value_and_grad(th1)
    assert len(calls) == 1
    ref_loss, ref_grad = prob._vg(th1, *prob.train)
    b, gb = prob._barrier_vg(np.asarray(th1))
    np.testing.assert_allclose(float(loss), float(ref_loss) + float(b), rtol=1e-14)
    assert float(loss) == value
    np.testing.assert_allclose(np.asarray(grad), np.asarray(ref_grad) + np.asarray(gb), rtol=1e-12, atol=0)
    prob.value(th0)  # the last trial is another point: its pullback must not serve th1
    loss2, grad2 = prob.value_and_grad(th1)
    assert len(calls) == 3
    np.testing.assert_array_equal(np.asarray(grad2), np.asarray(grad))
    assert float(loss2) == float(loss)
    prob.value(th0)
    assert prob._pending is not None
    prob.release()  # what `tune` calls when its steps end (a refused last step leaves a trial's)
    assert prob._pending is None


def test_robust_config_errors_name_the_flag(capsys):
    with pytest.raises(ValueError, match="--delay must be a positive number of hours with --comm 'delayed'"):
        TuneConfig(comm="delayed")
    assert optimize_run(["--comm", "sampled", "--out", "/nonexistent/never"]) == 2
    assert "--sample-period must be a positive" in capsys.readouterr().err
    delayed = ["--comm", "delayed", "--delay", "0.05", "--out", "/nonexistent/never"]
    assert optimize_run([*delayed, "--train-dt", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "`train_dt` (--train-dt) must be a positive number of hours, got -1.0" in err
    assert optimize_run([*delayed, "--barrier", "-0.5"]) == 2
    assert "`barrier` (--barrier) must be a number >= 0, got -0.5" in capsys.readouterr().err


@pytest.mark.slow  # ~80 s: 20 robust steps, then a chain of 128 under the same setting
def test_robust_tuning_lowers_amplification_in_its_setting():
    """Tuned with estimated accelerations, the gains lower c_N on a longer chain under the same
    setting than the paper gains do (they cannot bring the link gain below 1, see notebook 02)."""
    res = tune(TuneConfig(mesh=(4, 4), steps=20, comm="estimated", filter_tau=0.05, val_every=5))
    assert res.loss_final < res.loss_initial
    est = [scalability.mode_comm("estimated")]
    paper, tuned = (
        scalability.sweep(("chain",), (128,), est, gains=g)[0]["c_N"] for g in (fj.paper_gains(), res.gains)
    )
    assert tuned < 0.8 * paper
