"""Compiled kernels cannot go stale: an edit to a learner function that the stage kernel
inlines (the control law in controller.py) takes effect on the next run, with no cache to
delete by hand, and unchanged sources keep their cache; compilation is timed apart from the
simulation; ``python -m cdl_el.precompile`` fills the cache ahead of the first run."""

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
print(repr(res.compile_time), repr(res.wall_time))
"""


def _run(copy: Path) -> tuple[float, bool, float, float]:
    """(sum of the last r, whether the cache was stale afterwards, compile time, simulation
    time) of a 50 ms paper run from the package copy."""
    env = {**os.environ, "PYTHONPATH": str(copy)}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(copy)], env=env, check=True, cwd=copy,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), out[1] == "True", float(out[2]), float(out[3])


@pytest.fixture(scope="module")
def precompiled_copy(tmp_path_factory) -> tuple[Path, float, float]:
    """A copy of the package without caches, after ``python -m cdl_el.precompile`` (what the
    package build runs), with the sum of the last r and the compile time of its first run."""
    copy = tmp_path_factory.mktemp("package")
    shutil.copytree(REPO / "cdl_el", copy / "cdl_el",
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(copy)}
    subprocess.run([sys.executable, "-m", "cdl_el.precompile"], env=env, check=True,
                   cwd=copy, capture_output=True)
    r_sum, _, compiled, _ = _run(copy)
    return copy, r_sum, compiled


# Both tests share one precompiled copy (one compilation, not three): same worker.
@pytest.mark.slow
@pytest.mark.xdist_group("kernel_cache")
def test_precompile_fills_the_cache_for_the_first_run(precompiled_copy):
    """A copy of the package without caches, then ``python -m cdl_el.precompile``: the
    first run loads the kernels (compile time under a second)."""
    _, _, compiled = precompiled_copy
    assert compiled < 1.0


_ARM_IN_WATER = """
import sys
from numba.core.registry import CPUDispatcher
from cdl_el.app.cli import main
assert main(["--robot", "ur5", "--agents", "2", "--duration", "0.05", "--environment",
             "underwater", "--set", "controller.torque_limit=50", "--out", sys.argv[2],
             "--quiet", "--no-figures"]) == 0
compiled = sorted(
    f"{name}.{attr}" for name, module in list(sys.modules.items())
    if name.startswith("cdl_el") and module.__file__.startswith(sys.argv[1])
    for attr, fn in vars(module).items()
    if isinstance(fn, CPUDispatcher) and sum(fn.stats.cache_misses.values()))
print(compiled)
"""


@pytest.mark.slow
@pytest.mark.xdist_group("kernel_cache")
def test_precompile_covers_an_arm_in_water_with_torque_limits(precompiled_copy, tmp_path):
    """After ``python -m cdl_el.precompile``, a first UR5 run under water with torque limits
    (the plant's compiled environment term) compiles no kernel: every one it calls is
    loaded from the cache, none compiled for a signature the install missed (a read-only
    torque limit once was one)."""
    copy = precompiled_copy[0]
    env = {**os.environ, "PYTHONPATH": str(copy)}
    out = subprocess.run([sys.executable, "-c", _ARM_IN_WATER, str(copy), str(tmp_path / "run")],
                         env=env, check=True, cwd=copy, capture_output=True, text=True).stdout
    assert out.strip() == "[]", out


@pytest.mark.slow
@pytest.mark.xdist_group("kernel_cache")
def test_edit_to_an_inlined_function_takes_effect(precompiled_copy):
    """Edit the filtered error r of controller.py (inlined into the kernel), run again: the
    new law is used, its compilation is timed apart from the simulation, and the run after
    it finds its cache current (nothing left to drop) and loads in well under a second."""
    copy, before, _ = precompiled_copy
    source = copy / "cdl_el" / "learner" / "controller.py"
    text = source.read_text()
    law = "r[i, j] = dq[i, j] - (v - lam * e[i, j])"
    assert law in text
    source.write_text(text.replace(law, "r[i, j] = 2.0 * (dq[i, j] - (v - lam * e[i, j]))"))
    after, dropped_again, compiled, simulated = _run(copy)
    assert after != before
    assert not dropped_again
    # The edited kernels compile, and that time is not simulation time.
    assert compiled > 1.0 and simulated < 0.5 < compiled
    _, _, loaded, _ = _run(copy)
    assert loaded < 1.0
