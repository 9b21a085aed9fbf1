"""The design report against known answers: hold forces, link gain and lag, the transient bound."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import formation_jax as fj
from formation_jax.design import design_report, run, warnings_of

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_hold_force_of_the_outer_agents_exceeds_umax(tmp_path, capsys):
    """4x4 mesh, CW model: agents 30 km out radially need 3 n0^2 x = 25.35 km/h^2 to hold their place."""
    out = tmp_path / "d.json"
    assert run(["--mesh", "4x4", "--model", "cw", "--umax", "20", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    act = rep["actuator"]
    assert act["max_feedforward"][0] == pytest.approx(3 * fj.N0**2 * 30.0, rel=1e-9)  # the GCO itself is free
    assert max(act["max_feedforward"][1:]) < 1e-9
    assert act["infeasible_agents"] == [12, 13, 14, 15] and not act["feasible"]  # grid row 3: x = 30 km
    assert set(rep) == {"hurwitz_abscissa", "contractivity_margin", "link", "actuator"}
    assert set(rep["link"]) == {
        "peak_gain",
        "peak_frequency",
        "string_stable",
        "lag_per_link",
        "depth",
        "predicted_growth",
    }
    assert rep["link"]["depth"] == 6 and rep["link"]["string_stable"]
    printed = capsys.readouterr().out
    assert "warning: 4 agent(s) need more than --umax 20" in printed
    assert run(["--mesh", "4x4", "--model", "cw", "--umax", "26"]) == 0  # 25.35 fits under 26
    assert "warning" not in capsys.readouterr().out


def test_link_section_predicts_growth_and_lag():
    sc = fj.paper_sff((16,))
    est = design_report(sc, sc.gains, fj.Comm("estimated", filter_tau=0.05), actuator=False)["link"]
    assert not est["string_stable"] and est["depth"] == 15
    assert est["predicted_growth"] == pytest.approx(est["peak_gain"] ** 15) and est["peak_gain"] > 1.18
    late = design_report(sc, sc.gains, fj.Comm("delayed", delay=0.05), actuator=False)
    assert late["link"]["lag_per_link"] == pytest.approx(0.05) and late["link"]["string_stable"]
    lines = warnings_of(late)
    assert len(lines) == 1 and "0.75 h late" in lines[0]
    lossy = design_report(sc, sc.gains, fj.Comm("delayed", delay=0.05, drop_prob=0.1), actuator=False)
    assert "note" in lossy["link"] and warnings_of(lossy) == []


def test_transient_bound_bounds_the_simulated_control_deviation():
    """CW model, ideal links: max_t |u_i - u_i^ff| over the seeded perturbations stays under the bound."""
    sc = fj.paper_sff((3, 2), model="cw")
    bound = design_report(sc, sc.gains)["actuator"]["transient_bound"]
    feedforward = jax.jit(jax.vmap(sc.network.feedforward))
    worst = 0.0
    for seed in range(4):
        tr = fj.simulate(sc.network, sc.initial_state(seed), sc.gains, t_final=3.0, num_saves=601)
        ff = np.asarray(feedforward(tr.t))
        worst = max(worst, float(np.linalg.norm(np.asarray(tr.u) - ff, axis=-1).max()))
    assert 0.3 * bound < worst <= bound  # a bound, and not a loose one


def test_bad_input_is_one_line_and_simulate_warns_in_one_line(tmp_path, capsys):
    assert run(["--mesh", "4xq"]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "mesh" in err
    assert run(["--comm", "delayed"]) == 2
    assert "--delay" in capsys.readouterr().err
    assert run(["--umax", "lots"]) == 2  # argparse's own errors are one line too
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "--umax" in err
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run(
        [sys.executable, "-m", "formation_jax.simulate", "--mesh", "4x4", "--umax", "20", "--t-final", "0.5"]
        + ["--num-saves", "3"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr  # it warns, it does not refuse
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert lines == [
        "warning: 4 agent(s) need more than --umax 20 km/h^2 just to hold their place (agents 12, 13, 14, 15): "
        "the formation cannot be held"
    ]
