"""Runs sized before they start (issue: refusals, chunking, progress, Ctrl-C).

One test per row of the issue's table, made fast with small limits given through the flags;
the chunked Monte Carlo equals the unchunked one; Ctrl-C is sent to real processes.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import formation_jax as fj
from formation_jax import _budget
from formation_jax.simulate import run as simulate_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _one_line_error(capsys, rc, *words):
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


# -- sizing: the rows of the table ----------------------------------------------------------
def test_a_mesh_too_big_for_memory_is_refused_naming_the_mesh(tmp_path, capsys):
    out = tmp_path / "out.npz"
    rc = simulate_run(["--mesh", "100000x100000", "--out", str(out)])
    err = _one_line_error(capsys, rc, "--mesh", "more than", "available", "--memory-limit")
    assert "TiB" in err
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "flags, named",
    [
        (("--comm", "delayed", "--delay", "1e-9"), "--delay"),  # the step is capped at delay / 5
        (("--comm", "delayed", "--delay", "0.05", "--dt", "1e-9"), "--dt"),
        (("--drop-prob", "0.1", "--packet-period", "1e-9"), "--packet-period"),
        (("--comm", "sampled", "--sample-period", "1e-9"), "--sample-period"),
        (("--comm", "delayed", "--delay", "0.05", "--dt", "1e-5", "--max-steps", "1000"), "--dt"),
    ],
)
def test_a_fixed_step_run_over_the_step_budget_is_refused(tmp_path, capsys, flags, named):
    out = tmp_path / "out.npz"
    rc = simulate_run(["--mesh", "3x2", "--out", str(out), *flags])
    _one_line_error(capsys, rc, named, "step budget", "--max-steps")
    assert os.listdir(tmp_path) == []


def test_a_delay_buffer_too_big_is_refused_naming_delay_and_dt(tmp_path, capsys):
    # With the step budget raised, the 5e6-slot delay buffer of dt = 1e-8 (0.7 GiB, counted twice)
    # is what does not fit in 1 GiB.
    rc = simulate_run(
        ["--mesh", "3x2", "--comm", "delayed", "--delay", "0.05", "--dt", "1e-8", "--t-final", "1e-4",
         "--max-steps", str(10**12), "--memory-limit", "1GiB", "--num-saves", "2"]
    )  # fmt: skip
    _one_line_error(capsys, rc, "--delay / --dt", "delay buffer", "of --memory-limit")


def test_too_many_saves_are_refused_naming_num_saves(tmp_path, capsys):
    rc = simulate_run(["--mesh", "300x300", "--num-saves", "100000", "--out", str(tmp_path / "o.npz")])
    _one_line_error(capsys, rc, "--num-saves", "saves")
    # and under a small --memory-limit, a run that fits the machine is refused the same way
    rc = simulate_run(["--mesh", "64x64", "--num-saves", "1001", "--memory-limit", "400MiB"])
    _one_line_error(capsys, rc, "--num-saves", "of --memory-limit")
    rc = simulate_run(["--mesh", "3x2", "--memory-limit", "lots"])
    _one_line_error(capsys, rc, "--memory-limit", "'lots'")
    assert os.listdir(tmp_path) == []


def test_the_python_api_raises_the_same_errors():
    sc = fj.paper_sff((3, 2))
    x0 = sc.initial_state(0)
    with pytest.raises(ValueError, match=r"^`num_saves`: the run needs about .* more than the 1 MiB of `memory_limit`"):
        fj.simulate(sc.network, x0, sc.gains, num_saves=100_000, memory_limit="1MiB")
    with pytest.raises(ValueError, match=r"^`delay`: this fixed-step run takes 5\.9\d*e\+10 steps"):
        fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("delayed", delay=1e-9))
    with pytest.raises(ValueError, match=r"^`dt`: .* more than the step budget of 100"):
        fj.simulate(sc.network, x0, sc.gains, comm=fj.Comm("delayed", delay=0.05), max_steps=100)
    with pytest.raises(ValueError, match="`max_steps` must be a positive integer"):
        fj.simulate(sc.network, x0, sc.gains, max_steps=0)


def test_memory_sizes_parse_and_print():
    assert _budget.parse_memory(8) == 8 * 2**30
    assert _budget.parse_memory("500MiB") == 500 * 2**20
    assert _budget.parse_memory("2.5g") == int(2.5 * 2**30)
    assert _budget.parse_memory("4096B") == 4096
    for bad in ("-1", "0", "lots", True, "5 parsecs"):
        with pytest.raises(ValueError, match="memory_limit"):
            _budget.parse_memory(bad)
    assert _budget.format_bytes(74.5 * 2**30) == "74.5 GiB"
    assert 0 < _budget.available_memory() < 2**50


def test_the_sweep_and_the_tuner_are_sized_before_anything_is_written(tmp_path, capsys):
    from formation_jax.scalability import run as sweep_run
    from tuning.optimize import run as tune_run

    out = tmp_path / "sweep"
    rc = sweep_run(["--out", str(out), "--sizes", "8", "--modes", "delayed", "--delay", "1e-9"])
    _one_line_error(capsys, rc, "--delay", "step budget")
    rc = sweep_run(["--out", str(out), "--sizes", "8,1000000000", "--modes", "ideal"])
    _one_line_error(capsys, rc, "--sizes", "more than")
    assert not out.exists()
    out = tmp_path / "tune"
    rc = tune_run(["--agents", "64", "--comm", "delayed", "--delay", "1e-9", "--out", str(out)])
    _one_line_error(capsys, rc, "--delay", "step budget")
    rc = tune_run(
        ["--agents", "64", "--comm", "delayed", "--delay", "0.05", "--memory-limit", "400MiB", "--out", str(out)]
    )
    _one_line_error(capsys, rc, "--batch / --val-batch", "gradient checkpoints", "of --memory-limit")
    assert not out.exists()


# -- Monte Carlo: chunked draws, chunks that fit ---------------------------------------------
def test_initial_states_drawn_chunk_by_chunk_equal_the_whole_batch():
    sc = fj.paper_sff((3, 2))
    q, p = sc.initial_states(5, 11)
    rng = np.random.default_rng(5)  # docs/model.md: all position draws, then all momentum draws
    q_ref, p_ref = sc.reference_state(0.0)
    np.testing.assert_array_equal(q, q_ref + rng.uniform(-1, 1, size=(11, 6, 3)))
    np.testing.assert_array_equal(p, p_ref + rng.uniform(-0.5, 0.5, size=(11, 6, 3)))
    for start, count in ((0, 4), (4, 4), (8, 3), (10, 1)):
        qc, pc = sc.initial_states(5, 11, start=start, count=count)
        np.testing.assert_array_equal(qc, q[start : start + count])
        np.testing.assert_array_equal(pc, p[start : start + count])
    with pytest.raises(ValueError, match="`start`, `count`"):
        sc.initial_states(5, 11, start=9, count=3)


def test_a_monte_carlo_that_does_not_fit_chunks_itself_and_gives_the_same_numbers():
    from tuning.montecarlo import estimate, pick_chunk, rollouts

    sc = fj.paper_sff((4, 4))
    B, T = 12, 2.0
    est = estimate(16, 3, 21, network=False)
    per = sum(est.parts[k][0] for k in est.per_sample)
    fixed = est.total - per
    limit = f"{fixed + 6.5 * per:.0f}B"  # room for 6 samples at once
    assert pick_chunk(est, B, "auto", limit) == 6
    assert pick_chunk(est, B, "auto", "8GiB") == B
    with pytest.raises(ValueError, match=r"^`chunk`: 10 samples at once need more than .* at most 6"):
        pick_chunk(est, B, 10, limit)
    assert pick_chunk(est, B, 4, limit) == 4 and pick_chunk(est, B, None, "8GiB") == B
    with pytest.raises(ValueError, match="`net`: one sample"):
        pick_chunk(est, B, "auto", f"{fixed + 0.5 * per:.0f}B")

    def draw(s, c):
        return sc.initial_states(1, B, start=s, count=c)

    whole = rollouts(sc.network, sc.gains, *sc.initial_states(1, B), T, num_saves=21, chunk=None)
    chunked = rollouts(sc.network, sc.gains, None, None, T, num_saves=21, draw=draw, num_samples=B, memory_limit=limit)
    for k in ("loss", "c_n", "final_error", "steps"):
        np.testing.assert_allclose(chunked[k], whole[k], rtol=1e-12, atol=0)


def test_the_monte_carlo_cli_refuses_a_chunk_that_does_not_fit(tmp_path, capsys):
    from tuning.montecarlo import rollouts
    from tuning.montecarlo import run as mc_run

    out = tmp_path / "mc"
    rc = mc_run(["--agents", "16", "--samples", "8", "--comm", "delayed", "--delay", "1e-9", "--out", str(out)])
    _one_line_error(capsys, rc, "--delay", "step budget", "--max-steps")
    rc = mc_run(
        [
            "--agents",
            "16",
            "--samples",
            "8",
            "--drop-prob",
            "0.1",
            "--dt",
            "1e-5",
            "--max-steps",
            "100",
            "--out",
            str(out),
        ]
    )
    _one_line_error(capsys, rc, "--dt", "step budget of 100")
    sc = fj.paper_sff((4, 4))
    with pytest.raises(ValueError, match="^`delay`: this fixed-step run takes"):
        fj.FixedStep(sc.network, fj.Comm("delayed", delay=1e-9))
    model = fj.FixedStep(sc.network, fj.Comm("delayed", delay=1e-9), max_steps=10**11)
    with pytest.raises(ValueError, match="^`delay`: this fixed-step run takes"):
        rollouts(sc.network, sc.gains, *sc.initial_states(0, 2), 1.0, fixed_step=model)
    with pytest.raises(ValueError, match="^`delay` / `dt`: the run needs about"):
        fj.FixedStep(sc.network, fj.Comm("delayed", delay=1.0), dt=1e-6, max_steps=10**8, memory_limit="400MiB")
    rc = mc_run(["--agents", "16", "--samples", "8", "--chunk", "0", "--out", str(out)])
    _one_line_error(capsys, rc, "--chunk", "'0'")
    rc = mc_run(["--agents", "16", "--samples", "8", "--memory-limit", "lots", "--out", str(out)])
    _one_line_error(capsys, rc, "--memory-limit must be a size", "'lots'")
    rc = mc_run(["--agents", "65536", "--samples", "8", "--memory-limit", "400MiB", "--out", str(out)])
    _one_line_error(capsys, rc, "--agents", "of --memory-limit")
    assert not out.exists()


# -- progress and Ctrl-C, in real processes ------------------------------------------------
def _start(module, *args):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT
    )


def _interrupt_when(proc, marker: bytes, timeout=240):
    """Read stderr until ``marker`` shows (the run is computing), send SIGINT; returns (rc, seconds
    from the signal to the exit, stderr)."""
    os.set_blocking(proc.stderr.fileno(), False)
    seen = b""
    t_end = time.monotonic() + timeout
    while marker not in seen:
        if proc.poll() is not None or time.monotonic() > t_end:
            proc.kill()
            raise AssertionError(f"the run ended or stalled before {marker!r}: {seen.decode(errors='replace')}")
        chunk = proc.stderr.read()
        seen += chunk or b""
        time.sleep(0.05)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=30)
    waited = time.monotonic() - t0
    os.set_blocking(proc.stderr.fileno(), True)
    seen += proc.stderr.read()
    return rc, waited, seen.decode(errors="replace")


def _last_line(text):
    return text.replace("\r", "\n").strip().splitlines()[-1]


def test_ctrl_c_stops_a_simulation_at_once_and_writes_nothing(tmp_path):
    out = tmp_path / "out.npz"
    # about 20 s of work: 64x64 agents, 24000 steps of dt = 5e-4 h
    proc = _start(
        "formation_jax.simulate", "--mesh", "64x64", "--comm", "delayed", "--delay", "0.05", "--dt", "5e-4",
        "--num-saves", "201", "--out", str(out), "--progress",
    )  # fmt: skip
    rc, waited, err = _interrupt_when(proc, b"left")
    assert rc == 130, err
    assert waited < 3.0, waited
    assert "% " in err and "left" in err  # the progress bar with the time left
    assert _last_line(err) == "interrupted: stopped before the end, nothing written"
    assert os.listdir(tmp_path) == []


def test_progress_of_a_simulation_reaches_the_end(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "formation_jax.simulate", "--mesh", "4x4", "--comm", "delayed", "--delay", "0.05",
         "--num-saves", "101", "--progress"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    bars = [b for b in res.stderr.replace("\r", "\n").splitlines() if "elapsed" in b]
    assert bars and "100.0 %" in bars[-1] and "0:00 left" in bars[-1], res.stderr
    fractions = [float(b.split("]")[1].split("%")[0]) for b in bars]
    assert fractions == sorted(fractions)
    # without --progress (and stderr not a terminal) nothing but the result is printed
    quiet = subprocess.run(
        [sys.executable, "-m", "formation_jax.simulate", "--mesh", "3x2", "--num-saves", "11"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert quiet.returncode == 0 and "elapsed" not in quiet.stderr


@pytest.mark.slow
def test_ctrl_c_stops_a_monte_carlo_a_sweep_and_a_tuner(tmp_path):
    mc = tmp_path / "mc"
    proc = _start(
        "tuning.montecarlo", "--agents", "1024", "--samples", "4096", "--chunk", "32", "--out", str(mc), "--progress"
    )
    rc, waited, err = _interrupt_when(proc, b"left")
    assert rc == 130 and waited < 3.0, (rc, waited, err)
    assert not (mc / "summary.json").exists() and not (mc / "montecarlo.png").exists()
    sw = tmp_path / "sweep"
    proc = _start(
        "formation_jax.scalability", "--out", str(sw), "--graphs", "chain", "--sizes", "4096,4096",
        "--modes", "delayed", "--dt", "1e-3", "--progress",
    )  # fmt: skip
    rc, waited, err = _interrupt_when(proc, b"left")
    assert rc == 130 and waited < 3.0, (rc, waited, err)
    assert _last_line(err) == "interrupted: stopped before the end, nothing written"
    assert not any(p.name.startswith("scalability") for p in sw.iterdir())
    tu = tmp_path / "tune"
    proc = _start("tuning.optimize", "--agents", "64", "--steps", "40", "--out", str(tu), "--no-plot")
    rc, waited, err = _interrupt_when(proc, b"step    3/")
    assert rc == 130 and waited < 3.0, (rc, waited, err)
    assert _last_line(err) == f"interrupted; continue with: python -m tuning.optimize --resume {tu}"
    assert (tu / "checkpoint.npz").exists() and not (tu / "gains.json").exists()
    assert not [p for p in os.listdir(tu) if "tmp" in p]
    with open(tu / "config.json") as fh:
        assert json.load(fh)["config"]["steps"] == 40
    # and it resumes as a run stopped any other way
    res = subprocess.run(
        [sys.executable, "-m", "tuning.optimize", "--resume", str(tu)], capture_output=True, text=True, cwd=ROOT
    )
    assert res.returncode == 0, res.stderr
    with open(tu / "history.csv") as fh:
        assert fh.read().strip().splitlines()[-1].startswith("40,")


@pytest.mark.slow
def test_the_memory_estimates_bound_the_measured_peaks():
    """The estimate of a run bounds its measured peak resident memory (beyond the imports) and
    stays within 2x of it."""
    script = (
        "import resource, sys\n"
        "import formation_jax as fj\n"
        "from formation_jax.simulate import run, build_parser, size_up\n"
        "from formation_jax import _budget, cli\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n"
        "seen = {}\n"
        "orig = _budget.check\n"
        "def spy(est, *a, **k):\n"
        "    seen.setdefault('est', est.total)\n"
        "    return orig(est, *a, **k)\n"
        "_budget.check = spy\n"
        "assert run(sys.argv[1:]) == 0\n"
        "peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n"
        "print(seen['est'], peak - base)\n"
    )
    for flags in (
        ["--mesh", "64x64", "--num-saves", "2001"],
        ["--mesh", "64x64", "--num-saves", "1001", "--comm", "delayed", "--delay", "0.05"],
    ):
        res = subprocess.run(
            [sys.executable, "-c", script, *flags], capture_output=True, text=True, cwd=ROOT, timeout=600
        )
        assert res.returncode == 0, res.stderr
        est, peak = (int(v) for v in res.stdout.strip().splitlines()[-1].split())
        assert peak <= est <= 2 * peak, (flags, est, peak)


@pytest.mark.slow
def test_the_monte_carlo_cli_under_a_small_memory_limit_picks_a_chunk_and_the_same_numbers(tmp_path):
    from tuning.montecarlo import estimate, pick_chunk
    from tuning.montecarlo import run as mc_run

    est = estimate(16, 3, 11, network=False)
    per = sum(est.parts[k][0] for k in est.per_sample)
    limit = f"{est.total - per + 5.5 * per:.0f}B"  # room for 5 samples
    assert pick_chunk(est, 12, "auto", limit) == 5
    common = ["--agents", "16", "--samples", "12", "--t-final", "1", "--num-saves", "11"]
    assert mc_run([*common, "--memory-limit", limit, "--out", str(tmp_path / "a")]) == 0
    assert mc_run([*common, "--chunk", "12", "--out", str(tmp_path / "b")]) == 0
    a, b = (json.load(open(tmp_path / d / "summary.json")) for d in "ab")
    assert (a["chunk"], b["chunk"]) == (5, 12)
    for k in ("loss_mean", "loss_sem", "c_n_max", "steps_max"):
        assert a[k] == pytest.approx(b[k], rel=1e-12, abs=0), k


def test_a_raised_step_budget_lets_the_sweep_run():
    from formation_jax.scalability import sweep

    comms = [fj.Comm("delayed", delay=0.05)]
    kw = dict(t_final=0.5, dt=1e-4)  # 5000 steps
    with pytest.raises(
        ValueError, match=r"^`dt`: this fixed-step run takes 5e\+03 steps, more than the step budget of 1e\+03"
    ):
        sweep(("chain",), (4,), comms, max_steps=1000, **kw)
    (row,) = sweep(("chain",), (4,), comms, max_steps=5000, **kw)
    assert row["steps"] == 5000 and np.isfinite(row["c_N"])


def test_an_interrupt_names_the_outputs_already_complete(tmp_path):
    out = tmp_path / "first.txt"
    script = (
        "import sys, time\n"
        "from formation_jax import cli, resources\n"
        "with resources.stop_on_signals():\n"
        f"    cli.atomic_write({str(out)!r}, lambda p: open(p, 'w').write('done'))\n"
        "    print('written', flush=True)\n"
        "    time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    assert proc.stdout.readline().strip() == b"written"
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=30)
    err = proc.stderr.read().decode()
    assert rc == 130, err
    assert err.strip() == f"interrupted: stopped before the end, wrote only {out} (complete)"
    assert out.read_text() == "done" and os.listdir(tmp_path) == ["first.txt"]
