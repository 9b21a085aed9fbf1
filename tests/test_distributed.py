"""Runs over several real processes (JAX's distributed runtime on localhost, CPU collectives).

Every test starts separate Python processes, as a cluster launcher would: one coordinator
(process 0) and its peers, each with its own CPU device.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A process that SIGKILLs itself right after its first tuning step, as a crashed host would.
DIE_AFTER_ONE_STEP = """
import functools, os, signal, sys
import tuning._tune, tuning.optimize
real = tuning._tune.tune
def tune(*args, **kwargs):
    real(*args, stop_after=1, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)
tuning.optimize.tune = tune
sys.argv = ["tuning.optimize", *sys.argv[1:]]
tuning.optimize.main()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # One CPU device per process (no device count), with the session's compile flags (tests/conftest.py).
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    return env


def _start(args, script=None):
    cmd = [sys.executable, "-c", script, *args] if script else [sys.executable, "-m", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)


def _wait(procs, timeout=600):
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=timeout)
        out.append((p.returncode, stdout, stderr))
    return out


def _flags(port, k, n=2):
    return ["--coordinator", f"localhost:{port}", "--num-processes", str(n), "--process-id", str(k)]


def test_monte_carlo_on_two_processes_equals_one(tmp_path):
    # 9 samples in chunks of 4: the last chunk (1 sample) is padded to the 2 devices and cut back.
    # The two processes pick their chunk from memory limits that allow 4 and 6 samples: they must
    # agree on the smaller (each integrates the same chunks, or the collectives would not match).
    from tuning.montecarlo import estimate

    common = ["tuning.montecarlo", "--mesh", "2x2", "--samples", "9", "--t-final", "2", "--num-saves", "11"]
    est = estimate(4, 3, 11, network=False)
    per = sum(est.parts[k][0] for k in est.per_sample)
    limits = {1: f"{est.total - per + 4.5 * per:.0f}B", 0: f"{est.total - per + 6.5 * per:.0f}B"}
    port = _free_port()
    procs = [
        _start([*common, "--memory-limit", limits[k], "--out", str(tmp_path / f"two{k}"), *_flags(port, k)])
        for k in (1, 0)
    ]
    one = _start([*common, "--chunk", "4", "--out", str(tmp_path / "one")])
    (rc1, _, err1), (rc0, out0, err0), (rc, _, err) = _wait([*procs, one])
    assert rc == 0, err
    assert rc0 == 0 and rc1 == 0, err0 + err1
    assert not (tmp_path / "two1").exists()  # only process 0 writes
    single = json.loads((tmp_path / "one" / "summary.json").read_text())
    double = json.loads((tmp_path / "two0" / "summary.json").read_text())
    assert single["devices"] == 1 and double["devices"] == 2 and double["processes"] == 2
    assert double["samples"] == single["samples"] == 9 and double["failed"] == 0
    assert double["chunk"] == single["chunk"] == 4
    assert double["loss_mean"] == pytest.approx(single["loss_mean"], rel=1e-9)
    assert double["loss_sem"] == pytest.approx(single["loss_sem"], rel=1e-9)
    assert double["c_n_max"] == pytest.approx(single["c_n_max"], rel=1e-9)
    assert "2 device(s)" in out0


def test_sweep_on_two_processes_equals_one(tmp_path):
    """The SAS sweep deals its runs out over the processes and gathers every row back."""
    common = ["formation_jax.scalability", "--graphs", "chain,mesh", "--sizes", "4", "--modes", "ideal,delayed"]
    common += ["--t-final", "0.5"]
    port = _free_port()
    procs = [_start([*common, "--out", str(tmp_path / f"two{k}"), *_flags(port, k)]) for k in (1, 0)]
    one = _start([*common, "--out", str(tmp_path / "one")])
    (rc1, out1, err1), (rc0, out0, err0), (rc, _, err) = _wait([*procs, one])
    assert rc == 0, err
    assert rc0 == 0 and rc1 == 0, err0 + err1
    assert not (tmp_path / "two1").exists()
    assert out0.count("c_N=") == 2 and out1.count("c_N=") == 2  # each process ran two of the four
    single = json.loads((tmp_path / "one" / "scalability.json").read_text())["rows"]
    double = json.loads((tmp_path / "two0" / "scalability.json").read_text())["rows"]
    assert [(r["graph"], r["setting"]) for r in double] == [(r["graph"], r["setting"]) for r in single]
    for a, b in zip(single, double):
        for key in ("c_N", "peak", "peak0", "final"):
            assert b[key] == pytest.approx(a[key], rel=1e-12), (a, b)


@pytest.mark.slow  # about 90 s of three tuning processes: `python -m pytest -m slow`
def test_tuning_on_two_processes_survives_a_dead_process_and_resumes(tmp_path):
    """Two processes tune; process 1 dies after the first step.  Process 0 then fails at the next
    collective and exits non-zero, leaving no gains.json; resumed on two processes, the run ends
    with the gains of an uninterrupted single-process run."""
    common = ["--mesh", "2x2", "--steps", "2", "--batch", "2", "--val-batch", "2", "--horizon", "1", "--no-plot"]
    common += ["--distributed-timeout", "10"]
    one = _start(["tuning.optimize", *common, "--out", str(tmp_path / "one")])
    run = tmp_path / "two"
    port = _free_port()
    dying = _start([*common, "--out", str(tmp_path / "unused"), *_flags(port, 1)], script=DIE_AFTER_ONE_STEP)
    main = _start(["tuning.optimize", *common, "--out", str(run), *_flags(port, 0)])
    t0 = time.monotonic()
    (rc1, _, _), (rc0, _, err0) = _wait([dying, main])
    assert rc1 == -signal.SIGKILL
    assert rc0 not in (0, -signal.SIGKILL), err0  # failed by itself, not killed
    # Within the 10 s timeout of the dead peer, compile included; not hung.  The bound leaves room
    # for a loaded machine (129 s beside another slow test in a slow spell).
    assert time.monotonic() - t0 < 300
    assert err0.strip().splitlines()[-1].startswith("error: "), err0[-2000:]  # one line of its own
    assert (run / "checkpoint.npz").exists() and not (run / "gains.json").exists()
    assert not (tmp_path / "unused").exists()
    port = _free_port()
    again = ["tuning.optimize", "--resume", str(run), "--distributed-timeout", "10"]
    procs = [_start([*again, *_flags(port, k)]) for k in (1, 0)]
    (rc1, _, err1), (rc0, _, err0), (rc, _, err) = _wait([*procs, one])
    assert rc == 0, err
    assert rc0 == 0 and rc1 == 0, err0 + err1
    resumed = json.loads((run / "gains.json").read_text())
    single = json.loads((tmp_path / "one" / "gains.json").read_text())
    for key in ("K", "Jbar", "Rbar"):
        np.testing.assert_allclose(resumed[key], single[key], rtol=1e-9, atol=1e-12)
    assert resumed["loss_final"] == pytest.approx(single["loss_final"], rel=1e-9)
    history = (run / "history.csv").read_text().strip().splitlines()
    assert len(history) == 1 + 3  # header, step 0 and the two steps


def test_unreachable_coordinator_fails_in_one_line_after_the_timeout(tmp_path):
    port = _free_port()  # nobody serves it
    t0 = time.monotonic()
    proc = _start(
        ["tuning.montecarlo", "--mesh", "2x2", "--samples", "4", "--out", str(tmp_path / "mc"), *_flags(port, 1)]
        + ["--distributed-timeout", "3"]
    )
    ((rc, out, err),) = _wait([proc], timeout=120)
    elapsed = time.monotonic() - t0
    assert rc == 1, err
    assert err.strip().count("\n") == 0 and "--distributed-timeout" in err and f"localhost:{port}" in err, err
    assert 3 <= elapsed < 60
    assert not (tmp_path / "mc").exists()


@pytest.mark.parametrize(
    "flags, word",
    [
        (["--coordinator", "localhost:1234"], "--num-processes, --process-id must be given"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "--coordinator must be HOST:PORT"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "--process-id must be in 0..1"),
        (["--distributed-timeout", "0"], "--distributed-timeout must be a positive"),
    ],
)
def test_bad_distributed_flags_are_one_line_errors(flags, word, capsys, tmp_path):
    from formation_jax.scalability import run as sweep_run
    from tuning.montecarlo import run as mc_run
    from tuning.optimize import run as tune_run

    for run, extra in ((mc_run, []), (tune_run, []), (sweep_run, ["--out", str(tmp_path / "s")])):
        assert run([*extra, *flags]) == 2
        err = capsys.readouterr().err
        assert err.strip().count("\n") == 0 and word in err, err
    assert not (tmp_path / "s").exists()


AGENT_SHARDS = """
import json
import jax
import numpy as np
import formation_jax as fj

out = {"devices": len(jax.devices())}
for name, comm in (("ideal", None), ("delayed", fj.Comm("delayed", delay=0.05))):
    sc = fj.paper_sff((8, 8))
    x0 = sc.initial_state(3)
    kw = dict(t_final=2.0, num_saves=11, comm=comm)
    one = fj.simulate(sc.network, x0, sc.gains, **kw)
    net, xs = fj.shard_agents(sc.network, x0)
    many = fj.simulate(net, xs, sc.gains, **kw)
    scale = np.abs(np.asarray(one.q)).max()
    out[name] = {
        "q": float(np.abs(np.asarray(many.q) - np.asarray(one.q)).max() / scale),
        "p": float(np.abs(np.asarray(many.p) - np.asarray(one.p)).max() / np.abs(np.asarray(one.p)).max()),
        "input_devices": len(xs[0].sharding.device_set),
        "output_devices": len(many.q.sharding.device_set),
        "output_replicated": bool(many.q.sharding.is_fully_replicated),
    }
print(json.dumps(out))
"""


def test_one_formation_sharded_over_four_devices_equals_one_device():
    env = _env()
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
    res = subprocess.run(
        [sys.executable, "-c", AGENT_SHARDS], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    for name in ("ideal", "delayed"):
        r = out[name]
        assert r["input_devices"] == 4 and r["output_devices"] == 4 and not r["output_replicated"], r
        assert r["q"] < 1e-12 and r["p"] < 1e-12, r


def test_cluster_launchers_are_detected_and_a_plain_run_is_not(monkeypatch):
    from formation_jax import distributed

    for key in list(os.environ):
        if key.startswith(("SLURM_", "OMPI_", "JAX_COORDINATOR")):
            monkeypatch.delenv(key)
    assert not distributed._launched_by_cluster()
    assert distributed.initialize() is False and not distributed.is_active()  # a plain run: no runtime
    slurm = dict(SLURM_JOB_ID="7", SLURM_STEP_NODELIST="n[1-2]", SLURM_PROCID="0", SLURM_LOCALID="0")
    for key, value in slurm.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert not distributed._launched_by_cluster()  # srun with one task
    monkeypatch.setenv("SLURM_NTASKS", "2")
    assert distributed._launched_by_cluster()
    for key in (*slurm, "SLURM_NTASKS"):
        monkeypatch.delenv(key)
    monkeypatch.setenv("OMPI_MCA_orte_hnp_uri", "123.0;tcp://10.0.0.1:1234")
    monkeypatch.setenv("OMPI_COMM_WORLD_SIZE", "4")
    assert distributed._launched_by_cluster()
    monkeypatch.delenv("OMPI_MCA_orte_hnp_uri")
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "host0:1234")
    assert distributed._launched_by_cluster()


def test_uneven_tuning_batch_is_refused_not_left_unsharded(tmp_path):
    env = _env()
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
    res = subprocess.run(
        [sys.executable, "-m", "tuning.optimize", "--mesh", "2x2", "--batch", "3", "--out", str(tmp_path / "t")],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()[-1]
    assert err.startswith("error: ") and "--batch" in err and "multiple of the 2 devices" in err, res.stderr
    assert not (tmp_path / "t").exists()  # refused before anything was written


@pytest.mark.slow  # about 70 s: a tuning process and the same loss compiled here
def test_tuning_with_its_batch_over_two_devices_runs_and_equals_one_device(tmp_path):
    """The tuner's batch sharded over two CPU devices of one process: the first step's training
    loss (batch mean plus the contractivity barrier) equals the one-device value.  The barrier's
    gradient inside the sharded program never returned; it now runs in a program of its own."""
    from tuning._tune import Problem, TuneConfig

    env = _env()
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
    args = ["--mesh", "2x2", "--steps", "1", "--batch", "2", "--val-batch", "2", "--horizon", "0.5", "--no-plot"]
    res = subprocess.run(
        [sys.executable, "-m", "tuning.optimize", *args, "--out", str(tmp_path / "t")],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    rows = (tmp_path / "t" / "history.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    first = dict(zip(header, rows[1].split(",")))
    prob = Problem(TuneConfig(mesh=(2, 2), steps=1, batch=2, val_batch=2, horizon=0.5))
    loss, _ = prob.value_and_grad(prob.theta0())
    assert float(first["loss"]) == pytest.approx(float(loss), rel=1e-12)
    assert (tmp_path / "t" / "gains.json").exists()
