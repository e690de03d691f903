"""The closed loop: leader -> layer 1 -> layer 2 -> plant, integrated with fixed-step RK4.

State of the whole network, one flat vector:

    x = [q (N n) | q' (N n) | chihat (N 2n) | Ahat (N 2n 2n) | What^T (N n P)]

The hot loop per RK4 step is eight calls: four Pinocchio ABA calls on a merged model (the
plant's q'' for every agent at once) and four calls of one compiled kernel
(:func:`cdl_el.learner.kernels.stage_kernel`) that evaluates layer 1 and layer 2 of every agent at
the stage state.
The kernel's first call in a step also completes the previous step, records every
``record_every`` steps (with the divergence check and the running sum of What over the
learning window) and allocates centres of a trajectory network. The leader enters only
through its exact state chi0(t) at the stage times, precomputed per block of steps.

The weights, most of the state, are integrated by the same RK4 in closed form (their ODE
is linear in What, :func:`cdl_el.learner.kernels.rk4_weight_coefficients`): one read of What per
stage and one update per step, instead of four stored stage derivatives.
``tests/test_reference.py`` proves the result equals the plain implementation
(:mod:`cdl_el.simulation.reference`). The true H is evaluated after the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cdl_el.blas import one_blas_thread
from cdl_el.communication import Channel
from cdl_el.config import learning_window
from cdl_el.graph import Graph
from cdl_el.leader import Leader
from cdl_el.learner import kernels as kn
from cdl_el.learner.gains import Gains
from cdl_el.learner.rbf import LatticeRBF, TrajectoryRBF
from cdl_el.world.environment import SensorNoise
from cdl_el.world.plant import Plant


def steps_and_records(duration: float, dt: float, record_every: int) -> tuple[int, int]:
    """The RK4 steps of a run of ``duration`` seconds at step ``dt`` [s], and the records
    it keeps: one at every ``record_every``-th step from step 0 up to the last step (the
    run's end is a record when ``record_every`` divides the steps)."""
    steps = int(round(duration / dt))
    return steps, steps // record_every + 1


@dataclass
class SimulationResult:
    """Recorded signals of one run (T records, N agents, n joints, P neurons)."""

    t: NDArray
    q: NDArray
    dq: NDArray
    tau: NDArray
    e: NDArray
    r: NDArray
    H_nn: NDArray
    dqr: NDArray
    ddqr: NDArray
    xhat1: NDArray
    chi_error: NDArray
    A_error: NDArray
    W_norm: NDArray
    W_final: NDArray
    W_bar: NDArray | None
    window: tuple[float, float]
    window_samples: int
    status: str = "completed"
    message: str = ""
    wall_time: float = 0.0
    compile_time: float = 0.0
    steps: int = 0
    extra: dict = field(default_factory=dict)


#: ``idle(own, share, waiting)`` of :meth:`ClosedLoop.run`: the caller's own result and share
#: (lo, hi) of the agents, and whether the other processes are still integrating (polled
#: between pieces of work).
Idle = Callable[[SimulationResult, tuple[int, int], Callable[[], bool]], None]


class ClosedLoop:
    """The network of N arms under the two-layer controller.

    Args:
        plant: Ground truth (used only for q'').
        leader: The virtual leader.
        graph: Communication graph (Assumption 2 already checked).
        network: The RBF network design shared by all agents (input 2n): a full lattice, or
            centres allocated along each agent's own path.
        gains: Design parameters.
        q0, dq0: (N, n) initial joint positions [rad] and velocities [rad/s].
        W0: (N, P, n) initial weights (default zeros), in the saved-model layout; for a
            trajectory network non-zero only in the rows of the agent's ``centers0``.
        centers0: For a trajectory network, (N, P0, 2n) initial centres per agent (reuse).
        chihat0: (N, 2n) initial estimator states (default zeros, as in the paper).
        adapt: Integrate the weights (False freezes W0: reuse or PD baseline).
    """

    def __init__(
        self,
        plant: Plant,
        leader: Leader,
        graph: Graph,
        network: LatticeRBF | TrajectoryRBF,
        gains: Gains,
        q0: NDArray,
        dq0: NDArray,
        W0: NDArray | None = None,
        adapt: bool = True,
        centers0: list[NDArray] | None = None,
        chihat0: NDArray | None = None,
    ) -> None:
        self.plant, self.leader, self.graph, self.network, self.gains = (
            plant, leader, graph, network, gains)
        N, n = plant.N, plant.n
        if leader.n != n:
            raise ValueError(f"leader drives {leader.n} joints but the robots have {n}")
        if graph.num_agents != N:
            raise ValueError(f"graph has {graph.num_agents} agents but there are {N} robots")
        if network.dim != 2 * n:
            raise ValueError(f"network input is {network.dim}-D, expected 2n = {2 * n}")
        self.N, self.n, self.P = N, n, network.num_neurons
        self.m = 2 * n
        self.adapt = adapt
        # Block offsets of x = [q | q' | chihat | Ahat | What] (the kernels' layout) and its end.
        self.offsets = np.array([0, *kn.state_offsets(N, n), kn.state_offsets(N, n)[3]
                                 + N * self.P * n])
        self.x0 = np.zeros(self.offsets[-1])
        self._view(self.x0, 0)[:] = np.asarray(q0, dtype=float).reshape(N, n)
        self._view(self.x0, 1)[:] = np.asarray(dq0, dtype=float).reshape(N, n)
        if chihat0 is not None:
            self._view(self.x0, 2)[:] = chihat0
        self.centers, self.active = network.initial_state(N)
        if centers0 is not None:
            for i, c in enumerate(centers0):
                self.centers[i, : len(c)] = c
                self.active[i] = len(c)
        if W0 is not None:
            for i, w in enumerate(W0):
                w = np.asarray(w, dtype=float)
                # The kernels read an agent's first `active` weight slots only (the others
                # stay 0): a weight of a neuron without a centre would be silently unused.
                if np.any(w[self.active[i]:]):
                    raise ValueError(f"agent {i + 1}: W0 has non-zero weights beyond its "
                                     f"{self.active[i]} neurons; pass their centres as "
                                     "centers0")
                self._view(self.x0, 4)[i, :, : w.shape[0]] = w.T

    def _view(self, x: NDArray, block: int) -> NDArray:
        lo, hi = self.offsets[block], self.offsets[block + 1]
        shape = [(self.N, self.n), (self.N, self.n), (self.N, self.m),
                 (self.N, self.m, self.m), (self.N, self.n, self.P)][block]
        return x[lo:hi].reshape(shape)

    def run(
        self,
        duration: float,
        dt: float = 1e-3,
        record_every: int = 10,
        window: tuple[float, float] | None = None,
        divergence_bound: float = 1e3,
        progress: Callable[[float], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        monitor: Callable[[float, NDArray, NDArray], None] | None = None,
        timeline: list[tuple[int, Callable[[], None]]] | None = None,
        leakage_off_at: float | None = None,
        noise: SensorNoise | None = None,
        channel: Channel | None = None,
        processes: int = 1,
        idle: Idle | None = None,
    ) -> SimulationResult:
        """Integrate for ``duration`` seconds; see :class:`SimulationResult`.

        Args:
            duration: Simulated time [s].
            dt: RK4 step [s].
            record_every: Record every this many steps.
            window: [t_a, t_b] for Wbar (default: the last third of the run).
            divergence_bound: Largest admissible |q|, |q'| before the run is stopped.
            progress: Called with the simulated time at every record.
            should_stop: Polled at every record; True ends the run as "interrupted".
            monitor: Called at every record with (t, q (N, n), q_ref (n,)), e.g. a live view.
            timeline: (step, action) pairs in step order: each action (an event changing
                the world) runs at the start of its step, before the step's first stage,
                so it holds from t = step dt on (that step's record included).
            leakage_off_at: From this time on [s] the weights no longer leak (sigma = 0):
                the learning window of the "best" consolidation (:mod:`cdl_el.learner.
                consolidation`), where the leakage's ridge bias would remain in the model.
            noise: The sensors' errors (drawn once per step, before its first stage); the
                controller sees q + n_q, q' + n_dq, the plant integrates the true state.
            channel: Layer 1's messages over an imperfect network (SPEC 8): which edges are
                up and which deliver, decided per step before its first stage (after the
                timeline's actions of that step); None: the paper's ideal network.
            processes: Integrate the arms in this many processes (at most one per agent),
                each a contiguous share of the agents, with the numbers of one process (to
                round-off where an arm is alone in its share)
                (:mod:`cdl_el.simulation.shares`). Layer 1 couples the agents only through
                their estimates, which do not depend on the arms, so every process
                integrates all of layer 1 and its own share of layer 2 and the plant, and
                the processes never exchange anything until the end. Not with a
                ``monitor``, which needs every arm at every record.
            idle: With several processes, called once the caller's process has integrated
                its share, while the others finish theirs (e.g. imports the next step
                needs), with the caller's own result and its share (lo, hi) of the
                agents: its records of layer 1 (``t``, ``chi_error``, ``A_error``) are
                already the whole network's, those of the arms and the weights (``W_bar``)
                of agents lo..hi-1 only; and ``waiting()``, whether the others are still
                integrating (work that can as well be done later, in parallel, should
                not hold them up once they are done).
        """
        arguments = {"duration": duration, "dt": dt, "record_every": record_every, "window": window,
               "divergence_bound": divergence_bound, "progress": progress,
               "should_stop": should_stop, "monitor": monitor, "timeline": timeline,
               "leakage_off_at": leakage_off_at, "noise": noise, "channel": channel}
        if processes > 1 and self.N > 1 and monitor is None:
            from cdl_el.simulation import shares

            return shares.run_in_shares(self, arguments, min(processes, self.N), idle)
        return self.integrate(**arguments)

    def integrate(
        self,
        duration: float,
        dt: float,
        record_every: int,
        window: tuple[float, float] | None,
        divergence_bound: float,
        progress: Callable[[float], None] | None,
        should_stop: Callable[[], bool] | None,
        monitor: Callable[[float, NDArray, NDArray], None] | None,
        timeline: list[tuple[int, Callable[[], None]]] | None,
        leakage_off_at: float | None,
        noise: SensorNoise | None,
        channel: Channel | None,
        share: tuple[int, int] | None = None,
    ) -> SimulationResult:
        """:meth:`run` in this process; with ``share = (lo, hi)``, the arms of agents
        lo..hi-1 only (layer 1 of all): the records and weights of the other agents are then
        meaningless."""
        N, n, P, m = self.N, self.n, self.P, self.m
        g, net, graph = self.gains, self.network, self.graph
        steps, n_rec = steps_and_records(duration, dt, record_every)
        if window is None:
            window = learning_window(None, duration)
        ws = kn.build_workspace(
            self.x0, N, n, P, h=dt, gains=g, network=net, graph=graph, A0=self.leader.A0,
            centers=self.centers, active=self.active, adapt=self.adapt,
            record_every=record_every, n_rec=n_rec, window=window, bound=divergence_bound,
            leader_rows=kn.LEADER_ROWS,
            messages=None if channel is None else (
                channel.config.period_steps, channel.config.predict,
                channel.config.timeout_steps))
        fw, iw, fv, iv = ws.fw, ws.iw, ws.floats, ws.ints
        lo, hi = (0, N) if share is None else share
        iw[kn.I_OWN_LO], iw[kn.I_OWN_HI] = lo, hi
        # Other processes' arms stand still here (q' = 0): nothing reads them, and a
        # drifting q must not trip the divergence check.
        dq_all = fv["x"][N * n : 2 * N * n].reshape(N, n)
        dq_all[:lo] = 0.0
        dq_all[hi:] = 0.0
        kind = iw[kn.I_KIND]
        x = fv["x"]
        chi = fv["chi"].reshape(-1, m)
        # The plant sees the stage state xs (q, q' are its first blocks) and the stage's tau.
        xq, xdq, tau = fv["xs"][: N * n], fv["xs"][N * n : 2 * N * n], fv["tau"]
        status, message = "completed", ""
        accel = self.plant.bind(xq, xdq, tau, (lo, hi))  # the plant: q'' at the stage state
        noise_now = fv["noise"]
        draw = noise.draw if noise is not None else None
        if channel is not None:
            use, deliver = iv["use"], iv["deliver"]
            continuous = channel.config.period_steps == 0
            channel.now = 0
            channel.update(0)
        acc = np.zeros((hi - lo) * n)
        block_start, block_rows = 0, 0
        # Compile (or load from numba's cache) the kernel and the plant's own compiled
        # parts before the clock starts: compile time is not simulation time.
        compiling = time.perf_counter()
        kernel = kn.stage_entry(fw, iw, accel())
        compile_time = time.perf_counter() - compiling
        started = time.perf_counter()
        step = 0
        pending = list(timeline or [])
        if leakage_off_at is not None:
            def leakage_off() -> None:
                fv["rk"][:] = kn.weight_tables(dt, g.Gamma, 0.0 * g.sigma, self.adapt,
                                               n).ravel()

            off = int(np.ceil(leakage_off_at / dt - 1e-9))
            pending = sorted([*pending, (off, leakage_off)], key=lambda e: e[0])
        # The loop's only BLAS calls are the leader's per-block expm: one thread is plenty,
        # and OpenBLAS's idle workers would otherwise spin on a second core for the whole
        # run (a second run in parallel, e.g. a study on Dask, would lose that core).
        # Steps with nothing but the four stages (no record, leader block, event, message
        # or noise draw: stage 0 returns a code only on record steps) run in a tight inner
        # loop: the loop's own Python costs as much as a stage's arithmetic.
        every_step_special = channel is not None or draw is not None
        step = 0
        with one_blas_thread:
            while True:
                if 2 * (step - block_start) + 2 >= block_rows:
                    block_start = step
                    block_rows = 2 * min(kn.LEADER_BLOCK, steps - step + 1) + 1
                    chi[:block_rows] = self.leader.states_on_grid(step * dt, 0.5 * dt, block_rows)
                    iw[kn.I_BLOCK] = step
                if channel is not None:
                    channel.begin_step(step)
                while pending and pending[0][0] <= step:
                    pending.pop(0)[1]()
                if channel is not None:
                    if continuous:
                        if channel.changed:
                            use[:] = channel.up
                            channel.changed = False
                    elif channel.exchange_now(step):
                        deliver[:] = channel.deliveries(step)
                        iw[kn.I_EXCHANGE] = 1
                    else:
                        iw[kn.I_EXCHANGE] = 0
                if draw is not None:
                    draw(noise_now)
                code = kernel(fw, iw, acc, 0, step)
                if code != kn.STEPPED:
                    t = step * dt
                    if code == kn.DIVERGED:
                        bad = int(iw[kn.I_BAD_AGENT])
                        status = "diverged"
                        message = (f"simulation diverged at t = {t:.3f} s, agent {bad}: state "
                                   f"non-finite or beyond divergence_bound = {divergence_bound:g}; "
                                   "lower the gains (controller.K, Gamma) or simulation.dt")
                        break
                    if progress is not None:
                        progress(t)
                    if monitor is not None:
                        monitor(t, self._view(x, 0), chi[2 * (step - block_start), :n].copy())
                    if should_stop is not None and should_stop():
                        status, message = "interrupted", f"interrupted at t = {t:.3f} s"
                        break
                if step == steps:
                    break
                # The rest of this step, then the plain steps up to the next special one,
                # whose stage 0 needs no check (it returns a code only on record steps).
                special = step + 1
                if not every_step_special:
                    special = min(steps, -(-special // record_every) * record_every,
                                  block_start + (block_rows - 1) // 2,
                                  *(pending[0][:1] if pending else ()))
                for plain in range(step, special):
                    if plain > step:
                        kernel(fw, iw, acc, 0, plain)
                    acc = accel()
                    kernel(fw, iw, acc, 1, plain)
                    acc = accel()
                    kernel(fw, iw, acc, 2, plain)
                    acc = accel()
                    kernel(fw, iw, acc, 3, plain)
                    acc = accel()
                step = special

        wall = time.perf_counter() - started
        k_rec, n_window = int(iw[kn.I_K_REC]), int(iw[kn.I_N_WIN])
        shape = (n_rec, N, n)
        # Copies, so that a result does not keep the whole workspace alive.
        recs = {k: fv[f"rec_{k}"].reshape(shape)[:k_rec].copy() for k in kn.RECORDED_SIGNALS}
        W_view = self._view(x, 4)
        W_sum = fv["W_sum"].reshape(N, n, P)
        active = iv["active"]
        centers = fv["centers"].reshape(N, m, -1).transpose(0, 2, 1)  # stored as columns
        return SimulationResult(
            t=np.arange(k_rec) * (record_every * dt), **recs,
            chi_error=fv["rec_chi_error"].reshape(n_rec, N)[:k_rec].copy(),
            A_error=fv["rec_A_error"].reshape(n_rec, N)[:k_rec].copy(),
            W_final=W_view.transpose(0, 2, 1).copy(),
            W_bar=(W_sum / n_window).transpose(0, 2, 1).copy() if n_window else None,
            window=(float(window[0]), float(window[1])), window_samples=n_window,
            status=status, message=message, wall_time=wall, compile_time=compile_time,
            steps=step,
            extra={"channel": channel,
                   "centers": [centers[i, : active[i]].copy() for i in range(N)]
                   if kind else None, "active": active.copy(),
                   # Memory of the state and per-step buffers (linear in N), records apart.
                   "state_bytes": int(fw.nbytes + iw.nbytes - sum(
                       v.nbytes for k, v in fv.items() if k.startswith("rec_")))},
        )
