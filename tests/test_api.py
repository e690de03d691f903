"""The Python API as the README shows it: its example block runs as written, and what it
claims holds (the saved model equals the README's NumPy formula to 1e-12, load_run gives the
same metrics, set= reaches config.toml, reuse= runs frozen, figures() leaves matplotlib's
backend alone); import cdl_el loads neither Pinocchio nor numba."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import matplotlib
import pytest

# The README's example runs four scenarios: the full suite.
pytestmark = pytest.mark.slow


REPO = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (REPO / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_example_runs_and_holds(tmp_path, monkeypatch):
    """exec the README's block; then check each of its claims on the objects it made."""
    monkeypatch.chdir(tmp_path)
    backend = matplotlib.get_backend()
    scope: dict = {}
    exec(compile(readme_example(), "README.md", "exec"), scope)
    assert matplotlib.get_backend() == backend
    run, study, frozen, arm = (scope[k] for k in ("run", "study", "frozen", "arm"))
    assert run.status == "completed" and run.path.is_dir()
    assert "lambda = 4" in (study.path / "config.toml").read_text()
    assert frozen.metrics["mode"] == "frozen"
    assert frozen.metrics["reused_from"] == str(run.path.resolve())
    assert arm.metrics["scenario"] == "ur5" and len(arm.models) == 2
    assert set(scope["figures"]) >= {"fig3_tracking_error", "fig6_learned_dynamics"}
    assert scope["H"].shape == (len(run.trajectory["t"]), 2)


def test_import_is_light():
    """`import cdl_el` (and its API names) load neither Pinocchio nor numba."""
    code = ("import sys, cdl_el\ncdl_el.run, cdl_el.load_run, cdl_el.Run, cdl_el.LearnedModel\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pinocchio', 'numba')]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
