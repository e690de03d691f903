"""cdl-el: composite distributed learning and synchronization of Euler-Lagrange networks.

The Python API (the CLI is a thin layer over it)::

    import cdl_el
    run = cdl_el.run("paper_2dof", duration=20)      # -> cdl_el.Run
    H = run.models[0].predict(q, dq)                  # the learned dynamics of agent 1
    again = cdl_el.load_run(run.path)
    study = cdl_el.sweep(grid={"controller.lambda": [1, 2]}, seeds=[0, 1])   # on Dask

Packages by role; data flows one way: config -> world (robots, plant) -> leader/graph ->
learner (layer 1, layer 2, RBF networks, learned models, kernels) -> simulation -> results
-> app (CLI, plots, playback). The learner never imports the world (an import contract
checked by the suite). ``import cdl_el`` is light: Pinocchio and numba load when a run
needs them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from cdl_el.errors import (
    CdlError,
    ConfigError,
    GraphError,
    LeaderError,
    LearnedModelError,
    RobotError,
    RunDirectoryError,
)

if TYPE_CHECKING:
    from cdl_el.api import Run, RunOptions, load_run, run
    from cdl_el.learner.learned import LearnedModel
    from cdl_el.study import Sweep, sweep

__version__ = "0.1.0"

#: Public names loaded on first use (module that defines them).
_LAZY = {"run": "cdl_el.api", "load_run": "cdl_el.api", "Run": "cdl_el.api",
         "RunOptions": "cdl_el.api", "LearnedModel": "cdl_el.learner.learned",
         "sweep": "cdl_el.study", "Sweep": "cdl_el.study"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cdl_el' has no attribute {name!r}")


__all__ = [
    "CdlError",
    "ConfigError",
    "GraphError",
    "LeaderError",
    "LearnedModel",
    "LearnedModelError",
    "RobotError",
    "Run",
    "RunDirectoryError",
    "RunOptions",
    "Sweep",
    "__version__",
    "load_run",
    "run",
    "sweep",
]
