import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from tuning.montecarlo import rollouts, run, summarize
from tuning.objective import Objective

from .helpers import scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_rollouts_agree_with_simulate_and_objective():
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = sc.initial_states(4, 4)
    res = rollouts(sc.network, sc.gains, q0, p0, 3.0, num_saves=61, rtol=1e-9, atol=1e-9)
    obj = Objective(sc.network, 3.0, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res["loss"], obj.per_sample(sc.gains, jnp.asarray(q0), jnp.asarray(p0)), rtol=1e-7)
    tr = fj.simulate(sc.network, (q0[1], p0[1]), sc.gains, t_final=3.0, num_saves=61, rtol=1e-9, atol=1e-9)
    assert res["c_n"][1] == pytest.approx(fj.amplification(tr), rel=1e-7)
    qe = np.asarray(tr.q_err[-1])
    assert res["final_error"][1] == pytest.approx(np.linalg.norm(qe, axis=1).max(), rel=1e-6)
    s = summarize(res)
    assert s["failed"] == 0 and s["loss_sem"] > 0 and 1.0 <= s["c_n_percentiles"]["50"] <= s["c_n_max"]


def test_fixed_step_rollouts_agree_with_adaptive():
    """The fixed-step RK4 option (and every non-ideal setting) goes through FixedStep:
    in the ideal setting it reproduces the adaptive loss and final errors."""
    sc = scenario((3, 2), "nonlinear")
    q0, p0 = sc.initial_states(4, 4)
    ada = rollouts(sc.network, sc.gains, q0, p0, 3.0, num_saves=61, rtol=1e-9, atol=1e-9)
    fix = rollouts(sc.network, sc.gains, q0, p0, 3.0, fixed_step=fj.FixedStep(sc.network, None, 3.0))
    fine = rollouts(sc.network, sc.gains, q0, p0, 3.0, fixed_step=fj.FixedStep(sc.network, None, 3.0, dt=0.0025))
    np.testing.assert_allclose(fix["loss"], ada["loss"], rtol=2e-5)
    ratio = np.abs(fix["loss"] - ada["loss"]) / np.abs(fine["loss"] - ada["loss"])
    assert np.all((ratio > 10) & (ratio < 22))  # RK4: halving dt divides the error by ~16
    np.testing.assert_allclose(fix["final_error"], ada["final_error"], rtol=1e-5)
    assert np.all(fix["c_n"] >= ada["c_n"] * (1 - 1e-7))  # the sup over the finer step grid
    np.testing.assert_allclose(fix["c_n"], ada["c_n"], rtol=1e-2)


def test_cli_in_a_non_ideal_setting(tmp_path):
    out = tmp_path / "mc"
    argv = ["--mesh", "3x2", "--samples", "4", "--t-final", "2", "--comm", "delayed", "--delay", "0.1"]
    assert run([*argv, "--out", str(out)]) == 0
    data = json.loads((out / "summary.json").read_text())
    assert data["setting"]["comm"] == "delayed" and data["setting"]["delay"] == 0.1
    assert data["integrator"].startswith("fixed-step RK4")
    assert run(["--mesh", "3x2", "--samples", "4", "--dt", "0.01", "--out", str(tmp_path / "x")]) == 2


def test_cli_writes_summary(tmp_path, capsys):
    out = tmp_path / "mc"
    assert run(["--mesh", "3x2", "--samples", "8", "--t-final", "3", "--out", str(out)]) == 0
    data = json.loads((out / "summary.json").read_text())
    for key in ("loss_mean", "loss_sem", "final_error_percentiles", "c_n_percentiles"):
        assert key in data
    assert (out / "montecarlo.png").stat().st_size > 5000
    assert run(["--mesh", "3x2", "--samples", "1"]) == 2
    assert "--samples" in capsys.readouterr().err


SHARD_SCRIPT = """
import json, sys
import jax
import formation_jax as fj
from tuning.montecarlo import rollouts, batch_sharding
sc = fj.paper_sff((3, 2))
q0, p0 = sc.initial_states(9, 8)
res = rollouts(sc.network, sc.gains, q0, p0, 2.0, num_saves=21)
# The tuner's batch gradient (closed-form reverse pass) on the same sharded batch.
from tuning.objective import Objective
from tuning.sharding import shard_batch
obj = Objective(sc.network, 1.0)
val, grad = jax.jit(jax.value_and_grad(obj))(sc.gains, shard_batch(q0), shard_batch(p0))
grad = [float(x) for leaf in jax.tree_util.tree_leaves(grad) for x in leaf.ravel()]
print(json.dumps({"devices": len(jax.devices()), "sharded": batch_sharding(8) is not None,
                  "loss": res["loss"].tolist(), "c_n": res["c_n"].tolist(), "val": float(val), "grad": grad}))
"""


def _shard_run(devices):
    # The session's compile flags (tests/conftest.py) and the device count.
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS=flags)
    out = subprocess.run(
        [sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sharded_batch_equals_one_device():
    one, four = _shard_run(1), _shard_run(4)
    assert one["devices"] == 1 and not one["sharded"]
    assert four["devices"] == 4 and four["sharded"]
    np.testing.assert_allclose(four["loss"], one["loss"], rtol=1e-12)
    np.testing.assert_allclose(four["c_n"], one["c_n"], rtol=1e-12)
    assert four["val"] == pytest.approx(one["val"], rel=1e-12)
    assert np.abs(one["grad"]).max() > 0
    np.testing.assert_allclose(four["grad"], one["grad"], rtol=0, atol=1e-10 * np.abs(one["grad"]).max())
