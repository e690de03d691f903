"""One run with its arms split over processes gives the numbers of one process."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cdl_el import config
from cdl_el.simulation import shares
from cdl_el.simulation.closed_loop import SimulationResult

FIELDS = ("q", "dq", "tau", "e", "r", "H_nn", "dqr", "ddqr", "xhat1", "W_norm", "chi_error",
          "A_error", "W_final", "W_bar")


def _paper(duration: float, **sections):
    from cdl_el.scenario import build

    raw = config.read_raw(config.bundled_config_path())
    base = config.bundled_config_path().parent
    raw["robots"]["urdf"] = [str((base / p).resolve()) for p in raw["robots"]["urdf"]]
    raw["simulation"]["duration"] = duration
    for key, value in sections.items():
        raw[key] = value if key == "events" else {**raw.get(key, {}), **value}
    return build(config.validate(raw, base))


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


def test_split_sizes_and_the_environment_override(monkeypatch):
    """Shares are contiguous, cover every agent once and differ in size by at most one;
    CDL_EL_PROCESSES (a study worker's) overrides the CPU count."""
    for N in (1, 2, 5, 7, 1000):
        for parts in (1, 2, 3, 8):
            got = shares.split(N, parts)
            assert got[0][0] == 0 and got[-1][1] == N
            assert all(a[1] == b[0] for a, b in itertools.pairwise(got))
            sizes = [hi - lo for lo, hi in got]
            assert len(got) == min(N, parts) and max(sizes) - min(sizes) <= 1
    monkeypatch.setenv("CDL_EL_PROCESSES", "1")
    assert shares.available_processes() == 1
    monkeypatch.delenv("CDL_EL_PROCESSES")
    assert shares.available_processes() >= 1


def test_two_processes_give_the_numbers_of_one_bit_for_bit():
    """The paper scenario, 10 s, in 2 processes: every record, the final and the averaged
    weights equal one process's exactly; 3 and 5 processes agree to round-off (<= 1e-12:
    Pinocchio may round an arm's ABA differently in a smaller merged model)."""
    scn = _paper(10.0, learning={"window": [5.0, 10.0]})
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
    scn = _paper(
        6.0, environment={"preset": "underwater", "noise_q": 1e-3, "noise_dq": 1e-2},
        graph={"period": 0.01, "loss": 0.3},
        events=[{"t": 2.0, "kind": "payload", "agent": 4, "mass": 0.5},
                {"t": 3.0, "kind": "link_down", "edge": [1, 3]}])
    one, two = _run(scn, 1), _run(scn, 2)
    assert _largest_difference(one, two) <= 1e-12


def test_a_divergence_in_another_process_stops_the_run_where_one_process_would():
    """Agent 3 (in the second process) diverges: the run ends "diverged" at the same step,
    with the same records and message as in one process."""
    scn = _paper(5.0, simulation={"divergence_bound": 1.2})
    one, two = _run(scn, 1), _run(scn, 2)
    assert one.status == two.status == "diverged"
    assert "agent 3" in one.message and two.message == one.message
    assert len(two.t) == len(one.t) and two.steps == one.steps
    assert np.array_equal(two.q, one.q)


@pytest.mark.parametrize("processes", [1, 2])
def test_a_stop_keeps_the_same_records(processes):
    """should_stop answering True at the 101st record: the run is "interrupted" there, with
    the same records whether its arms are in one process or two."""
    calls = [0]

    def stop() -> bool:
        calls[0] += 1
        return calls[0] > 100

    scn = _paper(5.0)
    res = _run(scn, processes, should_stop=stop)
    reference = _run(scn, 1, should_stop=lambda: False)
    assert res.status == "interrupted" and len(res.t) == 101
    assert np.array_equal(res.q, reference.q[:101])
