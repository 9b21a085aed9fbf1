"""The notebooks execute from a clean kernel and are lint-clean (python-control's habit)."""

import glob
import os
import shutil
import subprocess
import sys

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NO_OPT = "--xla_backend_optimization_level=0"
NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))


def test_there_are_notebooks():
    names = [os.path.basename(p) for p in NOTEBOOKS]
    assert names == ["01_paper_example.ipynb", "02_scalability.ipynb", "03_tuning.ipynb", "04_monte_carlo.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_executes(path, tmp_path):
    book = nbformat.read(path, as_version=4)
    client = NotebookClient(book, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    # The kernel inherits this environment: the repository on its path, and the session's XLA flags
    # without `--xla_backend_optimization_level=0` (tests/conftest.py: notebooks run longer programs).
    saved = {k: os.environ.get(k, "") for k in ("PYTHONPATH", "XLA_FLAGS")}
    os.environ["PYTHONPATH"] = ROOT + (os.pathsep + saved["PYTHONPATH"] if saved["PYTHONPATH"] else "")
    os.environ["XLA_FLAGS"] = " ".join(f for f in saved["XLA_FLAGS"].split() if f != NO_OPT)
    try:
        client.execute()
    finally:
        os.environ.update(saved)
    errors = [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert errors == []


def test_notebooks_are_lint_clean():
    ruff = shutil.which("ruff")
    cmd = [ruff] if ruff else [sys.executable, "-m", "ruff"]
    out = subprocess.run([*cmd, "check", "notebooks"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
