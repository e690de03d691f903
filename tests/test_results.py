"""The evaluation's head start (the parts one process's own share fixes, computed while the
other processes finish their arms) changes no number of the evaluation, and is set aside
when the run's records are not those it was computed from."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import paper_scenario

from cdl_el.results import HeadStart, evaluate, evaluate_ahead

#: Metrics that time the run, not compute it.
TIMED = {"wall_time_s", "us_per_step", "compile_time_s"}


def _run_with_head_start(scn, mode: str = "adaptive", W0=None):
    sim = scn.config["simulation"]
    ahead: list[HeadStart] = []
    loop = scn.closed_loop(W0=W0, adapt=(mode == "adaptive"))
    best = mode == "adaptive" and scn.config["learning"]["consolidation"] == "best"
    res = loop.run(sim["duration"], sim["dt"], scn.record_every, scn.window,
                   sim["divergence_bound"], timeline=scn.timeline(None),
                   leakage_off_at=scn.window[0] if best else None, processes=2,
                   idle=lambda own, share, waiting: ahead.append(
                       evaluate_ahead(scn, own, share, mode)))
    assert res.extra["processes"] == 2 and len(ahead) == 1
    return res, ahead[0]


def _assert_same_evaluation(a, b, models: bool = True) -> None:
    assert set(a.trajectory) == set(b.trajectory)
    for key, value in a.trajectory.items():
        np.testing.assert_array_equal(value, b.trajectory[key], err_msg=key)
    assert {k: v for k, v in a.metrics.items() if k not in TIMED} == \
        {k: v for k, v in b.metrics.items() if k not in TIMED}
    assert set(a.orbit) == set(b.orbit)
    for key, value in a.orbit.items():
        np.testing.assert_array_equal(value, b.orbit[key], err_msg=key)
    assert len(a.models) == len(b.models) and (len(a.models) > 0) == models
    for m, n in zip(a.models, b.models, strict=True):
        np.testing.assert_array_equal(m.weights, n.weights)
        np.testing.assert_array_equal(m.centers, n.centers)
        assert m.meta == n.meta and m.window == n.window and m.agent == n.agent


@pytest.mark.parametrize("case", ["mean", "best", "payload", "water"])
def test_evaluation_with_the_head_start_is_the_evaluation_without(case):
    """Paper arms split over two processes (agents 1-2 in the caller's): the evaluation
    that takes the head start (the leader's states, the orbit's inverse dynamics and the
    own agents' saved models and predictions) is the one computed from the whole run
    alone, bit for bit: records, metrics, orbit and models; with the "best" consolidation
    (its ridge fit over the window's own records), with a payload event inside the window
    (the orbit's plant as at the window's end), and under water with joint friction (the
    orbit's air dynamics too). The head start is used: its models are the evaluation's."""
    sections = {"learning": {"consolidation": "best"}} if case == "best" else {}
    if case == "payload":
        sections = {"events": [{"t": 5.0, "kind": "payload", "agent": 1, "mass": 0.5}]}
    if case == "water":
        sections = {"environment": {"preset": "underwater", "joint_friction": True}}
    scn = paper_scenario(6.0, **sections)
    res, ahead = _run_with_head_start(scn)
    assert ahead.fits(res, "adaptive") and set(ahead.models) == {0, 1}
    assert ("H_air" in ahead.truth) == (case == "water")
    fast = evaluate(scn, res, "adaptive", ahead)
    assert fast.models[0] is ahead.models[0] and fast.models[1] is ahead.models[1]
    _assert_same_evaluation(fast, evaluate(scn, res, "adaptive"))


def test_a_trajectory_networks_head_start_is_its_evaluation():
    """Three UR5 arms (trajectory network: each agent's own allocated centres, the "best"
    consolidation), the caller's process integrating agent 1: the evaluation with the head
    start is the one without, bit for bit."""
    from cdl_el import api

    scn = api.prepare(api.RunOptions(robot="ur5", agents=3, duration=2.0, figures=False,
                                     overrides=(("learning.window", [1.0, 2.0]),)))
    assert scn.network.kind == "trajectory"
    res, ahead = _run_with_head_start(scn)
    assert set(ahead.models) == {0} and ahead.fits(res, "adaptive")
    assert len(ahead.models[0].centers) == res.extra["active"][0] > 10
    _assert_same_evaluation(evaluate(scn, res, "adaptive", ahead),
                            evaluate(scn, res, "adaptive"))


def test_frozen_weights_head_start_and_pd_have_none():
    """A reused (frozen) run's head start carries its weights as they ran, and changes
    nothing; a PD run has no model to start on, and evaluates the same."""
    scn = paper_scenario(4.0)
    rng = np.random.default_rng(1)
    W0 = [rng.normal(scale=0.1, size=(scn.network.num_neurons, scn.n)) for _ in range(scn.N)]
    res, ahead = _run_with_head_start(scn, "frozen", W0)
    np.testing.assert_array_equal(ahead.models[1].weights, W0[1])
    _assert_same_evaluation(evaluate(scn, res, "frozen", ahead), evaluate(scn, res, "frozen"))
    res, ahead = _run_with_head_start(scn, "pd")
    assert ahead.models == {} and ahead.truth == {}  # nothing to set against the orbit
    fast = evaluate(scn, res, "pd", ahead)
    assert fast.models == [] and fast.orbit == {}
    _assert_same_evaluation(fast, evaluate(scn, res, "pd"), models=False)


def test_a_head_start_of_other_records_is_set_aside():
    """A head start whose records are not the run's (another process stopped the run
    earlier, or it was made for another mode) does not fit, and evaluate computes
    everything itself: a head start made wrong on purpose changes nothing then."""
    scn = paper_scenario(6.0)
    res, ahead = _run_with_head_start(scn)
    wrong = HeadStart(ahead.mode, ahead.t, ahead.window, ahead.chi * 0.0, ahead.truth,
                      {}, {0: ahead.H_hat[0] * 0.0})
    assert not wrong.fits(res, "frozen")
    reference = evaluate(scn, res, "adaptive")
    # The same records, but cut: as after a stop another process asked; times shifted by
    # one record with the same count; another learning window.
    short = HeadStart(wrong.mode, wrong.t[:-1], wrong.window, wrong.chi[:-1], wrong.truth,
                      {}, wrong.H_hat)
    shifted = HeadStart(wrong.mode, wrong.t + (wrong.t[1] - wrong.t[0]), wrong.window,
                        wrong.chi, wrong.truth, {}, wrong.H_hat)
    other_window = HeadStart(wrong.mode, wrong.t, (wrong.window[0] + 1.0, wrong.window[1]),
                             wrong.chi, wrong.truth, {}, wrong.H_hat)
    for misfit in (short, shifted, other_window):
        assert not misfit.fits(res, "adaptive")
        _assert_same_evaluation(evaluate(scn, res, "adaptive", misfit), reference)
    # Not set aside where it fits: the wrong numbers show (the test would catch a head
    # start that was silently ignored, or one that computed the wrong agents).
    assert wrong.fits(res, "adaptive")
    used = evaluate(scn, res, "adaptive", wrong)
    assert np.all(used.orbit["H_hat"][:, 0] == 0.0)
    assert not np.array_equal(used.trajectory["q_leader"], reference.trajectory["q_leader"])


@pytest.mark.parametrize("waiting", [True, False])
def test_a_run_in_two_processes_evaluates_from_its_head_start(waiting, monkeypatch, tmp_path):
    """``api.execute`` (the CLI's and ``api.run``'s job) with the arms in two processes
    computes the head start while the other process is still integrating, and the
    evaluation takes it (it fits the run's records); when the other is done already (equal
    shares end together), none is computed, so that the evaluation and the figure
    processes start at once. The metrics are the same either way."""
    from cdl_el import api, results
    from cdl_el.simulation import shares

    seen = []
    original = results.evaluate

    def spy(scn, res, mode, head_start=None):
        seen.append(head_start is not None and head_start.fits(res, mode))
        return original(scn, res, mode, head_start)

    monkeypatch.setattr(results, "evaluate", spy)
    monkeypatch.setattr(shares._Coordination, "others_behind", lambda self, me: waiting)
    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    _, ev = api.execute(api.RunOptions(duration=3.0, figures=False, out=tmp_path / "run"))
    assert seen == [waiting] and ev.metrics["processes"] == 2
    monkeypatch.setenv("CDL_EL_PROCESSES", "1")
    _, alone = api.execute(api.RunOptions(duration=3.0, figures=False, out=tmp_path / "one"))
    assert {k: v for k, v in ev.metrics.items() if k not in TIMED | {"processes"}} == \
        {k: v for k, v in alone.metrics.items() if k not in TIMED | {"processes"}}


def _true_H_both_ways(monkeypatch, scn, res):
    """H_true of ``res`` computed in this process alone, then with a forked process for the
    later half of each epoch (the work threshold lowered to any run's); with the helpers
    started and what each one's process returned (None: it failed)."""
    from cdl_el import results

    monkeypatch.setenv("CDL_EL_PROCESSES", "1")
    alone = results._true_H_over_timeline(scn, res)
    payload_alone = list(scn.plant.payload)
    started, returned = [], []
    original_start, original_result = results._TrueHHelper.start, results._TrueHHelper.result

    def spy_start(*args):
        started.append(original_start(*args))
        return started[-1]

    def spy_result(self):
        returned.append(original_result(self))
        return returned[-1]

    monkeypatch.setattr(results._TrueHHelper, "start", spy_start)
    monkeypatch.setattr(results._TrueHHelper, "result", spy_result)
    monkeypatch.setattr(results, "TRUE_H_SPLIT_WORK", 0)
    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    split = results._true_H_over_timeline(scn, res)
    assert scn.plant.payload == payload_alone  # the world left as at the last record
    return alone, split, started, returned


@pytest.mark.parametrize("world", ["air", "underwater"])
def test_true_H_from_two_processes_is_the_same_bit_for_bit(world, monkeypatch):
    """A 6 s paper run with a payload event at 3 s (two epochs of about 300 records, each
    split at a chunk boundary), in air and under water (the environment's torque in H):
    H_true with a forked process computing the later half of each epoch is H_true computed
    in one process, bit for bit; the process returned its part (the caller did not
    compute it instead), was reaped, and its folder removed."""
    from cdl_el.app import plots

    scn = paper_scenario(6.0, environment={"preset": world},
                         events=[{"t": 3.0, "kind": "payload", "agent": 2, "mass": 0.5}])
    res, _ = _run_with_head_start(scn)
    alone, split, started, returned = _true_H_both_ways(monkeypatch, scn, res)
    assert len(started) == 1 and started[0] is not None
    assert len(returned) == 1 and returned[0] is not None and len(returned[0]) == 2
    np.testing.assert_array_equal(split, alone)
    assert not started[0].folder.exists() and started[0].pid not in plots._CHILDREN


def test_true_H_is_computed_here_when_the_forked_process_fails(monkeypatch):
    """The forked process raising (its exit status 1, no file): the caller computes those
    records itself, with the same numbers, and nothing is left behind."""
    import os

    from cdl_el import results

    scn = paper_scenario(6.0, events=[{"t": 3.0, "kind": "payload", "agent": 2,
                                        "mass": 0.5}])
    res, _ = _run_with_head_start(scn)
    caller, original = os.getpid(), results._true_H_rows

    def fails_in_the_child(*args):
        if os.getpid() != caller:
            raise RuntimeError("the forked process fails")
        return original(*args)

    monkeypatch.setattr(results, "_true_H_rows", fails_in_the_child)
    alone, split, started, returned = _true_H_both_ways(monkeypatch, scn, res)
    assert len(started) == 1 and started[0] is not None and returned == [None]
    np.testing.assert_array_equal(split, alone)
    assert not started[0].folder.exists()


def test_a_hard_exit_stops_the_true_H_process_and_removes_its_folder(monkeypatch):
    """``discard_rendering`` (what a second Ctrl-C runs before its hard exit) kills a true H
    process still at work and removes its folder, as it does for the figure processes."""
    import os
    import time

    from cdl_el import results
    from cdl_el.app import plots

    scn = paper_scenario(3.0)
    res, _ = _run_with_head_start(scn)
    caller, original = os.getpid(), results._true_H_rows

    def slow_in_the_child(*args):
        if os.getpid() != caller:
            time.sleep(60.0)
        return original(*args)

    monkeypatch.setattr(results, "_true_H_rows", slow_in_the_child)
    helper = results._TrueHHelper.start(scn, res, results._epochs(scn, res))
    assert helper is not None and helper.pid in plots._CHILDREN and helper.folder.is_dir()
    started = time.perf_counter()
    results.discard_rendering()
    assert time.perf_counter() - started < 10.0
    assert helper.pid == 0 and not helper.folder.exists() and helper not in results._RENDERING
    assert not plots._CHILDREN


def test_a_ctrl_c_as_the_true_H_process_starts_leaves_nothing_behind(monkeypatch):
    """A KeyboardInterrupt raised as the forked process has just started (when the signals
    held across the fork are given back): the process is killed and reaped, its folder
    removed, and the interrupt reaches the caller."""
    import time

    from cdl_el import results
    from cdl_el.app import plots

    scn = paper_scenario(3.0)
    res, _ = _run_with_head_start(scn)
    original = plots.in_child

    def interrupted(work, started=None):
        original(lambda: time.sleep(60.0), started=started)
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "in_child", interrupted)
    monkeypatch.setattr(results, "TRUE_H_SPLIT_WORK", 0)
    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    folders = []
    monkeypatch.setattr(results._TrueHHelper, "__post_init__",
                        lambda self: (folders.append(self.folder), results._RENDERING.add(self)))
    with pytest.raises(KeyboardInterrupt):
        results._true_H_over_timeline(scn, res)
    assert len(folders) == 1 and not folders[0].exists()
    assert not plots._CHILDREN and not results._RENDERING
