"""The closed loop: leader -> layer 1 -> layer 2 -> plant, integrated with fixed-step RK4.

State of the whole network, one flat vector (so one RK4 combine serves everything):

    x = [q (N n) | q' (N n) | chihat (N 2n) | Ahat (N 2n 2n) | What^T (N n P)]

Per RK4 stage, one compiled kernel evaluates layer 1 and layer 2 for every agent
(:func:`learner_rhs`); the plant's q'' comes from one merged Pinocchio ABA call. The
leader enters only through its exact state chi0(t) at the stage times.

Recording (every ``record_every`` steps) and the running mean of What over the learning
window happen outside the kernels; the true H is evaluated after the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .controller import agent_control, agent_features
from .estimator import agent_estimator, estimator_second_derivative
from .graph import Graph
from .leader import Leader
from .plant import Plant
from .rbf import LatticeRBF, TrajectoryRBF, allocate_centres

#: Steps per precomputed block of leader states.
LEADER_BLOCK = 2048
#: Steps between allocation checks of a trajectory network (10 ms at dt = 1e-3).
ALLOCATE_EVERY = 10


@dataclass(frozen=True)
class Gains:
    """Layer-1 and layer-2 design parameters (SPEC sections 3-4).

    Attributes:
        beta1, beta2: Estimator consensus gains [1/s].
        lam: lambda in r = e' + lambda e [1/s].
        K: Diagonal of the feedback gain, (n,) [N m s/rad].
        Gamma: Adaptation gain.
        sigma: sigma-modification (leakage) coefficient.
        use_xhat2: Reference velocity variant: xhat_i2 instead of d/dt xhat_i1.
    """

    beta1: float
    beta2: float
    lam: float
    K: NDArray
    Gamma: float
    sigma: float
    use_xhat2: bool = False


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
    steps: int = 0
    extra: dict = field(default_factory=dict)


def _learner_rhs(
    x, kprev, c, xs, dims, fparams, chi_block, rowref, stage, A0, in_ptr, in_src, in_w, grid,
    inv_eta2, centers, active, K, kout, tau, S, e, r, y, dxhat,
):
    """One RK4 stage without the plant: xs = x + c kprev, then kout = f(xs) except q''.

    The leader's state at this stage is ``chi_block[rowref[0] + (0, 1, 1, 2)[stage]]``
    (exact states on the half-step grid, precomputed per block).
    ``dims`` = (N, n, P, adapt, use_xhat2, network kind);
    ``fparams`` = (beta1, beta2, lam, Gamma, sigma, cutoff^2).
    Writes tau (N, n) for the plant call and e, r, y = W^T S for recording. Agents are
    independent within a stage (layer 1 reads the neighbours' stage state, never their
    derivatives): each agent's work is one self-contained call.
    """
    N, n, P = dims[0], dims[1], dims[2]
    chi0 = chi_block[rowref[0] + (stage + 1) // 2]
    adapt = dims[3] != 0
    use_xhat2 = dims[4] != 0
    kind = dims[5]
    m = 2 * n
    oq, odq, och = 0, N * n, 2 * N * n
    oA = och + N * m
    oW = oA + N * m * m
    # The stage state xs = x + c kprev, except for the weights (most of the state): the
    # control law reads them as W + c Wk directly.
    if c != 0.0:
        for k in range(oW):
            xs[k] = x[k] + c * kprev[k]
    else:
        xs[:oW] = x[:oW]
    q = xs[oq:odq].reshape((N, n))
    dq = xs[odq:och].reshape((N, n))
    chihat = xs[och:oA].reshape((N, m))
    Ahat = xs[oA:oW].reshape((N, m, m))
    W = x[oW:].reshape((N, n, P))
    Wk = kprev[oW:].reshape((N, n, P))
    kout[oq:odq] = xs[odq:och]
    kchi = kout[och:oA].reshape((N, m))
    kA = kout[oA:oW].reshape((N, m, m))
    kW = kout[oW:].reshape((N, n, P))
    for i in range(N):
        agent_estimator(i, chihat, Ahat, chi0, A0, in_ptr, in_src, in_w, fparams[0],
                        fparams[1], kchi, kA)
        agent_features(i, q, dq, kind, grid, inv_eta2, centers, active, fparams[5], S)
        agent_control(i, q, dq, chihat, kchi, W, Wk, c, S, active, fparams[2], K, fparams[3],
                      fparams[4], adapt, use_xhat2, tau, kW, e, r, y)
    dxhat[:] = kchi


learner_rhs = njit(cache=True)(_learner_rhs)


@njit(cache=True)
def rk4_combine(x, h, k1, k2, k3, k4):
    """x <- x + h/6 (k1 + 2 k2 + 2 k3 + k4)."""
    w = h / 6.0
    for i in range(x.size):
        x[i] += w * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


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
        W0: (N, P, n) initial weights (default zeros), in the saved-model layout.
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
        sizes = [N * n, N * n, N * self.m, N * self.m * self.m, N * self.P * n]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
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
        """
        N, n, P, m = self.N, self.n, self.P, self.m
        g, net, graph, plant = self.gains, self.network, self.graph, self.plant
        steps = int(round(duration / dt))
        if window is None:
            window = (duration * 2.0 / 3.0, duration)
        n_rec = steps // record_every + 1
        rec = {
            name: np.full((n_rec, N, n), np.nan)
            for name in ("q", "dq", "tau", "e", "r", "H_nn", "dqr", "ddqr", "xhat1", "W_norm")
        }
        chi_err = np.full((n_rec, N), np.nan)
        A_err = np.full((n_rec, N), np.nan)
        t_rec = np.arange(n_rec) * (record_every * dt)

        x = self.x0.copy()
        xs = np.empty_like(x)
        ks = [np.zeros_like(x) for _ in range(4)]
        tau = np.zeros((N, n))
        S = np.zeros((N, P))
        e, r, y = (np.zeros((N, n)) for _ in range(3))
        dxhat = np.zeros((N, m))
        d2xhat = np.zeros((N, m))
        kind = 0 if net.kind == "lattice" else 1
        dims = np.array([N, n, P, int(self.adapt), int(g.use_xhat2), kind], dtype=np.int64)
        cutoff2 = net.cutoff**2 if kind else 0.0
        fparams = np.array([g.beta1, g.beta2, g.lam, g.Gamma, g.sigma, cutoff2])
        centers, active = self.centers, self.active
        grow = kind == 1 and net.allocate and self.adapt
        if kind == 0:
            grid, inv_eta2 = net.grid, net.inv_eta2
        else:
            grid, inv_eta2 = np.zeros((2 * n, 1)), net.inv_eta2
            spacing2 = net.spacing**2
        K = np.ascontiguousarray(np.broadcast_to(np.asarray(g.K, dtype=float), (n,)))
        A0 = np.ascontiguousarray(self.leader.A0)
        in_ptr, in_src, in_w = graph.in_ptr, graph.in_src, graph.in_weight
        sq = slice(self.offsets[0], self.offsets[1])
        sdq = slice(self.offsets[1], self.offsets[2])
        W_view = self._view(x, 4)
        W_sum = np.zeros((N, n, P))
        n_window = 0
        coeffs = (0.0, 0.5 * dt, 0.5 * dt, dt)
        status, message = "completed", ""
        k_rec = 0
        started = time.perf_counter()
        step = 0
        chi_block = np.empty((0, m))
        block_start = 0

        rowref = np.zeros(1, dtype=np.int64)
        xq, xdq, tauf = xs[sq], xs[sdq], tau.reshape(-1)
        kd = [k[sdq] for k in ks]
        # The plant call: one merged ABA (continuous joints need the angle -> (cos, sin) map).
        accel = plant.acceleration
        comb_args = (x, dt, ks[0], ks[1], ks[2], ks[3])

        def stage_args(block: NDArray) -> list[tuple]:
            return [(x, ks[s - 1], coeffs[s], xs, dims, fparams, block, rowref, s, A0, in_ptr,
                     in_src, in_w, grid, inv_eta2, centers, active, K, ks[s], tau, S, e, r, y,
                     dxhat) for s in range(4)]

        kernel = learner_rhs
        a0 = a1 = a2 = a3 = None
        while step <= steps:
            local = step - block_start
            if local * 2 + 2 >= len(chi_block):
                block_start = step
                local = 0
                count = 2 * min(LEADER_BLOCK, steps - step + 1) + 1
                chi_block = self.leader.states_on_grid(step * dt, 0.5 * dt, count)
                a0, a1, a2, a3 = stage_args(chi_block)
            rowref[0] = 2 * local
            if grow and step % ALLOCATE_EVERY == 0:
                allocate_centres(self._view(x, 0), self._view(x, 1), centers, active,
                                 net.inv_scale2, spacing2)
            kernel(*a0)
            if step % record_every == 0:
                t = step * dt
                chi0 = chi_block[2 * local]
                if not self._record(k_rec, x, rec, chi_err, A_err, chi0, e, r, y, tau, dxhat,
                                    d2xhat, ks[0], divergence_bound):
                    bad = self._first_bad_agent(x, divergence_bound)
                    status = "diverged"
                    message = (f"simulation diverged at t = {t:.3f} s, agent {bad}: state "
                               f"non-finite or beyond divergence_bound = {divergence_bound:g}; "
                               "lower the gains (controller.K, Gamma) or simulation.dt")
                    break
                if window[0] - 1e-9 <= t <= window[1] + 1e-9:
                    W_sum += W_view
                    n_window += 1
                k_rec += 1
                if progress is not None:
                    progress(t)
                if monitor is not None:
                    monitor(t, self._view(x, 0), chi0[:n])
                if should_stop is not None and should_stop():
                    status, message = "interrupted", f"interrupted at t = {t:.3f} s"
                    break
                if step == steps:
                    break
            kd[0][:] = accel(xq, xdq, tauf)
            kernel(*a1)
            kd[1][:] = accel(xq, xdq, tauf)
            kernel(*a2)
            kd[2][:] = accel(xq, xdq, tauf)
            kernel(*a3)
            kd[3][:] = accel(xq, xdq, tauf)
            rk4_combine(*comb_args)
            step += 1

        wall = time.perf_counter() - started
        rec = {k: v[:k_rec] for k, v in rec.items()}
        return SimulationResult(
            t=t_rec[:k_rec], q=rec["q"], dq=rec["dq"], tau=rec["tau"], e=rec["e"], r=rec["r"],
            H_nn=rec["H_nn"], dqr=rec["dqr"], ddqr=rec["ddqr"], xhat1=rec["xhat1"],
            chi_error=chi_err[:k_rec], A_error=A_err[:k_rec], W_norm=rec["W_norm"],
            W_final=W_view.transpose(0, 2, 1).copy(),
            W_bar=(W_sum / n_window).transpose(0, 2, 1).copy() if n_window else None,
            window=(float(window[0]), float(window[1])), window_samples=n_window,
            status=status, message=message, wall_time=wall, steps=min(step, steps),
            extra={"centers": [centers[i, : active[i]].copy() for i in range(N)]
                   if kind else None, "active": active.copy()},
        )

    def _record(self, k, x, rec, chi_err, A_err, chi0, e, r, y, tau, dxhat, d2xhat, k0,
                bound) -> bool:
        n = self.n
        q, dq = self._view(x, 0), self._view(x, 1)
        if not (np.all(np.isfinite(x)) and np.abs(q).max() <= bound
                and np.abs(dq).max() <= bound):
            return False
        chihat, Ahat = self._view(x, 2), self._view(x, 3)
        lam = self.gains.lam
        if self.gains.use_xhat2:
            v = chihat[:, n:]
            dv = dxhat[:, n:]
        else:
            estimator_second_derivative(
                chihat, Ahat, dxhat, self._view(k0, 3), self.leader.A0 @ chi0,
                self.graph.in_ptr, self.graph.in_src, self.graph.in_weight,
                self.gains.beta1, d2xhat)
            v = dxhat[:, :n]
            dv = d2xhat[:, :n]
        rec["q"][k] = q
        rec["dq"][k] = dq
        rec["tau"][k] = tau
        rec["e"][k] = e
        rec["r"][k] = r
        rec["H_nn"][k] = y
        rec["dqr"][k] = v - lam * e
        # qr'' = d/dt(v) - lambda e', with e' = q' - d/dt xhat_i1 in both variants.
        rec["ddqr"][k] = dv - lam * (dq - dxhat[:, :n])
        rec["xhat1"][k] = chihat[:, :n]
        with np.errstate(over="ignore"):  # huge but finite weights just before divergence
            rec["W_norm"][k] = np.sqrt((self._view(x, 4) ** 2).sum(axis=2))
        chi_err[k] = np.linalg.norm(chihat - chi0, axis=1)
        A_err[k] = np.linalg.norm(Ahat - self.leader.A0, axis=(1, 2))
        return True

    def _first_bad_agent(self, x, bound) -> int:
        q, dq = self._view(x, 0), self._view(x, 1)
        bad = ~(np.isfinite(q).all(1) & np.isfinite(dq).all(1)
                & (np.abs(q).max(1) <= bound) & (np.abs(dq).max(1) <= bound))
        return int(np.argmax(bad)) + 1 if bad.any() else 1

