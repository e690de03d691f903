"""Consolidation (learner side, NumPy only): the "best" fit recovers the weights that
generated a torque signal, keeps the prior where the data says nothing, and "mean" is the
plain time average."""

from __future__ import annotations

import numpy as np

from cdl_el.learner.consolidation import consolidate, fit_torque
from cdl_el.learner.features import gaussian_features


def test_fit_recovers_the_generating_weights():
    """tau = W*^T S(Z) exactly on well-excited samples: the fit returns W* (to 1e-6 of its
    scale) whatever the prior."""
    rng = np.random.default_rng(0)
    centers = rng.uniform(-1, 1, size=(12, 2))
    Z = rng.uniform(-1.2, 1.2, size=(4000, 2))
    W_true = rng.normal(size=(12, 3))
    tau = gaussian_features(Z, centers, 0.6) @ W_true
    W = fit_torque(Z, tau, centers, 0.6, W_mean=np.zeros_like(W_true), ridge=1e-12)
    np.testing.assert_allclose(W, W_true, atol=1e-6 * np.abs(W_true).max())


def test_unexcited_centres_keep_the_prior():
    """A centre far from every sample (its feature ~ 0 on the window) keeps the time-average
    weight instead of being pulled to zero."""
    centers = np.array([[0.0, 0.0], [10.0, 10.0]])
    Z = np.random.default_rng(1).normal(scale=0.3, size=(500, 2))
    tau = gaussian_features(Z, centers, 0.5) @ np.array([[2.0], [0.0]])
    prior = np.array([[1.0], [5.0]])
    W = consolidate("best", prior, Z, tau, centers, 0.5)
    assert abs(W[0, 0] - 2.0) < 1e-3 and abs(W[1, 0] - 5.0) < 1e-9


def test_mean_is_the_time_average():
    """'mean' returns the time-averaged weights it is given, untouched."""
    prior = np.arange(6.0).reshape(3, 2)
    out = consolidate("mean", prior, np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((3, 2)), 1.0)
    assert out is prior
