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


def test_the_build_mirrors_its_caches_into_the_source_tree(tmp_path, monkeypatch):
    """setup.py's copy of the build's kernels into a checkout (for ``python -m pytest``
    there): each ``__pycache__`` of a module folder the checkout has gets the build's
    ``.nbi``/``.nbc`` files and the learner's stamp, and loses the caches the build did not
    make (a later signature, maybe from older inlined code, would pass for current under
    the new stamp); ``.pyc`` files are left alone, folders the checkout lacks are skipped."""
    import runpy

    import setuptools

    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: None)
    mirror = runpy.run_path(str(REPO / "setup.py"))["mirror_kernel_caches"]
    built, source = tmp_path / "build" / "cdl_el", tmp_path / "checkout" / "cdl_el"
    files = {"learner/__pycache__/kernels.stage_kernel-606.py311.nbi": "index",
             "learner/__pycache__/kernels.stage_kernel-606.py311.1.nbc": "data",
             "learner/__pycache__/cdl_el_learner.stamp": "new stamp",
             "world/__pycache__/environment_kernels.applied_torque-145.py311.nbi": "env",
             "gone/__pycache__/x.f-1.py311.nbi": "a module the checkout does not have"}
    for name, text in files.items():
        (built / name).parent.mkdir(parents=True, exist_ok=True)
        (built / name).write_text(text)
    stale = {"learner/__pycache__/kernels._record-427.py311.2.nbc": "older",
             "learner/__pycache__/cdl_el_learner.stamp": "old stamp",
             "learner/__pycache__/kernels.cpython-311.pyc": "bytecode"}
    for name, text in stale.items():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        (source / name).write_text(text)
    (source / "world").mkdir()
    mirror(built, source)
    got = {str(p.relative_to(source)): p.read_text() for p in source.rglob("*") if p.is_file()}
    assert got == {**{k: v for k, v in files.items() if not k.startswith("gone")},
                   "learner/__pycache__/kernels.cpython-311.pyc": "bytecode"}


def test_the_build_gives_its_sources_the_checkouts_modification_times(tmp_path, monkeypatch):
    """distutils copies a source into the build with whole seconds of its modification
    time; numba before 0.68 stamps a cache with that time and size, so setup.py gives each
    built source the checkout's time to the nanosecond, where the contents are the same
    (an edited one keeps its own)."""
    import os
    import runpy

    import setuptools

    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: None)
    copy_times = runpy.run_path(str(REPO / "setup.py"))["copy_modification_times"]
    source, built = tmp_path / "checkout" / "cdl_el", tmp_path / "build" / "cdl_el"
    for folder in (source / "learner", built / "learner"):
        folder.mkdir(parents=True)
    for name, text in (("kernels.py", "same"), ("rbf.py", "checkout")):
        (source / "learner" / name).write_text(text)
        os.utime(source / "learner" / name, ns=(1_797_579_999_123_456_789,) * 2)
    (built / "learner" / "kernels.py").write_text("same")
    (built / "learner" / "rbf.py").write_text("edited since")
    for name in ("kernels.py", "rbf.py"):
        os.utime(built / "learner" / name, (1_797_579_999, 1_797_579_999))  # whole seconds
    copy_times(source, built)
    assert (built / "learner" / "kernels.py").stat().st_mtime_ns == 1_797_579_999_123_456_789
    assert (built / "learner" / "rbf.py").stat().st_mtime_ns == 1_797_579_999_000_000_000
