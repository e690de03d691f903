"""A straightforward reference implementation of the closed loop (plain NumPy, no tricks).

One function per equation of SPEC sections 3-4, the RBF evaluated by its direct formula
on the lattice centres, one Pinocchio ABA call per agent, and a textbook RK4 on a dict of
arrays. It exists to be obviously right and to be the baseline every speed figure of the
fast path (:mod:`cdl_el.simulation.closed_loop`) is a ratio against; a test proves both
give the same trajectory. Lattice networks only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cdl_el.blas import one_blas_thread
from cdl_el.communication import Channel
from cdl_el.graph import Graph
from cdl_el.leader import Leader
from cdl_el.learner.gains import Gains
from cdl_el.learner.rbf import LatticeRBF, gaussian_features
from cdl_el.world.environment import SensorNoise
from cdl_el.world.plant import Plant


def estimator_state_rhs(chihat, Ahat, chi0, adjacency, beta1):
    """chihat_i' = Ahat_i chihat_i + beta1 sum_j a_ij (chihat_j - chihat_i), chihat_0 = chi0."""
    nodes = np.vstack([chi0[None], chihat])  # node 0 is the leader
    consensus = adjacency @ nodes - adjacency.sum(axis=1, keepdims=True) * chihat
    return np.einsum("iab,ib->ia", Ahat, chihat) + beta1 * consensus


def estimator_matrix_rhs(Ahat, A0, adjacency, beta2):
    """Ahat_i' = beta2 sum_j a_ij (Ahat_j - Ahat_i), Ahat_0 = A0."""
    nodes = np.concatenate([A0[None], Ahat])
    consensus = np.einsum("ij,jab->iab", adjacency, nodes)
    return beta2 * (consensus - adjacency.sum(axis=1)[:, None, None] * Ahat)


def estimator_rhs_messages(chihat, Ahat, chi0, A0, graph, use, held, held_A, beta1, beta2,
                           sampled, predict):
    """SPEC 8: the estimator law over the edges in use (``use``, in the graph's CSR in-edge
    order), each with its source's current state (continuous) or the value held from its
    last delivery (sampled); returns (chihat', Ahat', held'), held' = Ahat_i held (predict)
    or 0 (zero-order hold)."""
    dchihat = np.einsum("iab,ib->ia", Ahat, chihat)
    dAhat = np.zeros_like(Ahat)
    dheld = np.zeros_like(held) if held is not None else None
    for e, (j, i, w) in enumerate(zip(graph.in_src, graph.in_dst, graph.in_weight,
                                      strict=True)):
        if sampled and predict:
            dheld[e] = Ahat[i - 1] @ held[e]
        if not use[e]:
            continue
        if sampled:
            src, src_A = held[e], held_A[e]
        elif j == 0:
            src, src_A = chi0, A0
        else:
            src, src_A = chihat[j - 1], Ahat[j - 1]
        dchihat[i - 1] += beta1 * w * (src - chihat[i - 1])
        dAhat[i - 1] += beta2 * w * (src_A - Ahat[i - 1])
    return dchihat, dAhat, dheld


def tracking_error(q, chihat, n):
    """e_i = q_i - xhat_i1."""
    return q - chihat[:, :n]


def reference_velocity(dchihat, chihat, e, lam, n, use_xhat2):
    """qr_i' = d/dt xhat_i1 - lambda e_i (or xhat_i2 - lambda e_i)."""
    v = chihat[:, n:] if use_xhat2 else dchihat[:, :n]
    return v - lam * e


def filtered_error(dq, dqr):
    """r_i = q_i' - qr_i'."""
    return dq - dqr


def rbf_features(q, dq, centers, eta):
    """S(Z_i), Z_i = (q_i, q_i'), by the direct Gaussian formula; (N, P)."""
    return gaussian_features(np.concatenate([q, dq], axis=1), centers, eta)


def control_torque(W, S, r, K):
    """tau_i = What_i^T S(Z_i) - K r_i, with W (N, P, n)."""
    return np.einsum("ipj,ip->ij", W, S) - K * r


def weight_rhs(W, S, r, Gamma, sigma):
    """What_ij' = -Gamma_j (S(Z_i) r_ij + sigma_j What_ij); Gamma, sigma (n,) or scalars."""
    return -Gamma * (S[:, :, None] * r[:, None, :] + sigma * W)


def plant_acceleration(plant: Plant, q, dq, tau):
    """q_i'' = ABA_i(q_i, q_i', tau_i), one call per agent."""
    return plant.acceleration_per_agent(q, dq, tau)


@dataclass
class ReferenceResult:
    t: NDArray
    q: NDArray
    dq: NDArray
    wall_time: float
    steps: int


@one_blas_thread  # as the fast path's loop (cdl_el.blas)
def simulate(plant: Plant, leader: Leader, graph: Graph, network: LatticeRBF, gains: Gains,
             q0: NDArray, dq0: NDArray, duration: float, dt: float = 1e-3,
             record_every: int = 10, adapt: bool = True,
             W0: NDArray | None = None, noise: SensorNoise | None = None,
             chihat0: NDArray | None = None, channel: Channel | None = None,
             timeline: list | None = None) -> ReferenceResult:
    """RK4 of the closed loop; records t, q, dq every ``record_every`` steps.

    ``W0`` (N, P, n) are the initial weights (default zeros); ``adapt = False`` freezes
    them (reuse of a learned model). ``noise``: the controller sees q + n_q, q' + n_dq,
    one draw per step held over its stages. ``chihat0``: initial estimates (default 0).
    ``channel``: layer 1's messages (SPEC 8), with ``timeline``'s (step, action) pairs
    acting on it (graph events) at the start of their steps.
    The environment, friction and torque limits are the plant's
    (:meth:`~cdl_el.world.plant.Plant.acceleration_per_agent`)."""
    N, n = plant.N, plant.n
    m = 2 * n
    adjacency = graph.adjacency()
    centers, eta = network.centers(), network.eta
    K = np.broadcast_to(np.asarray(gains.K, dtype=float), (n,))
    state = {
        "q": np.array(q0, dtype=float), "dq": np.array(dq0, dtype=float),
        "chihat": np.zeros((N, m)) if chihat0 is None else np.array(chihat0, dtype=float),
        "Ahat": np.zeros((N, m, m)),
        "W": (np.zeros((N, network.num_neurons, n)) if W0 is None
              else np.array(W0, dtype=float)),
    }

    sensed = np.zeros(2 * N * n)  # this step's sensor errors
    sampled = channel is not None and channel.config.period_steps > 0
    E = len(graph.in_src)
    if sampled:
        state["held"] = np.zeros((E, m))
        held_A = np.zeros((E, m, m))
        last_rx = np.full(E, -1)
    use = np.ones(E, dtype=bool)

    def rhs(t, s):
        chi0 = leader.state(t)
        if channel is None:
            dchihat = estimator_state_rhs(s["chihat"], s["Ahat"], chi0, adjacency,
                                          gains.beta1)
            dAhat = estimator_matrix_rhs(s["Ahat"], leader.A0, adjacency, gains.beta2)
        else:
            dchihat, dAhat, dheld = estimator_rhs_messages(
                s["chihat"], s["Ahat"], chi0, leader.A0, graph, use, s.get("held"),
                held_A if sampled else None, gains.beta1, gains.beta2, sampled,
                channel.config.predict)
        q_meas = s["q"] + sensed[: N * n].reshape(N, n)
        dq_meas = s["dq"] + sensed[N * n :].reshape(N, n)
        e = tracking_error(q_meas, s["chihat"], n)
        dqr = reference_velocity(dchihat, s["chihat"], e, gains.lam, n, gains.use_xhat2)
        r = filtered_error(dq_meas, dqr)
        S = rbf_features(q_meas, dq_meas, centers, eta)
        tau = control_torque(s["W"], S, r, K)
        dW = weight_rhs(s["W"], S, r, gains.Gamma, gains.sigma) if adapt else 0 * s["W"]
        ddq = plant_acceleration(plant, s["q"], s["dq"], tau)
        out = {"q": s["dq"], "dq": ddq, "chihat": dchihat, "Ahat": dAhat, "W": dW}
        if sampled:
            out["held"] = dheld
        return out

    def add(s, k, h):
        return {key: s[key] + h * k[key] for key in s}

    steps = int(round(duration / dt))
    ts, qs, dqs = [], [], []
    started = time.perf_counter()
    pending = list(timeline or [])
    if channel is not None:
        channel.now = 0
        channel.update(0)
    for step in range(steps + 1):
        t = step * dt
        if channel is not None:
            channel.begin_step(step)
        while pending and pending[0][0] <= step:
            pending.pop(0)[1]()
        if channel is not None:
            if not sampled:
                use[:] = channel.up
            else:
                if channel.exchange_now(step):
                    deliver = channel.deliveries(step)
                    for e in np.nonzero(deliver)[0]:
                        j = graph.in_src[e]
                        state["held"][e] = (leader.state(t) if j == 0
                                            else state["chihat"][j - 1])
                        held_A[e] = leader.A0 if j == 0 else state["Ahat"][j - 1]
                        last_rx[e] = step
                use[:] = (last_rx >= 0) & (step - last_rx <= channel.config.timeout_steps)
        if step % record_every == 0:
            ts.append(t)
            qs.append(state["q"].copy())
            dqs.append(state["dq"].copy())
        if step == steps:
            break
        if noise is not None:
            noise.draw(sensed)
        k1 = rhs(t, state)
        k2 = rhs(t + dt / 2, add(state, k1, dt / 2))
        k3 = rhs(t + dt / 2, add(state, k2, dt / 2))
        k4 = rhs(t + dt, add(state, k3, dt))
        state = {key: state[key] + dt / 6 * (k1[key] + 2 * k2[key] + 2 * k3[key] + k4[key])
                 for key in state}
    wall = time.perf_counter() - started
    return ReferenceResult(np.array(ts), np.array(qs), np.array(dqs), wall, steps)
