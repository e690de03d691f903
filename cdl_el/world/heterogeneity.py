"""Per-agent variation of one arm: scaled link masses and inertias, and a tip payload.

Each link's mass and inertia tensor (about its centre of mass) are multiplied by a factor
drawn uniformly from [1 - F, 1 + F], independently per link and per agent, from a seeded
generator; the centre of mass stays. An optional payload is a point mass [kg] rigidly
attached at the origin of the last link of the chain. The URDF is edited with yourdfpy;
the per-agent URDFs and the factors used are written to the run directory.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import numpy as np

from cdl_el.errors import RobotError

if TYPE_CHECKING:
    import yourdfpy

# yourdfpy (with trimesh) takes about a second to import: it is imported by the functions
# that edit a URDF, so that a run of identical arms never pays for it.


def _load(text: str) -> yourdfpy.URDF:
    import yourdfpy

    try:
        return yourdfpy.URDF.load(io.BytesIO(text.encode()), load_meshes=False,
                                  build_scene_graph=False,
                                  filename_handler=yourdfpy.filename_handler_null)
    except Exception as exc:
        raise RobotError(f"yourdfpy cannot parse the URDF for scaling: {exc}") from None


def _tip_link(robot: yourdfpy.Robot) -> str:
    """The child link of the last movable joint along the deepest chain."""
    children = {j.parent: [] for j in robot.joints}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    parents = {j.child for j in robot.joints}
    roots = [link.name for link in robot.links if link.name not in parents]
    best: tuple[int, str] = (-1, roots[0] if roots else robot.links[0].name)

    def walk(link: str, movable: int, last: str) -> None:
        nonlocal best
        if not children.get(link):
            if movable > best[0]:
                best = (movable, last)
            return
        for j in children[link]:
            moves = j.type not in ("fixed",)
            walk(j.child, movable + moves, j.child if moves else last)

    for r in roots:
        walk(r, 0, r)
    return best[1]


def scale_urdf(text: str, heterogeneity: float, payload: float,
               rng: np.random.Generator) -> tuple[str, dict]:
    """A varied copy of the URDF ``text`` and the parameters used (factors, masses)."""
    urdf = _load(text)
    robot = urdf.robot
    factors: dict[str, float] = {}
    masses: dict[str, float] = {}
    for link in robot.links:
        inertial = link.inertial
        if inertial is None or inertial.mass is None:
            continue
        f = float(rng.uniform(1.0 - heterogeneity, 1.0 + heterogeneity)) if heterogeneity else 1.0
        inertial.mass = float(inertial.mass) * f
        if inertial.inertia is not None:
            inertial.inertia = np.asarray(inertial.inertia, dtype=float) * f
        factors[link.name] = f
        masses[link.name] = inertial.mass
    tip = None
    if payload > 0:
        import yourdfpy

        tip = _tip_link(robot)
        point = 1e-6 * np.eye(3)  # a point mass, regularised so the tensor stays valid
        robot.links.append(yourdfpy.Link(
            name="cdl_payload",
            inertial=yourdfpy.Inertial(origin=np.eye(4), mass=float(payload), inertia=point)))
        robot.joints.append(yourdfpy.Joint(name="cdl_payload_joint", type="fixed", parent=tip,
                                           child="cdl_payload", origin=np.eye(4)))
    out = urdf.write_xml_string()
    out = out.decode() if isinstance(out, bytes) else out
    return out, {"mass_factors": factors, "link_masses": masses, "payload": payload,
                 "payload_link": tip}
