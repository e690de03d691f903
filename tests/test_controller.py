"""The layer-2 control law computes exactly SPEC section 4, agent by agent."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.learner.controller import control_law, network_features
from cdl_el.learner.rbf import LatticeRBF, gaussian_features


def test_control_law_matches_equations():
    """tau = W^T S(q, dq) - K r, r = dq - (v - lambda e), W_j' = -Gamma_j (S r_j + sigma_j W_j)
    with a different Gamma and sigma per joint."""
    rng = np.random.default_rng(3)
    N, n = 3, 2
    net = LatticeRBF(2 * n)
    P = net.num_neurons
    q, dq = rng.normal(size=(N, n)), rng.normal(size=(N, n))
    chihat, dchihat = rng.normal(size=(N, 2 * n)), rng.normal(size=(N, 2 * n))
    W = rng.normal(size=(N, n, P))
    K = np.array([10.0, 7.0])
    lam, Gamma, sigma = 2.0, np.array([10.0, 4.0]), np.array([1e-3, 5e-3])
    for use_xhat2 in (False, True):
        out = {k: np.zeros((N, n)) for k in ("tau", "e", "r", "y")}
        S, dW = np.zeros((N, P)), np.zeros((N, n, P))
        active = np.full(N, P)
        network_features(q, dq, 0, net.grid, net.inv_eta2, np.zeros((N, 1, 2 * n)), active,
                         0.0, S)
        control_law(q, dq, chihat, dchihat, W, S, active, lam, K, Gamma, sigma, True,
                    use_xhat2, out["tau"], dW, out["e"], out["r"], out["y"])
        for i in range(N):
            s = gaussian_features(np.r_[q[i], dq[i]], net.centers(), net.eta)
            e = q[i] - chihat[i, :n]
            v = chihat[i, n:] if use_xhat2 else dchihat[i, :n]
            r = dq[i] - (v - lam * e)
            np.testing.assert_allclose(S[i], s, rtol=1e-12)
            np.testing.assert_allclose(out["e"][i], e)
            np.testing.assert_allclose(out["r"][i], r)
            np.testing.assert_allclose(out["tau"][i], W[i] @ s - K * r, rtol=1e-12)
            np.testing.assert_allclose(
                dW[i], -Gamma[:, None] * (np.outer(r, s) + sigma[:, None] * W[i]), rtol=1e-12)


def test_frozen_weights_do_not_adapt():
    """adapt=False gives W' = 0 and still uses W in the torque."""
    net = LatticeRBF(2)
    W = np.ones((1, 1, net.num_neurons))
    S, dW = np.zeros((1, net.num_neurons)), np.full((1, 1, net.num_neurons), 5.0)
    tau, e, r, y = (np.zeros((1, 1)) for _ in range(4))
    active = np.array([net.num_neurons])
    network_features(np.zeros((1, 1)), np.zeros((1, 1)), 0, net.grid, net.inv_eta2,
                     np.zeros((1, 1, 2)), active, 0.0, S)
    control_law(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 2)), np.zeros((1, 2)), W,
                S, active, 2.0, np.array([10.0]), np.array([10.0]), np.array([1e-3]), False,
                False, tau, dW, e, r, y)
    assert np.all(dW == 0)
    assert tau[0, 0] == pytest.approx(S.sum(), rel=1e-14)
