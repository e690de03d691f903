"""Consolidation: how the saved weights Wbar are formed from the learning window.

The learner's own signals over the window [t_a, t_b] are its input ``Z(t) = (q, q')``, its
weights ``What(t)`` and its applied torque ``tau(t)``. Two ways to turn them into one
fixed model ``Hhat(Z) = Wbar^T S(Z)``:

* ``"mean"`` (the paper's Theorem 2): ``Wbar = mean_t What(t)``. The weights keep oscillating
  within each period of the orbit (the adaptation follows the error), and the mean of the
  weights is not the mean of the models they give: 1.5-2.3 % off on the paper's arms.
* ``"best"``: two steps. (1) Within the window the weights stop leaking (sigma = 0, the
  simulator's ``leakage_off_at``): at steady state the sigma term is a ridge penalty
  ``sigma K`` that biases the online model by 1.5-2 % on the paper's arms (SPEC section 6);
  it has done its job (bounded weights through the transient) by then. (2) The saved
  weights are the fixed weights that best reproduce the arm's own torque along the window,

      Wbar = argmin_W  sum_t |W^T S(Z_t) - tau_t|^2 + rho |W - W_mean|^2.

  Why tau: along any motion, ``M r' + C r = tau - H`` exactly (subtract
  ``H = M qr'' + C qr' + g`` from the plant ``M q'' + C q' + g = tau``), so the torque the
  agent applied *is* H up to ``M r' + C r``, which is small once it tracks. The online
  estimate ``What^T S`` differs from H by ``K r + M r' + C r``: the feedback carries the
  difference, about ten times more (K is a bandwidth of 50 1/s times the inertia, r' ~ the
  orbit's frequencies times r). The ridge ``rho`` (:data:`RIDGE` times the mean diagonal of
  ``S^T S``) pulls the directions the window does not excite (centres off the orbit) to the
  time average instead of zero, so the model away from the orbit stays what adaptation made
  it. Nothing of the plant is used: Z, tau and What are the agent's own.

This module is part of the learner (NumPy only).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cdl_el.learner.features import gaussian_features

#: The consolidation methods (``learning.consolidation``).
METHODS = ("mean", "best")
#: Ridge weight of "best", relative to the mean diagonal of S^T S.
RIDGE = 1e-6


def fit_torque(Z: NDArray, tau: NDArray, centers: NDArray, eta: NDArray, W_mean: NDArray,
               ridge: float = RIDGE, chunk: int = 2048) -> NDArray:
    """The "best" weights (P, n): ridge least squares of ``W^T S(Z_t) = tau_t`` over the
    window samples, towards ``W_mean``.

    Args:
        Z: (T, 2n) network inputs (q, q') over the window [rad, rad/s].
        tau: (T, n) torques the agent applied at those samples [N m].
        centers, eta: the agent's network (P, 2n) and widths (broadcastable to (P, 2n)).
        W_mean: (P, n) the time-averaged weights (the prior).
        ridge: rho relative to the mean diagonal of S^T S.
        chunk: samples per block of the normal equations (bounds the (chunk, P) features).
    """
    P = centers.shape[0]
    A = np.zeros((P, P))
    b = np.zeros((P, tau.shape[1]))
    for lo in range(0, len(Z), chunk):
        S = gaussian_features(Z[lo:lo + chunk], centers, eta)
        A += S.T @ S
        b += S.T @ tau[lo:lo + chunk]
    rho = ridge * max(float(np.trace(A)) / P, 1e-300)
    A[np.diag_indices(P)] += rho
    return np.linalg.solve(A, b + rho * W_mean)


def consolidate(method: str, W_mean: NDArray, Z: NDArray, tau: NDArray, centers: NDArray,
                eta: NDArray) -> NDArray:
    """Wbar (P, n) of one agent by ``method`` (see the module docstring)."""
    if method == "mean" or len(Z) == 0:
        return W_mean
    if method == "best":
        return fit_torque(Z, tau, centers, eta, W_mean)
    raise ValueError(f"unknown consolidation {method!r}; use one of {METHODS}")


__all__ = ["METHODS", "RIDGE", "consolidate", "fit_torque"]
