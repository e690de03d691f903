"""Gaussian features and the network input, with NumPy alone: the format of a saved learned
model, evaluable anywhere (no numba, no Pinocchio)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: The network input layout: Z = concat(q, q') (the paper's "dominant" 2n dimensions).
INPUT_LAYOUT = "q,dq"


def pack_z(q: ArrayLike, dq: ArrayLike) -> NDArray:
    """Z = concat(q, q') along the last axis: (..., n) and (..., n) -> (..., 2n) [rad, rad/s]."""
    return np.concatenate([np.asarray(q, dtype=float), np.asarray(dq, dtype=float)], axis=-1)


def gaussian_features(Z: ArrayLike, centers: ArrayLike, eta: ArrayLike) -> NDArray:
    """S_k(Z) = exp(-sum_d ((Z_d - c_kd) / eta_kd)^2) for a batch of inputs.

    The format of a saved learned model; needs nothing but NumPy.

    Args:
        Z: (T, d) or (d,) inputs.
        centers: (P, d) centres.
        eta: width broadcastable to (P, d).

    Returns:
        (T, P) or (P,) features.
    """
    Z = np.asarray(Z, dtype=float)
    centers = np.asarray(centers, dtype=float)
    inv = 1.0 / np.broadcast_to(np.asarray(eta, dtype=float), centers.shape) ** 2
    single = Z.ndim == 1
    Z = np.atleast_2d(Z)
    # sum_d (Z_d - c_kd)^2 / eta_kd^2 expanded into three matrix products (no (T, P, d)
    # temporary); the cancellation error is ~1e-15 of |Z / eta|^2, far below the features'
    # use. Clipped at 0 where rounding makes a zero distance slightly negative.
    const = np.sum(centers**2 * inv, axis=1)
    scaled = (centers * inv).T
    out = np.empty((Z.shape[0], centers.shape[0]))
    chunk = max(1, int(1e6 // max(1, centers.shape[0])))  # bounds the (chunk, P) temporaries
    for lo in range(0, Z.shape[0], chunk):
        z = Z[lo : lo + chunk]
        exponent = (z**2) @ inv.T - 2.0 * (z @ scaled) + const
        out[lo : lo + chunk] = np.exp(-np.maximum(exponent, 0.0))
    return out[0] if single else out
