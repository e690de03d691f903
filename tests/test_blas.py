"""One BLAS thread for a run's small linear algebra (:mod:`cdl_el.blas`): building a
scenario, the simulation loop and the evaluation compute the leader's matrix exponentials
with one thread, whatever the caller set, and give the caller's setting back."""

from __future__ import annotations

from itertools import pairwise

from conftest import paper_scenario
from threadpoolctl import threadpool_info, threadpool_limits

from cdl_el import leader as leader_module
from cdl_el.results import evaluate, start_record_figures


def _blas_threads() -> dict[str, int]:
    return {lib["filepath"]: lib["num_threads"] for lib in threadpool_info()
            if lib["user_api"] == "blas"}


def test_a_run_exponentiates_with_one_blas_thread(monkeypatch, tmp_path):
    """With the caller's BLAS at two threads: every expm of the build, the loop, the
    record figures' start and the evaluation sees one thread in every BLAS library loaded;
    the caller's two threads are back afterwards."""
    seen: list[str] = []
    original = leader_module.expm

    def expm(A):
        seen.append(set(_blas_threads().values()))
        return original(A)

    monkeypatch.setattr(leader_module, "expm", expm)
    monkeypatch.setenv("CDL_EL_PROCESSES", "2")  # the record figures start a process
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        assert len(before) >= 2 and set(before.values()) == {2}, before  # NumPy's and SciPy's
        scn = paper_scenario(0.5)
        steps = {"build": len(seen)}
        res = scn.closed_loop().run(0.5, 1e-3, 10)
        steps["loop"] = len(seen)
        pending = start_record_figures(scn, res, tmp_path / "run")
        steps["record figures"] = len(seen)
        evaluate(scn, res, "adaptive")
        steps["evaluation"] = len(seen)
        assert _blas_threads() == before
    if pending is not None:
        pending.discard()
    counts = list(steps.values())
    assert counts[0] > 0 and all(b > a for a, b in pairwise(counts)), steps
    assert all(threads == {1} for threads in seen), (steps, seen)
