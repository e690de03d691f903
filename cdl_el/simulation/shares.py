"""One run, its arms integrated by several processes: the network split into shares of agents.

Layer 1 couples the agents, but only through their estimates (chihat_j, Ahat_j), whose
dynamics never read an arm's state (SPEC section 3). So with the agents split into
contiguous shares, every process integrates all of layer 1 (a few dozen numbers per agent)
and the arms, layer 2 and weights of its own share, with the same RK4 steps in the same
order: each agent's numbers are the ones one process computes, bit for bit
(``tests/test_shares.py``), and the processes exchange nothing until the end, when each
child sends its share's records and weights to the parent through a pipe.

The parent integrates the first share itself, reports progress and polls ``should_stop``.
A stop, or a divergence in any process, is flagged in a shared page; the others stop at
their next record, and the run is cut to the records every process has. Children are
forked (the scenario, the compiled kernels and the loaded models come along), ignore
SIGINT (the parent decides) and stop when the parent goes away.
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from cdl_el.learner import kernels as kn

if TYPE_CHECKING:
    from cdl_el.simulation.closed_loop import ClosedLoop, SimulationResult

#: Flag values in the shared page: nothing yet, a stop asked by the parent's caller, a
#: divergence somewhere.
_RUNNING, _STOPPED, _DIVERGED = 0, 1, 2


def available_processes() -> int:
    """The processes a run may use: the CPUs this process may run on, or the
    ``CDL_EL_PROCESSES`` environment variable (a study's workers set it to 1: they already
    take one core each); 1 where processes cannot be forked."""
    if not hasattr(os, "fork"):  # pragma: no cover - Windows: one process
        return 1
    env = os.environ.get("CDL_EL_PROCESSES", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def split(N: int, parts: int) -> list[tuple[int, int]]:
    """N agents in ``parts`` contiguous shares whose sizes differ by at most one."""
    parts = max(1, min(parts, N))
    bounds = [round(k * N / parts) for k in range(parts + 1)]
    return [(bounds[k], bounds[k + 1]) for k in range(parts)]


def run_in_shares(loop: ClosedLoop, args: tuple, processes: int,
                  idle: Callable[[], None] | None = None) -> SimulationResult:
    """:meth:`ClosedLoop.run` (``args``: its arguments up to ``channel``) with the agents
    split over ``processes`` processes; ``idle`` runs in this process once its own share is
    done."""
    shares = split(loop.N, processes)
    should_stop = args[6]
    # One page shared with the children: [flag, record count at which to stop].
    page = mmap.mmap(-1, mmap.PAGESIZE)
    flag = np.frombuffer(page, dtype=np.int64, count=2)
    flag[:] = 0
    kn.compile_stage_kernel()  # once, before the fork: the children inherit it
    parent = os.getpid()
    children: list[tuple[int, int, tuple[int, int]]] = []
    try:
        for share in shares[1:]:
            read, write = os.pipe()
            pid = os.fork()
            if pid == 0:  # pragma: no cover - runs in the child (its coverage is not kept)
                os.close(read)
                _child(loop, args, share, flag, parent, write)
            os.close(write)
            children.append((pid, read, share))

        records = [0]

        def parent_should_stop() -> bool:
            records[0] += 1
            if should_stop is not None and should_stop():
                _flag_stop(flag, _STOPPED, records[0])
                return True
            return _told_to_stop(flag, records[0])

        started = time.perf_counter()
        own = loop.integrate(*args[:6], parent_should_stop, *args[7:], share=shares[0])
        if own.status == "diverged":
            _flag_stop(flag, _DIVERGED, len(own.t) + 1)
        parts = [(shares[0], _share_of(own, shares[0]))]
        if idle is not None and own.status == "completed":
            idle()
        for pid, read, share in children:
            with os.fdopen(read, "rb") as pipe:
                data = pipe.read()
            os.waitpid(pid, 0)
            result = pickle.loads(data) if data else {
                "error": "the process integrating agents "
                         f"{share[0] + 1}-{share[1]} ended without a result"}
            if "error" in result:
                raise RuntimeError(result["error"])
            parts.append((share, result))
        children = []
        wall = time.perf_counter() - started
    finally:
        for pid, read, _ in children:  # the parent failed: the children must not outlive it
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                os.close(read)
            except OSError:
                pass
    return _assemble(own, parts, wall)


def _flag_stop(flag: np.ndarray, why: int, records: int) -> None:
    """Ask every process to stop once it holds ``records`` records (the earliest ask
    wins; a divergence outranks a stop). A process that diverged holding k records found
    the state bad at record k + 1's step: the others stop at that step, holding k + 1, as
    one process stops there; the run keeps k."""
    if flag[0] == _RUNNING or records < flag[1]:
        flag[1] = records
    flag[0] = max(flag[0], why)


def _told_to_stop(flag: np.ndarray, records: int) -> bool:
    """Whether a process that holds ``records`` records should stop now: the others
    stop at the same record, so the run keeps every record up to there, as one process
    would."""
    return flag[0] != _RUNNING and records >= flag[1]


def _child(loop: ClosedLoop, args: tuple, share: tuple[int, int], flag: np.ndarray,
           parent: int, write: int) -> None:  # pragma: no cover - runs in the child
    """Integrate ``share``, send its part through ``write``, and exit (never returns)."""
    code = 0
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)

        records = [0]

        def should_stop() -> bool:
            records[0] += 1
            return _told_to_stop(flag, records[0]) or os.getppid() != parent

        res = loop.integrate(*args[:5], None, should_stop, None, *args[8:], share=share)
        if res.status == "diverged":
            _flag_stop(flag, _DIVERGED, len(res.t) + 1)
        payload = pickle.dumps(_share_of(res, share), protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException:
        payload = pickle.dumps({"error": traceback.format_exc()})
        code = 1
    try:
        with os.fdopen(write, "wb") as pipe:
            pipe.write(payload)
    finally:
        os._exit(code)


def _share_of(res: SimulationResult, share: tuple[int, int]) -> dict:
    """The part of a result that belongs to agents share[0]..share[1]-1."""
    lo, hi = share
    centers = res.extra["centers"]
    return {
        "records": {k: getattr(res, k)[:, lo:hi].copy() for k in kn.RECORDED_SIGNALS},
        "W_final": res.W_final[lo:hi].copy(),
        "W_bar": None if res.W_bar is None else res.W_bar[lo:hi].copy(),
        "active": res.extra["active"][lo:hi].copy(),
        "centers": None if centers is None else centers[lo:hi],
        "status": res.status, "message": res.message, "steps": res.steps,
        "records_kept": len(res.t), "window_samples": res.window_samples,
    }


def _assemble(own: SimulationResult, parts: list, wall: float) -> SimulationResult:
    """One result from the shares' parts, cut to the records every process has."""
    keep = min(p["records_kept"] for _, p in parts)
    diverged = [p for _, p in parts if p["status"] == "diverged"]
    if diverged:  # the earliest divergence is the run's
        first = min(diverged, key=lambda p: p["steps"])
        status, message = "diverged", first["message"]
    elif any(p["status"] == "interrupted" for _, p in parts):
        status = "interrupted"
        message = next(p["message"] for _, p in parts if p["status"] == "interrupted")
    else:
        status, message = own.status, own.message
    for key in kn.RECORDED_SIGNALS:
        signal_ = getattr(own, key)[:keep]
        for (lo, hi), p in parts:
            signal_[:, lo:hi] = p["records"][key][:keep]
        setattr(own, key, signal_)
    for (lo, hi), p in parts:
        own.W_final[lo:hi] = p["W_final"]
        if own.W_bar is not None and p["W_bar"] is not None:
            own.W_bar[lo:hi] = p["W_bar"]
        own.extra["active"][lo:hi] = p["active"]
        if own.extra["centers"] is not None:
            own.extra["centers"][lo:hi] = p["centers"]
    own.t = own.t[:keep]
    own.chi_error, own.A_error = own.chi_error[:keep], own.A_error[:keep]
    own.status, own.message = status, message
    own.steps = min(p["steps"] for _, p in parts)
    own.wall_time = wall
    own.extra["processes"] = len(parts)
    return own
