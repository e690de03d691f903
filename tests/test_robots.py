"""Robots: example-robot-data arms, locked and continuous joints, refusals, heterogeneity."""

from __future__ import annotations

import json
import re

import numpy as np
import pinocchio as pin
import pytest
from conftest import PENDULUM_URDF

from cdl_el import config
from cdl_el.errors import RobotError
from cdl_el.scenario import build
from cdl_el.world.plant import Plant
from cdl_el.world.robots import ROBOTS, load_robot, load_urdf_text, robot_urdf_path

EXPECTED_DOF = {"ur3": 6, "ur5": 6, "ur10": 6, "panda": 7, "z1": 6, "xarm7": 7, "so100": 5,
                "so101": 5, "double_pendulum": 2, "double_pendulum_continuous": 2, "kinova": 6,
                "ur5_gripper": 6, "asr_twodof": 2, "finger_edu": 3, "talos_left_arm": 6,
                "baxter_left": 7, "baxter_right": 7, "tiago_arm": 7}


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_registry_arm_loads_with_expected_dof(name):
    """Every listed arm loads fixed-base with its arm joints only (grippers locked)."""
    robot = load_robot(name)
    assert robot.dof == EXPECTED_DOF[name]
    if name != "finger_edu":  # a finger robot: its finger joints are the arm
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
    """For nq != nv, the plant takes angles: ABA on angles equals ABA on the configuration
    (cos, sin) Pinocchio builds from them, per agent and in the merged models (which hold
    the continuous joints as revolute ones)."""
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
    """A floating joint, a link with two parents, and joints that loop back to a link
    (cut off from the root: Pinocchio would drop them unsaid) are clear RobotErrors."""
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
    loop = _urdf(_joint("j1", "base", "a") + _fixed("xy", "x", "y") + _fixed("yx", "y", "x")
                 + _joint("xz", "x", "z"), "a x y z")
    with pytest.raises(RobotError, match="loop through link"):
        load_urdf_text(loop, "l.urdf")


@pytest.mark.parametrize(("broken", "phrase"), [
    (PENDULUM_URDF.replace('rpy="0 0 0"', 'rpy="0, 0, 0"'), "link 'rod' has <origin rpy="),
    (PENDULUM_URDF.replace('<axis xyz="0 -1 0"/>', '<axis xyz="0,-1,0"/>'), "joint 'j' has <axis"),
    (PENDULUM_URDF.replace('izz="0.02"', 'izz="0.02,"'), "<inertia izz="),
    (PENDULUM_URDF.replace('<limit lower="-2" upper="2" effort="10" velocity="10"/>', ""),
     "joint 'j' is revolute but has no <limit>"),
    (PENDULUM_URDF.replace(' effort="10"', ""), "a <limit> without effort"),
    # Pinocchio would load these without the link's inertial, raising nothing.
    (PENDULUM_URDF.replace('<mass value="1"/>', '<mass value="1,"/>'), "<mass value="),
    (PENDULUM_URDF.replace('<mass value="1"/>', '<mass value="1 "/>'), "<mass value="),
    # A <limit> given keeps its numbers in the fix (a velocity limit is not dropped).
    (PENDULUM_URDF.replace(' effort="10"', ""), 'velocity="10"/>'),
])
def test_a_urdf_slip_is_named_with_a_fix_that_loads(broken, phrase):
    """A number list written with commas (in a joint, or in an inertial, which Pinocchio
    would load zeroed), or a revolute joint without the limits URDF requires (urdfdom
    refuses it with a message Pinocchio drops): the error names the element, and the XML it
    says to write, pasted in its place, loads."""
    with pytest.raises(RobotError, match=re.escape(phrase)) as err:
        load_urdf_text(broken, "p.urdf")
    message = str(err.value)
    fix = re.search(r"write (<limit[^>]*/>|(\w+)=\"([^\"]*)\")", message)
    assert fix is not None, message
    if fix.group(1).startswith("<limit"):
        fixed = re.sub(r"<limit[^>]*/>", "", broken).replace(
            '<axis xyz="0 -1 0"/>', '<axis xyz="0 -1 0"/>' + fix.group(1))
    else:  # the message quotes the element as written: put the value it gives there
        written = re.search(r'<\w+ (\w+="[^"]*")>', message).group(1)
        assert written in broken, message
        fixed = broken.replace(written, fix.group(0).removeprefix("write "))
    robot = load_urdf_text(fixed, "p.urdf")
    assert robot.dof == 1


def test_an_inertial_urdfdom_cannot_read_is_refused_even_when_the_checks_pass():
    """A tab between an inertial's numbers (Python's XML parser makes it a space, urdfdom
    does not): Pinocchio would load the link with no mass; the error names the link."""
    tip = ('<link name="tip"><inertial><origin xyz="0.1\t0 0"/><mass value="0.5"/><inertia '
           'ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial></link>'
           '<joint name="j2" type="continuous"><parent link="rod"/><child link="tip"/>'
           '<origin xyz="0.5 0 0"/><axis xyz="0 -1 0"/></joint></robot>')
    with pytest.raises(RobotError, match=r"could not read an <inertial> .*link 'tip'"):
        load_urdf_text(PENDULUM_URDF.replace("</robot>", tip), "p.urdf")
    fixed = load_urdf_text(PENDULUM_URDF.replace("</robot>", tip.replace("\t", " ")), "p.urdf")
    assert fixed.model.inertias[2].mass == 0.5


def test_a_slip_in_a_visual_does_not_refuse_the_arm(capfd):
    """Pinocchio builds the model whatever a visual says (pybullet's racecar has a mesh
    scale of four numbers): the arm loads, with the same dynamics, and what urdfdom said
    is kept, with its link, for the run's warnings instead of raw lines on the terminal."""
    visual = ('<visual><geometry><mesh filename="rod.stl" scale="1 1 1 1"/></geometry>'
              '</visual></link>')
    capfd.readouterr()
    robot = load_urdf_text(PENDULUM_URDF.replace("</inertial></link>", "</inertial>" + visual),
                           "p.urdf")
    assert robot.dof == 1 and robot.model.inertias[1].mass == 1.0
    [note] = robot.parser_notes
    assert "Mesh scale was specified, but could not be parsed" in note
    assert note.endswith("(link 'rod', its visual)")
    assert capfd.readouterr().err == ""
    assert load_urdf_text(PENDULUM_URDF, "p.urdf").parser_notes == ()


def test_what_urdfdom_reports_of_an_arm_it_loads_is_one_warning_of_the_run(tmp_path, capfd):
    """An inertial without <inertia> (airo-models' Schunk gripper has one): the run completes
    and warns once, before it starts and in metrics.json, naming the link; its playback
    prints none of urdfdom's lines."""
    from cdl_el.app.cli import main

    point_mass = ('<link name="tip"><inertial><origin xyz="0.1 0 0"/><mass value="0.5"/>'
                  '</inertial></link><joint name="j2" type="continuous"><parent link="rod"/>'
                  '<child link="tip"/><origin xyz="0.5 0 0"/><axis xyz="0 -1 0"/></joint>'
                  '</robot>')
    urdf = tmp_path / "p.urdf"
    urdf.write_text(PENDULUM_URDF.replace("</robot>", point_mass))
    out = tmp_path / "run"
    capfd.readouterr()
    assert main(["--urdf", str(urdf), "--agents", "2", "--duration", "0.5", "--out",
                 str(out), "--quiet", "--no-figures"]) == 0
    err = capfd.readouterr().err
    said = "Inertial element must have inertia element (link 'tip', its inertial)"
    assert err.count(said) == 1 and "Error:" not in err, err
    [warning] = json.loads((out / "metrics.json").read_text())["warnings"]
    assert said in warning and "(p.urdf): urdfdom" in warning
    # Playing the run back rebuilds the arm from its saved URDF, quietly: it was said.
    assert main(["play", str(out), "--html", str(tmp_path / "p.html")]) == 0
    assert "Error:" not in capfd.readouterr().err


def test_what_urdfdom_does_not_read_is_not_refused_and_a_decimal_comma_gets_no_guess():
    """urdfdom reads no axis of a fixed joint and only the first <origin>: slips there load;
    "0,5 1" may be a decimal comma, so the error names it without guessing a value."""
    fixed = """<link name="cap"/><joint name="fix" type="fixed"><parent link="rod"/>
      <child link="cap"/><axis xyz="1,0,0"/></joint></robot>"""
    assert load_urdf_text(PENDULUM_URDF.replace("</robot>", fixed), "p.urdf").dof == 1
    second = PENDULUM_URDF.replace('<axis xyz="0 -1 0"/>',
                              '<origin xyz="0 0 0"/><origin xyz="1,2,3"/><axis xyz="0 -1 0"/>')
    assert load_urdf_text(second, "p.urdf").dof == 1
    with pytest.raises(RobotError, match=r"which is not 3 numbers separated by spaces$"):
        load_urdf_text(PENDULUM_URDF.replace('<axis xyz="0 -1 0"/>', '<axis xyz="0,5 -1 0"/>'),
                       "p.urdf")


def test_urdfdom_refusal_is_its_own_message_not_a_visual_slip_before_it(capfd):
    """A file urdfdom refuses for a joint type, with a visual slip before it that
    Pinocchio would let pass: the one error names the joint type, and nothing reaches the
    terminal at file-descriptor level."""
    visual = ('<visual><geometry><mesh filename="rod.stl" scale="1 1 1 1"/></geometry>'
              '</visual></link>')
    broken = PENDULUM_URDF.replace("</inertial></link>", "</inertial>" + visual).replace(
        'type="revolute"', 'type="revolving"')
    capfd.readouterr()
    with pytest.raises(RobotError, match=re.escape("no known type [revolving]")):
        load_urdf_text(broken, "p.urdf")
    assert capfd.readouterr().err == ""


def test_a_locked_joint_needs_no_limit():
    """A finger joint without <limit>, locked by the hand pattern, is fixed before Pinocchio
    reads the file: the arm loads, with the finger locked."""
    finger = """<link name="tip"><inertial><mass value="0.1"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial></link>
      <joint name="finger_joint" type="revolute"><parent link="rod"/><child link="tip"/>
      <origin xyz="0.5 0 0"/><axis xyz="0 0 1"/></joint></robot>"""
    robot = load_urdf_text(PENDULUM_URDF.replace("</robot>", finger), "p.urdf")
    assert robot.dof == 1 and "finger_joint" in robot.locked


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
    from cdl_el.app.cli import main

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


def _urdf(joints: str, links: str) -> str:
    inertial = ('<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" '
                'ixy="0" ixz="0" iyz="0"/></inertial>')
    body = "".join(f'<link name="{n}">{inertial}</link>' for n in links.split())
    return f'<robot name="t"><link name="base"/>{body}{joints}</robot>'


def _joint(name: str, parent: str, child: str, extra: str = "") -> str:
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child '
            f'link="{child}"/><origin xyz="0.1 0 0"/><axis xyz="0 0 1"/><limit lower="-1" '
            f'upper="1" effort="10" velocity="2"/>{extra}</joint>')


def _fixed(name: str, parent: str, child: str) -> str:
    return (f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child '
            f'link="{child}"/><origin xyz="0.1 0 0"/></joint>')


def test_mimic_joints_and_their_drive_are_never_independent():
    """A gripper's drive joint, the knuckles that mimic it and what they move are locked,
    whatever their names; the arm joints stay."""
    text = _urdf(_joint("j1", "base", "a") + _joint("j2", "a", "b") + _joint("drive", "b", "c")
                 + _joint("left_knuckle", "b", "d", '<mimic joint="drive" multiplier="1"/>')
                 + _joint("tip", "d", "e"), "a b c d e")
    robot = load_urdf_text(text, "t.urdf")
    assert robot.joint_names == ["j1", "j2"]
    assert set(robot.locked) == {"drive", "left_knuckle", "tip"}
    # Even with no lock pattern at all, a mimic joint is locked.
    assert load_urdf_text(text, "t.urdf", lock=None).joint_names == ["j1", "j2"]


def test_hand_pattern_locks_the_subtree_and_spares_a_finger_robot():
    """A joint named like a hand locks everything it moves; a URDF that is nothing but
    "finger" joints keeps them all (finger_edu)."""
    hand = _urdf(_joint("j1", "base", "a") + _joint("hand_joint", "a", "b")
                 + _joint("digit_1", "b", "c"), "a b c")
    assert load_urdf_text(hand, "t.urdf").joint_names == ["j1"]
    finger = _urdf(_joint("finger_1", "base", "a") + _joint("finger_2", "a", "b"), "a b")
    assert load_urdf_text(finger, "t.urdf").joint_names == ["finger_1", "finger_2"]


def test_chain_selects_one_arm_of_a_tree():
    """robots.chain ROOT:TIP keeps the joints between those links only; unknown links and a
    tip off the root's branch are one-line errors."""
    text = _urdf(_joint("l1", "base", "la") + _joint("l2", "la", "lb") + _joint("r1", "base", "ra")
                 + _joint("r2", "ra", "rb"), "la lb ra rb")
    robot = load_urdf_text(text, "t.urdf", chain=("base", "rb"))
    assert robot.joint_names == ["r1", "r2"] and set(robot.locked) == {"l1", "l2"}
    with pytest.raises(RobotError, match="link 'nope' is not a link"):
        load_urdf_text(text, "t.urdf", chain=("base", "nope"))
    with pytest.raises(RobotError, match="does not hang below"):
        load_urdf_text(text, "t.urdf", chain=("la", "rb"))
    baxter = load_robot("baxter_left")
    assert baxter.joint_names[0] == "left_s0" and "right_s0" in baxter.locked


def _two_branch_tree() -> str:
    """Two branches off ``base``: l1-l2 ending at lb, and r1, a fixed joint, r2-r3 ending at
    rc."""
    return _urdf(_joint("l1", "base", "la") + _joint("l2", "la", "lb")
                 + _joint("r1", "base", "ra") + _fixed("rf_fixed", "ra", "rf")
                 + _joint("r2", "rf", "rb") + _joint("r3", "rb", "rc"), "la lb ra rf rb rc")


def test_branches_of_a_tree_and_of_an_arm():
    """Robot.branches: the root link and, per branch of movable joints, its end link and the
    movable joints from the root to it (a fixed joint is not counted); a single branch for
    every listed arm and for a tree cut to one branch by robots.chain."""
    text = _two_branch_tree()
    assert load_urdf_text(text, "t.urdf").branches() == ("base", [("lb", 2), ("rc", 3)])
    assert load_urdf_text(text, "t.urdf", chain=("base", "rc")).branches() == (
        "base", [("rc", 3)])
    for name in ROBOTS:
        root, tips = load_robot(name).branches()
        assert len(tips) == 1 and tips[0][1] == EXPECTED_DOF[name], (name, root, tips)


def test_a_branched_urdf_run_warns_with_a_chain_that_works(tmp_path, capsys, monkeypatch):
    """A run of a URDF whose joints branch says so, once, in metrics.json and on stderr,
    before the simulation starts, naming every branch's end and a --chain for the branch
    with the most joints; that --chain, as printed, gives a run without the warning."""
    import cdl_el.api
    from cdl_el.app.cli import main

    said_before_the_run = []
    execute = cdl_el.api.execute

    def spy(*args, **kwargs):
        said_before_the_run.append(capsys.readouterr().err)
        return execute(*args, **kwargs)

    monkeypatch.setattr(cdl_el.api, "execute", spy)
    urdf = tmp_path / "tree.urdf"
    urdf.write_text(_two_branch_tree())
    common = ["--urdf", str(urdf), "--agents", "2", "--duration", "0.5", "--quiet",
              "--no-figures"]
    assert main([*common, "--out", str(tmp_path / "whole")]) == 0
    [before] = said_before_the_run
    assert before.count("form 2 branches") == 1
    err = before + capsys.readouterr().err
    warnings = json.loads((tmp_path / "whole" / "metrics.json").read_text())["warnings"]
    [warning] = [w for w in warnings if "branches" in w]
    assert ("(tree.urdf) was controlled whole, as one arm: the URDF's 5 joints form 2 "
            "branches, ending at links lb, rc") in warning
    assert err.count("form 2 branches") == 1
    chain = warning.split("e.g. --chain ")[1]
    assert chain == "base:rc"
    assert main([*common, "--chain", chain, "--out", str(tmp_path / "one")]) == 0
    assert "branches" not in said_before_the_run[1] + capsys.readouterr().err
    metrics = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert not any("branches" in w for w in metrics["warnings"])
    assert len(metrics["agents"][0]["learned_H_relative_rms"]) == 3


def test_undeclared_namespace_prefix_is_read():
    """A URDF with tool attributes whose prefix is never declared (drake:...) loads like
    Pinocchio reads it."""
    text = _urdf(_joint("j1", "base", "a"), "a").replace(
        '<link name="a">', '<link name="a" drake:accepting_renamer="true">')
    assert load_urdf_text(text, "t.urdf").joint_names == ["j1"]


def test_a_tree_refused_for_a_massless_joint_is_told_its_chain():
    """The singular-mass-matrix refusal, which a humanoid URDF meets before any run, names
    the branches and the --chain of the longest; an arm's refusal does not."""
    from cdl_el.design import require_inertia

    tree = load_urdf_text(_two_branch_tree(), "t.urdf")
    with pytest.raises(RobotError, match=r"lock the joint: .*; or: the URDF's 5 joints form 2 "
                                         r"branches.*e\.g\. --chain base:rc$"):
        require_inertia(tree, np.diag([1.0, 1.0, 1.0, 1.0, 0.0]), "here")
    arm = load_urdf_text(_two_branch_tree(), "t.urdf", chain=("base", "rc"))
    with pytest.raises(RobotError) as refused:
        require_inertia(arm, np.diag([1.0, 1.0, 0.0]), "here")
    assert "--chain" not in str(refused.value) and "robots.lock" in str(refused.value)
