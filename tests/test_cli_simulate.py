import functools
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import formation_jax as fj
from formation_jax.simulate import run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args, **environ):
    """Run the CLI; keyword arguments set environment variables (None removes one)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.update(environ)
    env = {k: v for k, v in env.items() if v is not None}
    return subprocess.run(
        [sys.executable, "-m", "formation_jax.simulate", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=600,
    )


def test_cli_paper_example_writes_outputs(tmp_path, capsys):
    out, png, gif = tmp_path / "out.npz", tmp_path / "fig.png", tmp_path / "run.gif"
    res = _cli(
        "--mesh", "3x2", "--t-final", "11.84", "--num-saves", "101", "--out", str(out), "--plot", str(png),
        "--animate", str(gif), "--frames", "6",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 6
    data = np.load(out)
    assert data["q"].shape == (101, 6, 3) and data["t"][-1] == pytest.approx(11.84)
    err = data["q"] - data["q_ref"]
    assert np.abs(err[-1]).max() < 1e-3 * np.abs(err[0]).max()  # follower errors converge
    assert png.stat().st_size > 10_000
    assert "c_N=" in res.stdout
    bad = _cli("--mesh", "3xq", "--out", str(tmp_path / "no.npz"))
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().count("\n") == 0 and "mesh" in bad.stderr
    assert not (tmp_path / "no.npz").exists()
    for flags, word in ((("--animate", str(tmp_path / "run.avi")), "--animate"), (("--frames", "5"), "--frames")):
        code = run(["--mesh", "3x2", "--out", str(tmp_path / "no.npz"), *flags])  # as the command runs it
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err, err
        assert err.strip().count("\n") == 0 and word in err
        assert not (tmp_path / "no.npz").exists() and not (tmp_path / "run.avi").exists()


def test_cli_compilation_cache(tmp_path):
    """The CLI's persistent compilation cache: the first run writes its programs, a second run
    compiles nothing new and prints the same numbers, and "off" writes nothing anywhere."""
    args = ("--mesh", "4x2", "--t-final", "2", "--num-saves", "3")
    cache = tmp_path / "xla"
    # JAX's own variable (the test session's shared cache) would take precedence: unset it.
    cli = functools.partial(_cli, JAX_COMPILATION_CACHE_DIR=None)
    first = cli(*args, FORMATION_JAX_CACHE_DIR=str(cache))
    assert first.returncode == 0, first.stderr
    entries = sorted(os.listdir(cache))
    assert any(e.endswith("-cache") for e in entries), entries
    second = cli(*args, FORMATION_JAX_CACHE_DIR=str(cache))
    assert second.returncode == 0, second.stderr
    assert second.stdout == first.stdout and "c_N=" in first.stdout
    assert sorted(os.listdir(cache)) == entries  # every program was found in the cache
    off = cli(*args, FORMATION_JAX_CACHE_DIR="off", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert off.returncode == 0 and off.stdout == first.stdout
    assert not (tmp_path / "xdg").exists()
    default = cli(*args, XDG_CACHE_HOME=str(tmp_path / "xdg"), FORMATION_JAX_CACHE_DIR=None)
    assert default.returncode == 0 and default.stdout == first.stdout
    # The default place holds the same programs (JAX's keys differ from one cache directory to
    # another, so compare the programs' names, not the keys).
    names = lambda es: sorted(e.rsplit("-", 2)[0] for e in es)  # noqa: E731
    assert names(os.listdir(tmp_path / "xdg" / "formation_jax" / "xla")) == names(entries)


def test_compilation_cache_settings(tmp_path, monkeypatch, capsys):
    """What the commands' `enable_compilation_cache` makes of the environment, in this process
    (the runs above show the commands use it): empty means off, a directory that cannot be
    created turns the cache off with a note, and a directory set through JAX is kept."""
    import jax

    from formation_jax.cli import enable_compilation_cache

    session = jax.config.values["jax_compilation_cache_dir"]
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        for off in ("", "off", "0", " None "):
            monkeypatch.setenv("FORMATION_JAX_CACHE_DIR", off)
            assert enable_compilation_cache() is None
            assert jax.config.values["jax_compilation_cache_dir"] is None
        assert not (tmp_path / "xdg").exists()
        monkeypatch.setenv("FORMATION_JAX_CACHE_DIR", str(blocked / "xla"))
        assert enable_compilation_cache() is None
        assert jax.config.values["jax_compilation_cache_dir"] is None
        err = capsys.readouterr().err
        assert "compilation cache off" in err and str(blocked) in err and err.count("\n") == 1
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
        monkeypatch.setenv("FORMATION_JAX_CACHE_DIR", str(tmp_path / "ours"))
        assert enable_compilation_cache() == str(tmp_path / "jax")  # JAX's own setting wins
        assert not (tmp_path / "ours").exists()
    finally:
        jax.config.update("jax_compilation_cache_dir", session)


def _bad(capsys, tmp_path, args, message):
    out = tmp_path / "never.npz"
    code = run(["--out", str(out), "--t-final", "0.5", "--num-saves", "5", *args])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err.count("\n") == 0 and err.startswith("error:"), err
    assert message in err, err
    assert not out.exists()


def test_cli_bad_inputs(capsys, tmp_path):
    _bad(capsys, tmp_path, ["--x0", str(tmp_path / "missing.npz")], "does not exist")
    np.savez(tmp_path / "short.npz", q=np.zeros((5, 3)), p=np.zeros((6, 3)))
    _bad(capsys, tmp_path, ["--x0", str(tmp_path / "short.npz")], "shape (6, 3)")
    q = np.zeros((6, 3))
    q[1, 1] = np.nan
    np.savez(tmp_path / "nan.npz", q=q, p=np.zeros((6, 3)))
    _bad(capsys, tmp_path, ["--x0", str(tmp_path / "nan.npz")], "non-finite")
    gains = {
        "K": np.diag([30.0, 30, 20]).tolist(),
        "Jbar": np.eye(3).tolist(),
        "Rbar": np.diag([34.4, 42.3, 10.59]).tolist(),
    }
    (tmp_path / "g.json").write_text(json.dumps(gains))
    _bad(capsys, tmp_path, ["--gains", str(tmp_path / "g.json")], "`Jbar` must be skew-symmetric")
    gains["Jbar"] = np.zeros((3, 3)).tolist()
    gains["Rbar"] = np.diag([1.0, -1, 1]).tolist()
    (tmp_path / "g.json").write_text(json.dumps(gains))
    _bad(capsys, tmp_path, ["--gains", str(tmp_path / "g.json")], "`Rbar` must be positive definite")
    _bad(capsys, tmp_path, ["--mesh", "3x2x"], "mesh")
    _bad(capsys, tmp_path, ["--offsets", "10,0,0"], "2 vectors of length 3")
    _bad(capsys, tmp_path, ["--model", "kepler"], "invalid choice")
    _bad(capsys, tmp_path, ["--num-saves", "1"], "--num-saves")


def test_cli_runs_noncontractive_gains_with_warning(tmp_path, capsys):
    gains = {
        "K": np.diag([30.0, 30, 20]).tolist(),
        "Jbar": np.zeros((3, 3)).tolist(),
        "Rbar": np.diag([0.5, 0.5, 0.5]).tolist(),
    }
    (tmp_path / "weak.json").write_text(json.dumps(gains))
    out = tmp_path / "o.npz"
    with pytest.warns(UserWarning, match="contractivity check fails"):
        code = run(["--gains", str(tmp_path / "weak.json"), "--t-final", "0.5", "--num-saves", "5", "--out", str(out)])
    assert code == 0 and out.exists()


_CODEGEN = """
import os, sys
from formation_jax import cli
first = cli.use_elemental_codegen()
flags = os.environ.get("XLA_FLAGS", "")
import jax.numpy as jnp
jnp.ones(2).block_until_ready()  # the backend now exists: too late for an XLA flag
os.environ["XLA_FLAGS"] = ""
late = cli.use_elemental_codegen()
print(first, repr(flags), late, repr(os.environ["XLA_FLAGS"]), sep="|")
"""


@pytest.mark.parametrize(
    "given",
    [
        "",
        "--xla_cpu_use_fusion_emitters=true",
        "--xla_cpu_use_fusion_emitters=true --xla_cpu_experimental_ynn_fusion_type=dot",
    ],
)
def test_the_sweep_command_sets_the_elemental_codegen_before_jax_starts(given):
    """`cli.use_elemental_codegen` (called by the sweep command) adds its XLA flags before JAX creates
    its backend, keeps a value already in XLA_FLAGS, and does nothing once the backend exists."""
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS=given)
    out = subprocess.run([sys.executable, "-c", _CODEGEN], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    first, flags, late, after = out.stdout.strip().split("|")
    if not given:
        want = "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type="
        assert (first, flags) == ("True", repr(want))
    elif "ynn" not in given:
        assert (first, flags) == ("True", repr(given + " --xla_cpu_experimental_ynn_fusion_type="))
    else:
        assert (first, flags) == ("False", repr(given))
    assert (late, after) == ("False", "''")
    assert "_cli.use_elemental_codegen()" in open(os.path.join(ROOT, "formation_jax", "scalability.py")).read()


_EXPLICIT_FLAGS = """
import os, sys
from formation_jax.simulate import run
from jax._src import xla_bridge
code = run(sys.argv[1:] + ["--mesh", "2x2", "--t-final", "0.2", "--num-saves", "3"])
print(code, xla_bridge.backends_are_initialized(), repr(os.environ.get("XLA_FLAGS", "")), sep="|")
"""


@pytest.mark.parametrize("flags, sets", [([], False), (["--mass-spread", "0.2"], True)])
def test_simulate_sets_the_codegen_flags_for_runs_without_the_closed_form(flags, sets):
    """simulate sets `cli.CODEGEN_FLAGS` before JAX starts for per-agent masses (gains) or a plant
    that is not the model, and leaves XLA's defaults for the paper's closed form."""
    from formation_jax.simulate import _without_closed_form, build_parser

    for argv, want in [
        ([], False),
        (["--gain-spread", "0.1"], True),
        (["--mass-spread", "0.1"], True),
        (["--model", "cw", "--truth", "nonlinear"], True),
        (["--model", "cw", "--truth", "cw"], False),
        (["--model", "j2"], False),
    ]:
        assert _without_closed_form(build_parser().parse_args(argv)) is want, argv
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS="")
    cmd = [sys.executable, "-c", _EXPLICIT_FLAGS, *flags]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    code, started, flags_after = out.stdout.strip().splitlines()[-1].split("|")
    want = "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type=" if sets else ""
    assert (code, started, flags_after) == ("0", "True", repr(want))


def test_a_gains_file_of_per_agent_gains_runs_them(tmp_path, capsys):
    """`--gains` with a file of per-agent gains (what the tuner writes for `--gains-kind per_agent`
    or `field`) runs those gains, not their agent mean: the same trajectory as `--gain-spread`, whose
    gains the file holds; a mesh of another size is refused in one line."""
    from formation_jax.simulate import _without_closed_form, build_parser

    sc = fj.paper_sff((2, 2), gain_spread=0.2)
    per, shared = tmp_path / "per.json", tmp_path / "shared.json"
    fj.save_gains(per, sc.gains)
    data = json.loads(per.read_text())
    del data["per_agent"]  # the agent mean alone, what `--gains` ran before it read `per_agent`
    shared.write_text(json.dumps(data))
    assert _without_closed_form(build_parser().parse_args(["--gains", str(per)]))
    assert not _without_closed_form(build_parser().parse_args(["--gains", str(shared)]))
    common = ["--mesh", "2x2", "--t-final", "1.0", "--num-saves", "5"]
    runs = {}
    for name, flags in (("file", ["--gains", str(per)]), ("spread", ["--gain-spread", "0.2"]),
                        ("mean", ["--gains", str(shared)])):  # fmt: skip
        out = tmp_path / f"{name}.npz"
        assert run([*common, *flags, "--out", str(out)]) == 0, capsys.readouterr().err
        runs[name] = np.load(out)["q"]
    np.testing.assert_array_equal(runs["file"], runs["spread"])
    assert np.abs(runs["file"] - runs["mean"]).max() > 1e-6
    assert run(["--mesh", "3x2", "--gains", str(per), "--out", str(tmp_path / "no.npz")]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "per-agent gains of 4 agents" in err and "has 6" in err, err
    assert not (tmp_path / "no.npz").exists()
