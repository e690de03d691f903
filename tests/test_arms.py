"""Every listed arm out of the box: ``cdl-el --robot NAME`` with no other option designs its
own gains, step, leader and network, completes with exit 0, tracks, and saves a model that
matches Pinocchio's RNEA of the arm as locked.

The figures come from the run directory alone (``benchmarks/arms.py``'s independent
check: NumPy on ``learned/agent_<i>.npz``, Pinocchio on ``robots/agent_<i>.urdf``). The
suite runs 2 agents for 120 s; the full 200 s, 5-agent table is ``benchmarks/arms.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from cdl_el.app.cli import main

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from arms import ARMS, BARS, BEST_BARS, check_run  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("name", ARMS)
def test_arm_out_of_the_box(name, tmp_path):
    """Exit 0; over the last third the worst tracking error <= 0.05 rad; every agent's saved
    model (the default "best" consolidation) within 1 % as a vector and 2 % on every joint
    with torque RMS > 1 N m of RNEA on the recorded leader reference (tighter than the
    any-arm bars of 3 % / 5 %); at most 1000 neurons per agent; the run is named after the
    arm."""
    out = tmp_path / "run"
    code = main(["--robot", name, "--agents", "2", "--duration", "120", "--out", str(out),
                 "--quiet", "--no-figures"])
    assert code == 0
    row = check_run(out)
    assert row["status"] == "completed"
    assert row["tracking_last_third"] <= BARS["tracking"]
    assert row["vector_max"] <= BEST_BARS["vector"], row["agents"]
    assert row["loaded_max"] is None or row["loaded_max"] <= BEST_BARS["loaded"], row["agents"]
    assert row["neurons_max"] <= BARS["neurons"]
    assert f'name = "{name}"' in (out / "config.toml").read_text()


@pytest.mark.slow
def test_own_three_link_arm_out_of_the_box(tmp_path):
    """A 3-DOF planar arm generated here (not from any package) through --urdf with no other
    option: the same bars, saved models within 1 % / 2 %."""
    from cdl_el.world.planar_arm import planar_chain_urdf

    urdf = tmp_path / "three_link.urdf"
    urdf.write_text(planar_chain_urdf([(2.0, 0.4, 0.03), (1.2, 0.35, 0.015),
                                       (0.6, 0.25, 0.005)], "three_link"))
    out = tmp_path / "run"
    assert main(["--urdf", str(urdf), "--agents", "2", "--duration", "120", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    row = check_run(out)
    assert row["dof"] == 3 and row["tracking_last_third"] <= BARS["tracking"]
    assert row["vector_max"] <= BEST_BARS["vector"], row["agents"]
    assert row["loaded_max"] is None or row["loaded_max"] <= BEST_BARS["loaded"], row["agents"]
