"""The learner (estimator, RBF networks, controller, learned-model format, their compiled
kernels: ``cdl_el.learner``) never sees the plant: an import contract checked with
import-linter (``[tool.importlinter]`` in pyproject.toml), and at run time."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
        "sys.exit(lint_imports_command())"]


def lint(cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = None
    if pythonpath is not None:
        import os

        env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run([*LINT, "--config", str(cwd / "pyproject.toml"), "--no-cache"],
                          cwd=cwd, capture_output=True, text=True, env=env)


def test_import_contract_holds():
    """Nothing in cdl_el.learner imports cdl_el.world, the simulation, Pinocchio, ...; the
    learner and the world are independent."""
    proc = lint(REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 kept, 0 broken" in proc.stdout


def test_import_contract_catches_a_learner_that_imports_the_world(tmp_path):
    """The contract is not vacuous: one learner module importing the plant breaks it."""
    shutil.copytree(REPO / "cdl_el", tmp_path / "cdl_el",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    rbf = tmp_path / "cdl_el" / "learner" / "rbf.py"
    rbf.write_text(rbf.read_text() + "\nfrom cdl_el.world import plant  # noqa\n")
    proc = lint(tmp_path, pythonpath=tmp_path)
    assert proc.returncode != 0
    assert "cdl_el.learner.rbf -> cdl_el.world.plant" in proc.stdout


def test_importing_the_learner_loads_no_pinocchio():
    """Importing every learner module in a fresh interpreter leaves Pinocchio, yourdfpy and
    the world unloaded."""
    modules = sorted(p.stem for p in (REPO / "cdl_el" / "learner").glob("*.py")
                     if p.stem != "__init__")
    code = ("import sys\n" + "".join(f"import cdl_el.learner.{m}\n" for m in modules)
            + "bad = [m for m in sys.modules if m.split('.')[0] in "
              "('pinocchio', 'yourdfpy') or m.startswith('cdl_el.world')]\n"
              "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
