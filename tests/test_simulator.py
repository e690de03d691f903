"""The closed loop integrates the right equations with a converged step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cdl_el import config
from cdl_el.scenario import build


def paper(duration: float = 5.0, **overrides):
    raw = config.read_raw(config.bundled_config_path())
    raw["simulation"]["duration"] = duration
    for key, value in overrides.items():
        section, name = key.split("__")
        raw[section][name] = value
    return build(config.validate(raw, config.bundled_config_path().parent))


def test_merged_aba_equals_per_agent_aba():
    """One ABA call on the merged N-tree model equals N separate calls."""
    scn = paper()
    rng = np.random.default_rng(0)
    q, dq, tau = (rng.normal(size=(5, 2)) for _ in range(3))
    merged = scn.plant.acceleration(q.ravel(), dq.ravel(), tau.ravel()).reshape(5, 2)
    np.testing.assert_allclose(merged, scn.plant.acceleration_per_agent(q, dq, tau),
                               rtol=1e-12, atol=1e-12)


def test_rk4_step_is_converged():
    """dt = 1e-3 and dt = 5e-4 give the same q to 1e-6 rad over 5 s (SPEC: 3e-7)."""
    a = paper(5.0).closed_loop().run(5.0, 1e-3, 10)
    b = paper(5.0).closed_loop().run(5.0, 5e-4, 20)
    assert a.q.shape == b.q.shape
    assert np.abs(a.q - b.q).max() < 1e-6


def test_true_H_equals_rnea_when_tracking_exactly():
    """H = M qr'' + C qr' + g equals RNEA(q, q', q'') where q' = qr' and q'' = qr''."""
    scn = paper()
    rng = np.random.default_rng(2)
    q, dq, ddq = (rng.normal(size=(7, 5, 2)) for _ in range(3))
    H = scn.plant.true_H(q, dq, dq, ddq)
    for i in range(5):
        np.testing.assert_allclose(H[:, i], scn.plant.inverse_dynamics(i, q[:, i], dq[:, i],
                                                                       ddq[:, i]), atol=1e-10)


def _options(robot: str, environment: str, agents: int = 4):
    from cdl_el.api import RunOptions

    return RunOptions(duration=5.0, heterogeneity=0.3, seed=3, agents=agents,
                      environment=environment, robot=None if robot == "paper" else robot,
                      urdf=None if robot != "paper" else
                      config.bundled_config_path().parent.parent / "urdf" /
                      "paper_robot_1.urdf")


@pytest.mark.parametrize("robot, environment, agents", [
    ("paper", "air", 4), ("paper", "air", 40), ("ur5", "air", 4),
    ("double_pendulum_continuous", "underwater", 4)])
def test_true_H_equals_crba_coriolis_gravity_of_each_agent(robot, environment, agents):
    """H = M(q) qr'' + C(q, q') qr' + g(q) - tau_env with qr' != q', from each agent's own
    model by CRBA, Coriolis matrix and gravity (the plant computes M qr'' + g by one RNEA
    at rest, for every agent of a merged group at once; 40 paper arms make two groups)."""
    import pinocchio as pin

    from cdl_el.api import prepare
    from cdl_el.world.plant import symmetric

    scn = prepare(_options(robot, environment, agents))
    assert len(scn.plant.groups) == (2 if agents == 40 else 1)
    plant = scn.plant
    rng = np.random.default_rng(1)
    q, dq, dqr, ddqr = (rng.normal(size=(40, scn.N, scn.n)) for _ in range(4))
    H = plant.true_H(q, dq, dqr, ddqr)
    want = np.empty_like(H)
    for i, model in enumerate(plant.models):
        data = model.createData()
        for t in range(len(q)):
            qi = plant._config(i, q[t, i])
            want[t, i] = (symmetric(pin.crba(model, data, qi)) @ ddqr[t, i]
                          + pin.computeCoriolisMatrix(model, data, qi, dq[t, i]) @ dqr[t, i]
                          + pin.computeGeneralizedGravity(model, data, qi))
    world = plant.environment_torque(q, dq)
    if world is not None:
        want -= world
    np.testing.assert_allclose(H, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("robot, environment", [("paper", "air"),
                                                ("double_pendulum_continuous", "underwater")])
def test_inverse_dynamics_all_equals_each_agents_rnea(robot, environment):
    """The orbit's RNEA of every agent at once (one call per merged group and sample)
    equals Pinocchio's RNEA of each agent's own model, agent by agent (heterogeneous arms,
    so that a misplaced agent shows; continuous joints; the world's term where there is
    one, tested in test_environment)."""
    import pinocchio as pin

    from cdl_el.api import prepare

    scn = prepare(_options(robot, environment))
    rng = np.random.default_rng(4)
    q, dq, ddq = (rng.normal(size=(6, scn.n)) for _ in range(3))
    got = scn.plant.inverse_dynamics_all(q, dq, ddq)
    assert got.shape == (6, scn.N, scn.n)
    for i, model in enumerate(scn.plant.models):
        data = model.createData()
        for t in range(6):
            qi = scn.plant._config(i, q[t])
            want = pin.rnea(model, data, qi, dq[t], ddq[t])
            if scn.plant.forces is not None:
                want = want - scn.plant.forces(q[t][None, None], dq[t][None, None],
                                               slice(i, i + 1))[0, 0]
            np.testing.assert_allclose(got[t, i], want, rtol=1e-12, atol=1e-12)
    # The agents differ: a result taken from the wrong agent would fail above.
    assert np.abs(got[:, 0] - got[:, 1]).max() > 1e-3


_UNALIGNED_CONTINUOUS = """<robot name="tilted"><link name="base"/>
<link name="l1"><inertial><mass value="2"/><origin xyz="0.1 0 0.3"/>
<inertia ixx="0.02" iyy="0.03" izz="0.01" ixy="0.001" ixz="0" iyz="0.002"/></inertial></link>
<link name="l2"><inertial><mass value="1"/><origin xyz="0 0.2 0.1"/>
<inertia ixx="0.01" iyy="0.01" izz="0.02" ixy="0" ixz="0.001" iyz="0"/></inertial></link>
<joint name="j1" type="continuous"><parent link="base"/><child link="l1"/>
<origin xyz="0 0 0.1"/><axis xyz="0 0.6 0.8"/></joint>
<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.5"/>
<axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="50" velocity="3"/></joint></robot>"""


@pytest.mark.parametrize("arm", ["kinova", "double_pendulum_continuous", "unaligned"])
def test_merged_models_take_continuous_joints_as_angles(arm, tmp_path):
    """A merged model holds each continuous joint as a revolute joint of the same axis
    (q = the angle, nq = nv, so the hot loop's ABA needs no pin.integrate), and its q'' and
    RNEA equal those of each agent's own URDF model, which takes (cos, sin), at angles far
    beyond +-pi: for example-robot-data's Kinova and continuous double pendulum, and a URDF
    written here whose continuous joint turns about an unaligned axis."""
    import pinocchio as pin

    from cdl_el.api import RunOptions, prepare

    if arm == "unaligned":
        urdf = tmp_path / "tilted.urdf"
        urdf.write_text(_UNALIGNED_CONTINUOUS)
        options = RunOptions(urdf=urdf, agents=3, heterogeneity=0.2, duration=1.0,
                             figures=False)
    else:
        options = RunOptions(robot=arm, agents=3, heterogeneity=0.2, duration=1.0,
                             figures=False)
    plant = prepare(options).plant
    assert any(m.nq != m.nv for m in plant.models)  # the agents' own models: (cos, sin)
    assert all(g[2].nq == g[2].nv for g in plant.groups)
    rng = np.random.default_rng(5)
    N, n = plant.N, plant.n
    for _ in range(20):
        q, dq, tau, ddq = (rng.uniform(-7.0, 7.0, (N, n)) for _ in range(4))
        got = plant.acceleration(q.ravel(), dq.ravel(), tau.ravel()).reshape(N, n)
        np.testing.assert_allclose(got, plant.acceleration_per_agent(q, dq, tau), rtol=1e-11,
                                   atol=1e-11 * np.abs(got).max())
        (_, _, merged, data, _), = plant.groups
        rnea = pin.rnea(merged, data, q.ravel(), dq.ravel(), ddq.ravel()).reshape(N, n)
        for i, model in enumerate(plant.models):
            want = pin.rnea(model, model.createData(), plant._config(i, q[i]), dq[i], ddq[i])
            np.testing.assert_allclose(rnea[i], want, rtol=1e-11, atol=1e-11 * np.abs(want).max())


def test_merged_models_keep_each_arms_armature_and_gravity():
    """Rotor armature set on each agent's own model (different per agent) reaches the merged
    model (appendModel alone drops it): merged q'' equals each agent's ABA, in air and in
    space (g = 0)."""
    import pinocchio as pin

    from cdl_el.world.environment import Environment
    from cdl_el.world.plant import Plant
    from cdl_el.world.robots import load_robot

    base = load_robot("kinova")
    robots = []
    for k in (1, 2):
        model = pin.Model(base.model)
        model.armature = np.linspace(0.1, 0.5, model.nv) * k
        robots.append(dataclasses.replace(base, model=model))
    rng = np.random.default_rng(8)
    for environment in (Environment(), Environment(preset="space")):
        plant = Plant(robots, environment=environment)
        assert all(g[2].nq == g[2].nv for g in plant.groups)
        q, dq, tau = (rng.uniform(-2.0, 2.0, (2, plant.n)) for _ in range(3))
        got = plant.acceleration(q.ravel(), dq.ravel(), tau.ravel()).reshape(2, plant.n)
        np.testing.assert_allclose(got, plant.acceleration_per_agent(q, dq, tau), rtol=1e-11,
                                   atol=1e-11 * np.abs(got).max())


def test_weights_beyond_an_agents_neurons_are_refused():
    """Initial weights for slots that have no centre would never be read: a ValueError."""
    from cdl_el.learner.rbf import TrajectoryRBF
    from cdl_el.simulation.closed_loop import ClosedLoop

    scn = paper(1.0)
    net = TrajectoryRBF(4, scale=0.8, max_neurons=50)
    W0 = np.zeros((scn.N, 50, 2))
    W0[0, 3] = 1.0
    centres = [np.zeros((3, 4))] * scn.N
    with pytest.raises(ValueError, match="agent 1: W0 has non-zero weights beyond its 3"):
        ClosedLoop(scn.plant, scn.leader, scn.graph, net, scn.gains, scn.q0, scn.dq0, W0=W0,
                   centers0=centres)
    W0[0, 3] = 0.0
    W0[0, 2] = 1.0  # within the agent's centres: accepted
    ClosedLoop(scn.plant, scn.leader, scn.graph, net, scn.gains, scn.q0, scn.dq0, W0=W0,
               centers0=centres)


@pytest.mark.parametrize("variant", ["estimator_derivative", "xhat2"])
def test_record_layout_and_reference_derivatives(variant):
    """Records at 100 Hz; recorded qr' and qr'' are consistent (finite differences), for
    both reference-velocity variants."""
    scn = paper(4.0, controller__reference_velocity=variant)
    res = scn.closed_loop().run(4.0, 1e-3, 10)
    assert res.t.shape == (401,) and res.q.shape == (401, 5, 2)
    assert res.status == "completed"
    fd = np.gradient(res.dqr, res.t, axis=0)
    np.testing.assert_allclose(fd[5:-5], res.ddqr[5:-5], atol=2e-2)


def test_divergence_stops_with_partial_result():
    """A destabilising gain stops the run as 'diverged' and keeps the records so far."""
    scn = paper(20.0)
    scn.gains = dataclasses.replace(scn.gains, K=np.array([-200.0, -200.0]))
    res = scn.closed_loop().run(20.0, 1e-3, 10, divergence_bound=50.0)
    assert res.status == "diverged"
    assert "agent" in res.message and 0 < len(res.t) < 2001
    assert np.all(np.isfinite(res.q))


@pytest.mark.parametrize("variant", ["estimator_derivative", "xhat2"])
def test_both_reference_velocity_variants_track(variant):
    """Both choices of qr' (d/dt xhat_i1 or xhat_i2) bring the error down within 30 s."""
    scn = paper(30.0, controller__reference_velocity=variant)
    res = scn.closed_loop().run(30.0, 1e-3, 10)
    q_ref = scn.leader.state(res.t)[:, :2]
    err = np.linalg.norm(res.q - q_ref[:, None], axis=2)
    assert err[-300:].max() < 0.05


def test_truncated_network_reproduces_dense_closed_loop():
    """20 s of the paper scenario with the dense lattice and with the trajectory network
    holding the same 256 centres (cutoff 5, feature error < 1.4e-11): same q to 1e-7 rad."""
    from cdl_el.learner.rbf import TrajectoryRBF
    from cdl_el.simulation.closed_loop import ClosedLoop

    scn = paper(20.0)
    dense = scn.closed_loop().run(20.0, 1e-3, 10)
    sparse_net = TrajectoryRBF(4, scale=0.8, width=1.0, max_neurons=256, cutoff=5.0,
                               initial_centers=scn.network.centers(), allocate=False)
    loop = ClosedLoop(scn.plant, scn.leader, scn.graph, sparse_net, scn.gains, scn.q0, scn.dq0)
    sparse = loop.run(20.0, 1e-3, 10)
    assert np.abs(dense.q - sparse.q).max() < 1e-7


def test_grouped_merged_models_equal_per_agent_aba():
    """With more joints than one merged model holds, the groups together still equal N
    separate ABA calls, and the true H equals per-agent M qr'' + C qr' + g."""
    from cdl_el.world.plant import MAX_MERGED_DOF, Plant

    scn = paper()
    robots = scn.robots * 8  # 40 arms, 80 joints
    plant = Plant(robots)
    assert len(plant.groups) == -(-80 // MAX_MERGED_DOF)
    rng = np.random.default_rng(5)
    q, dq, tau = (rng.normal(size=(40, 2)) for _ in range(3))
    merged = plant.acceleration(q.ravel(), dq.ravel(), tau.ravel()).reshape(40, 2)
    np.testing.assert_allclose(merged, plant.acceleration_per_agent(q, dq, tau), atol=1e-11)
    H = plant.true_H(q[None], dq[None], dq[None], tau[None])[0]
    for i in (0, 17, 39):
        expected = (plant.mass_matrix(i, q[i]) @ tau[i] + plant.coriolis_matrix(i, q[i], dq[i])
                    @ dq[i] + plant.gravity(i, q[i]))
        np.testing.assert_allclose(H[i], expected, atol=1e-10)




@pytest.mark.parametrize("dof", [1, 2, 3])
@pytest.mark.parametrize("processes", [1, pytest.param(2, marks=pytest.mark.skipif(
    not hasattr(__import__("os"), "fork"), reason="a run in two processes needs fork"))])
def test_recorded_weight_norm_is_the_norm_of_the_weights(dof, processes, tmp_path):
    """W_norm[k, i, j] = |What_ij| at record k: at the last record (the run's end, as the
    steps are a multiple of the record interval) it is, bit for bit, the square root of
    the sum of each agent's final weights squared per joint, added in neuron order, for an
    odd and an even number of joints (the record sums two joints side by side), in one
    process and in two (each records its own arms)."""
    import math

    from conftest import PENDULUM_URDF

    from cdl_el import api
    from cdl_el.world.planar_arm import planar_chain_urdf

    if dof == 2:
        scn = paper(2.0)
    else:
        urdf = tmp_path / "arm.urdf"
        urdf.write_text(PENDULUM_URDF if dof == 1 else planar_chain_urdf(
            [(2.0, 0.4, 0.03), (1.2, 0.35, 0.015), (0.6, 0.25, 0.005)], "planar3"))
        scn = api.prepare(api.RunOptions(urdf=urdf, agents=3, duration=2.0, figures=False))
    sim = scn.config["simulation"]
    steps = int(round(2.0 / sim["dt"]))
    assert steps % scn.record_every == 0
    res = scn.closed_loop().run(2.0, sim["dt"], scn.record_every, processes=processes)
    assert res.extra.get("processes", 1) == processes and res.W_norm.shape[2] == dof
    expected = np.zeros((scn.N, dof))
    for i in range(scn.N):
        for j in range(dof):
            total = 0.0
            for w in res.W_final[i, : res.extra["active"][i], j].tolist():
                total += w * w
            expected[i, j] = math.sqrt(total)
    assert expected.min() > 0  # the weights moved
    np.testing.assert_array_equal(res.W_norm[-1], expected)
