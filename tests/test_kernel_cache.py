"""Compiled kernels cannot go stale: an edit to a learner function that the stage kernel
inlines (the control law in controller.py) takes effect on the next run, with no cache to
delete by hand, and unchanged sources keep their cache."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = """
import sys
from cdl_el import config
from cdl_el.learner import cache, controller, estimator, kernels, rbf
from cdl_el.scenario import build
assert kernels.__file__.startswith(sys.argv[1]), kernels.__file__
raw = config.read_raw(config.bundled_config_path())
raw["simulation"]["duration"] = 0.05
scn = build(config.validate(raw, config.bundled_config_path().parent))
res = scn.closed_loop().run(0.05, 1e-3, 10)
print(repr(float(res.r[-1].sum())))
print(cache.ensure_fresh([controller, estimator, rbf, kernels]))
"""


def _run(copy: Path) -> tuple[float, bool]:
    env = {**os.environ, "PYTHONPATH": str(copy)}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(copy)], env=env, check=True, cwd=copy,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), out[1] == "True"


@pytest.mark.slow
def test_edit_to_an_inlined_function_takes_effect(tmp_path):
    """Run, edit the filtered error r of controller.py (inlined into the kernel), run again:
    the new law is used; the second run's cache is then current (nothing left to drop)."""
    shutil.copytree(REPO / "cdl_el", tmp_path / "cdl_el",
                    ignore=shutil.ignore_patterns("__pycache__"))
    before, _ = _run(tmp_path)
    source = tmp_path / "cdl_el" / "learner" / "controller.py"
    text = source.read_text()
    law = "r[i, j] = dq[i, j] - (v - lam * e[i, j])"
    assert law in text
    source.write_text(text.replace(law, "r[i, j] = 2.0 * (dq[i, j] - (v - lam * e[i, j]))"))
    after, dropped_again = _run(tmp_path)
    assert after != before
    assert not dropped_again
