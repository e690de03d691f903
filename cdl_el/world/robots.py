"""Loading robot arms from URDF into Pinocchio models (the plant side only).

A robot here is a fixed-base serial arm. Joints that are not part of the arm (grippers,
fingers) are locked at a configured value (Pinocchio reduced model). 1-DOF revolute and
prismatic joints enter the controller as their coordinate; a continuous (unbounded)
joint, whose Pinocchio configuration is (cos, sin) with nq != nv, enters as its angle:
:meth:`Robot.configuration` maps the controller's angles to Pinocchio's configuration.

The arms of example-robot-data are loaded from the package's data (version 6 ships the
URDFs and meshes only; the Python loaders moved to example-robot-data-loaders, which pins
the data to 5.0). We depend on the data alone and build the models ourselves with
Pinocchio, so the newest data is used and meshes resolve offline from the installed
package. The learner never imports this module.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import sys
import tempfile
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from cdl_el.config import DEFAULT_LOCK_PATTERN
from cdl_el.errors import RobotError


@dataclass(frozen=True)
class RobotSpec:
    """An arm of example-robot-data.

    Attributes:
        urdf: Path below the package's ``robots`` folder.
        ready: A nominal ("ready") pose of the arm's unlocked joints [rad], or None for the
            middle of the joint range (neutral where unlimited).
        description: One line for ``cdl-el robots``.
        chain: ``(root_link, tip_link)``: only the joints between them are the arm, every
            other movable joint is locked (one arm of a bigger robot); None: the whole URDF.
    """

    urdf: str
    ready: tuple[float, ...] | None = None
    description: str = ""
    chain: tuple[str, str] | None = None


ROBOTS: dict[str, RobotSpec] = {
    "ur3": RobotSpec("ur_description/urdf/ur3_robot.urdf",
                     (0.0, -1.2, 1.2, -1.57, -1.57, 0.0), "Universal Robots UR3, 6 DOF"),
    "ur5": RobotSpec("ur_description/urdf/ur5_robot.urdf",
                     (0.0, -1.2, 1.2, -1.57, -1.57, 0.0), "Universal Robots UR5, 6 DOF"),
    "ur10": RobotSpec("ur_description/urdf/ur10_robot.urdf",
                      (0.0, -1.2, 1.2, -1.57, -1.57, 0.0), "Universal Robots UR10, 6 DOF"),
    "ur5_gripper": RobotSpec("ur_description/urdf/ur5_gripper.urdf",
                             (0.0, -1.2, 1.2, -1.57, -1.57, 0.0),
                             "Universal Robots UR5 with a gripper body, 6 DOF"),
    "panda": RobotSpec("panda_description/urdf/panda.urdf",
                       (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
                       "Franka Emika Panda, 7 DOF (fingers locked)"),
    "z1": RobotSpec("z1_description/urdf/z1.urdf", (0.0, 1.0, -1.0, 0.0, 0.0, 0.0),
                    "Unitree Z1, 6 DOF (gripper locked)"),
    # Shoulder lifted off the vertical: at q2 = 0 joints 1 and 3 are coaxial (singular).
    "xarm7": RobotSpec("xarm_description/urdf/xarm7.urdf",
                       (0.0, 0.5, 0.0, 1.2, 0.0, 1.0, 0.0), "UFactory xArm7, 7 DOF"),
    "so100": RobotSpec("so_arm_description/urdf/so100.urdf", None,
                       "SO-ARM100, 5 DOF (gripper locked)"),
    "so101": RobotSpec("so_arm_description/urdf/so101.urdf", None,
                       "SO-ARM101, 5 DOF (gripper locked)"),
    "double_pendulum": RobotSpec("double_pendulum_description/urdf/double_pendulum.urdf",
                                 (0.0, 0.0), "planar double pendulum, 2 DOF"),
    "double_pendulum_continuous": RobotSpec(
        "double_pendulum_description/urdf/double_pendulum_continuous.urdf", (0.0, 0.0),
        "planar double pendulum with continuous joints, 2 DOF"),
    "kinova": RobotSpec("kinova_description/robots/kinova.urdf", None,
                        "Kinova Jaco2 6 DOF (three continuous joints)"),
    "asr_twodof": RobotSpec("asr_twodof_description/urdf/TwoDofs.urdf", None,
                            "ASR two-DOF planar arm, 2 DOF"),
    "finger_edu": RobotSpec("finger_edu_description/robots/finger_edu.urdf", None,
                            "TriFinger Edu finger, 3 DOF"),
    "talos_left_arm": RobotSpec("talos_data/robots/talos_left_arm.urdf", None,
                                "PAL Talos left arm, 6 DOF (gripper locked)"),
    "baxter_left": RobotSpec("baxter_description/urdf/baxter.urdf", None,
                             "Rethink Baxter left arm s0..w2, 7 DOF (rest of the robot "
                             "locked)", chain=("left_arm_mount", "left_wrist")),
    "baxter_right": RobotSpec("baxter_description/urdf/baxter.urdf", None,
                              "Rethink Baxter right arm s0..w2, 7 DOF (rest of the robot "
                              "locked)", chain=("right_arm_mount", "right_wrist")),
    "tiago_arm": RobotSpec("tiago_description/robots/tiago.urdf", None,
                           "PAL TIAGo arm arm_1..arm_7, 7 DOF (base, torso, head and hand "
                           "locked)", chain=("torso_lift_link", "arm_7_link")),
}


@lru_cache(maxsize=1)
def example_robot_data_share() -> Path:
    """The ``share`` folder holding ``example-robot-data/robots`` (the meshes' package root)."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise RobotError("example-robot-data is not installed; pip install "
                         "'example-robot-data>=6'") from None
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    if not (share / "example-robot-data" / "robots").is_dir():
        raise RobotError(f"example-robot-data is installed but has no robots folder at {share}")
    return share


def robot_urdf_path(name: str) -> Path:
    """URDF file of the example-robot-data arm ``name``."""
    if name not in ROBOTS:
        raise RobotError(f"unknown robot '{name}'; 'cdl-el robots' lists the available ones: "
                         f"{', '.join(sorted(ROBOTS))}")
    return example_robot_data_share() / "example-robot-data" / "robots" / ROBOTS[name].urdf


@dataclass
class Robot:
    """A Pinocchio model of one arm and where it came from.

    Attributes:
        name: The URDF's robot name.
        source: Path of the URDF it was loaded from (for visuals and provenance).
        model: Pinocchio model (fixed base, locked joints removed).
        locked: Names and values of the joints locked out of the arm.
        urdf_text: The URDF the model was built from (after any per-agent scaling).
        parameters: Per-link masses [kg] and scale factors actually used.
        package_dirs: Folders that ``package://`` mesh paths resolve against.
        parser_notes: What urdfdom, the parser inside Pinocchio, reported of a file it
            built a model from anyway (e.g. "Inertial element must have inertia element
            (link 'tip', its inertial)"), for the run's warnings.
    """

    name: str
    source: Path
    model: pin.Model
    locked: dict[str, float] = field(default_factory=dict)
    urdf_text: str = ""
    parameters: dict = field(default_factory=dict)
    package_dirs: list[str] = field(default_factory=list)
    parser_notes: tuple[str, ...] = ()

    @property
    def dof(self) -> int:
        """Number of actuated joints n (= nv)."""
        return self.model.nv

    @property
    def has_continuous_joints(self) -> bool:
        return self.model.nq != self.model.nv

    @property
    def joint_names(self) -> list[str]:
        return [str(name) for name in list(self.model.names)[1:]]

    def branches(self) -> tuple[str, list[tuple[str, int]]]:
        """The URDF's root link and, per branch of its movable joints (after locking), the
        link at its end and the movable joints from the root to it, in file order: one
        entry for an arm, several for a tree (a humanoid, two arms, unlocked fingers)."""
        return urdf_branches(ET.fromstring(self.urdf_text))

    def branch_note(self) -> str | None:
        """For a URDF whose movable joints branch: one clause saying so, with the
        ``--chain`` that keeps the branch with the most joints (shell-quoted; left out for
        link names with a colon, which ROOT:TIP cannot carry); None for one branch."""
        root, tips = self.branches()
        if len(tips) < 2:
            return None
        ends = ", ".join(tip for tip, _ in tips[:8]) + (f", ... ({len(tips)} in all)"
                                                         if len(tips) > 8 else "")
        longest = max(tips, key=lambda tip: tip[1])[0]
        hint = (f", e.g. --chain {shlex.quote(f'{root}:{longest}')}"
                if ":" not in root + longest else "")
        return (f"the URDF's {self.dof} joints form {len(tips)} branches, ending at links "
                f"{ends}; for one branch pass --chain ROOT:TIP (robots.chain in a config){hint}")

    def configuration(self, theta: np.ndarray) -> np.ndarray:
        """Pinocchio configuration (nq,) of joint coordinates theta (nv,) [rad or m]."""
        if not self.has_continuous_joints:
            return np.asarray(theta, dtype=float)
        return pin.integrate(self.model, pin.neutral(self.model), np.asarray(theta, float))

    def angle_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper limits per joint coordinate; +-inf where unlimited."""
        lo, hi = np.full(self.dof, -np.inf), np.full(self.dof, np.inf)
        for j in range(1, self.model.njoints):
            joint = self.model.joints[j]
            if joint.nq == joint.nv:
                a = self.model.lowerPositionLimit[joint.idx_q]
                b = self.model.upperPositionLimit[joint.idx_q]
                if b > a and np.isfinite(a) and np.isfinite(b) and (b - a) < 1e6:
                    lo[joint.idx_v], hi[joint.idx_v] = a, b
        return lo, hi

    def nominal(self, ready: tuple[float, ...] | None = None) -> np.ndarray:
        """A nominal pose: ``ready`` if given, else the middle of each joint's range (0 where
        unlimited)."""
        if ready is not None:
            q = np.asarray(ready, dtype=float)
            if q.shape != (self.dof,):
                raise RobotError(f"ready pose of '{self.name}' has {q.size} values, the arm "
                                 f"has {self.dof} joints")
            return q
        lo, hi = self.angle_limits()
        bounded = np.isfinite(lo) & np.isfinite(hi)
        # Only bounded joints are averaged: -inf + inf would warn (and is not used).
        mid = np.zeros(self.dof)
        mid[bounded] = 0.5 * (lo[bounded] + hi[bounded])
        return mid


def _check_structure(root: ET.Element, where: str) -> None:
    """Refuse floating bases and closed chains before Pinocchio sees the file."""
    children: dict[str, str] = {}
    parent_of: dict[str, str] = {}  # child link -> parent link
    for joint in root.findall("joint"):
        jtype = joint.get("type", "")
        jname = joint.get("name", "?")
        if jtype in ("floating", "planar"):
            raise RobotError(f"{where}: joint '{jname}' is {jtype}; only fixed-base arms are "
                             "supported (remove the floating joint or fix the base)")
        child = joint.find("child")
        if child is not None:
            link = child.get("link", "")
            if link in children:
                raise RobotError(f"{where}: link '{link}' is the child of both "
                                 f"'{children[link]}' and '{jname}' (a closed chain); only "
                                 "serial/tree arms are supported")
            children[link] = jname
            parent = joint.find("parent")
            if parent is not None:
                parent_of[link] = parent.get("link", "")
    # Each link has one parent joint at most (above), so a loop is a link that is its own
    # ancestor; Pinocchio would drop the part cut off from the root without a word.
    for start in parent_of:
        seen, link = {start}, parent_of[start]
        while link in parent_of:
            if link in seen:
                raise RobotError(f"{where}: the joints form a loop through link '{link}' (a "
                                 "closed chain); only serial/tree arms are supported")
            seen.add(link)
            link = parent_of[link]


def _check_limits(root: ET.Element, where: str) -> None:
    """Refuse a movable joint without the <limit effort velocity> URDF requires of a
    revolute or prismatic joint and of any <limit> given (urdfdom refuses it with a message
    Pinocchio does not pass on); run after locking, which turns the joints it locks into
    fixed ones without limits."""
    for joint in root.findall("joint"):
        jtype, jname = joint.get("type", ""), joint.get("name", "?")
        limit = joint.find("limit")
        needs = jtype in ("revolute", "prismatic") or limit is not None
        if not needs or (limit is not None and limit.get("effort") is not None
                         and limit.get("velocity") is not None):
            continue
        unit, span = ("rad", "3.14") if jtype != "prismatic" else ("m", "1")
        got = "no <limit>" if limit is None else "a <limit> without " + " and ".join(
            a for a in ("effort", "velocity") if limit.get(a) is None)
        given = {} if limit is None else limit.attrib
        fix = (f'<limit lower="{given.get("lower", "-" + span)}" '
               f'upper="{given.get("upper", span)}" effort="{given.get("effort", "0")}" '
               f'velocity="{given.get("velocity", "0")}"/>')
        raise RobotError(
            f"{where}: joint '{jname}' is {jtype} but has {got}, which URDF requires; "
            f"write {fix} in it (its range in {unit}; 0: no effort or speed limit)"
            + (', or make it type="continuous"' if jtype == "revolute" and limit is None
               else ""))


#: The numeric attributes of joints and inertials that urdfdom reads (tag -> attribute ->
#: how many numbers). A slip there (a comma between the numbers, a fourth number, a space
#: around a mass) and urdfdom cannot read it: Pinocchio then refuses a joint with a bare
#: "not a valid URDF model", and loads a link without its <inertial> (no mass, centre of
#: mass or inertia) raising nothing. Visuals are not checked: a slip there changes what
#: playback draws, not the dynamics.
_JOINT_NUMBERS = {
    "origin": {"xyz": 3, "rpy": 3},
    "axis": {"xyz": 3},
    "limit": {k: 1 for k in ("lower", "upper", "effort", "velocity")},
    "dynamics": {"damping": 1, "friction": 1},
    "safety_controller": {k: 1 for k in ("soft_lower_limit", "soft_upper_limit",
                                         "k_position", "k_velocity")},
    "mimic": {"multiplier": 1, "offset": 1},
    "calibration": {"rising": 1, "falling": 1},
}
_INERTIAL_NUMBERS = {
    "origin": {"xyz": 3, "rpy": 3},
    "mass": {"value": 1},
    "inertia": {k: 1 for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
}
#: What locking a joint reads of it (:func:`_lock_joints`); the rest it removes.
_READ_BY_LOCKING = ("origin", "axis", "limit")
# A C++ double as urdfdom reads it (istringstream): no inf/nan, no hex, no underscores.
_DECIMAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def _number_slip(attr: str, value: str, count: int, strict: bool) -> str | None:
    """Why ``value`` is not ``count`` numbers as urdfdom reads them (None: it is), with the
    value to write where that is unambiguous. ``strict``: a single number with spaces
    around it is a slip too (urdfdom's inertial parser refuses it)."""
    tokens = [t for t in value.split(" ") if t]
    if count == 1 and strict and tokens != [value]:
        tokens = [value]
    if len(tokens) == count and all(_DECIMAL.fullmatch(t) for t in tokens):
        return None
    what = "a number" if count == 1 else f"{count} numbers separated by spaces"
    if "$(" in value or "${" in value:
        return (f"which is not {what}; it is a xacro expression: expand the file first (pip "
                "install xacro; xacro robot.urdf.xacro > robot.urdf)")
    # Commas as separators ("1.57, 1.31 1.57", "0,-1,0"), never as decimal marks: a comma
    # between two digits next to a space ("0,5 1") may be either, and gets no hint.
    fixed = [t for t in re.split(r"[\s,]+", value.strip()) if t]
    ambiguous = re.search(r"\d,\d", value) is not None and " " in value.strip()
    if (not ambiguous and len(fixed) == count and all(_DECIMAL.fullmatch(t) for t in fixed)
            and " ".join(fixed) != value):
        return f'which is not {what}; write {attr}="{" ".join(fixed)}"'
    return f"which is not {what}"


def _check_numbers(root: ET.Element, where: str, *, locking: bool) -> None:
    """Refuse a numeric attribute of a joint or of a link's <inertial> that urdfdom cannot
    read: the error names the element and the attribute and, where it is clear, the value
    to write. ``locking``: before locking, only what locking reads of every joint; after
    it, the rest (a locked joint has lost its other elements). urdfdom reads the first
    element of each kind, and no axis of a fixed joint."""
    checks = []
    for joint in root.findall("joint"):
        for tag, attrs in _JOINT_NUMBERS.items():
            if (tag in _READ_BY_LOCKING) != locking:
                continue
            if tag == "axis" and joint.get("type") in ("fixed", "floating"):
                continue
            checks.append(("joint", joint, joint.find(tag), attrs, False))
    if not locking:
        for link in root.findall("link"):
            inertial = link.find("inertial")
            if inertial is not None:
                checks.extend(("link", link, inertial.find(tag), attrs, True)
                              for tag, attrs in _INERTIAL_NUMBERS.items())
    for kind, owner, el, attrs, strict in checks:
        if el is None:
            continue
        for attr, count in attrs.items():
            value = el.get(attr)
            slip = None if value is None else _number_slip(attr, value, count, strict)
            if slip is not None:
                raise RobotError(f"{where}: {kind} '{owner.get('name', '?')}' has "
                                 f"<{el.tag} {attr}=\"{value}\">, {slip}")


_MOVABLE = ("revolute", "continuous", "prismatic")


def _tree(root: ET.Element) -> tuple[dict[str, list[ET.Element]], dict[str, ET.Element]]:
    """The joints of a URDF below each link (parent link -> joints), and the joint above
    each link (child link -> joint: one at most, :func:`_check_structure`)."""
    below: dict[str, list[ET.Element]] = {}
    by_child: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is not None:
            below.setdefault(parent.get("link", ""), []).append(j)
        if child is not None:
            by_child[child.get("link", "")] = j
    return below, by_child


def _moved_by(below: dict[str, list[ET.Element]], joint: ET.Element) -> set[str]:
    """The joint itself (if movable) and every movable joint in the subtree of its child
    link."""
    out, stack = set(), [joint]
    while stack:
        j = stack.pop()
        if j.get("type") in _MOVABLE:
            out.add(j.get("name", ""))
        child = j.find("child")
        stack.extend(below.get(child.get("link", "") if child is not None else "", []))
    return out


def urdf_branches(root: ET.Element) -> tuple[str, list[tuple[str, int]]]:
    """:meth:`Robot.branches` of a URDF that :func:`_check_structure` accepted (a tree, so
    every walk up ends at the root): its root link (the one that is no joint's child) and,
    for each movable joint with no movable joint below it, its child link and the number of
    movable joints on the path from the root to it, in file order."""
    below, by_child = _tree(root)
    links = [link.get("name", "") for link in root.findall("link")]
    root_link = next((link for link in links if link not in by_child), links[0] if links else "")

    def depth(link: str) -> int:
        count = 0
        while link in by_child:
            j = by_child[link]
            count += j.get("type") in _MOVABLE
            link = j.find("parent").get("link", "")
        return count

    return root_link, [
        (j.find("child").get("link", ""), depth(j.find("child").get("link", "")))
        for j in root.findall("joint")
        if j.get("type") in _MOVABLE and _moved_by(below, j) == {j.get("name", "")}]


def _locked_set(root: ET.Element, where: str, pattern: str | None,
                chain: tuple[str, str] | None) -> set[str]:
    """The movable joints that are not part of the arm.

    * ``chain = (root_link, tip_link)``: every movable joint off the path between them.
    * Otherwise the hand: joints whose name matches ``pattern``, and everything they move
      (the joints below their child link). If that would leave no
      joint at all, the URDF is itself the "hand" (a finger robot) and the pattern is not
      applied.
    * Always: a joint with ``<mimic>`` is never an independent DOF, so it is locked, with
      its drive joint and everything they move (a gripper's drive joint and knuckles).
    """
    movable = {j.get("name", ""): j for j in root.findall("joint") if j.get("type") in _MOVABLE}
    below, by_child = _tree(root)
    mimic: set[str] = set()
    for j in movable.values():
        m = j.find("mimic")
        if m is not None:
            mimic |= _moved_by(below, j)
            driver = movable.get(m.get("joint", ""))
            if driver is not None:
                mimic |= _moved_by(below, driver)
    if chain is not None:
        links = {link.get("name", "") for link in root.findall("link")}
        for which, link in zip(("root", "tip"), chain, strict=True):
            if link not in links:
                raise RobotError(f"URDF '{where}': robots.chain {which} link '{link}' is not a "
                                 f"link of this URDF (it has {len(links)} links, e.g. "
                                 f"{', '.join(sorted(links)[:8])})")
        path, link = set(), chain[1]
        while link != chain[0]:
            j = by_child.get(link)
            if j is None:
                raise RobotError(f"URDF '{where}': robots.chain tip link '{chain[1]}' does not "
                                 f"hang below root link '{chain[0]}'; give ROOT:TIP along one "
                                 "branch of the tree")
            if j.get("type") in _MOVABLE:
                path.add(j.get("name", ""))
            link = j.find("parent").get("link", "")
        return (set(movable) - path) | mimic
    hand: set[str] = set()
    if pattern:
        for name, j in movable.items():
            if re.search(pattern, name, re.IGNORECASE):
                hand |= _moved_by(below, j)
        if not set(movable) - hand - mimic:
            hand = set()
    return hand | mimic


def _lock_joints(root: ET.Element, where: str, pattern: str | None,
                 values: dict[str, float], chain: tuple[str, str] | None = None
                 ) -> dict[str, float]:
    """Turn the locked joints of the URDF tree (:func:`_locked_set`, and every joint named
    in ``values``) into fixed joints at their locked value.

    Editing the URDF (rather than Pinocchio's reduced model) keeps every frame name
    unique and gives visuals and dynamics the same locked pose. A revolute joint locked at
    v becomes a fixed joint with origin ``origin * Rot(axis, v)``; a prismatic one
    ``origin * Trans(axis v)``. Default value: 0, or the lower limit if 0 is outside.
    """
    movable = {j.get("name", ""): j for j in root.findall("joint")
               if j.get("type") in _MOVABLE}
    for name in values:
        if name not in movable:
            raise RobotError(f"URDF '{where}': cannot lock joint '{name}', which is not a "
                             f"movable joint; movable joints: {', '.join(movable)}")
    to_lock = _locked_set(root, where, pattern, chain) | set(values)
    locked: dict[str, float] = {}
    for name, joint in movable.items():
        if name not in to_lock:
            continue
        limit = joint.find("limit")
        lower = float(limit.get("lower", 0.0)) if limit is not None else 0.0
        upper = float(limit.get("upper", 0.0)) if limit is not None else 0.0
        value = values.get(name, 0.0 if not (upper > lower and not lower <= 0 <= upper)
                           else lower)
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None
                                            else "1 0 0").split()])
        axis = axis / np.linalg.norm(axis)
        origin = joint.find("origin")
        xyz = np.array([float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None
                                           else "0 0 0").split()])
        rpy = np.array([float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None
                                           else "0 0 0").split()])
        R = pin.rpy.rpyToMatrix(*rpy)
        if joint.get("type") == "prismatic":
            xyz = xyz + R @ (axis * value)
        else:
            R = R @ pin.AngleAxis(value, axis).matrix()
        if origin is None:
            origin = ET.SubElement(joint, "origin")
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
        origin.set("rpy", " ".join(repr(float(v)) for v in pin.rpy.matrixToRpy(R)))
        joint.set("type", "fixed")
        for tag in ("axis", "limit", "dynamics", "mimic", "safety_controller"):
            for el in joint.findall(tag):
                joint.remove(el)
        locked[name] = float(value)
    return locked


_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def native_stderr(out: list[str]) -> Iterator[list[str]]:
    """Collect what C++ code (urdfdom, inside Pinocchio) writes to the process's stderr
    while the block runs, into ``out`` (one string), instead of the terminal: Python's
    ``sys.stderr`` never sees it, so it can only be caught at file descriptor 2. Other
    threads' writes to it in that time are collected too; two captures never overlap. If
    there is no descriptor 2 to redirect, nothing is collected."""
    with _STDERR_LOCK:
        if sys.stderr is not None:
            sys.stderr.flush()
        try:
            saved = os.dup(2)
        except OSError:
            yield out
            return
        try:
            with tempfile.TemporaryFile() as tmp:
                os.dup2(tmp.fileno(), 2)
                try:
                    yield out
                finally:
                    os.dup2(saved, 2)
                    tmp.seek(0)
                    out.append(tmp.read().decode(errors="replace"))
        finally:
            os.close(saved)


#: urdfdom's summaries of an error it printed just before ("... for Link [x]"), and its
#: generic last words.
_URDFDOM_SUMMARIES = re.compile(r"Could not parse (visual|collision|inertial|link) element|"
                                r"joint xml is not initialized correctly|Failed to build tree")
#: The one inertial slip Pinocchio reads past: it keeps the link's mass, as a point.
_NO_INERTIA = "Inertial element must have inertia element"


def _urdfdom_findings(text: str) -> list[tuple[str, str | None, str | None]]:
    """urdfdom's "Error:" messages in ``text`` as (message, link, element), each once: a
    summary "Could not parse <element> element for Link [<link>]" is folded into the
    reason printed just before it."""
    found: list[tuple[str, str | None, str | None]] = []
    folded = False
    for message in (m.strip() for m in re.findall(r"Error:\s*(.+)", text)):
        summary = re.match(r"Could not parse (\w+) element for Link \[([^\]]*)\]", message)
        if summary and found and not folded:
            found[-1] = (found[-1][0], summary.group(2), summary.group(1))
            folded = True
            continue
        folded = bool(summary)
        found.append((message, None, None))
    return list(dict.fromkeys(found))


def _urdfdom_error(found: list[tuple[str, str | None, str | None]]) -> str | None:
    """The message of the error that made urdfdom refuse the file: the first that is
    neither a summary nor a visual's or collision's (links are read before joints, and
    Pinocchio builds a model whatever a visual says)."""
    for message, _, element in found:
        if element not in ("visual", "collision") and not _URDFDOM_SUMMARIES.search(message):
            return message
    return found[0][0] if found else None


def load_urdf_text(
    text: str,
    where: str,
    source: Path | None = None,
    *,
    lock: str | None = DEFAULT_LOCK_PATTERN,
    lock_values: dict[str, float] | None = None,
    package_dirs: list[str] | None = None,
    chain: tuple[str, str] | None = None,
) -> Robot:
    """Build a fixed-base arm from URDF text (see :func:`load_urdf`)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        # Attributes of tools such as Drake (drake:...) often come without their namespace
        # declaration; Pinocchio ignores them, so declare the prefixes and read on.
        declared = _declare_prefixes(text) if "unbound prefix" in str(exc) else None
        if declared is None:
            raise RobotError(f"URDF file '{where}' is not well-formed XML: {exc}") from None
        text = declared
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc2:
            raise RobotError(f"URDF file '{where}' is not well-formed XML: {exc2}") from None
    if root.tag != "robot":
        raise RobotError(f"URDF file '{where}' has root element <{root.tag}>, expected <robot>")
    _check_structure(root, f"URDF '{where}'")
    _check_numbers(root, f"URDF '{where}'", locking=True)  # what locking reads of the joints
    locked = _lock_joints(root, where, lock, dict(lock_values or {}), chain)
    # The rest as Pinocchio will read it: a locked joint is fixed, without limits.
    _check_numbers(root, f"URDF '{where}'", locking=False)
    _check_limits(root, f"URDF '{where}'")
    if locked:
        text = ET.tostring(root, encoding="unicode")
    printed: list[str] = []
    failure: Exception | None = None
    with native_stderr(printed):
        try:
            model = pin.buildModelFromXML(text)
        except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError
            failure = exc
    found = _urdfdom_findings("".join(printed))
    if failure is not None:
        # urdfdom's own message names the element ("Joint [j1] has no known type
        # [revolving]"); Pinocchio's says only that the model is not valid.
        msg = _urdfdom_error(found) or (str(failure).strip().splitlines()[0]
                                        if str(failure).strip() else type(failure).__name__)
        raise RobotError(f"Pinocchio cannot build a model from '{where}': {msg}; fix the "
                         "URDF there") from None
    # What urdfdom said of a model that loads is a warning of the run ...
    notes = tuple(message if link is None else f"{message} (link '{link}', its {element})"
                  for message, link, element in found)
    for note, (message, _, element) in zip(notes, found, strict=True):
        # ... except an <inertial> it could not read, which Pinocchio loads without it: no
        # mass at all (a tab between its numbers, which the checks above never see).
        if element == "inertial" and message != _NO_INERTIA:
            raise RobotError(f"URDF '{where}': urdfdom could not read an <inertial> ({note}), "
                             "and Pinocchio would load that link without its mass and "
                             "inertia; write its numbers as plain decimals separated by "
                             "single spaces")
    for j in range(1, model.njoints):
        if model.joints[j].nv != 1:
            raise RobotError(f"URDF '{where}': joint '{model.names[j]}' has "
                             f"{model.joints[j].nv} DOF; only 1-DOF joints are supported")
    if model.nv == 0:
        left = " left after locking" if locked else ""
        raise RobotError(f"URDF '{where}' has no movable joint{left}; an arm needs at least one")
    masses = {str(model.names[j]): float(model.inertias[j].mass) for j in range(1, model.njoints)}
    return Robot(name=str(root.get("name", Path(where).stem)), source=source or Path(where),
                 model=model, locked=locked, urdf_text=text,
                 parameters={"joint_body_masses": masses},
                 package_dirs=list(package_dirs or []), parser_notes=notes)


def _declare_prefixes(text: str) -> str | None:
    """``text`` with a namespace declaration added to the root element for every prefix it
    uses without declaring (None if there is none to add)."""
    used = set(re.findall(r"[\s<]([A-Za-z_][\w.-]*):[A-Za-z_][\w.-]*\s*=?", text))
    declared = set(re.findall(r"xmlns:([A-Za-z_][\w.-]*)\s*=", text))
    missing = sorted(used - declared - {"xmlns", "xml", "http", "https", "package", "file"})
    match = re.search(r"<robot\b", text)
    if not missing or match is None:
        return None
    decl = "".join(f' xmlns:{p}="urn:cdl-el:undeclared:{p}"' for p in missing)
    return text[: match.end()] + decl + text[match.end():]


def parse_chain(text: str | None) -> tuple[str, str] | None:
    """``"ROOT:TIP"`` (two link names) as a tuple; None stays None."""
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise RobotError(f"robots.chain must be 'ROOT_LINK:TIP_LINK', got '{text}'")
    return parts[0].strip(), parts[1].strip()


def load_urdf(
    path: str | Path,
    *,
    lock: str | None = DEFAULT_LOCK_PATTERN,
    lock_values: dict[str, float] | None = None,
    chain: tuple[str, str] | None = None,
) -> Robot:
    """Load a fixed-base serial arm from ``path``.

    Args:
        path: URDF file.
        lock: Regular expression; joints whose name or child link matches are locked with
            everything they move (a hand; None: lock none). Mimic joints are always locked.
        lock_values: Joint name -> locked value [rad or m] (locks that joint too).
        chain: ``(root_link, tip_link)``: only the joints between them stay movable.

    Raises:
        RobotError: the file is missing, is not valid XML/URDF, has a floating base or a
            closed chain, or no movable joint.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotError(f"URDF file '{path}' does not exist; check the path in robots.urdf")
    text = path.read_text(errors="replace")
    dirs = [str(path.parent)]
    with contextlib.suppress(RobotError):  # meshes of example-robot-data, when installed
        dirs.append(str(example_robot_data_share()))
    return load_urdf_text(text, str(path), path, lock=lock, lock_values=lock_values,
                          package_dirs=dirs, chain=chain)


def load_robot(name: str, *, lock_values: dict[str, float] | None = None) -> Robot:
    """An arm of example-robot-data by name (``cdl-el robots`` lists them)."""
    return load_urdf(robot_urdf_path(name), lock_values=lock_values, chain=ROBOTS[name].chain)

