"""One run, its arms integrated by several processes: the network split into shares of agents.

Layer 1 couples the agents, but only through their estimates (chihat_j, Ahat_j), whose
dynamics never read an arm's state (SPEC section 3). So with the agents split into
contiguous shares, every process integrates all of layer 1 (a few dozen numbers per agent)
and the arms, layer 2 and weights of its own share, with the same RK4 steps in the same
order: each agent's numbers are the ones one process computes (bit for bit on the paper in
two processes; to round-off, 1e-13, where an arm is alone in its share, as Pinocchio's ABA
rounds a smaller merged model differently; ``tests/test_shares.py``), and the processes
exchange nothing until the end, when each child writes its share's records and weights into
memory it shares with the parent (:class:`_SharedPart`) and sends the rest of its result
(status, counts, centres) through a pipe.

The parent integrates the first share itself, reports progress and polls ``should_stop``.
A stop, a divergence or a failure in any process goes through a shared page
(:class:`_Coordination`): every process then stops at the same record, so the result of a
stop (records and weights alike) is the one of one process stopped there. After a
divergence the records are one process's too, but a process that had already passed the
diverging step when it learnt of it ends at its next record: its agents' final weights are
from there (a diverged run's weights are not a model; its records are what it computed).
Children are forked (the scenario, the compiled kernels and the loaded models come along),
ignore SIGINT and SIGTERM (the parent decides) and stop when the parent goes away; where
processes cannot be forked (Windows) or forking is unsafe (macOS), a run stays in one
process.
"""

from __future__ import annotations

import contextlib
import contextvars
import itertools
import math
import mmap
import multiprocessing
import os
import pickle
import signal
import sys
import time
import traceback
from typing import TYPE_CHECKING, Any

import numpy as np

from cdl_el.learner import kernels as kn
from cdl_el.simulation.closed_loop import steps_and_records

if TYPE_CHECKING:
    from cdl_el.simulation.closed_loop import ClosedLoop, Idle, SimulationResult


#: The limit :func:`processes_limited` puts on :func:`available_processes`, in the calling
#: context only (a ``threading.Thread`` starts without it; ``contextvars.copy_context`` and
#: ``asyncio.to_thread`` carry it over).
_PROCESS_LIMIT: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "cdl_el_process_limit", default=None)


@contextlib.contextmanager
def processes_limited(limit: int):
    """:func:`available_processes` at most ``limit`` in this thread for the block: a
    study's case runs under ``processes_limited(1)``, as its worker already takes a core
    and a process with Dask's threads must not fork. Unlike setting ``CDL_EL_PROCESSES``
    for the block, it is the calling thread's (context's) alone: cases on several threads
    of one Dask worker cannot end each other's limit (the variable is process-wide).
    Nested, the smaller limit holds."""
    if int(limit) != limit or limit < 1:
        raise ValueError(f"a process limit is a positive integer, got {limit!r}")
    outer = _PROCESS_LIMIT.get()
    token = _PROCESS_LIMIT.set(int(limit) if outer is None else min(outer, int(limit)))
    try:
        yield
    finally:
        _PROCESS_LIMIT.reset(token)


def available_processes() -> int:
    """The processes a run may use: the CPUs this process may run on, or the
    ``CDL_EL_PROCESSES`` environment variable, at most the limit of
    :func:`processes_limited` in this thread: an upper bound, also on an explicit
    ``simulation.processes``; 1 where processes cannot be forked safely."""
    if not hasattr(os, "fork") or sys.platform == "darwin":  # pragma: no cover
        return 1  # Windows cannot fork; macOS's system libraries are not fork-safe
    limit = _PROCESS_LIMIT.get()
    env = os.environ.get("CDL_EL_PROCESSES", "").strip()
    if env.isdigit() and int(env) >= 1:
        available = int(env)
    else:
        try:
            available = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            available = os.cpu_count() or 1
    return available if limit is None else min(available, limit)


@contextlib.contextmanager
def stop_signals_held():
    """SIGINT and SIGTERM held (blocked) in this process for the block: around a fork, so
    that neither reaches a child before it has left them to its parent
    (:func:`leave_stop_signals_to_parent`), nor the parent before it knows the child. Yields
    the mask to restore."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield previous
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def leave_stop_signals_to_parent(previous: set) -> None:  # pragma: no cover - in children
    """In a child forked under :func:`stop_signals_held`: ignore SIGINT (a terminal's Ctrl-C
    reaches the whole group) and SIGTERM, which are the parent's to act on, then restore
    the mask ``previous``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def split(N: int, parts: int) -> list[tuple[int, int]]:
    """N agents in ``parts`` contiguous shares whose sizes differ by at most one, the
    smaller ones first (the first is the caller's, :func:`run_in_shares`)."""
    parts = max(1, min(parts, N))
    size, larger = divmod(N, parts)
    bounds = [0]
    for k in range(parts):
        bounds.append(bounds[-1] + size + (k >= parts - larger))
    return [(bounds[k], bounds[k + 1]) for k in range(parts)]


class _Coordination:
    """The page the processes share: a flag, the record count at which every process stops,
    and each process's record count, under one lock (made before the fork).

    Every process, at each record, counts it and checks the stop, atomically. A stop asked
    at any time makes every process stop at the same record: the next one the furthest
    process reaches (so that one has not passed it yet), and no process runs past it. A
    divergence (found at a record's step, that record not written) stops the others at that
    step too, unless one had already passed it.

    Each process ``me`` is one process, forked before its first record: it keeps its own
    count, and only it writes that count's cell.
    """

    RUNNING, STOPPED, DIVERGED, FAILED = 0, 1, 2, 3

    def __init__(self, processes: int) -> None:
        self._page = mmap.mmap(-1, max(mmap.PAGESIZE, 8 * (2 + processes)))
        # int64 cells [state, stop record, count of process 0, 1, ...]: a memoryview reads
        # and writes them as Python ints (every record of every process goes through here;
        # NumPy scalars cost several times more).
        self._cells = memoryview(self._page).cast("q")[: 2 + processes]
        self._processes = processes
        self._counts = [0] * processes
        self._lock = multiprocessing.get_context("fork").Lock()
        self._parent = os.getpid()

    @contextlib.contextmanager
    def _locked(self):
        """The lock, held for microseconds; or None when it cannot be had, because the
        process holding it was killed (out of memory, or the parent's hard exit on a second
        Ctrl-C): after 5 s, or at once in a child whose parent is gone. The caller stops."""
        for waited in itertools.count():
            if self._lock.acquire(timeout=0.5):
                break
            orphan = os.getpid() != self._parent and os.getppid() != self._parent
            if orphan or waited >= 10:
                yield None
                return
        try:
            yield self._lock
        finally:
            self._lock.release()

    def record(self, me: int, stop_here: bool = False) -> bool:
        """Process ``me`` wrote a record: whether it stops now. ``stop_here``: it asks for
        the stop (its caller's should_stop)."""
        # The usual case, at every record of every process: the lock free at once.
        if not self._lock.acquire(False):
            return self._record_waiting(me, stop_here)
        try:
            return self._count(me, stop_here)
        finally:
            self._lock.release()

    def _record_waiting(self, me: int, stop_here: bool) -> bool:
        with self._locked() as held:
            return True if held is None else self._count(me, stop_here)

    def _count(self, me: int, stop_here: bool) -> bool:
        """:meth:`record` under the lock."""
        cells = self._cells
        # Only process ``me`` writes its count: its own copy (made at the fork) is current.
        mine = self._counts[me] = self._counts[me] + 1
        cells[2 + me] = mine
        state = cells[0]
        if stop_here and state == self.RUNNING:
            others = [cells[2 + k] + 1 for k in range(self._processes) if k != me]
            cells[1] = max([mine, *others])
            cells[0] = state = self.STOPPED
        return state != self.RUNNING and mine >= cells[1]

    def others_behind(self, me: int) -> bool:
        """Whether another process has written fewer records than process ``me``: when
        ``me`` has finished, whether another is still integrating (one that has written its
        last record may still have a few steps past it, and its result to send). Read
        without the lock: the counts only grow, so a stale read says True."""
        cells, mine = self._cells, self._counts[me]
        return any(cells[2 + k] < mine for k in range(self._processes) if k != me)

    def stop(self, why: int, me: int, at: int) -> None:
        """Process ``me`` cannot go on (it diverged at record ``at``'s step, or failed):
        the others stop at that record, or at their next one if they passed it."""
        with self._locked() as held:
            if held is None:
                return
            target = 0 if why == self.FAILED else at
            if self._cells[0] == self.RUNNING or target < self._cells[1]:
                self._cells[1] = target
            self._cells[0] = max(self._cells[0], why)


class _SharedPart:
    """Memory one child shares with the parent, mapped before the fork: the child writes
    its share's records and weights into it, the parent copies them from there into the
    run's arrays.

    Pickled through the pipe, the other share's records of 1000 agents over 20 s (160 MB)
    took 0.3-0.9 s after the last share was integrated (pickling, the pipe's 64 kB at a
    time, unpickling, each a copy). Here the child writes them once, while the parent may
    still be integrating, and the parent reads them in place. Layout: each of
    ``kn.RECORDED_SIGNALS`` as (records, agents, n), then ``W_final`` and ``W_bar`` as
    (agents, P, n), float64.
    """

    ARRAYS = (*kn.RECORDED_SIGNALS, "W_final", "W_bar")

    def __init__(self, records: int, agents: int, n: int, P: int) -> None:
        self._layout: dict[str, tuple[int, tuple[int, ...]]] = {}
        offset = 0
        for key in self.ARRAYS:
            shape = (records, agents, n) if key in kn.RECORDED_SIGNALS else (agents, P, n)
            self._layout[key] = (offset, shape)
            offset += 8 * math.prod(shape)
        # Anonymous and shared: no file, and pages only where the child writes.
        self._buffer = mmap.mmap(-1, max(offset, 1))

    def view(self, key: str) -> np.ndarray:
        """The array ``key`` in the shared memory (writable)."""
        offset, shape = self._layout[key]
        return np.frombuffer(self._buffer, np.float64, math.prod(shape), offset).reshape(shape)

    def write(self, res: SimulationResult, share: tuple[int, int]) -> dict:
        """In the child: share's records and weights of ``res`` into the shared memory;
        returns the rest of its part (:func:`_outcome`, active counts, centres), which
        goes through the pipe."""
        lo, hi = share
        kept = len(res.t)
        for key in kn.RECORDED_SIGNALS:
            self.view(key)[:kept] = getattr(res, key)[:, lo:hi]
        self.view("W_final")[...] = res.W_final[lo:hi]
        if res.W_bar is not None:
            self.view("W_bar")[...] = res.W_bar[lo:hi]
        centers = res.extra["centers"]
        return {**_outcome(res), "has_W_bar": res.W_bar is not None,
                "active": res.extra["active"][lo:hi].copy(),
                "centers": None if centers is None else centers[lo:hi]}

    def read(self, part: dict) -> dict:
        """In the parent: the child's ``part`` (from the pipe) with its arrays, views of the
        shared memory (valid until the last of them is dropped)."""
        kept = part["records_kept"]
        return {**part, "records": {k: self.view(k)[:kept] for k in kn.RECORDED_SIGNALS},
                "W_final": self.view("W_final"),
                "W_bar": self.view("W_bar") if part["has_W_bar"] else None}


def run_in_shares(loop: ClosedLoop, arguments: dict[str, Any], processes: int,
                  idle: Idle | None = None) -> SimulationResult:
    """:meth:`ClosedLoop.run` (``arguments``: its arguments up to ``channel``, by name)
    with the agents split over ``processes`` processes; ``idle`` runs in this process once
    its own share is done, with this process's result, its share and a ``waiting()``
    that tells whether the others are still integrating (a stop asked after that lets
    the others finish)."""
    # A state the first record finds diverged already (the record's own check, over every
    # agent): one process says so at t = 0, every agent's weights as given. Split, only
    # the process owning that arm would find it, and the others would run on to their
    # next record before they heard of it.
    if kn.first_bad_agent(loop.x0, loop.N, loop.n, loop.P, loop.active,
                          float(arguments["divergence_bound"]), 0, loop.N):
        return loop.integrate(**arguments)
    # The parent takes the first share, a smallest one: it finishes first and spends the
    # wait on ``idle`` (a stop asked after that lets the others finish, a fraction of a
    # second for shares that differ by one agent).
    shares = split(loop.N, processes)
    should_stop = arguments["should_stop"]
    page = _Coordination(len(shares))
    # Compile (or load) the kernels and the plant's compiled parts once, before the fork:
    # the children inherit them instead of each compiling its own.
    kn.compile_stage_kernel()
    size = loop.N * loop.n
    loop.plant.bind(np.zeros(size), np.zeros(size), np.zeros(size))()
    records = steps_and_records(arguments["duration"], arguments["dt"],
                                arguments["record_every"])[1]
    parent = os.getpid()
    children: list[tuple[int, int, tuple[int, int], _SharedPart]] = []
    try:
        # SIGINT (a terminal's Ctrl-C goes to the whole group) and SIGTERM are the parent's
        # to act on: held across the fork, ignored by the children.
        with stop_signals_held() as blocked:
            for me, share in enumerate(shares[1:], start=1):
                shared = _SharedPart(records, share[1] - share[0], loop.n, loop.P)
                read, write = os.pipe()
                try:
                    pid = os.fork()
                except OSError:
                    os.close(read)
                    os.close(write)
                    raise
                if pid == 0:  # pragma: no cover - runs in the child (coverage not kept)
                    os.close(read)
                    _child(loop, arguments, share, me, page, parent, write, blocked, shared)
                os.close(write)
                children.append((pid, read, share, shared))

        def parent_should_stop() -> bool:
            return page.record(0, should_stop is not None and should_stop())

        started = time.perf_counter()
        own = loop.integrate(**{**arguments, "should_stop": parent_should_stop}, share=shares[0])
        finished, reading = [time.perf_counter()], 0.0
        if own.status == "diverged":
            page.stop(page.DIVERGED, 0, len(own.t) + 1)
        # The caller's own share is in ``own`` already: only its outcome is needed.
        parts = [(shares[0], _outcome(own))]
        if idle is not None and own.status == "completed":
            idle(own, shares[0], lambda: page.others_behind(0))
        while children:
            pid, read, share, shared = children[0]
            with os.fdopen(read, "rb") as pipe:
                data = pipe.read()
            _, status = os.waitpid(pid, 0)
            children.pop(0)
            loading = time.perf_counter()
            try:
                result = pickle.loads(data)
            except Exception:  # a truncated result: the child was killed
                result = {"error": f"the process integrating agents {share[0] + 1}-"
                                   f"{share[1]} ended without a result (wait status "
                                   f"{status}: killed, e.g. out of memory?)"}
            if "error" in result:
                raise RuntimeError(result["error"])
            parts.append((share, shared.read(result)))
            reading += time.perf_counter() - loading
            finished.append(result["finished"])
        # Until the last share was integrated, and its reading back (with the copies of
        # the shares into the result, below): ``idle``'s own work (the next step's, e.g. a
        # figure) is not the simulation's.
        wall = max(finished) - started + reading
    finally:
        for pid, read, _, _ in children:  # the parent failed: the children must not outlive it
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(OSError):
                os.waitpid(pid, 0)
            with contextlib.suppress(OSError):
                os.close(read)
    assembling = time.perf_counter()
    result = _assemble(own, parts)
    result.wall_time = wall + (time.perf_counter() - assembling)
    return result


def _child(loop: ClosedLoop, arguments: dict[str, Any], share: tuple[int, int], me: int,
           page: _Coordination, parent: int, write: int, blocked: set,
           shared: _SharedPart) -> None:  # pragma: no cover - runs in the child
    """Integrate ``share``, write its records and weights into ``shared`` and the rest of
    its part through ``write``, and exit (never returns)."""
    code = 0
    try:
        leave_stop_signals_to_parent(blocked)

        checked = [time.monotonic()]

        def should_stop() -> bool:
            # An orphan stops (the parent was killed): checked every 0.1 s, as the system
            # call costs more than the record itself.
            if page.record(me):
                return True
            now = time.monotonic()
            if now - checked[0] < 0.1:
                return False
            checked[0] = now
            return os.getppid() != parent

        res = loop.integrate(**{**arguments, "progress": None, "should_stop": should_stop,
                                "monitor": None}, share=share)
        if res.status == "diverged":
            page.stop(page.DIVERGED, me, len(res.t) + 1)
        part = shared.write(res, share)
        part["finished"] = time.perf_counter()  # (system-wide: comparable in the parent)
        payload = pickle.dumps(part, protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException:
        page.stop(page.FAILED, me, 0)
        payload = pickle.dumps({"error": traceback.format_exc()})
        code = 1
    try:
        with os.fdopen(write, "wb") as pipe:
            pipe.write(payload)
    finally:
        os._exit(code)


def _outcome(res: SimulationResult) -> dict:
    """How a process's integration ended: status, message, steps, records kept."""
    return {"status": res.status, "message": res.message, "steps": res.steps,
            "records_kept": len(res.t), "window_samples": res.window_samples}


def _assemble(own: SimulationResult, parts: list) -> SimulationResult:
    """One result from the shares' parts, cut to the records every process has: ``own``
    (the caller's result, its share's arrays in place) with the arrays of the other parts
    (:meth:`_SharedPart.read`) copied in."""
    keep = min(p["records_kept"] for _, p in parts)
    # A divergence is the run's only where the kept records end (not after a stop).
    diverged = [p for _, p in parts if p["status"] == "diverged" and p["records_kept"] == keep]
    if diverged:  # the earliest divergence is the run's
        first = min(diverged, key=lambda p: p["steps"])
        status, message = "diverged", first["message"]
    elif any(p["status"] == "interrupted" for _, p in parts):
        status = "interrupted"
        message = next(p["message"] for _, p in parts if p["status"] == "interrupted")
    else:
        status, message = own.status, own.message
    others = [(share, p) for share, p in parts if "records" in p]
    for key in kn.RECORDED_SIGNALS:
        signal_ = getattr(own, key)[:keep]
        for (lo, hi), p in others:
            signal_[:, lo:hi] = p["records"][key][:keep]
        setattr(own, key, signal_)
    for (lo, hi), p in others:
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
    own.extra["processes"] = len(parts)
    return own
