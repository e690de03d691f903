"""Gaussian radial-basis-function network on a regular lattice.

    s_k(Z) = exp(-sum_d ((Z_d - mu_kd) / eta_d)^2),     Hhat(Z) = W^T S(Z)

with centres mu_k on the full lattice ``nodes`` points per dimension over
[lower_d, upper_d] (the paper: 4 nodes on [-1.2, 1.2] in each of the 2n dimensions of
Z = (q, q'), width eta = 0.8, 256 neurons for n = 2).

On a full lattice the Gaussian factorises, so S(Z) is the outer product of ``dim``
one-dimensional vectors ``g_d[c] = exp(-((Z_d - c_d) / eta_d)^2)``: ``dim * nodes``
exponentials instead of ``nodes ** dim``. Neuron k has the multi-index
(k_0, ..., k_{dim-1}) in C order (first dimension most significant), the same order as
:meth:`LatticeRBF.centers`.

This module is part of the learner: it never sees the plant.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigError

#: Largest full lattice accepted (neurons per agent).
MAX_NEURONS = 2**22


@njit(cache=True)
def lattice_features(z: NDArray, grid: NDArray, inv_eta2: NDArray, out: NDArray) -> None:
    """Write S(z) of a full lattice into ``out`` (nodes ** dim,), by the factorised product.

    Args:
        z: (dim,) network input.
        grid: (dim, nodes) lattice coordinates per dimension.
        inv_eta2: (dim,) 1 / eta_d^2.
        out: (nodes ** dim,) output buffer.
    """
    dim, k = grid.shape
    out[0] = 1.0
    size = 1
    # Build from the least significant dimension up, so every inner loop runs forward
    # over a contiguous block: out[c * size + idx] = g_d[c] * out[idx].
    for d in range(dim - 1, -1, -1):
        for c in range(k - 1, -1, -1):
            u = z[d] - grid[d, c]
            gc = np.exp(-u * u * inv_eta2[d])
            base = c * size
            for idx in range(size):
                out[base + idx] = out[idx] * gc
        size *= k


class LatticeRBF:
    """A Gaussian RBF network whose centres are a full regular lattice.

    Args:
        dim: Input dimension (2n for Z = (q, q')).
        nodes: Lattice points per dimension (>= 2).
        lower, upper: Lattice bounds, scalars or (dim,) arrays [rad, rad/s].
        eta: Gaussian width, scalar or (dim,) [same units as Z].
    """

    def __init__(
        self,
        dim: int,
        nodes: int = 4,
        lower: ArrayLike = -1.2,
        upper: ArrayLike = 1.2,
        eta: ArrayLike = 0.8,
    ) -> None:
        if int(dim) != dim or dim < 1:
            raise ConfigError("network", f"input dimension must be a positive integer, got {dim}")
        if int(nodes) != nodes or nodes < 2:
            raise ConfigError("network.nodes", f"must be an integer >= 2, got {nodes}")
        self.dim = int(dim)
        self.nodes = int(nodes)
        if self.nodes**self.dim > MAX_NEURONS:
            raise ConfigError("network.nodes", f"a full lattice of {self.nodes}^{self.dim} = "
                                               f"{self.nodes**self.dim:.3g} neurons exceeds "
                                               f"{MAX_NEURONS}; use fewer nodes")
        self.lower = np.broadcast_to(np.asarray(lower, dtype=float), (self.dim,)).copy()
        self.upper = np.broadcast_to(np.asarray(upper, dtype=float), (self.dim,)).copy()
        self.eta = np.broadcast_to(np.asarray(eta, dtype=float), (self.dim,)).copy()
        if np.any(self.upper <= self.lower):
            raise ConfigError("network.upper", "must exceed network.lower in every dimension")
        if np.any(self.eta <= 0):
            raise ConfigError("network.eta", f"must be > 0, got {self.eta.tolist()}")
        self.grid = np.linspace(self.lower, self.upper, self.nodes, axis=1)
        self.inv_eta2 = 1.0 / self.eta**2

    @property
    def num_neurons(self) -> int:
        """P = nodes ** dim."""
        return self.nodes**self.dim

    def centers(self) -> NDArray:
        """(P, dim) lattice centres in the network's neuron order."""
        mesh = np.meshgrid(*self.grid, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def features(self, z: ArrayLike) -> NDArray:
        """S(z), shape (P,), for one input (dim,)."""
        out = np.empty(self.num_neurons)
        lattice_features(np.ascontiguousarray(z, dtype=float), self.grid, self.inv_eta2, out)
        return out


def gaussian_features(Z: ArrayLike, centers: ArrayLike, eta: ArrayLike) -> NDArray:
    """Direct evaluation S_k(Z) = exp(-sum_d ((Z_d - c_kd) / eta_kd)^2) for a batch.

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
    eta = np.broadcast_to(np.asarray(eta, dtype=float), centers.shape)
    single = Z.ndim == 1
    Z = np.atleast_2d(Z)
    out = np.empty((Z.shape[0], centers.shape[0]))
    # Chunk over samples to bound the (chunk, P, d) temporary.
    chunk = max(1, int(2e7 // max(1, centers.size)))
    for lo in range(0, Z.shape[0], chunk):
        u = (Z[lo : lo + chunk, None, :] - centers[None]) / eta[None]
        out[lo : lo + chunk] = np.exp(-np.einsum("tpd,tpd->tp", u, u))
    return out[0] if single else out
