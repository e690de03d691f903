"""Layer 2: the decentralised deterministic-learning controller (SPEC section 4).

Each agent uses only its own q, q' and its own estimator state:

    e_i   = q_i - xhat_i1
    qr_i' = v_i - lambda e_i,       v_i = d/dt xhat_i1  (or xhat_i2, the variant)
    r_i   = q_i' - qr_i'
    tau_i = What_i^T S(Z_i) - K r_i,          Z_i = (q_i, q_i')
    What_ij' = -Gamma_j (S(Z_i) r_ij + sigma_j What_ij)   (column j: joint j's output)

Units: q [rad], q' [rad/s], tau [N m], K [N m s/rad], lambda [1/s].
``adapt = False`` freezes What (reuse of a learned model, or the PD baseline with What = 0).
This module is part of the learner: it never sees the plant.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from cdl_el.learner.rbf import agent_input, lattice_features, trajectory_features


@njit(cache=True)
def control_law(
    q: NDArray,
    dq: NDArray,
    chihat: NDArray,
    dchihat: NDArray,
    W: NDArray,
    S: NDArray,
    active: NDArray,
    lam: float,
    K: NDArray,
    Gamma: NDArray,
    sigma: NDArray,
    adapt: bool,
    use_xhat2: bool,
    tau: NDArray,
    dW: NDArray,
    e: NDArray,
    r: NDArray,
    y: NDArray,
) -> None:
    """All agents' control torques and weight derivatives at weights What = W.

    The simulator evaluates the same law stage by stage with RK4's weights in closed form
    (:mod:`cdl_el.simulation.closed_loop`); this is the law itself, one equation per line.

    Args:
        q, dq: (N, n) joint positions and velocities.
        chihat, dchihat: (N, 2n) estimator state and its derivative (layer 1).
        W: (N, n, P) weights, one row of P per joint (What_i^T).
        S: (N, P) features S(Z_i), Z_i = (q_i, dq_i) (see :mod:`cdl_el.learner.rbf`).
        active: (N,) neurons in use per agent; slots beyond hold S = 0 and W = 0.
        lam, K, Gamma, sigma: gains; K, Gamma and sigma are (n,), one value per joint
            (K the diagonal of the feedback matrix).
        adapt: integrate the weights (False: dW = 0).
        use_xhat2: take xhat_i2 instead of d/dt xhat_i1 as the reference velocity.
        tau, e, r, y: (N, n) outputs: torque, position error, filtered error, W^T S.
        dW: (N, n, P) output: weight derivatives.
    """
    n = q.shape[1]
    for i in range(q.shape[0]):
        P = active[i]
        agent_errors(i, q, dq, chihat, dchihat, lam, use_xhat2, e, r)
        for j in range(n):
            y[i, j] = dot(W[i, j], S[i], P)
            tau[i, j] = torque(y[i, j], K[j], r[i, j])
            dW[i, j, :] = 0.0
            if adapt:
                g = weight_drive(Gamma[j], r[i, j])
                for p in range(P):
                    dW[i, j, p] = g * S[i, p] - Gamma[j] * sigma[j] * W[i, j, p]


@njit(cache=True, inline="always")
def torque(y, K_j, r_ij):
    """tau_ij = (What_i^T S(Z_i))_j - K_j r_ij [N m]: the network's feed-forward y and the
    filtered-error feedback."""
    return y - K_j * r_ij


@njit(cache=True, inline="always")
def weight_drive(Gamma_j, r_ij):
    """-Gamma_j r_ij, the factor of S(Z_i) in What_ij' = -Gamma_j (S r_ij + sigma_j What_ij)."""
    return -Gamma_j * r_ij


@njit(cache=True, inline="always")
def agent_errors(i, q, dq, chihat, dchihat, lam, use_xhat2, e, r):
    """e_i = q_i - xhat_i1 and r_i = q_i' - qr_i' (row i of e and r)."""
    n = q.shape[1]
    for j in range(n):
        v = chihat[i, n + j] if use_xhat2 else dchihat[i, j]
        e[i, j] = q[i, j] - chihat[i, j]
        r[i, j] = dq[i, j] - (v - lam * e[i, j])


# What^T S is where a run spends most of its arithmetic. Reassociating the sum lets LLVM keep
# it in SIMD registers (about 2x here): the bits then depend on the CPU's vector width but on
# nothing else, so a rerun on the same machine is identical. (Inlined code takes the flags of
# its caller: the simulator's stage kernel is compiled with the same one.)
@njit(cache=True, inline="always", fastmath={"reassoc"})
def dot(a, b, P):
    """sum_p a_p b_p over the first P entries (What^T S for one joint, or S . S')."""
    acc = 0.0
    for p in range(P):
        acc += a[p] * b[p]
    return acc


@njit(cache=True)
def network_features(q, dq, kind, grid, inv_eta2, centers, active, cutoff2, S):
    """S(Z_i) for every agent: the full lattice (kind 0) or trajectory centres (kind 1),
    ``centers`` (N, 2n, Pmax) holding each agent's centres as columns."""
    z = np.empty(2 * q.shape[1])
    for i in range(q.shape[0]):
        agent_features(i, q, dq, kind, grid, inv_eta2, centers, active, cutoff2, S, z)


@njit(cache=True, inline="always")
def agent_features(i, q, dq, kind, grid, inv_eta2, centers, active, cutoff2, S, z):
    """:func:`network_features` for agent i alone; z is a (2n,) scratch buffer."""
    agent_input(i, q, dq, z)
    if kind == 0:
        lattice_features(z, grid, inv_eta2, S[i])
    else:
        trajectory_features(z, centers[i], active[i], inv_eta2, cutoff2, S[i])
