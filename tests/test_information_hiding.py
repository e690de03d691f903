"""The learner (estimator, RBF network, controller, its compiled kernels, learned model)
never sees the plant."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cdl_el"
LEARNER = ["estimator", "rbf", "controller", "learned", "kernels"]
FORBIDDEN = {"pinocchio", "cdl_el.plant", "cdl_el.robots", "cdl_el.simulator",
             "cdl_el.scenario", "cdl_el.results", "example_robot_data", "yourdfpy"}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = "cdl_el" + ("." + base if base else "")
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("module", LEARNER)
def test_learner_source_imports_nothing_of_the_plant(module):
    """No import statement of a learner module names Pinocchio or a plant-side module."""
    imports = imported_modules(PACKAGE / f"{module}.py")
    bad = {m for m in imports if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)}
    assert not bad, f"cdl_el.{module} imports {bad}"


def test_importing_the_learner_loads_no_pinocchio():
    """Importing every learner module in a fresh interpreter leaves Pinocchio unloaded."""
    code = ("import sys\n" + "".join(f"import cdl_el.{m}\n" for m in LEARNER)
            + "bad = [m for m in sys.modules if m.split('.')[0] in "
              "('pinocchio', 'yourdfpy') or m in ('cdl_el.plant', 'cdl_el.robots')]\n"
              "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
