"""Robots: example-robot-data arms, locked and continuous joints, refusals, heterogeneity."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from cdl_el import config
from cdl_el.errors import RobotError
from cdl_el.plant import Plant
from cdl_el.robots import ROBOTS, load_robot, load_urdf_text, robot_urdf_path
from cdl_el.scenario import build

EXPECTED_DOF = {"ur3": 6, "ur5": 6, "ur10": 6, "panda": 7, "z1": 6, "xarm7": 7, "so100": 5,
                "so101": 5, "double_pendulum": 2, "double_pendulum_continuous": 2, "kinova": 6}


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_registry_arm_loads_with_expected_dof(name):
    """Every listed arm loads fixed-base with its arm joints only (grippers locked)."""
    robot = load_robot(name)
    assert robot.dof == EXPECTED_DOF[name]
    assert not any("finger" in j or "gripper" in j.lower() for j in robot.joint_names)
    assert robot.model.joints[1].shortname() != "JointModelFreeFlyer"
    # Several agents of the arm share one merged Pinocchio model (appendModel needs unique
    # frame names: the z1 and so100 have a link and a fixed joint of the same name), and
    # its ABA equals the per-agent ABA.
    plant = Plant([robot, robot, robot])
    rng = np.random.default_rng(1)
    q, dq, tau = (rng.normal(scale=0.3, size=(3, robot.dof)) for _ in range(3))
    merged = plant.acceleration(q.ravel(), dq.ravel(), tau.ravel()).reshape(3, robot.dof)
    np.testing.assert_allclose(merged, plant.acceleration_per_agent(q, dq, tau), rtol=1e-9,
                               atol=1e-9 * np.abs(merged).max())


def test_locked_fingers_are_fixed_at_their_value():
    """Panda's fingers are locked at 0 and leave 7 DOF; a chosen value moves the finger."""
    robot = load_robot("panda")
    assert robot.locked == {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    opened = load_robot("panda", lock_values={"panda_finger_joint1": 0.03})
    assert opened.locked["panda_finger_joint1"] == pytest.approx(0.03)
    d0, d1 = robot.model.createData(), opened.model.createData()
    q = np.zeros(7)
    pin.forwardKinematics(robot.model, d0, q)
    pin.forwardKinematics(opened.model, d1, q)
    f0 = robot.model.getFrameId("panda_leftfinger")
    pin.updateFramePlacements(robot.model, d0)
    pin.updateFramePlacements(opened.model, d1)
    gap = np.linalg.norm(d1.oMf[f0].translation - d0.oMf[f0].translation)
    assert gap == pytest.approx(0.03, abs=1e-9)


@pytest.mark.parametrize("name", ["double_pendulum_continuous", "kinova"])
def test_continuous_joints_enter_as_angles(name):
    """For nq != nv, the plant maps angles to (cos, sin): ABA on angles equals ABA on the
    configuration Pinocchio builds from them, per agent and merged."""
    robot = load_robot(name)
    assert robot.has_continuous_joints
    plant = Plant([robot, robot])
    rng = np.random.default_rng(0)
    theta, dq, tau = (rng.normal(size=(2, robot.dof)) for _ in range(3))
    ref = np.stack([pin.aba(robot.model, robot.model.createData(),
                            pin.integrate(robot.model, pin.neutral(robot.model), theta[i]),
                            dq[i], tau[i]) for i in range(2)])
    np.testing.assert_allclose(plant.acceleration_per_agent(theta, dq, tau), ref, atol=1e-10)
    merged = plant.acceleration(theta.ravel(), dq.ravel(), tau.ravel()).reshape(2, -1)
    np.testing.assert_allclose(merged, ref, atol=1e-9)


def test_floating_base_and_closed_chain_are_refused():
    """A floating joint and a link with two parents are clear RobotErrors."""
    floating = """<robot name="f"><link name="world"/><link name="b"/>
      <joint name="free" type="floating"><parent link="world"/><child link="b"/></joint>
      </robot>"""
    with pytest.raises(RobotError, match="fixed-base"):
        load_urdf_text(floating, "f.urdf")
    closed = """<robot name="c"><link name="a"/><link name="b"/><link name="c"/>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="revolute"><parent link="a"/><child link="c"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j3" type="revolute"><parent link="c"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""
    with pytest.raises(RobotError, match="closed chain"):
        load_urdf_text(closed, "c.urdf")


def test_unknown_robot_and_unknown_locked_joint():
    """Unknown names list the valid ones; locking a missing joint names the movable ones."""
    with pytest.raises(RobotError, match="ur5"):
        robot_urdf_path("ur6")
    with pytest.raises(RobotError, match="shoulder_pan_joint"):
        load_robot("ur5", lock_values={"no_such_joint": 0.0})


def _ur5_cfg(**robots) -> dict:
    raw = {"robots": {"name": "ur5", "agents": 3, **robots}, "simulation": {"duration": 1.0}}
    return config.validate(raw)


def test_heterogeneity_scales_masses_within_bounds_reproducibly():
    """Factors lie in [1-F, 1+F], differ between agents, and repeat with the same seed."""
    a, b = build(_ur5_cfg(heterogeneity=0.2)), build(_ur5_cfg(heterogeneity=0.2))
    base = load_robot("ur5")
    base_mass = np.array([base.model.inertias[j].mass for j in range(1, 7)])
    masses = []
    for robot in a.robots:
        f = np.array(list(robot.parameters["mass_factors"].values()))
        assert np.all((f >= 0.8) & (f <= 1.2))
        m = np.array([robot.model.inertias[j].mass for j in range(1, 7)])
        masses.append(m)
        assert not np.allclose(m, base_mass)
    assert not np.allclose(masses[0], masses[1])
    for ra, rb in zip(a.robots, b.robots, strict=True):
        assert ra.urdf_text == rb.urdf_text


def test_payload_adds_its_mass():
    """A 1 kg payload adds 1 kg to the last body of every agent."""
    plain, loaded = build(_ur5_cfg()), build(_ur5_cfg(payload=1.0))
    m0 = sum(i.mass for i in plain.robots[0].model.inertias)
    m1 = sum(i.mass for i in loaded.robots[0].model.inertias)
    assert m1 - m0 == pytest.approx(1.0)


def test_run_directory_records_per_agent_robots(tmp_path):
    """robots/agent_<i>.urdf and robots/parameters.json hold what each agent used."""
    from cdl_el.cli import main

    out = tmp_path / "run"
    assert main(["--robot", "ur3", "--agents", "2", "--heterogeneity", "0.1", "--seed", "7",
                 "--set", "controller.K=[5, 5, 2, 0.2, 0.2, 0.05]", "--duration", "0.5",
                 "--out", str(out), "--quiet", "--no-figures"]) == 0
    params = json.loads((out / "robots" / "parameters.json").read_text())
    assert [p["agent"] for p in params] == [1, 2]
    assert all(0.9 <= f <= 1.1 for p in params for f in p["mass_factors"].values())
    urdf = (out / "robots" / "agent_2.urdf").read_text()
    model = pin.buildModelFromXML(urdf)
    assert model.nv == 6
