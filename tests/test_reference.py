"""The fast closed loop (fused kernels, merged ABA) equals the plain reference implementation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import paper_scenario

from cdl_el import config
from cdl_el.scenario import build
from cdl_el.simulation.reference import simulate

# The plain reference implementation over 20 s: the full suite.
pytestmark = pytest.mark.slow


REPO = Path(__file__).resolve().parents[1]


def test_fast_path_equals_reference_over_20s():
    """Paper scenario, dt = 1e-3, 20 s: max |dq_fast - dq_reference| <= 1e-9 rad/s."""
    raw = config.read_raw(config.bundled_config_path())
    raw["simulation"]["duration"] = 20.0
    scn = build(config.validate(raw, config.bundled_config_path().parent))
    fast = scn.closed_loop().run(20.0, 1e-3, 10)
    ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0, scn.dq0,
                   20.0, 1e-3, 10)
    assert fast.dq.shape == ref.dq.shape == (2001, 5, 2)
    assert np.abs(fast.dq - ref.dq).max() <= 1e-9
    assert np.abs(fast.q - ref.q).max() <= 1e-9
    # Not trivially equal: the robots moved and learned something.
    assert np.abs(ref.dq).max() > 0.5


@pytest.mark.parametrize("case", ["xhat2", "frozen_weights", "two_merged_groups"])
def test_fast_path_equals_reference_in_other_modes(case):
    """The other code paths equal the reference too (max |q|, |dq| differences <= 1e-9):
    the xhat_i2 reference velocity; frozen non-zero weights (reuse of a learned model); and
    40 heterogeneous arms, more joints than one merged Pinocchio model holds."""
    W0, adapt, duration = None, True, 4.0
    if case == "xhat2":
        scn = paper_scenario(duration, controller={"reference_velocity": "xhat2"})
    elif case == "frozen_weights":
        scn = paper_scenario(duration)
        rng = np.random.default_rng(7)
        W0 = rng.normal(scale=2.0, size=(scn.N, scn.network.num_neurons, scn.n))
        adapt = False
    else:
        duration = 1.5
        N = 40
        rng = np.random.default_rng(N)
        scn = paper_scenario(duration, robots={"urdf": [str(REPO / "urdf" / "paper_robot_2.urdf")],
                                       "agents": N, "heterogeneity": 0.2},
                     graph={"edges": [[int(rng.integers(0, i)), i, 1.0]
                                      for i in range(1, N + 1)]},
                     initial={"q": [0.2, 0.1], "dq": [0.0, 0.0]})
        assert len(scn.plant.groups) == 2
    fast = scn.closed_loop(W0=W0, adapt=adapt).run(duration, 1e-3, 10)
    ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0, scn.dq0,
                   duration, 1e-3, 10, adapt=adapt, W0=W0)
    assert fast.q.shape == ref.q.shape
    assert np.abs(fast.dq - ref.dq).max() <= 1e-9
    assert np.abs(fast.q - ref.q).max() <= 1e-9
    assert np.abs(ref.dq).max() > 0.1


@pytest.mark.parametrize("world", ["space", "underwater_surface", "friction", "noise",
                                   "torque_limit"])
def test_fast_path_equals_reference_in_every_environment(world, tmp_path):
    """Each world of SPEC 7 on the paper scenario, 4 s: the fast path (compiled tau_env,
    merged ABA, noise in the kernel's measurement) equals the reference (Pinocchio external
    forces per agent, NumPy friction, clipping and noise) to 1e-9, and the world changed the
    trajectory (against air, by more than 1e-4)."""
    duration = 2.0
    sections: dict = {}
    if world == "space":
        sections["environment"] = {"preset": "space"}
    elif world == "underwater_surface":
        # z = 0 runs through the paper arms' vertical plane: links cross the surface.
        sections["environment"] = {"preset": "underwater", "surface": 0.0,
                                   "drag_coefficient": 2.0}
    elif world == "friction":
        urdfs = []
        for k in range(1, 6):
            text = (REPO / "urdf" / f"paper_robot_{k}.urdf").read_text()
            text = text.replace('type="revolute">', 'type="revolute"><dynamics damping="0.3" '
                                                    'friction="0.5"/>')
            path = tmp_path / f"paper_robot_{k}.urdf"
            path.write_text(text)
            urdfs.append(str(path))
        sections["robots"] = {"urdf": urdfs}
        sections["environment"] = {"joint_friction": True}
    elif world == "noise":
        sections["environment"] = {"noise_q": 1e-3, "noise_dq": 1e-2}
    else:
        sections["controller"] = {"torque_limit": [3.0, 1.0]}
    scn = paper_scenario(duration, **sections)
    if world == "friction":
        assert np.allclose(scn.plant.models[0].damping, 0.3)
    fast = scn.closed_loop().run(duration, 1e-3, 10, noise=scn.sensor_noise())
    ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0, scn.dq0,
                   duration, 1e-3, 10, noise=scn.sensor_noise())
    assert np.abs(fast.dq - ref.dq).max() <= 1e-9
    assert np.abs(fast.q - ref.q).max() <= 1e-9
    air = paper_scenario(duration).closed_loop().run(duration, 1e-3, 10)
    assert np.abs(fast.q - air.q).max() > 1e-4
    if world == "torque_limit":
        assert (np.abs(fast.tau) > np.array([3.0, 1.0])).any()  # the limit bound


@pytest.mark.parametrize("case", ["predict_loss", "zero_order_timeout", "schedule",
                                  "link_and_agent_events", "sampled_with_events"])
def test_fast_path_equals_reference_over_imperfect_networks(case):
    """Layer 1 over the channel of SPEC 8, paper scenario, 2 s: the fast path (the kernels'
    message path) equals the reference (a per-edge NumPy law, held values in its RK4 state)
    to 1e-9, and the network changed the estimates (against the ideal one, by more than
    1e-3)."""
    graph, events = {}, None
    if case == "predict_loss":
        graph = {"period": 0.01, "loss": 0.3}
    elif case == "zero_order_timeout":
        graph = {"period": 0.005, "loss": 0.5, "hold": "zero_order", "timeout": 0.02}
    elif case == "schedule":
        graph = {"schedule": [{"edges": [[0, 1], [1, 2], [3, 4]], "dwell": 0.5},
                              {"edges": [[1, 3], [4, 5]], "dwell": 0.5}]}
    elif case == "link_and_agent_events":
        events = [{"t": 0.7, "kind": "link_down", "edge": [1, 3]},
                  {"t": 1.2, "kind": "agent_down", "agent": 1},
                  {"t": 1.5, "kind": "agent_up", "agent": 1},
                  {"t": 1.6, "kind": "link_up", "edge": [1, 3]}]
    else:
        graph = {"period": 0.02, "loss": 0.2}
        events = [{"t": 0.5, "kind": "agent_down", "agent": 3},
                  {"t": 1.0, "kind": "agent_up", "agent": 3}]
    scn = paper_scenario(2.0, graph=graph, **({"events": events} if events else {}))
    channel = scn.channel()
    fast = scn.closed_loop().run(2.0, 1e-3, 10, timeline=scn.timeline(channel),
                                 channel=channel)
    channel = scn.channel()
    ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0,
                   scn.dq0, 2.0, 1e-3, 10, channel=channel, timeline=scn.timeline(channel))
    assert np.abs(fast.dq - ref.dq).max() <= 1e-9
    assert np.abs(fast.q - ref.q).max() <= 1e-9
    ideal = paper_scenario(2.0).closed_loop().run(2.0, 1e-3, 10)
    assert np.abs(fast.chi_error - ideal.chi_error).max() > 1e-3
