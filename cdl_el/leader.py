"""The virtual leader: a linear oscillator ``chi0' = A0 chi0`` (node 0 of the graph).

``chi0 = [x01; x02]`` in R^{2n}; the joint-space reference the arms follow is
``q_ref = x01`` (first n entries), with ``dq_ref = (A0 chi0)[:n]`` and
``ddq_ref = (A0^2 chi0)[:n]``. The solution is exact: ``chi0(t) = expm(A0 t) chi0(0)``.

Assumption 1 (checked on construction): every eigenvalue of A0 lies on the imaginary
axis and A0 is diagonalisable, so the leader is periodic or quasi-periodic and bounded.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from .errors import LeaderError

#: Relative tolerance on |Re(lambda)| for Assumption 1.
REAL_PART_TOL = 1e-9
#: Eigenvector-matrix condition number above which A0 is treated as defective.
DEFECTIVE_COND = 1e8


def _format_eigs(eigs: NDArray) -> str:
    return ", ".join(f"{e.real:.4g}{e.imag:+.4g}j" for e in eigs)


def check_assumption_1(A0: NDArray) -> None:
    """Raise :class:`LeaderError` unless A0 has only imaginary, non-defective eigenvalues."""
    eigs, vecs = np.linalg.eig(A0)
    scale = max(1.0, float(np.abs(eigs).max(initial=0.0)))
    if np.any(np.abs(eigs.real) > REAL_PART_TOL * scale):
        raise LeaderError(
            "leader.A0 violates Assumption 1: eigenvalues must lie on the imaginary axis, "
            f"got [{_format_eigs(eigs)}]; use a skew-symmetric or oscillator A0"
        )
    if np.linalg.cond(vecs) > DEFECTIVE_COND:
        raise LeaderError(
            "leader.A0 violates Assumption 1: it is defective (not diagonalisable), so the "
            f"leader grows without bound; eigenvalues [{_format_eigs(eigs)}]"
        )


class Leader:
    """Exact solution of the virtual leader.

    Args:
        A0: (2n, 2n) system matrix satisfying Assumption 1.
        chi0: (2n,) initial state chi0(0).
    """

    def __init__(self, A0: ArrayLike, chi0: ArrayLike) -> None:
        A0 = np.array(A0, dtype=float)
        chi0 = np.array(chi0, dtype=float)
        if A0.ndim != 2 or A0.shape[0] != A0.shape[1] or A0.shape[0] % 2:
            raise LeaderError(f"leader.A0 must be a square 2n x 2n matrix, got shape {A0.shape}")
        if chi0.shape != (A0.shape[0],):
            raise LeaderError(
                f"leader.chi0 must have {A0.shape[0]} entries to match A0, got shape {chi0.shape}"
            )
        if not (np.all(np.isfinite(A0)) and np.all(np.isfinite(chi0))):
            raise LeaderError("leader.A0 and leader.chi0 must be finite")
        check_assumption_1(A0)
        self.A0 = A0
        self.chi0 = chi0
        self.A0.flags.writeable = False
        self.chi0.flags.writeable = False
        self._offset_cache: dict[tuple[float, int], NDArray] = {}

    @property
    def n(self) -> int:
        """Number of joints the leader drives."""
        return self.A0.shape[0] // 2

    @property
    def frequencies(self) -> NDArray:
        """Distinct non-negative angular frequencies |Im(lambda)| of A0 [rad/s]."""
        w = np.abs(np.linalg.eigvals(self.A0).imag)
        return np.unique(np.round(w, 12))

    @property
    def slowest_period(self) -> float:
        """2 pi / (smallest non-zero frequency) [s]; inf for a constant leader."""
        w = self.frequencies
        w = w[w > 1e-12]
        return float(2 * np.pi / w.min()) if w.size else float("inf")

    def state(self, t: ArrayLike) -> NDArray:
        """chi0(t) = expm(A0 t) chi0(0) for a scalar or an array of times; shape (..., 2n)."""
        t = np.asarray(t, dtype=float)
        Phi = expm(self.A0 * t[..., None, None])
        return Phi @ self.chi0

    def states_on_grid(self, t0: float, h: float, count: int) -> NDArray:
        """chi0 at ``t0 + k h`` for k = 0..count-1, shape (count, 2n), exact to round-off.

        One matrix exponential for the base time and a batch of exponentials of
        ``A0 k h``, so nothing accumulates across the grid.
        """
        base = expm(self.A0 * t0) @ self.chi0
        key = (float(h), int(count))
        offsets = self._offset_cache.get(key)
        if offsets is None:
            offsets = expm(self.A0 * (h * np.arange(count))[:, None, None])
            self._offset_cache = {key: offsets}  # keep one grid: the simulator reuses it
        return offsets @ base

    def reference(self, chi: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Joint-space reference (q, dq, ddq), each (..., n), from leader states (..., 2n)."""
        n = self.n
        d1 = chi @ self.A0.T
        d2 = d1 @ self.A0.T
        return chi[..., :n], d1[..., :n], d2[..., :n]
