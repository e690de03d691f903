"""Compile every numba kernel a run uses into numba's on-disk cache, before the first run.

The package build runs this (``setup.py``: ``pip install .`` compiles the kernels into the
installed package's ``__pycache__``), so the first ``cdl-el`` after an install loads them in
milliseconds instead of compiling them for ten seconds or more. numba keys its cache by the
contents of each source file and the machine it compiled for; if either differs (an edit,
another CPU), the kernels compile on first use as before. By hand: ``python -m
cdl_el.precompile`` (it needs numba and NumPy only, not Pinocchio).
"""

from __future__ import annotations

import sys
import time


def precompile() -> dict[str, float]:
    """Compile (or load) each kernel; returns the seconds each group took."""
    import numpy as np
    from numba import types

    from cdl_el.learner import kernels
    from cdl_el.learner.rbf import LatticeRBF, TrajectoryRBF
    from cdl_el.world import environment_kernels

    took = {}
    started = time.perf_counter()
    kernels.compile_stage_kernel()
    kernels.state_offsets.compile((types.int64, types.int64))
    took["closed-loop kernel"] = time.perf_counter() - started
    started = time.perf_counter()
    # The design step evaluates the networks' features from Python.
    z = np.zeros(4)
    LatticeRBF(4, 2, -np.ones(4), np.ones(4), np.ones(4)).features(z)
    TrajectoryRBF(4, np.ones(4)).features(z, np.zeros((1, 4)))
    took["network features"] = time.perf_counter() - started
    started = time.perf_counter()
    environment_kernels.compile_kernels()
    took["environment"] = time.perf_counter() - started
    return took


def main(argv: list[str] | None = None) -> int:
    took = precompile()
    print("cdl-el: kernels compiled: " + ", ".join(f"{k} {v:.1f} s" for k, v in took.items()),
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
