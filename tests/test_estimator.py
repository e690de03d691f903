"""Layer 1 converges as Theorem 1 says, and its A-error follows the exact linear solution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from cdl_el.graph import Graph, paper_tree_edges
from cdl_el.leader import Leader
from cdl_el.learner.estimator import estimator_rhs, estimator_second_derivative

A0 = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.eye(2), np.zeros((2, 2))]])


def integrate(graph: Graph, leader: Leader, T: float, dt: float = 1e-3, every: int = 100,
              beta1: float = 1.0, beta2: float = 1.0):
    """RK4 of the estimator alone, with the exact leader; returns (t, chihat, Ahat) samples."""
    N, m = graph.num_agents, 2 * leader.n
    chihat, Ahat = np.zeros((N, m)), np.zeros((N, m, m))

    def f(t, c, A):
        dc, dA = np.empty_like(c), np.empty_like(A)
        estimator_rhs(c, A, leader.state(t), leader.A0, graph.in_ptr, graph.in_src,
                      graph.in_weight, beta1, beta2, dc, dA)
        return dc, dA

    ts, cs, As = [], [], []
    steps = int(round(T / dt))
    for k in range(steps + 1):
        t = k * dt
        if k % every == 0:
            ts.append(t)
            cs.append(chihat.copy())
            As.append(Ahat.copy())
        if k == steps:
            break
        k1 = f(t, chihat, Ahat)
        k2 = f(t + dt / 2, chihat + dt / 2 * k1[0], Ahat + dt / 2 * k1[1])
        k3 = f(t + dt / 2, chihat + dt / 2 * k2[0], Ahat + dt / 2 * k2[1])
        k4 = f(t + dt, chihat + dt * k3[0], Ahat + dt * k3[1])
        chihat = chihat + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        Ahat = Ahat + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return np.array(ts), np.array(cs), np.array(As)


def test_matrix_error_follows_exact_solution():
    """Atilde(t) = expm(-beta2 H t) Atilde(0) (H = leader Laplacian), to RK4 accuracy."""
    graph = Graph(5, paper_tree_edges())
    leader = Leader(A0, [0, 0.8, 0.8, 0])
    t, _, Ahat = integrate(graph, leader, 10.0, beta2=0.7)
    H = graph.leader_laplacian()
    At0 = -np.tile(A0.ravel(), (5, 1))
    for k in range(0, len(t), 10):
        exact = expm(-0.7 * H * t[k]) @ At0
        np.testing.assert_allclose((Ahat[k] - A0).reshape(5, -1), exact, atol=1e-10)


@pytest.mark.slow
def test_state_error_converges_exponentially():
    """|chihat_i - chi0| and |Ahat_i - A0| drop below 1e-3 by 20 s and keep decaying
    exponentially: log-error falls linearly with a rate of at least 0.5 per second."""
    graph = Graph(5, paper_tree_edges())
    leader = Leader(A0, [0, 0.8, 0.8, 0])
    # RK4 at 5 ms, 40 s in 8000 steps: the worst error after 20 s agrees with 1 ms to 7
    # digits; at 40 s RK4's floor, 3e-11 (1 ms: 3e-12), is far below the 1e-7 bound.
    t, chihat, Ahat = integrate(graph, leader, 40.0, dt=5e-3, every=20)
    chi_err = np.linalg.norm(chihat - leader.state(t)[:, None, :], axis=2).max(axis=1)
    A_err = np.linalg.norm(Ahat - A0, axis=(2, 3)).max(axis=1)
    at20 = np.searchsorted(t, 20.0)
    assert chi_err[at20:].max() < 1e-3 and A_err[at20:].max() < 1e-3
    late = t >= 20.0
    slope = np.polyfit(t[late], np.log(chi_err[late]), 1)[0]
    assert slope < -0.5
    assert chi_err[-1] < 1e-7


@pytest.mark.slow
def test_second_derivative_matches_finite_difference():
    """estimator_second_derivative is the time derivative of chihat' along the flow."""
    graph = Graph(5, paper_tree_edges())
    leader = Leader(A0, [0, 0.8, 0.8, 0])
    dt = 1e-4
    t, chihat, Ahat = integrate(graph, leader, 3.0, dt=dt, every=1)
    k = len(t) // 2

    def rhs(j):
        dc, dA = np.empty((5, 4)), np.empty((5, 4, 4))
        estimator_rhs(chihat[j], Ahat[j], leader.state(t[j]), A0, graph.in_ptr, graph.in_src,
                      graph.in_weight, 1.0, 1.0, dc, dA)
        return dc, dA

    dc, dA = rhs(k)
    out = np.empty((5, 4))
    estimator_second_derivative(chihat[k], Ahat[k], dc, dA, A0 @ leader.state(t[k]),
                                graph.in_ptr, graph.in_src, graph.in_weight, 1.0, out)
    fd = (rhs(k + 1)[0] - rhs(k - 1)[0]) / (2 * dt)
    np.testing.assert_allclose(out, fd, atol=1e-6)
