"""Loading robot arms from URDF into Pinocchio models (the plant side only).

A robot here is a fixed-base serial arm whose every movable joint is a 1-DOF revolute
or prismatic joint (nq = nv). The learner never imports this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import RobotError


@dataclass
class Robot:
    """A Pinocchio model of one arm and where it came from.

    Attributes:
        name: The URDF's robot name.
        source: Path of the URDF it was loaded from.
        model: Pinocchio model (fixed base).
        visual_model: Pinocchio geometry model of the visuals (may be empty).
    """

    name: str
    source: Path
    model: pin.Model
    visual_model: pin.GeometryModel | None = None

    @property
    def dof(self) -> int:
        """Number of actuated joints n."""
        return self.model.nv

    @property
    def joint_names(self) -> list[str]:
        return [str(name) for name in list(self.model.names)[1:]]

    @property
    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.model.lowerPositionLimit.copy(), self.model.upperPositionLimit.copy()


def load_urdf(path: str | Path, *, with_visuals: bool = False) -> Robot:
    """Load a fixed-base serial arm from ``path``.

    Raises:
        RobotError: the file is missing, is not valid XML/URDF, or is not a serial arm
            with only 1-DOF joints.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotError(f"URDF file '{path}' does not exist; check the path in robots.urdf")
    text = path.read_text(errors="replace")
    try:
        import xml.etree.ElementTree as ET

        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotError(f"URDF file '{path}' is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise RobotError(f"URDF file '{path}' has root element <{root.tag}>, expected <robot>")
    try:
        model = pin.buildModelFromXML(text)
    except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RobotError(f"Pinocchio cannot build a model from '{path}': {msg}") from None
    if model.nv == 0:
        raise RobotError(f"URDF '{path}' has no movable joint; an arm needs at least one")
    if model.nq != model.nv:
        raise RobotError(
            f"URDF '{path}' has joints with nq != nv (continuous or multi-DOF joints); "
            "only 1-DOF revolute/prismatic joints are supported here"
        )
    for j in range(1, model.njoints):
        if model.joints[j].nv != 1:
            raise RobotError(
                f"URDF '{path}': joint '{model.names[j]}' has {model.joints[j].nv} DOF; "
                "only 1-DOF joints are supported"
            )
    visual_model = None
    if with_visuals:
        try:
            visual_model = pin.buildGeomFromUrdf(
                model, str(path), pin.GeometryType.VISUAL, package_dirs=[str(path.parent)]
            )
        except Exception:
            visual_model = None
    return Robot(name=str(root.get("name", path.stem)), source=path, model=model,
                 visual_model=visual_model)
