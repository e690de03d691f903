"""The generated planar 2-link arms reproduce the paper's closed form (SPEC section 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy

from cdl_el.world.planar_arm import PAPER_ARMS, PlanarArmParameters, paper_arm_name, planar_arm_urdf
from cdl_el.world.plant import Plant
from cdl_el.world.robots import load_urdf

REPO = Path(__file__).resolve().parents[1]
G = 9.81


def closed_form(p: PlanarArmParameters, q, dq):
    """M, C, g of SPEC section 1 (paper's formulas with the typos fixed)."""
    lc1, lc2 = p.l1 / 2, p.l2 / 2
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    M11 = p.m1 * lc1**2 + p.m2 * (p.l1**2 + lc2**2 + 2 * p.l1 * lc2 * c2) + p.I1 + p.I2
    M12 = p.m2 * (lc2**2 + p.l1 * lc2 * c2) + p.I2
    M22 = p.m2 * lc2**2 + p.I2
    h = p.m2 * p.l1 * lc2 * s2
    C = np.array([[-h * dq[1], -h * (dq[0] + dq[1])], [h * dq[0], 0.0]])
    g = np.array([(p.m1 * lc1 + p.m2 * p.l1) * G * np.cos(q[0])
                  + p.m2 * lc2 * G * np.cos(q[0] + q[1]),
                  p.m2 * lc2 * G * np.cos(q[0] + q[1])])
    return np.array([[M11, M12], [M12, M22]]), C, g


@pytest.mark.parametrize("index", range(1, 6))
def test_generated_model_matches_closed_form(tmp_path, index):
    """M (symmetrised CRBA), C (Pinocchio's Coriolis matrix) and g equal the closed form to
    1e-10 at random states, and so does RNEA for random accelerations."""
    params = PAPER_ARMS[index - 1]
    path = tmp_path / "arm.urdf"
    path.write_text(planar_arm_urdf(params, "arm"))
    plant = Plant([load_urdf(path)])
    rng = np.random.default_rng(index)
    for _ in range(50):
        q, dq, ddq = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        M, C, g = closed_form(params, q, dq)
        np.testing.assert_allclose(plant.mass_matrix(0, q), M, rtol=0, atol=1e-10)
        np.testing.assert_allclose(plant.coriolis_matrix(0, q, dq), C, rtol=0, atol=1e-10)
        np.testing.assert_allclose(plant.gravity(0, q), g, rtol=0, atol=1e-10)
        np.testing.assert_allclose(plant.inverse_dynamics(0, q, dq, ddq)[0],
                                   M @ ddq + C @ dq + g, rtol=0, atol=1e-10)


def test_skew_symmetry_of_mdot_minus_2c(tmp_path):
    """M' - 2C is skew-symmetric (the property the paper's proof uses)."""
    path = tmp_path / "arm.urdf"
    path.write_text(planar_arm_urdf(PAPER_ARMS[2], "arm"))
    plant = Plant([load_urdf(path)])
    rng = np.random.default_rng(0)
    q, dq = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
    eps = 1e-6
    Mdot = (plant.mass_matrix(0, q + eps * dq) - plant.mass_matrix(0, q - eps * dq)) / (2 * eps)
    S = Mdot - 2 * plant.coriolis_matrix(0, q, dq)
    np.testing.assert_allclose(S, -S.T, atol=1e-8)


@pytest.mark.parametrize("index", range(1, 6))
def test_committed_urdfs_are_generator_output(index):
    """urdf/paper_robot_<i>.urdf is exactly what the generator writes for table row i."""
    path = REPO / "urdf" / f"{paper_arm_name(index)}.urdf"
    assert path.read_text() == planar_arm_urdf(PAPER_ARMS[index - 1], paper_arm_name(index))


def test_generated_urdf_validates_and_loads_with_yourdfpy(tmp_path):
    """yourdfpy parses the URDF back with two revolute joints about -y and the given masses."""
    path = tmp_path / "arm.urdf"
    path.write_text(planar_arm_urdf(PAPER_ARMS[0], "arm"))
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False)
    assert urdf.validate()
    revolute = [j for j in urdf.robot.joints if j.type == "revolute"]
    assert [tuple(j.axis) for j in revolute] == [(0.0, -1.0, 0.0)] * 2
    assert [urdf.link_map[f"link{i}"].inertial.mass for i in (1, 2)] == [2.0, 0.85]


def test_invalid_parameters_are_refused():
    """A non-positive mass is a RobotError naming the parameter."""
    from cdl_el.errors import RobotError

    with pytest.raises(RobotError, match="m1"):
        PlanarArmParameters(0.0, 1.0, 1.0, 1.0, 0.1, 0.1)


def test_pinocchio_gravity_is_minus_z(tmp_path):
    """The convention of SPEC section 1 relies on Pinocchio's default gravity (0, 0, -9.81)."""
    path = tmp_path / "arm.urdf"
    path.write_text(planar_arm_urdf(PAPER_ARMS[0], "arm"))
    model = pin.buildModelFromUrdf(str(path))
    np.testing.assert_allclose(model.gravity.linear, [0, 0, -G])
