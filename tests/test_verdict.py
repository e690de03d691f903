"""Every run ends with an honest verdict: an arm that does not track is exit 4 and
``not_converged`` (never exit 0), and a refused step comes with fixes that work when pasted."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest

from cdl_el.app.cli import EXIT_INPUT, EXIT_NOT_CONVERGED, main

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from arms import BARS, check_run  # noqa: E402


def test_too_weak_arm_is_not_converged(tmp_path, capsys):
    """UR5s with gains too weak to hold the arm up: exit 4, status not_converged in
    metrics.json, one stderr line naming the agent, the joint and a cause; the run is kept."""
    out = tmp_path / "run"
    # Judged after a 5 s transient: the arms have collapsed well before the 15 s end.
    code = main(["--robot", "ur5", "--agents", "2", "--duration", "15", "--set",
                 "controller.K=0.02", "--set", "controller.Gamma=0.01", "--set",
                 "metrics.transient=5", "--out", str(out), "--quiet", "--no-figures"])
    assert code == EXIT_NOT_CONVERGED == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not converged: agent" in err[0] and "joint" in err[0]
    assert "likely cause" in err[0]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "not_converged"
    assert metrics["summary"]["tracking_error_max_after_transient"] > 0.05
    assert (out / "learned" / "agent_2.npz").is_file()


def _fixes(message: str) -> list[list[str]]:
    """The alternative fixes of a refusal: each ``--set ...`` group after "fix:"."""
    text = message.split("fix: ", 1)[1]
    groups = []
    for part in text.split(", or "):
        part = part.split(" (")[0]
        groups.append(shlex.split(part))
    return groups


@pytest.mark.slow
def test_refused_step_prints_fixes_that_work(tmp_path, capsys):
    """UR3s with the paper's K = 10 are refused (exit 2, nothing written); each printed fix,
    pasted after the same command, gives a run that completes, tracks and learns."""
    base = ["--robot", "ur3", "--agents", "3", "--duration", "60", "--set", "controller.K=10",
            "--quiet", "--no-figures"]
    code = main([*base, "--out", str(tmp_path / "refused")])
    assert code == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fix: --set 'controller.K=[" in err
    assert "the worst of 3" in err and not (tmp_path / "refused").exists()
    for k, fix in enumerate(_fixes(err)):
        out = tmp_path / f"fixed{k}"
        assert main([*base, *fix, "--out", str(out)]) == 0, fix
        row = check_run(out)
        assert row["tracking_last_third"] <= BARS["tracking"]
        assert row["vector_max"] <= BARS["vector"], row["agents"]
        assert row["loaded_max"] is None or row["loaded_max"] <= BARS["loaded"], row["agents"]


def test_a_burst_after_tracking_is_not_called_a_slow_transient():
    """One agent's error within the tolerance for a leader period, then far above it, then
    back within it at the end (the bursts a 10-joint iCub chain showed): the verdict names
    when it came within (from the estimator's settling on, also inside the transient), the
    burst's time and peak, and does not advise running longer, also when the burst peaks
    where judging starts and only shrinks after (robosuite's Sawyer). Still a slow
    transient: an error that only shrinks into the tolerance by the end, also one that was
    within it before the estimator settled, or passed through it for less than a period
    (an underdamped approach), or peaked above twice the tolerance only inside the
    transient."""
    import numpy as np
    from conftest import paper_scenario

    from cdl_el.results import verdict

    scn = paper_scenario(20.0)
    res = scn.closed_loop().run(20.0, 1e-3, 10)
    tol = scn.config["metrics"]["tolerance"]
    t = res.t
    after = t >= 10.0 - 1e-9
    start = int(np.argmax(after))
    assert 6.0 < scn.leader.slowest_period < 9.0  # a stretch from 1 s to 10 s holds
    agents = [{"estimator_settling_time": 1.0, "active_neurons": 256}] * scn.N
    settled = int(np.searchsorted(t, 1.0 - 1e-9))

    def judge(error):
        track = np.full((len(t), scn.N), 0.2 * tol)
        track[:, 2] = error
        status, message = verdict(scn, res, track, after, agents)
        assert status == "not_converged" and "agent 3's" in message
        return message

    def burst(at: int, peak: float) -> str:
        return (f"within the tolerance at t = {t[settled]:g} s it rose again to {peak:.3g} "
                f"rad at t = {t[at]:g} s: a burst, not a slow transient")

    spike = np.full(len(t), 0.2 * tol)
    k = int(np.searchsorted(t, 15.0))
    spike[k] = 6 * tol
    message = judge(spike)
    assert burst(k, 6 * tol) in message
    assert "run longer" not in message and "try a larger controller.K on joint" in message
    # Within from 1 s, peaking where judging starts (10 s), only shrinking after.
    sawyer = np.full(len(t), 0.2 * tol)
    sawyer[start:] = np.linspace(6 * tol, 0.5 * tol, len(t) - start)
    assert burst(start, 6 * tol) in judge(sawyer)
    slow = "a slow transient; run longer"
    shrinking = np.linspace(6 * tol, 0.5 * tol, len(t))
    assert slow in judge(shrinking)
    early = shrinking.copy()
    early[:settled] = 0.2 * tol  # within before the estimator settled: not tracking yet
    assert slow in judge(early)
    passing = shrinking.copy()
    passing[(t >= 2.0) & (t < 2.5)] = 0.2 * tol  # through the tolerance for half a second
    assert slow in judge(passing)
    before = np.full(len(t), 0.2 * tol)  # within, a peak inside the transient only
    before[(t >= 8.0) & (t < 10.0)] = 6 * tol
    before[start:] = np.linspace(1.5 * tol, 0.5 * tol, len(t) - start)
    assert slow in judge(before)


@pytest.mark.parametrize(("duration", "transient", "judged", "skipped"), [
    (12.0, 5.0, True, 5.0), (12.0, 20.0, False, 4.0),
    # Its last record (12 s) is not after the transient: not judged, like a 12 s run.
    (12.005, 12.0, False, 12.005 / 3)])
def test_the_summary_leaves_out_the_transient_the_verdict_skips(duration, transient, judged,
                                                                skipped):
    """A paper run of about 12 s: judged (a record after metrics.transient), its summary's
    transient and every "after the transient" tracking error start at metrics.transient,
    where the verdict starts (not at a third of the run, which would report errors the
    verdict never saw beside its "completed"); not judged, they start at a third of the
    run. Each worst error is recomputed from trajectory.npz."""
    import numpy as np

    import cdl_el

    run = cdl_el.run(duration=duration, figures=False,
                     set={"metrics.transient": transient, "metrics.tolerance": 10.0})
    summary = run.metrics["summary"]
    assert summary["judged"] is judged and summary["transient"] == pytest.approx(skipped)
    tr = run.trajectory
    after = tr["t"] >= skipped - 1e-9
    track = np.linalg.norm(tr["q"] - tr["q_leader"][:, None], axis=2)[after]
    worst = [a["tracking_error_max_after_transient"] for a in run.metrics["agents"]]
    assert worst == pytest.approx(track.max(axis=0).tolist(), rel=1e-12)
    assert summary["tracking_error_max_after_transient"] == max(worst)
