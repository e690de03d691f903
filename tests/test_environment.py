"""Environments (SPEC section 7): the plant's buoyancy, drag, friction, zero gravity, torque
limits and sensor noise, checked against an implementation written here from SPEC 7 with
Pinocchio frame Jacobians at each link's centre of mass (not the plant's code); full runs
show the same learner learns each world (the saved model matches the world's true H, not
the air dynamics), and bad input is one line naming the key."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from cdl_el import config
from cdl_el.app.cli import main
from cdl_el.scenario import build
from cdl_el.world.environment import Environment
from cdl_el.world.plant import Plant
from cdl_el.world.robots import load_robot, load_urdf

REPO = Path(__file__).resolve().parents[1]


# --- SPEC section 7, written out independently ---------------------------------------------
def spec_environment_torque(model: pin.Model, q: np.ndarray, dq: np.ndarray,
                            env: dict) -> np.ndarray:
    """sum_l J_l^T (f_b,l + f_d,l) + tau_f at one state, from SPEC 7: a frame at each
    body's centre of mass, its world position from the frame placement and its
    world-aligned linear Jacobian J_l from ``getFrameJacobian``; v_l = J_l q'."""
    model = pin.Model(model)
    if env.get("preset") == "space":
        model.gravity = pin.Motion.Zero()
    frames = []
    for j in range(1, model.njoints):
        if model.inertias[j].mass > 0:
            frames.append((j, model.addFrame(pin.Frame(
                f"com_{j}", j, 0, pin.SE3(np.eye(3), model.inertias[j].lever),
                pin.FrameType.OP_FRAME))))
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    tau = np.zeros(model.nv)
    if env.get("preset") == "underwater":
        rho, rho_l = env.get("fluid_density", 1000.0), env.get("link_density", 2700.0)
        cd, zs = env.get("drag_coefficient", 1.0), env.get("surface")
        g = model.gravity.linear
        for j, f in frames:
            J = pin.getFrameJacobian(model, data, f, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            p = data.oMf[f].translation
            v = J @ dq
            V = model.inertias[j].mass / rho_l
            s = 1.0 if zs is None else 0.5 * (1 + np.tanh((zs - p[2]) / 0.05))
            force = -s * rho * V * g - 0.5 * s * rho * cd * V ** (2 / 3) * np.linalg.norm(v) * v
            tau += J.T @ force
    if env.get("joint_friction"):
        tau += -model.damping * dq - model.friction * np.tanh(dq / 0.01)
    return tau


def spec_H(model: pin.Model, q, dq, ddq, env: dict) -> np.ndarray:
    """H = M q'' + C q' + g - tau_env on samples (T, n) (on the orbit: RNEA)."""
    m = pin.Model(model)
    if env.get("preset") == "space":
        m.gravity = pin.Motion.Zero()
    d = m.createData()
    return np.array([pin.rnea(m, d, a, b, c) - spec_environment_torque(model, a, b, env)
                     for a, b, c in zip(q, dq, ddq, strict=True)])


def _with_dynamics(urdf: str, damping: float, friction: float) -> str:
    """Every movable joint of the URDF with <dynamics damping friction> (replacing any)."""
    urdf = re.sub(r"<dynamics[^>]*/>", "", urdf)
    tag = f'<dynamics damping="{damping}" friction="{friction}"/>'
    return re.sub(r'(<joint[^>]*type="(?:revolute|continuous|prismatic)"[^>]*>)',
                  r"\1" + tag, urdf)


# --- the plant against SPEC 7 ---------------------------------------------------------------
@pytest.mark.parametrize("arm", ["ur5", "panda", "kinova", "xarm7", "double_pendulum_continuous"])
@pytest.mark.parametrize("world", ["underwater", "surface", "friction"])
def test_environment_torque_matches_frame_jacobians(arm, world, tmp_path):
    """The plant's compiled tau_env equals SPEC 7 written with Pinocchio frame Jacobians,
    to 1e-10 relative, at random states of arms with aligned and unaligned joint axes: fully
    submerged, with a free surface through the arm (some links partly wet), and with joint
    friction from the URDF's <dynamics>."""
    robot = load_robot(arm)
    env = {"underwater": {"preset": "underwater"},
           "surface": {"preset": "underwater", "surface": 0.4, "drag_coefficient": 2.0},
           "friction": {"preset": "air", "joint_friction": True}}[world]
    if world == "friction":
        path = tmp_path / "arm.urdf"
        path.write_text(_with_dynamics(robot.urdf_text, 0.5, 1.0))
        robot = load_urdf(path)
        assert np.allclose(robot.model.damping, 0.5) and np.allclose(robot.model.friction, 1.0)
    plant = Plant([robot, robot], Environment(**env))
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.5, 1.5, (6, 2, plant.n))
    dq = rng.uniform(-2.0, 2.0, (6, 2, plant.n))
    got = plant.environment_torque(q, dq)
    want = np.array([[spec_environment_torque(robot.model, robot.configuration(q[t, i]),
                                              dq[t, i], env) for i in range(2)]
                     for t in range(6)])
    assert np.abs(want).max() > 0.05  # not trivially zero
    assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()


def test_free_surface_makes_buoyancy_vary_along_the_orbit():
    """With the free surface of configs/ur5_underwater.toml (mid-height of the links'
    orbit), a link's buoyancy torque contribution is not a constant fraction of its gravity
    load: the submerged fraction of some link sweeps from below 0.1 to above 0.9 along the
    leader's orbit, while fully submerged every link's fraction stays 1."""
    scn = build(config.load(config.resolve_config_path("ur5_underwater")))
    surface = scn.config["environment"]["surface"]
    t = np.linspace(0.0, scn.leader.slowest_period, 300)
    q = scn.leader.reference(scn.leader.state(t).reshape(len(t), -1))[0]
    model = scn.plant.models[0]
    data = model.createData()
    z = []
    for qk in q:
        pin.forwardKinematics(model, data, qk)
        z.append([data.oMi[j].act(model.inertias[j].lever)[2] for j in range(1, model.njoints)])
    s = 0.5 * (1 + np.tanh((surface - np.array(z)) / 0.05))
    swept = s.max(axis=0) - s.min(axis=0)
    assert swept.max() > 0.8, swept
    # ... and the plant's force follows it: tau_env along the orbit differs from the fully
    # submerged one by more than round-off, and equals SPEC 7.
    deep = Plant(scn.robots, Environment(preset="underwater"))
    wet = scn.plant.environment_torque(q[:, None], 0 * q[:, None])[:, 0]
    full = deep.environment_torque(q[:, None], 0 * q[:, None])[:, 0]
    assert np.abs(wet - full).max() > 0.1 * np.abs(full).max()
    env = {"preset": "underwater", "surface": surface}
    want = np.array([spec_environment_torque(model, qk, 0 * qk, env) for qk in q[::30]])
    assert np.allclose(wet[::30], want, rtol=0, atol=1e-10 * np.abs(want).max())


def test_space_has_no_gravity_and_air_is_untouched():
    """Space: q'' = M^-1 (tau - C q') (no gravity), in every merged group; air: the plant's
    acceleration equals plain ABA (the paper's plant is unchanged)."""
    robot = load_robot("ur5")
    rng = np.random.default_rng(1)
    q, dq, tau = (rng.uniform(-1, 1, (2, 6)) for _ in range(3))
    space = Plant([robot, robot], Environment(preset="space"))
    m = robot.model
    d = m.createData()
    for i in range(2):
        M = pin.crba(m, d, q[i])
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(m, d, q[i], dq[i])
        want = np.linalg.solve(M, tau[i] - C @ dq[i])
        assert np.allclose(space.acceleration(q.ravel(), dq.ravel(), tau.ravel())[6 * i:6 * i + 6],
                           want, atol=1e-9)
    air = Plant([robot, robot])
    assert air.forces is None
    want = np.concatenate([pin.aba(m, d, q[i], dq[i], tau[i]) for i in range(2)])
    assert np.allclose(air.acceleration(q.ravel(), dq.ravel(), tau.ravel()), want, atol=1e-12)


def test_true_H_and_inverse_dynamics_include_the_world():
    """The plant's true H (records) and inverse dynamics (orbit) are SPEC 7's H under water
    with a surface and with friction; ``environment=False`` gives the air RNEA."""
    robot = load_robot("ur5")
    env = {"preset": "underwater", "surface": 0.3, "joint_friction": True}
    plant = Plant([robot], Environment(**env))
    rng = np.random.default_rng(5)
    q, dq, ddq = (rng.uniform(-1, 1, (4, 6)) for _ in range(3))
    want = spec_H(robot.model, q, dq, ddq, env)
    assert np.allclose(plant.inverse_dynamics(0, q, dq, ddq), want, atol=1e-9)
    # true_H at q' = qr', q'' = qr'' is the same H
    assert np.allclose(plant.true_H(q[:, None], dq[:, None], dq[:, None], ddq[:, None])[:, 0],
                       want, atol=1e-9)
    air = np.array([pin.rnea(robot.model, robot.model.createData(), a, b, c)
                    for a, b, c in zip(q, dq, ddq, strict=True)])
    assert np.allclose(plant.inverse_dynamics(0, q, dq, ddq, environment=False), air)


def test_torque_limit_clips_what_the_arm_receives():
    """With limits, q'' is ABA at the clipped torque, on the fast and the reference path."""
    robot = load_robot("ur5")
    limit = np.array(robot.model.effortLimit)
    plant = Plant([robot], torque_limit=limit)
    q, dq = np.zeros(6), np.zeros(6)
    tau = 3 * limit * np.array([1, -1, 0.1, 1, -1, 0.2])
    m = robot.model
    want = pin.aba(m, m.createData(), q, dq, np.clip(tau, -limit, limit))
    assert np.allclose(plant.acceleration(q, dq, tau), want)
    assert np.allclose(plant.acceleration_per_agent(q[None], dq[None], tau[None])[0], want)


def test_hot_loops_q_dd_under_water_with_limits_is_aba_at_the_felt_torque():
    """The plant's bound q'' (the hot loop's: one compiled call writes the torque the arms
    feel, then ABA) of two UR5 under water with a surface, friction and torque limits is
    ABA at clip(tau) + tau_env(q, q') of SPEC 7 written out here, at every call, for the
    buffers' contents at that call."""
    robots = [load_robot("ur5"), load_robot("ur5")]
    env = {"preset": "underwater", "surface": 0.3, "joint_friction": True}
    limit = np.array(robots[0].model.effortLimit)
    plant = Plant(robots, Environment(**env), torque_limit=np.stack([limit, limit]))
    q, dq, tau = np.zeros(12), np.zeros(12), np.zeros(12)
    accel = plant.bind(q, dq, tau)
    rng = np.random.default_rng(9)
    for _ in range(3):
        q[:], dq[:] = rng.uniform(-1, 1, 12), rng.uniform(-1, 1, 12)
        tau[:] = rng.uniform(-2, 2, 12) * np.tile(limit, 2)
        got = accel()
        for i, robot in enumerate(robots):
            m, block = robot.model, slice(6 * i, 6 * i + 6)
            felt = np.clip(tau[block], -limit, limit) + spec_environment_torque(
                m, q[block], dq[block], env)
            want = pin.aba(m, m.createData(), q[block], dq[block], felt)
            np.testing.assert_allclose(got[block], want, rtol=1e-9, atol=1e-9)


def test_friction_on_an_arm_without_any_warns(tmp_path, capsys):
    """joint_friction on a URDF whose joints declare zero damping and friction (the stock
    UR5): the run says, in one warning line, that nothing changed."""
    assert main(["--robot", "ur5", "--agents", "2", "--duration", "1", "--out",
                 str(tmp_path / "run"), "--quiet", "--no-figures", "--set",
                 "environment.joint_friction=true"]) == 0
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "zero damping and friction" in err


# --- bad input ------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "key"), [
    (["--environment", "mars"], "--environment"),
    (["--environment", "underwater", "--set", "environment.fluid_density=-1"],
     "environment.fluid_density"),
    (["--set", "environment.noise_q=-0.001"], "environment.noise_q"),
    (["--set", "environment.noise_dq=-1"], "environment.noise_dq"),
    (["--set", "environment.preset=vacuum"], "environment.preset"),
    (["--set", "environment.surface=0.3"], "environment.surface"),
    (["--set", "environment.joint_friction=1"], "environment.joint_friction"),
    (["--set", "controller.torque_limit=-5"], "controller.torque_limit"),
    (["--set", 'events=[{t = 1.0, kind = "payload", mass = 2.0, agent = 4}]'],
     "events[0].agent"),
])
def test_bad_environment_input_is_one_line_exit_2(args, key, tmp_path, capsys):
    """Exit 2, one line on stderr naming the key, no run directory."""
    out = tmp_path / "run"
    code = main(["--robot", "ur5", "--agents", "3", "--duration", "2", "--out", str(out),
                 "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and key in err, err
    assert not out.exists()


def test_torque_limit_urdf_without_limits_is_refused(tmp_path, capsys):
    """"urdf" on a URDF that gives no effort limits: one line with a pasteable fix."""
    text = re.sub(r'effort="[^"]*"', 'effort="0"', load_robot("ur5").urdf_text)
    path = tmp_path / "nolimits.urdf"
    path.write_text(text)
    code = main(["--urdf", str(path), "--agents", "2", "--duration", "2", "--quiet",
                 "--out", str(tmp_path / "run"), "--set", "controller.torque_limit=urdf"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "controller.torque_limit" in err and "[50.0" in err


# --- full runs: the same learner in each world ----------------------------------------------
def _run(tmp_path: Path, *args: str) -> tuple[Path, dict]:
    out = tmp_path / "run"
    assert main([*args, "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def _saved_vs_spec(out: Path, env: dict, air: bool = False) -> list[tuple[float, float]]:
    """(vector, worst loaded joint) relative RMS error of each saved model against SPEC 7's
    H on the leader's orbit over the learning window, from the run directory alone (the
    learned npz by its formula, the agents' URDFs, the recorded leader)."""
    from conftest import saved_model_torque

    cfg = config.load(out / "config.toml")
    with np.load(out / "trajectory.npz") as f:
        t, q, dq, ddq = (f[k] for k in ("t", "q_leader", "dq_leader", "ddq_leader"))
    lo, hi = cfg["learning"]["window"]
    win = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    q, dq, ddq = q[win][::5], dq[win][::5], ddq[win][::5]
    result = []
    for i in range(1, cfg["robots"]["agents"] + 1):
        model = pin.buildModelFromUrdf(str(out / "robots" / f"agent_{i}.urdf"))
        truth = spec_H(model, q, dq, ddq, {"preset": "air"} if air else env)
        hat = saved_model_torque(out / "learned" / f"agent_{i}.npz", q, dq)
        vec = np.sqrt(np.sum((hat - truth) ** 2) / np.sum(truth ** 2))
        rms = np.sqrt(np.mean(truth ** 2, axis=0))
        rel = np.sqrt(np.mean((hat - truth) ** 2, axis=0)) / rms
        result.append((float(vec), float(rel[rms > 0.05 * rms.max()].max())))
    return result


@pytest.mark.slow
@pytest.mark.parametrize("world", ["underwater", "space"])
def test_ur5_learns_its_world_out_of_the_box(world, tmp_path):
    """``--robot ur5 --agents 3 --duration 200 --environment WORLD``: exit 0, tracking
    <= 0.05 rad over the last third, each saved model within 3 % (vector) / 5 % (worst
    loaded joint) of SPEC 7's H, and (under water) more than 10 % off the air RNEA."""
    out, metrics = _run(tmp_path, "--robot", "ur5", "--agents", "3", "--duration", "200",
                        "--environment", world)
    assert metrics["status"] == "completed"
    assert metrics["environment"]["preset"] == world
    with np.load(out / "trajectory.npz") as f:
        t, q, ql = f["t"], f["q"], f["q_leader"]
    last = t >= 200 * 2 / 3
    assert np.linalg.norm(q[last] - ql[last][:, None], axis=2).max() <= 0.05
    for vec, joint in _saved_vs_spec(out, {"preset": world}):
        assert vec <= 0.03 and joint <= 0.05
    if world == "underwater":
        for vec, _ in _saved_vs_spec(out, {"preset": world}, air=True):
            assert vec > 0.10
        assert metrics["summary"]["learned_H_vs_air_vector_relative_rms_min"] > 0.10


@pytest.mark.slow
def test_ur5_underwater_with_a_free_surface(tmp_path):
    """configs/ur5_underwater.toml (the surface through the links' orbit): the learned
    model meets 3 % / 5 % against SPEC 7's H with that surface."""
    out, metrics = _run(tmp_path, "ur5_underwater")
    assert metrics["status"] == "completed"
    env = {"preset": "underwater", "surface": metrics["environment"]["surface"]}
    assert env["surface"] == 0.45
    for vec, joint in _saved_vs_spec(out, env):
        assert vec <= 0.03 and joint <= 0.05


@pytest.mark.slow
def test_pick_and_place_recovers_after_each_event(tmp_path):
    """configs/ur5_pick_and_place.toml: after each payload event the worst tracking error
    is below 0.05 rad again within 30 s, the events are recorded, and the model saved from
    the window after the release matches the true H of the plant then (3 % / 5 %)."""
    out, metrics = _run(tmp_path, "ur5_pick_and_place")
    assert metrics["status"] == "completed"
    assert [(e["t"], e["mass"]) for e in metrics["events"]] == [(100.0, 2.0), (200.0, 0.0)]
    with np.load(out / "trajectory.npz") as f:
        t, q, ql = f["t"], f["q"], f["q_leader"]
    err = np.linalg.norm(q - ql[:, None], axis=2).max(axis=1)
    for t_event in (100.0, 200.0):
        assert err[(t >= t_event + 30.0) & (t < t_event + 100.0)].max() <= 0.05
    for vec, joint in _saved_vs_spec(out, {"preset": "air"}):
        assert vec <= 0.03 and joint <= 0.05


@pytest.mark.slow
def test_pick_and_place_window_under_load_sees_the_payload(tmp_path):
    """A model saved from a window while the 2 kg are held is the loaded arm's H
    (independently: the agents' URDFs with a point mass at the tip link's origin), and
    is far from the unloaded arm's."""
    out, _ = _run(tmp_path, "ur5_pick_and_place", "--set",
                        "learning.window=[150.0, 200.0]", "--duration", "200", "--set",
                        'events=[{t = 100.0, kind = "payload", mass = 2.0}]')
    from conftest import saved_model_torque

    cfg = config.load(out / "config.toml")
    with np.load(out / "trajectory.npz") as f:
        t, q, dq, ddq = (f[k] for k in ("t", "q_leader", "dq_leader", "ddq_leader"))
    win = t >= 150.0 - 1e-9
    q, dq, ddq = q[win][::5], dq[win][::5], ddq[win][::5]
    for i in range(1, cfg["robots"]["agents"] + 1):
        model = pin.buildModelFromUrdf(str(out / "robots" / f"agent_{i}.urdf"))
        tip = model.njoints - 1
        unloaded = spec_H(model, q, dq, ddq, {})
        model.inertias[tip] = model.inertias[tip] + pin.Inertia(2.0, np.zeros(3),
                                                                np.zeros((3, 3)))
        loaded = spec_H(model, q, dq, ddq, {})
        hat = saved_model_torque(out / "learned" / f"agent_{i}.npz", q, dq)
        assert np.sqrt(np.sum((hat - loaded) ** 2) / np.sum(loaded ** 2)) <= 0.03
        assert np.sqrt(np.sum((hat - unloaded) ** 2) / np.sum(unloaded ** 2)) > 0.05


@pytest.mark.slow
def test_joint_friction_is_learned(tmp_path):
    """A UR5 whose URDF joints have damping = 0.5, friction = 1.0, joint friction on: the
    saved models are within 5 % of SPEC 7's H including friction."""
    path = tmp_path / "ur5_friction.urdf"
    path.write_text(_with_dynamics(load_robot("ur5").urdf_text, 0.5, 1.0))
    out, metrics = _run(tmp_path, "--urdf", str(path), "--agents", "2", "--duration", "200",
                        "--set", "environment.joint_friction=true")
    assert metrics["status"] == "completed"
    for vec, joint in _saved_vs_spec(out, {"joint_friction": True}):
        assert vec <= 0.05 and joint <= 0.05


@pytest.mark.slow
def test_sensor_noise_run_completes_and_learns(tmp_path):
    """Noise of 1e-3 rad and 1e-2 rad/s on what the controller sees: exit 0, tracking
    <= 0.05 rad over the last third, saved models within 5 %; the same seed gives the same
    numbers (the noise is seeded)."""
    args = ("--robot", "ur5", "--agents", "2", "--duration", "200", "--set",
            "environment.noise_q=0.001", "--set", "environment.noise_dq=0.01")
    out, metrics = _run(tmp_path, *args)
    assert metrics["status"] == "completed"
    assert metrics["summary"]["tracking_error_max_after_transient"] <= 0.05
    for vec, joint in _saved_vs_spec(out, {}):
        assert vec <= 0.05 and joint <= 0.05
    # Seeded: the same config and seed give the same numbers, another seed others.
    short = [*args[:5], "5", *args[6:]]
    taus = []
    for name, seed in (("a", "0"), ("b", "0"), ("c", "1")):
        assert main([*short, "--seed", seed, "--out", str(tmp_path / name), "--quiet",
                     "--no-figures"]) == 0
        with np.load(tmp_path / name / "trajectory.npz") as f:
            taus.append(f["tau"])
    assert np.array_equal(taus[0], taus[1])
    assert not np.array_equal(taus[0], taus[2])


@pytest.mark.slow
def test_torque_limits_that_bind_are_reported(tmp_path, capsys):
    """A UR5 whose URDF effort limits sit between what it needs on the orbit and what its
    transient asks for (joints 1 and 4), with ``controller.torque_limit = "urdf"``: the run
    completes and still tracks, and the summary and metrics.json give each joint's
    saturated fraction: non-zero on the joints that bound, zero on the others."""
    limits = iter(["2.0", "80", "30", "1.5", "1.0", "1.0"])
    text = re.sub(r'effort="[^"]*"', lambda _: f'effort="{next(limits)}"',
                  load_robot("ur5").urdf_text)
    path = tmp_path / "ur5_weak.urdf"
    path.write_text(text)
    out = tmp_path / "run"
    code = main(["--urdf", str(path), "--agents", "2", "--duration", "100", "--out",
                 str(out), "--no-figures", "--set", "controller.torque_limit=urdf"])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    metrics = json.loads((out / "metrics.json").read_text())
    frac = np.array([a["torque_saturation_fraction"] for a in metrics["agents"]])
    assert frac.shape == (2, 6)
    assert (frac[:, [0, 3]] > 0).all() and (frac[:, [1, 2]] == 0).all(), frac
    assert "torque saturated" in stdout
    assert metrics["summary"]["tracking_error_max_after_transient"] <= 0.05
    with np.load(out / "trajectory.npz") as f:
        tau = f["tau"]
    # The reported fraction is that of the recorded commands beyond the URDF's limits.
    assert np.allclose(frac, np.mean(np.abs(tau) > np.array([2.0, 80, 30, 1.5, 1.0, 1.0]),
                                     axis=0))
