"""Any arm: the same code path (no per-robot branch in the controller) tracks and learns
for arms of 2, 3, 6 and 7 DOF; the UR5 and Panda scenarios meet their bars.

The learned models are evaluated from the saved files with NumPy, on the leader's orbit
recorded in trajectory.npz, against Pinocchio's RNEA of each agent's own (scaled) URDF
from the run directory.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import saved_model_torque

from cdl_el.app.cli import main
from cdl_el.world.planar_arm import planar_chain_urdf

# 200 s UR5 and Panda runs: the full suite, not the quick tier.
# One worker computes the module's shared runs (pytest -n: fixtures are per worker).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ndof_runs")]


REPO = Path(__file__).resolve().parents[1]
PLANAR = {
    2: [(2.0, 0.35, 0.06125), (0.85, 0.31, 0.02042)],
    3: [(2.0, 0.4, 0.03), (1.2, 0.35, 0.015), (0.6, 0.25, 0.005)],
}
PLANAR_GAINS = {2: ("[20, 10]", "200"), 3: ("[30, 15, 5]", "100")}


def run(out: Path, args: list[str]) -> dict:
    assert main([*args, "--out", str(out), "--quiet", "--no-figures"]) == 0
    return {"dir": out, "metrics": json.loads((out / "metrics.json").read_text())}


@pytest.fixture(scope="session")
def ur5_run(tmp_path_factory) -> dict:
    """configs/ur5_5agents.toml: 5 UR5, heterogeneity 0.2, 200 s."""
    return run(tmp_path_factory.mktemp("ur5") / "run", [str(REPO / "configs" /
                                                             "ur5_5agents.toml")])


@pytest.fixture(scope="session")
def panda_run(tmp_path_factory) -> dict:
    """configs/panda_5agents.toml: 5 Panda (fingers locked), heterogeneity 0.2, 200 s."""
    return run(tmp_path_factory.mktemp("panda") / "run", [str(REPO / "configs" /
                                                               "panda_5agents.toml")])


@pytest.fixture(scope="session")
def planar_runs(tmp_path_factory) -> dict:
    """Generated planar 2- and 3-link arms with the UR5 scenario's settings, 200 s."""
    runs = {}
    for dof, links in PLANAR.items():
        folder = tmp_path_factory.mktemp(f"planar{dof}")
        urdf = folder / "arm.urdf"
        urdf.write_text(planar_chain_urdf(links, f"planar{dof}"))
        K, Gamma = PLANAR_GAINS[dof]
        runs[dof] = run(folder / "run", [str(REPO / "configs" / "ur5_5agents.toml"), "--urdf",
                                         str(urdf), "--set", f"controller.K={K}", "--set",
                                         f"controller.Gamma={Gamma}"])
    return runs


def learned_errors(run_dir: Path) -> list[dict]:
    """Per agent: relative RMS of the saved Hhat vs RNEA on the leader orbit (last third),
    per joint and as a vector, and each joint's RMS torque."""
    with np.load(run_dir / "trajectory.npz") as f:
        t, q, dq, ddq = f["t"], f["q_leader"], f["dq_leader"], f["ddq_leader"]
    keep = t >= t[-1] * 2 / 3
    q, dq, ddq = q[keep], dq[keep], ddq[keep]
    out = []
    for urdf in sorted((run_dir / "robots").glob("agent_*.urdf"),
                       key=lambda p: int(p.stem.split("_")[1])):
        i = int(urdf.stem.split("_")[1])
        H_hat = saved_model_torque(run_dir / "learned" / f"agent_{i}.npz", q, dq)
        model = pin.buildModelFromXML(urdf.read_text())
        data = model.createData()
        H = np.array([pin.rnea(model, data, pin.integrate(model, pin.neutral(model), q[k]),
                               dq[k], ddq[k]) for k in range(len(q))])
        out.append({
            "per_joint": np.sqrt(((H_hat - H) ** 2).sum(0) / (H**2).sum(0)),
            "vector": float(np.sqrt(((H_hat - H) ** 2).sum() / (H**2).sum())),
            "torque_rms": np.sqrt((H**2).mean(0)),
            "neurons": np.load(run_dir / "learned" / f"agent_{i}.npz")["centers"].shape[0],
        })
    return out


def worst_tracking(run_dir: Path, after: float = 50.0) -> float:
    with np.load(run_dir / "trajectory.npz") as f:
        err = np.linalg.norm(f["q"] - f["q_leader"][:, None, :], axis=2)
        return float(err[f["t"] >= after].max())


@pytest.mark.parametrize("dof", [2, 3, 6, 7])
def test_same_code_path_across_dof(dof, planar_runs, ur5_run, panda_run):
    """Arms of 2, 3, 6 and 7 DOF, one trajectory-network controller: worst tracking error
    <= 0.06 rad after 50 s, and every saved model within 6 % (vector) and 8 % (each joint
    carrying > 1 N m RMS) of RNEA on the leader orbit."""
    result = {2: planar_runs[2], 3: planar_runs[3], 6: ur5_run, 7: panda_run}[dof]
    metrics = result["metrics"]
    assert {a["robot"] for a in metrics["agents"]} and len(metrics["agents"]) == 5
    assert worst_tracking(result["dir"]) <= 0.06
    for agent in learned_errors(result["dir"]):
        assert len(agent["per_joint"]) == dof
        assert agent["vector"] <= 0.06
        loaded = agent["torque_rms"] > 1.0
        assert np.all(agent["per_joint"][loaded] <= 0.08), agent


@pytest.mark.parametrize("scenario", ["ur5", "panda"])
def test_arm_scenario_bars(scenario, ur5_run, panda_run):
    """Five heterogeneous UR5 / Panda agents (200 s): worst tracking <= 0.06 rad after the
    transient; each saved model <= 3 % relative RMS as a vector and <= 5 % on every joint
    whose RMS torque exceeds 1 N m; at most 1000 active neurons per agent."""
    result = {"ur5": ur5_run, "panda": panda_run}[scenario]
    assert worst_tracking(result["dir"]) <= 0.06
    for agent in learned_errors(result["dir"]):
        assert agent["vector"] <= 0.03, agent
        loaded = agent["torque_rms"] > 1.0
        assert np.all(agent["per_joint"][loaded] <= 0.05), agent
        assert agent["neurons"] <= 1000
    for a in result["metrics"]["agents"]:
        assert a["active_neurons"] <= 1000 and a["network_memory_bytes"] > 0


def test_reuse_of_a_trajectory_network(ur5_run, tmp_path):
    """The UR5 learned models reload (own centres) and track with frozen weights."""
    out = tmp_path / "reuse"
    assert main([str(REPO / "configs" / "ur5_5agents.toml"), "--reuse", str(ur5_run["dir"]),
                 "--duration", "30", "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert worst_tracking(out, after=20.0) <= 0.06
