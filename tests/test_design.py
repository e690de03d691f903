"""The design step turns an arm's nominal description into settings that obey its rules:
K proportional to the joint inertias except where RK4 needs softening, Gamma and sigma
tied to K, a step that divides the record period, a leader inside the joint limits, and
explicit values that always win. Truth: Pinocchio's CRBA of the nominal model."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cdl_el import config, design
from cdl_el.scenario import build
from cdl_el.world.robots import ROBOTS, load_robot


def _arm_cfg(name: str, **overrides) -> dict:
    raw = config.arm_preset(name, 3)
    raw["robots"]["name"] = name
    for key, value in overrides.items():
        config.apply_override(raw, key, value)
    return config.validate(raw)


def _crba(robot, q) -> np.ndarray:
    M = pin.crba(robot.model, robot.model.createData(), robot.configuration(q))
    return np.triu(M) + np.triu(M, 1).T


def test_soften_gains_lowers_only_the_stiff_joints():
    """A light wrist next to a heavy shoulder: only the wrist's K drops, and the fastest mode
    ends within the bound; a K already within it is returned unchanged."""
    M = np.diag([5.0, 1e-3])
    M_inv = np.linalg.inv(M)[None]
    K = np.array([100.0, 100.0])
    soft = design.soften_gains(K, M_inv, 1000.0)
    assert soft[0] == 100.0 and soft[1] < 100.0
    assert design.feedback_rate(soft, M_inv) <= 1000.0
    assert np.array_equal(design.soften_gains(soft, M_inv, 1000.0), soft)


def test_step_candidates_divide_the_record_period():
    """Every candidate step is a whole divisor of the record period, at most 1 ms, a short
    decimal a user would type (two significant digits), largest first."""
    steps = design.step_candidates(0.01)
    assert steps == [1e-3, 5e-4, 4e-4, 2.5e-4, 2e-4, 1e-4]
    for h in steps:
        assert abs(0.01 / h - round(0.01 / h)) < 1e-9
    # A record period with no short divisor in range still gets every whole divisor.
    assert design.step_candidates(0.0007)[0] == pytest.approx(0.0007)


@pytest.mark.parametrize("name", ["ur5", "panda", "so101", "kinova"])
def test_designed_gains_follow_the_rules(name):
    """K_j = max(BANDWIDTH * mean-orbit M_jj, max-orbit |RNEA_j| / (lambda DROOP)) (CRBA and
    RNEA of the nominal arm), unless softened for RK4, which leaves at least half the joints
    alone; Gamma_j / K_j and sigma_j K_j are the same on every joint; the designed step keeps
    RK4's fastest mode within the margin on the orbit; config.toml records what the run
    uses."""
    scn = build(_arm_cfg(name))
    c = scn.config["controller"]
    K, Gamma, sigma = (np.asarray(c[k]) for k in ("K", "Gamma", "sigma"))
    robot = load_robot(name)
    t = np.linspace(0, scn.leader.slowest_period, 720)
    q, dq, ddq = (a[design.orbit_indices(720)] for a in
                  scn.leader.reference(scn.leader.state(t)))
    M = np.stack([_crba(robot, qk) for qk in q])
    data = robot.model.createData()
    tau = np.abs(np.stack([pin.rnea(robot.model, data, robot.configuration(a), b, d)
                           for a, b, d in zip(q, dq, ddq, strict=True)])).max(axis=0)
    target = np.maximum(design.BANDWIDTH * np.diagonal(M, axis1=1, axis2=2).mean(axis=0),
                        tau / (c["lambda"] * design.DROOP))
    assert np.all(target * (1 + 1e-3) >= K)
    unsoftened = target * (1 - 1e-3) <= K
    assert unsoftened.sum() >= len(K) // 2  # the heavy joints keep their K
    np.testing.assert_allclose(Gamma / K, (Gamma / K)[0], rtol=2e-3)
    np.testing.assert_allclose(sigma * K, design.RIDGE, rtol=2e-3)
    dt = scn.config["simulation"]["dt"]
    assert abs(0.01 / dt - round(0.01 / dt)) < 1e-9
    assert dt * design.feedback_rate(K, np.linalg.inv(M)) <= design.RK4_DESIGN_MARGIN * 1.01
    np.testing.assert_array_equal(scn.gains.K, K)
    assert scn.config["estimator"]["initial"] == "own_position"


def _softened_for_1ms(K, hold, M_inv, record_period):
    """The rule before the step-aware softening: soften for 1 ms, raise to the hold gains,
    then take the largest candidate step within the margin (or the smallest)."""
    soft = np.maximum(design.soften_gains(K, M_inv, design.RK4_DESIGN_MARGIN / design.MAX_DT),
                      hold)
    rate = design.feedback_rate(soft, M_inv)
    steps = design.step_candidates(record_period)
    return soft, next((h for h in steps if h * rate <= design.RK4_DESIGN_MARGIN), steps[-1])


def test_softening_for_the_step_never_gives_up_a_step_or_stiffness():
    """Random coupled arms (60 draws: 3 joints, inertias over four decades, hold gains
    5-90 % of K): the step-aware rule takes a step at least as large as softening for 1 ms
    did, and at the same step gains at least as stiff; within the margin, or else at the
    smallest step with a rate at most FALLBACK_RATE_SLACK above the 1 ms rule's."""
    rng = np.random.default_rng(11)  # 3 draws where the stiffest softening is > 10 % faster
    shrunk = stiffer = missed = 0
    for _ in range(60):
        L = rng.normal(size=(4, 3, 3)) * np.logspace(-4, 0, 3)[None, :, None]
        M = L @ np.swapaxes(L, 1, 2) + 1e-5 * np.eye(3)
        M_inv = np.linalg.inv(M)
        K = 50.0 * np.diagonal(M, axis1=1, axis2=2).mean(axis=0) * rng.uniform(1, 30, 3)
        hold = K * rng.uniform(0.05, 0.9, 3)
        soft, h, rate = design.soften_for_step(K, hold, M_inv, 0.01)
        old, h_old = _softened_for_1ms(K, hold, M_inv, 0.01)
        assert h >= h_old
        assert np.all(hold <= soft * (1 + 1e-12)) and np.all(soft <= K * (1 + 1e-12))
        assert rate == pytest.approx(design.feedback_rate(soft, M_inv))
        if h * rate > design.RK4_DESIGN_MARGIN:  # no step fits: the smallest, and no faster
            assert h == design.step_candidates(0.01)[-1]  # than the 1 ms rule, but for slack
            rate_old = design.feedback_rate(old, M_inv)
            assert rate <= design.FALLBACK_RATE_SLACK * rate_old * (1 + 1e-12)
        if h == h_old:
            assert np.all(soft >= old * (1 - 1e-12))
        shrunk += h < design.MAX_DT
        stiffer += bool(np.any(soft > 1.2 * old))
        missed += h * rate > design.RK4_DESIGN_MARGIN
    assert shrunk > 10 and stiffer > 10 and missed > 3  # the cases this is about occur


def test_a_shrunk_step_softens_only_as_far_as_it_needs():
    """Kinova's hold gains are too fast for 1 ms, so its step shrinks; the joints are then
    softened for that step, not for 1 ms: the fastest mode (CRBA of the nominal arm) uses at
    least 3/4 of RK4's design margin at the designed step (before: 0.56, with the gains
    softened for 1 ms)."""
    scn = build(_arm_cfg("kinova"))
    dt = scn.config["simulation"]["dt"]
    assert dt < design.MAX_DT
    robot = load_robot("kinova")
    t = np.linspace(0, scn.leader.slowest_period, 720)
    q = scn.leader.reference(scn.leader.state(t))[0][design.orbit_indices(720)]
    M_inv = np.linalg.inv(np.stack([_crba(robot, qk) for qk in q]))
    K = np.asarray(scn.config["controller"]["K"])
    rate = design.feedback_rate(K, M_inv)
    assert 0.75 * design.RK4_DESIGN_MARGIN <= dt * rate <= design.RK4_DESIGN_MARGIN * 1.01


def test_explicit_values_win():
    """A given K, lambda, Gamma, sigma or dt is used as given; the rest is still designed."""
    scn = build(_arm_cfg("ur5", **{"controller.lambda": 3.0, "controller.Gamma": 7.0,
                                   "simulation.dt": 5e-4}))
    c = scn.config["controller"]
    assert c["lambda"] == 3.0 and c["Gamma"] == 7.0 and scn.config["simulation"]["dt"] == 5e-4
    assert isinstance(c["K"], list) and len(c["K"]) == 6
    np.testing.assert_allclose(np.asarray(c["sigma"]) * np.asarray(c["K"]), design.RIDGE,
                               rtol=2e-3)


def test_design_reads_the_nominal_arm_only():
    """Heterogeneity changes the agents, not the design: the same gains with and without."""
    plain = build(_arm_cfg("ur5"))
    varied = build(_arm_cfg("ur5", **{"robots.heterogeneity": 0.3}))
    assert plain.config["controller"] == varied.config["controller"]
    assert plain.config["simulation"]["dt"] == varied.config["simulation"]["dt"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_leader_respects_position_and_speed_limits(name):
    """The designed leader stays inside every joint's limits and below half its URDF speed
    limit over a whole period."""
    scn = build(_arm_cfg(name))
    robot = scn.robots[0]
    t = np.linspace(0.0, scn.leader.slowest_period, 2000)
    q, dq, _ = scn.leader.reference(scn.leader.state(t))
    lo, hi = robot.angle_limits()
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    vmax = design.velocity_limits(robot)
    assert np.all(np.abs(dq) <= design.VELOCITY_FRACTION * vmax * (1 + 1e-6))
