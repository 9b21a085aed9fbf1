"""The documentation site builds without a warning, and the repository describes itself."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, NO_MKDOCS_2_WARNING="1"),
        timeout=600,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    model = (site / "model" / "index.html").read_text()
    assert 'id="the-tuning-loss"' in model and 'id="gainsjson"' in model
    api = (site / "api" / "simulation" / "index.html").read_text()
    for name in ("_simulate.simulate", "Trajectory", "paper_sff", "FixedStep", "network.network", "Network"):
        assert f'id="formation_jax.{name}"' in api, name
    assert '<span class="doc-section-title">Parameters:' in api and "Args:" not in api  # Google sections parsed
    for stem in ("01_paper_example", "02_scalability", "03_tuning", "04_monte_carlo"):
        page = (site / "notebooks" / stem / "index.html").read_text()
        figures = re.findall(r'src="(\.\./' + stem + r'_\d+_\d+\.png)"', page)
        assert figures, stem  # the stored outputs' figures are on the page
        assert all((site / "notebooks" / stem / f).resolve().is_file() for f in figures)
    assert "Forward solve" in (site / "benchmarks" / "index.html").read_text()


def _tracked():
    out = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:  # not a git checkout (e.g. an sdist): every file of the tree
        return [
            os.path.relpath(os.path.join(d, f), ROOT)
            for d, _, fs in os.walk(ROOT)
            if ".git" not in d and "site" not in d.split(os.sep)
            for f in fs
        ]
    return out.stdout.split()


def test_nothing_points_outside_the_repository():
    """Users only have the repository: no file names a model page or folder that is not in it."""
    bad = re.compile(r"MODEL\.md|shared folder|\.\./shared|shared/MODEL")
    hits = []
    for rel in _tracked():
        if not rel.endswith((".py", ".md", ".ipynb", ".toml", ".yml", ".txt", ".cfg")) or rel == "tests/test_docs.py":
            continue
        with open(os.path.join(ROOT, rel), encoding="utf-8") as fh:
            for k, line in enumerate(fh, 1):
                if bad.search(line):
                    hits.append(f"{rel}:{k}: {line.strip()[:80]}")
    assert hits == []
    assert os.path.isfile(os.path.join(ROOT, "docs", "model.md"))


def test_readme_is_a_short_guide_starting_with_the_two_commands():
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as fh:
        text = fh.read()
    assert len(text) <= 15_000, len(text)
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1).strip().splitlines()
    assert block == [
        "pip install -e . && python -m tuning.optimize --agents 64",
        'pip install -e ".[test]" && python -m pytest',
    ]
    with open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8") as fh:
        assert block[1] in fh.read()  # CI runs exactly README's test command
