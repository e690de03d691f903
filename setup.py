"""Build hook: compile the numba kernels into the package while it is built (the project's
metadata is in pyproject.toml)."""

from __future__ import annotations

import os
import subprocess
import sys

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithKernels(build_py):
    """build_py, then ``python -m cdl_el.precompile`` on the built package: numba writes its
    cache into the package's ``__pycache__`` folders, which the wheel carries, so the first
    run after ``pip install .`` does not wait on the compiler. Best effort: if it fails, the
    kernels compile on first use. ``CDL_EL_NO_PRECOMPILE=1`` skips it."""

    def run(self) -> None:
        super().run()
        if os.environ.get("CDL_EL_NO_PRECOMPILE"):
            return
        env = {**os.environ, "PYTHONPATH": os.path.abspath(self.build_lib)}
        try:
            subprocess.run([sys.executable, "-m", "cdl_el.precompile"], cwd=self.build_lib,
                           env=env, check=True, timeout=1800)
        except (OSError, subprocess.SubprocessError) as exc:
            print(f"cdl-el: kernels not precompiled ({exc}); they compile on first use",
                  file=sys.stderr)


setup(cmdclass={"build_py": BuildPyWithKernels})
