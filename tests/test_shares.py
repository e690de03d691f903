"""One run with its arms split over processes gives the numbers of one process."""

from __future__ import annotations

import itertools
import os
import sys

import numpy as np
import pytest
from conftest import paper_scenario

from cdl_el.simulation import shares
from cdl_el.simulation.closed_loop import SimulationResult

FIELDS = ("q", "dq", "tau", "e", "r", "H_nn", "dqr", "ddqr", "xhat1", "W_norm", "chi_error",
          "A_error", "W_final", "W_bar")


def _run(scn, processes: int, **kwargs) -> SimulationResult:
    sim = scn.config["simulation"]
    channel = scn.channel()
    return scn.closed_loop().run(sim["duration"], sim["dt"], scn.record_every, scn.window,
                                 sim["divergence_bound"], timeline=scn.timeline(channel),
                                 noise=scn.sensor_noise(), channel=channel,
                                 processes=processes, **kwargs)


def _largest_difference(a: SimulationResult, b: SimulationResult) -> float:
    assert len(a.t) == len(b.t) and a.steps == b.steps
    return max(float(np.abs(getattr(a, k) - getattr(b, k)).max()) for k in FIELDS
               if getattr(a, k) is not None)


def test_coordination_stops_every_process_at_the_record_the_furthest_reaches_next():
    """The shared page's arithmetic, three processes' records in one: a stop asked by one
    at its 5th record, while the others have written 7 and 6, ends every process at
    record 8 (the next the furthest writes); a divergence found at record 4 of another
    run stops the others there, or at their next record if they had passed it."""
    page = shares._Coordination(3)
    for me, count in ((1, 7), (2, 6), (0, 4)):
        assert not any(page.record(me) for _ in range(count))
    assert not page.record(0, stop_here=True)  # its 5th
    assert [page.record(1)] == [True]  # its 8th
    assert [page.record(2), page.record(2)] == [False, True]
    assert [page.record(0), page.record(0), page.record(0)] == [False, False, True]
    page = shares._Coordination(2)
    assert not any(page.record(1) for _ in range(6))
    page.stop(page.DIVERGED, 0, 4)
    assert page.record(1)  # past record 4 already: it stops at its next
    assert not any(page.record(0) for _ in range(3)) and page.record(0)  # at 4


def test_others_behind_while_another_process_has_fewer_records():
    """``others_behind(me)``, what the caller's ``idle`` polls as ``waiting()``: true while
    another process has written fewer records than ``me``, false once every one has
    written as many (or more)."""
    page = shares._Coordination(3)
    for me, count in ((0, 5), (1, 5), (2, 3)):
        assert not any(page.record(me) for _ in range(count))
    assert page.others_behind(0) and page.others_behind(1) and not page.others_behind(2)
    assert not any(page.record(2) for _ in range(2))
    assert not page.others_behind(0) and not page.others_behind(1)


def test_idle_is_told_the_other_process_is_still_integrating():
    """The caller's ``idle`` starts with ``waiting()`` true while the other process is held
    back (a timeline action at its first step sleeps 2 s in that process only), and sees it
    turn false once that process has written its last record."""
    import os
    import time

    scn = paper_scenario(1.0)
    sim = scn.config["simulation"]
    caller = os.getpid()

    def hold_back_the_other() -> None:
        if os.getpid() != caller:
            time.sleep(2.0)

    seen = []

    def idle(own: SimulationResult, share: tuple[int, int], waiting) -> None:
        seen.append(waiting())
        deadline = time.monotonic() + 20.0
        while waiting() and time.monotonic() < deadline:
            time.sleep(0.01)
        seen.append(waiting())

    res = scn.closed_loop().run(sim["duration"], sim["dt"], scn.record_every, scn.window,
                                sim["divergence_bound"], timeline=[(1, hold_back_the_other)],
                                processes=2, idle=idle)
    assert res.extra["processes"] == 2 and seen == [True, False]


def test_simulation_time_leaves_out_the_work_done_while_waiting():
    """``idle`` (the caller's next work, while the other processes finish their arms) runs
    once, with the caller's own result and share (the first, a smallest), and its time is
    not the simulation's: a 2 s sleep there leaves the reported wall time well below the
    elapsed time. Its ``waiting()`` turns false once the other process has written its
    last record (polled there for at most 10 s)."""
    import time

    scn = paper_scenario(1.0)
    seen = []

    def idle(own: SimulationResult, share: tuple[int, int], waiting) -> None:
        seen.append((len(own.t), share))
        time.sleep(2.0)
        deadline = time.monotonic() + 10.0
        while waiting() and time.monotonic() < deadline:
            time.sleep(0.01)
        seen.append(waiting())

    started = time.perf_counter()
    res = _run(scn, 2, idle=idle)
    elapsed = time.perf_counter() - started
    assert res.extra["processes"] == 2 and seen == [(len(res.t), (0, 2)), False]
    assert 0.0 < res.wall_time < elapsed - 1.5


def test_split_sizes_and_the_environment_override(monkeypatch):
    """Shares are contiguous, cover every agent once, differ in size by at most one and
    grow (the caller's share, the first, is a smallest: it finishes first);
    CDL_EL_PROCESSES (a study worker's) overrides the CPU count."""
    for N in (1, 2, 3, 5, 7, 11, 1000):
        for parts in (1, 2, 3, 8):
            got = shares.split(N, parts)
            assert got[0][0] == 0 and got[-1][1] == N
            assert all(a[1] == b[0] for a, b in itertools.pairwise(got))
            sizes = [hi - lo for lo, hi in got]
            assert len(got) == min(N, parts) and max(sizes) - min(sizes) <= 1
            assert sizes == sorted(sizes)  # the caller's (the first) finishes first
    monkeypatch.setenv("CDL_EL_PROCESSES", "1")
    assert shares.available_processes() == 1
    monkeypatch.delenv("CDL_EL_PROCESSES")
    assert shares.available_processes() >= 1


@pytest.mark.skipif(sys.platform == "darwin" or not hasattr(os, "fork"),
                    reason="always one process where forking is unsafe: nothing to limit")
def test_a_process_limit_is_the_calling_threads_alone(monkeypatch):
    """processes_limited(1) bounds available_processes() in its thread for its block only:
    thread A enters, thread B enters, A leaves, and B (a second case on the same Dask
    worker) is still limited, while the main thread outside saw CDL_EL_PROCESSES all
    along; a limit below 1 is refused."""
    import threading

    monkeypatch.setenv("CDL_EL_PROCESSES", "4")
    seen: dict[str, list[int]] = {"A": [], "B": [], "main": []}
    a_in, b_in, a_out, b_checked = (threading.Event() for _ in range(4))

    def case_a() -> None:
        with shares.processes_limited(1):
            seen["A"].append(shares.available_processes())
            a_in.set()
            b_in.wait(10)
        seen["A"].append(shares.available_processes())
        a_out.set()

    def case_b() -> None:
        a_in.wait(10)
        with shares.processes_limited(1):
            seen["B"].append(shares.available_processes())
            b_in.set()
            a_out.wait(10)
            seen["B"].append(shares.available_processes())  # A has left its block
        b_checked.set()

    threads = [threading.Thread(target=case_a), threading.Thread(target=case_b)]
    for t in threads:
        t.start()
    b_in.wait(10)
    seen["main"].append(shares.available_processes())
    for t in threads:
        t.join(10)
    assert b_checked.is_set()
    assert seen == {"A": [1, 4], "B": [1, 1], "main": [4]}
    with shares.processes_limited(8):  # an upper bound: never more than there is
        assert shares.available_processes() == 4
        with shares.processes_limited(2):
            assert shares.available_processes() == 2
            with shares.processes_limited(3):  # nested, the smaller limit holds
                assert shares.available_processes() == 2
        assert shares.available_processes() == 4
    with pytest.raises(ValueError, match="positive integer"), shares.processes_limited(0):
        pass


def test_two_processes_give_the_numbers_of_one_bit_for_bit():
    """The paper scenario, 10 s, in 2 processes: every record, the final and the averaged
    weights equal one process's exactly; 3 and 5 processes agree to round-off (<= 1e-12:
    Pinocchio may round an arm's ABA differently in a smaller merged model)."""
    scn = paper_scenario(10.0, learning={"window": [5.0, 10.0]})
    one = _run(scn, 1)
    two = _run(scn, 2)
    assert one.status == two.status == "completed" and two.extra["processes"] == 2
    assert _largest_difference(one, two) == 0.0
    assert np.abs(one.q).max() > 0.5 and np.abs(one.W_final).max() > 0.1  # it moved, learned
    for processes in (3, 5):
        assert _largest_difference(one, _run(scn, processes)) <= 1e-12


def test_split_with_events_noise_fluid_and_a_lossy_channel():
    """Payload events, sensor noise, water and a lossy sampled channel with a failing link,
    in 2 processes: the same numbers as one (every process draws the same noise and
    losses, and applies every event)."""
    scn = paper_scenario(
        6.0, environment={"preset": "underwater", "noise_q": 1e-3, "noise_dq": 1e-2},
        graph={"period": 0.01, "loss": 0.3},
        events=[{"t": 2.0, "kind": "payload", "agent": 4, "mass": 0.5},
                {"t": 3.0, "kind": "link_down", "edge": [1, 3]}])
    one, two = _run(scn, 1), _run(scn, 2)
    assert _largest_difference(one, two) <= 1e-12


def test_split_with_a_schedule_an_agent_outage_and_frozen_weights():
    """A switching topology (two halves of the tree, 0.5 s each) with agent 1 down from 1 s
    to 2 s, in 2 processes: the numbers of one; and frozen weights (what --reuse runs: given
    What, no adaptation) likewise."""
    scn = paper_scenario(
        3.0, graph={"schedule": [{"edges": [[0, 1], [1, 2], [3, 4]], "dwell": 0.5},
                                 {"edges": [[1, 3], [4, 5]], "dwell": 0.5}]},
        events=[{"t": 1.0, "kind": "agent_down", "agent": 1},
                {"t": 2.0, "kind": "agent_up", "agent": 1}])
    one, two = _run(scn, 1), _run(scn, 2)
    assert _largest_difference(one, two) == 0.0
    sim = scn.config["simulation"]

    def frozen(processes: int) -> SimulationResult:
        channel = scn.channel()
        return scn.closed_loop(W0=one.W_final, adapt=False).run(
            sim["duration"], sim["dt"], scn.record_every, scn.window,
            sim["divergence_bound"], timeline=scn.timeline(channel), channel=channel,
            processes=processes)

    a, b = frozen(1), frozen(2)
    assert np.array_equal(a.W_final, one.W_final)  # frozen: What never moved
    assert _largest_difference(a, b) == 0.0


def test_a_divergence_in_another_process_stops_the_run_where_one_process_would():
    """Agent 3 (in the second process) diverges: the run ends "diverged" at the same step,
    with the same records and message as in one process."""
    scn = paper_scenario(5.0, simulation={"divergence_bound": 1.2})
    one, two = _run(scn, 1), _run(scn, 2)
    assert one.status == two.status == "diverged"
    assert "agent 3" in one.message and two.message == one.message
    assert len(two.t) == len(one.t) and two.steps == one.steps
    assert np.array_equal(two.q, one.q)


@pytest.mark.parametrize("slow_caller", [False, True])
def test_a_stop_leaves_records_and_weights_of_one_process_stopped_there(slow_caller):
    """should_stop answering True from its 101st call on, in 2 processes: the run is
    "interrupted" with every record and every agent's final and averaged weights equal to
    those of one process stopped at the same record, also when the caller's process is slowed
    down (the other process is then ahead when the stop comes: the stop takes effect at the
    record it reaches next, and the caller's process catches up)."""
    import time

    calls = [0]

    def stop() -> bool:
        calls[0] += 1
        if slow_caller and calls[0] <= 100:
            # 0.2 s over the first 100 records: the other process gets hundreds of records
            # ahead, even on a loaded machine (0.05 s was not always enough there).
            time.sleep(0.002)
        return calls[0] > 100

    scn = paper_scenario(30.0, learning={"window": [0.5, 30.0]})
    res = _run(scn, 2, should_stop=stop)
    kept = len(res.t)
    assert res.status == "interrupted" and kept >= 101
    if slow_caller:  # the other process was ahead: the stop waited for it
        assert kept > 101
    one = [0]

    def stop_at_the_same_record() -> bool:
        one[0] += 1
        return one[0] >= kept

    reference = _run(scn, 1, should_stop=stop_at_the_same_record)
    assert reference.status == "interrupted" and len(reference.t) == kept
    assert _largest_difference(res, reference) == 0.0
    assert res.window_samples == reference.window_samples > 0


def test_a_trajectory_network_with_the_best_consolidation_in_two_processes():
    """Three UR5 arms (trajectory network, centres allocated along each path, "best"
    consolidation switching the leakage off mid-run), 3 s in 2 processes: the records and
    weights equal one process's to round-off (<= 1e-10), and so do the allocated centres."""
    import cdl_el.api as api

    scn = api.prepare(api.RunOptions(robot="ur5", agents=3, duration=3.0,
                                     overrides=(("learning.window", [1.0, 3.0]),)))
    assert scn.network.kind == "trajectory"
    assert scn.config["learning"]["consolidation"] == "best"
    sim = scn.config["simulation"]

    def run(processes: int):
        return scn.closed_loop().run(sim["duration"], sim["dt"], scn.record_every,
                                     scn.window, sim["divergence_bound"],
                                     timeline=scn.timeline(), leakage_off_at=scn.window[0],
                                     processes=processes)

    one, two = run(1), run(2)
    # Round-off only: the arm alone in its process is rounded differently by Pinocchio.
    assert _largest_difference(one, two) <= 1e-10
    assert np.array_equal(one.extra["active"], two.extra["active"])
    for a, b in zip(one.extra["centers"], two.extra["centers"], strict=True):
        assert a.shape == b.shape and np.abs(a - b).max() <= 1e-10
    assert min(one.extra["active"]) > 10  # centres were allocated


def test_a_failing_process_stops_the_others_and_its_error_surfaces():
    """A process that fails 1 s into a 30 s run (a timeline action raising in the child
    only): the parent stops within a few records instead of running to the end, and raises
    with the child's traceback."""
    import os

    parent = os.getpid()

    def fail_in_the_child() -> None:
        if os.getpid() != parent:
            raise ZeroDivisionError("boom in a child")

    calls = [0]

    def count() -> bool:
        calls[0] += 1
        return False

    scn = paper_scenario(30.0)
    with pytest.raises(RuntimeError, match="boom in a child"):
        scn.closed_loop().run(30.0, 1e-3, 10, None, 1e3, should_stop=count,
                              timeline=[(1000, fail_in_the_child)], processes=2)
    assert calls[0] < 1500  # of 3001 records


def test_records_and_weights_come_through_shared_memory_not_the_pipe(monkeypatch):
    """The other process's records and weights reach the caller through the memory they
    share: what comes through the pipe (status, counts, no centres for a lattice) pickles
    to under 1 kB, against 480 kB of that process's records, and the run's numbers are one
    process's."""
    import pickle

    piped = []
    read = shares._SharedPart.read

    def spy(self, part):
        piped.append(len(pickle.dumps(part, protocol=pickle.HIGHEST_PROTOCOL)))
        return read(self, part)

    monkeypatch.setattr(shares._SharedPart, "read", spy)
    scn = paper_scenario(10.0, learning={"window": [5.0, 10.0]})
    two = _run(scn, 2)
    assert len(piped) == 1 and piped[0] < 1000, piped
    assert _largest_difference(_run(scn, 1), two) == 0.0


@pytest.mark.parametrize("when", ["integrating", "after writing its records"])
def test_a_process_killed_without_a_result_is_an_error_naming_its_agents(when, monkeypatch):
    """The other process killed (SIGKILL, as the kernel's out-of-memory killer does) 1 s
    into a 3 s run, or once it has written its records and weights into the shared memory
    but before its outcome went through the pipe: the caller raises, naming that process's
    agents and the wait status, instead of taking records from memory nobody finished."""
    import os
    import signal

    parent = os.getpid()
    timeline = []
    if when == "integrating":
        def die_in_the_child() -> None:
            if os.getpid() != parent:
                os.kill(os.getpid(), signal.SIGKILL)

        timeline = [(1000, die_in_the_child)]
    else:
        write = shares._SharedPart.write

        def write_then_die(self, res, share):
            write(self, res, share)
            os.kill(os.getpid(), signal.SIGKILL)  # (only the child writes)

        monkeypatch.setattr(shares._SharedPart, "write", write_then_die)
    scn = paper_scenario(3.0)
    with pytest.raises(RuntimeError, match=r"agents 3-5 ended without a result .*killed"):
        scn.closed_loop().run(3.0, 1e-3, 10, None, 1e3, timeline=timeline, processes=2)


def test_a_state_diverged_from_the_start_is_one_processs_result():
    """Agent 4 (in the other process's share) starts beyond the divergence bound: the run
    is "diverged" at t = 0 naming agent 4, with the records and every agent's final weights
    of one process (split, the caller's share would have run on until it heard of it)."""
    scn = paper_scenario(2.0)
    results = []
    for processes in (1, 2):
        loop = scn.closed_loop()
        loop._view(loop.x0, 0)[3, 0] = 2.0e3
        results.append(loop.run(2.0, 1e-3, 10, None, 1e3, processes=processes))
    one, two = results
    assert one.status == two.status == "diverged" and "agent 4" in two.message
    assert two.message == one.message and two.steps == one.steps == 0
    assert np.array_equal(two.W_final, one.W_final) and len(two.t) == len(one.t)
