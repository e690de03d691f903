"""The paper's scenario end to end: SPEC section 6 figures, on the default suite.

The learned models are evaluated from the saved files with NumPy only, on the leader's
orbit, against Pinocchio's RNEA: nothing of the project's own evaluation is trusted.
"""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from conftest import load_run, run_cli, saved_model_torque

from cdl_el.config import tomllib

# Full 300 s paper runs: the full suite, not the quick tier.
# One worker computes the module's shared runs (pytest -n: fixtures are per worker).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("paper_runs")]


def tail_rms(run: dict) -> np.ndarray:
    """Per-agent RMS of |q_i - x01| over the last two leader periods (4 pi s)."""
    tr = run["traj"]
    t = tr["t"]
    tail = t >= t[-1] - 4 * np.pi
    err = np.linalg.norm(tr["q"] - tr["q_leader"][:, None, :], axis=2)
    return np.sqrt(np.mean(err[tail] ** 2, axis=0))


def test_estimator_errors_below_1e3_by_20s(paper_run):
    """Every |chihat_i - chi0| and |Ahat_i - A0| is below 1e-3 for all t >= 20 s."""
    tr = paper_run["traj"]
    late = tr["t"] >= 20.0
    assert tr["chi_error"][late].max() < 1e-3
    assert tr["A_error"][late].max() < 1e-3


def test_worst_tracking_error_after_50s(paper_run):
    """max_i |q_i - x01| <= 0.025 rad for all t >= 50 s."""
    tr = paper_run["traj"]
    err = np.linalg.norm(tr["q"] - tr["q_leader"][:, None, :], axis=2)
    assert err[tr["t"] >= 50.0].max() <= 0.025


def saved_model_error(run_dir) -> np.ndarray:
    """(N, n) relative RMS per joint of each saved learned/agent_<i>.npz, by its documented
    formula, against Pinocchio's rnea on the paper's leader orbit q_ref = 0.8 (sin t, cos t)."""
    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    out = []
    t = np.linspace(0, 2 * np.pi, 629)
    q = np.c_[0.8 * np.sin(t), 0.8 * np.cos(t)]
    dq = np.c_[0.8 * np.cos(t), -0.8 * np.sin(t)]
    ddq = -q
    for i, urdf in enumerate(cfg["robots"]["urdf"], start=1):
        H_hat = saved_model_torque(run_dir / "learned" / f"agent_{i}.npz", q, dq)
        model = pin.buildModelFromUrdf(urdf)
        data = model.createData()
        H = np.array([pin.rnea(model, data, q[k], dq[k], ddq[k]) for k in range(len(t))])
        out.append(np.sqrt(((H_hat - H) ** 2).sum(0) / (H**2).sum(0)))
    return np.array(out)


def test_learned_models_match_rnea_on_the_leader_orbit(paper_run):
    """Each learned/agent_<i>.npz (the paper's consolidation, the mean of What), evaluated
    by its documented formula on the leader orbit, matches Pinocchio's rnea(q, q', q'') to
    <= 3 % relative RMS per joint."""
    rel = saved_model_error(paper_run["dir"])
    assert np.all(rel <= 0.03), rel
    assert json.loads((paper_run["dir"] / "metrics.json").read_text())[
        "consolidation"] == "mean"


def test_best_consolidation_is_within_half_a_percent(paper_best_run):
    """With learning.consolidation = "best" (no leakage in the window, the agent's own
    torque fitted), every saved model is within 0.5 % relative RMS per joint of rnea."""
    rel = saved_model_error(paper_best_run["dir"])
    assert np.all(rel <= 0.005), rel


def test_reuse_after_a_restart_tracks_like_live_learning(paper_best_run, tmp_path):
    """The saved models, reused with frozen weights after a restart from another phase of
    the orbit (leader.time_offset = 2 s), track within 1.2x of the live-learning run's
    RMS error over its last two periods."""
    out = tmp_path / "restart"
    assert run_cli(["--reuse", str(paper_best_run["dir"]), "--duration", "100", "--set",
                    "leader.time_offset=2.0", "--out", str(out), "--no-figures"]) == 0
    reused = load_run(out)
    assert reused["metrics"]["mode"] == "frozen"
    assert np.all(tail_rms(reused) <= 1.2 * tail_rms(paper_best_run)), (
        tail_rms(reused), tail_rms(paper_best_run))


def test_metrics_report_the_same_learning_accuracy(paper_run):
    """metrics.json's per-joint learned-H error agrees with the independent check (<= 3 %)."""
    metrics = json.loads((paper_run["dir"] / "metrics.json").read_text())
    assert metrics["status"] == "completed"
    for agent in metrics["agents"]:
        assert max(agent["learned_H_relative_rms"]) <= 0.03
        assert agent["estimator_settling_time"] < 20.0


def test_reuse_tracks_like_adaptive_and_beats_pd(paper_run, reuse_run, pd_run):
    """Frozen learned weights track within 1.2x of the adaptive run's tail RMS error and at
    least 20x better than the PD-only baseline."""
    adaptive, reuse, pd = tail_rms(paper_run), tail_rms(reuse_run), tail_rms(pd_run)
    assert np.all(reuse <= 1.2 * adaptive), (reuse, adaptive)
    assert np.all(pd >= 20 * reuse), (pd, reuse)
    assert reuse_run["metrics"]["mode"] == "frozen"
    assert pd_run["metrics"]["status"] == "not_converged"  # the baseline says it fails


def test_the_default_run_writes_the_papers_figures(paper_run):
    """The default run's five figures (figs. 3-6 of the paper and the estimator errors) are
    PNG files of the size their figures declare at the saved resolution."""
    import struct

    from cdl_el.app.plots import DPI, make_figures

    folder = paper_run["dir"] / "figures"
    names = {"fig3_tracking_error", "fig4_joint_tracking", "fig5_weight_convergence",
             "fig6_learned_dynamics", "estimator_errors"}
    assert {p.stem for p in folder.glob("*.png")} == names
    with np.load(paper_run["dir"] / "orbit.npz") as f:
        orbit = {k: f[k] for k in f.files}
    figures = make_figures(paper_run["traj"], paper_run["metrics"], orbit)
    for name in names:
        data = (folder / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        size = struct.unpack(">II", data[16:24])  # the IHDR chunk: width, height [px]
        assert size == tuple(round(x * DPI) for x in figures[name].get_size_inches()), name
