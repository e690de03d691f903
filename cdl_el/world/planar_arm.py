"""Generator of planar two-link arm URDFs (the paper's robots).

Conventions (SPEC section 1), chosen so that Pinocchio reproduces the paper's closed
form exactly:

* links extend along +x of their joint frame, centre of mass at ``lc = l / 2``;
* both joint axes are ``0 -1 0``, so a positive angle lifts the link from the
  horizontal towards +z, and gravity is -z (Pinocchio's default), giving
  ``g1 = (m1 lc1 + m2 l1) g cos q1 + m2 lc2 g cos(q1 + q2)``;
* ``I`` is the link's moment of inertia [kg m^2] about its centre of mass and the
  joint axis (URDF ``iyy``). The other principal moments do not enter the planar
  dynamics; they are set so the inertia tensor is physically valid (triangle
  inequality) for a slender rod: ``ixx = I / 100``, ``izz = I``.

The URDF is built and validated with yourdfpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yourdfpy

from cdl_el.errors import RobotError

#: Joint limits written into the URDF [rad]; wide enough never to bind in the paper's runs.
JOINT_LIMIT = math.pi
#: Effort [N m] and velocity [rad/s] limits (informative only; the simulator does not clip).
EFFORT_LIMIT = 200.0
VELOCITY_LIMIT = 20.0


@dataclass(frozen=True)
class PlanarArmParameters:
    """Physical parameters of one planar two-link arm.

    Attributes:
        m1, m2: Link masses [kg].
        l1, l2: Link lengths [m]; centres of mass at l/2.
        I1, I2: Moments of inertia about the centre of mass, normal to the plane [kg m^2].
    """

    m1: float
    m2: float
    l1: float
    l2: float
    I1: float
    I2: float

    def __post_init__(self) -> None:
        for name in ("m1", "m2", "l1", "l2", "I1", "I2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise RobotError(
                    f"planar arm parameter {name} = {value!r} must be a finite positive number"
                )


#: The paper's table "Parameters of the robot" (SPEC section 1).
PAPER_ARMS: tuple[PlanarArmParameters, ...] = (
    PlanarArmParameters(2.0, 0.85, 0.35, 0.31, 61.25e-3, 20.42e-3),
    PlanarArmParameters(2.2, 0.90, 0.50, 0.40, 70.00e-3, 25.21e-3),
    PlanarArmParameters(2.3, 1.00, 0.60, 0.50, 72.14e-3, 27.10e-3),
    PlanarArmParameters(1.9, 0.90, 0.52, 0.48, 67.21e-3, 25.40e-3),
    PlanarArmParameters(2.4, 1.50, 0.57, 0.53, 73.42e-3, 22.63e-3),
)


def _origin(xyz: tuple[float, float, float], rpy: tuple[float, float, float] = (0, 0, 0)):
    """4x4 homogeneous transform from a translation and roll-pitch-yaw angles."""
    roll, pitch, yaw = rpy
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T[:3, 3] = xyz
    return T


def _link(name: str, mass: float, length: float, inertia: float, color) -> yourdfpy.Link:
    radius = 0.025
    rod = yourdfpy.Visual(
        name=f"{name}_rod",
        origin=_origin((length / 2, 0.0, 0.0), (0.0, math.pi / 2, 0.0)),
        geometry=yourdfpy.Geometry(cylinder=yourdfpy.Cylinder(radius=radius, length=length)),
        material=yourdfpy.Material(name=f"{name}_color", color=yourdfpy.Color(rgba=color)),
    )
    hub = yourdfpy.Visual(
        name=f"{name}_hub",
        origin=_origin((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
        geometry=yourdfpy.Geometry(cylinder=yourdfpy.Cylinder(radius=1.6 * radius, length=0.06)),
        material=yourdfpy.Material(name="hub_color", color=yourdfpy.Color(rgba=(0.2, 0.2, 0.2, 1))),
    )
    inertial = yourdfpy.Inertial(
        origin=_origin((length / 2, 0.0, 0.0)),
        mass=float(mass),
        inertia=np.diag([inertia / 100.0, inertia, inertia]),
    )
    return yourdfpy.Link(name=name, inertial=inertial, visuals=[rod, hub])


_LINK_COLORS = ((0.85, 0.45, 0.10, 1.0), (0.10, 0.45, 0.85, 1.0), (0.20, 0.70, 0.30, 1.0),
                (0.70, 0.20, 0.60, 1.0))


def planar_chain_robot(links: list[tuple[float, float, float]], name: str) -> yourdfpy.Robot:
    """A planar serial chain of (mass [kg], length [m], inertia [kg m^2]) links, with the
    conventions of the module docstring (one revolute joint about -y per link)."""
    if not links:
        raise RobotError("a planar chain needs at least one link")
    base = yourdfpy.Link(
        name="base_link",
        visuals=[
            yourdfpy.Visual(
                name="base_box",
                origin=_origin((0.0, 0.0, -0.05)),
                geometry=yourdfpy.Geometry(box=yourdfpy.Box(size=np.array([0.1, 0.1, 0.1]))),
                material=yourdfpy.Material(
                    name="base_color", color=yourdfpy.Color(rgba=(0.5, 0.5, 0.5, 1))
                ),
            )
        ],
    )
    limit = yourdfpy.Limit(
        effort=EFFORT_LIMIT, velocity=VELOCITY_LIMIT, lower=-JOINT_LIMIT, upper=JOINT_LIMIT
    )
    axis = np.array([0.0, -1.0, 0.0])
    out_links, joints = [base], []
    parent, offset = "base_link", 0.0
    for k, (mass, length, inertia) in enumerate(links, start=1):
        for label, value in (("mass", mass), ("length", length), ("inertia", inertia)):
            if not (math.isfinite(value) and value > 0):
                raise RobotError(f"link {k} {label} = {value!r} must be a finite positive number")
        out_links.append(_link(f"link{k}", mass, length, inertia,
                               _LINK_COLORS[(k - 1) % len(_LINK_COLORS)]))
        joints.append(yourdfpy.Joint(
            name=f"joint{k}", type="revolute", parent=parent, child=f"link{k}",
            origin=_origin((offset, 0.0, 0.0)), axis=axis, limit=limit,
        ))
        parent, offset = f"link{k}", length
    out_links.append(yourdfpy.Link(name="tip"))
    joints.append(yourdfpy.Joint(name="tip_joint", type="fixed", parent=parent, child="tip",
                                 origin=_origin((offset, 0.0, 0.0))))
    return yourdfpy.Robot(name=name, links=out_links, joints=joints)


def planar_arm_robot(params: PlanarArmParameters, name: str = "planar_arm") -> yourdfpy.Robot:
    """The yourdfpy description of one planar two-link arm (see module docstring)."""
    return planar_chain_robot(
        [(params.m1, params.l1, params.I1), (params.m2, params.l2, params.I2)], name)


def planar_chain_urdf(links: list[tuple[float, float, float]], name: str) -> str:
    """URDF text of a planar chain (see :func:`planar_chain_robot`), validated by yourdfpy."""
    return _to_text(planar_chain_robot(links, name), name)


def _to_text(robot: yourdfpy.Robot, name: str) -> str:
    urdf = yourdfpy.URDF(robot=robot, load_meshes=False)
    if not urdf.validate():
        raise RobotError(f"generated URDF for '{name}' failed yourdfpy validation")
    text = urdf.write_xml_string()
    return text if isinstance(text, str) else text.decode()


def planar_arm_urdf(params: PlanarArmParameters, name: str = "planar_arm") -> str:
    """URDF text of one planar two-link arm, validated by yourdfpy."""
    return _to_text(planar_arm_robot(params, name), name)


def paper_arm_name(index: int) -> str:
    """File stem of the paper's robot ``index`` (1-based)."""
    return f"paper_robot_{index}"


def write_paper_arms(directory: str | Path) -> list[Path]:
    """Write the paper's five arms as ``paper_robot_<i>.urdf`` into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, params in enumerate(PAPER_ARMS, start=1):
        path = directory / f"{paper_arm_name(i)}.urdf"
        path.write_text(planar_arm_urdf(params, paper_arm_name(i)))
        paths.append(path)
    return paths
