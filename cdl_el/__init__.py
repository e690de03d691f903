"""cdl-el: composite distributed learning and synchronization of Euler-Lagrange networks.

Data flow (one module per concept): config -> robots/plant -> graph/leader ->
estimator (layer 1) -> controller + rbf (layer 2) -> simulator -> results -> plots.
The learner (estimator, rbf, controller, learned) never imports Pinocchio or the plant.
"""

from cdl_el.errors import (
    CdlError,
    ConfigError,
    GraphError,
    LeaderError,
    LearnedModelError,
    RobotError,
    RunDirectoryError,
)

__version__ = "0.1.0"

__all__ = [
    "CdlError",
    "ConfigError",
    "GraphError",
    "LeaderError",
    "LearnedModelError",
    "RobotError",
    "RunDirectoryError",
    "__version__",
]
