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

from cdl_el.errors import LeaderError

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

        One matrix exponential for the base time, and expm(A0 k h) for every k as the
        product of two exponentials, expm(A0 B a h) expm(A0 b h) with k = a B + b and
        B ~ sqrt(count): about 2 sqrt(count) exponentials, one rounding step per entry,
        nothing accumulates across the grid.
        """
        base = expm(self.A0 * t0) @ self.chi0
        key = (float(h), int(count))
        offsets = self._offset_cache.get(key)
        if offsets is None:
            B = max(1, int(np.ceil(np.sqrt(count))))
            fine = expm(self.A0 * (h * np.arange(B))[:, None, None])
            coarse = expm(self.A0 * (h * B * np.arange(-(-count // B)))[:, None, None])
            m = self.A0.shape[0]
            offsets = (coarse[:, None] @ fine[None]).reshape(-1, m, m)[:count]
            self._offset_cache = {key: offsets}  # keep one grid: the simulator reuses it
        # einsum, not matmul: no BLAS call, whose worker threads would then spin on the
        # second core for a while after every block of the simulation.
        return np.einsum("kij,j->ki", offsets, base)

    def reference(self, chi: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Joint-space reference (q, dq, ddq), each (..., n), from leader states (..., 2n)."""
        n = self.n
        d1 = chi @ self.A0.T
        d2 = d1 @ self.A0.T
        return chi[..., :n], d1[..., :n], d2[..., :n]


def default_harmonics(n: int) -> NDArray:
    """Harmonics 1, 1, 2, 2, 3, ...: joints in pairs, each pair a quarter period apart."""
    return np.array([(j + 2) // 2 for j in range(n)], dtype=int)


def periodic_leader(
    nominal: ArrayLike,
    amplitude: ArrayLike,
    frequency: float,
    harmonics: ArrayLike | None = None,
    phase: ArrayLike | None = None,
) -> tuple[NDArray, NDArray]:
    """A0 (2n x 2n) and chi0 whose first n states are the absolute joint reference

        q_j(t) = nominal_j + amplitude_j sin(h_j omega t + phase_j).

    The motion is a sum of modes z = [1, sin(w t), cos(w t), sin(2 w t), ...] (eigenvalues
    0 and +-i k w: Assumption 1 holds, the leader is periodic with period 2 pi / w). The
    state is chi = T z with T = [C; D]: C (n x 2n) reads the joint reference off the modes,
    D completes T to an invertible matrix (an orthonormal basis of C's null space), so
    ``x01 = q_ref`` exactly and A0 = T Lambda T^{-1}. Note that x02 is then not q_ref';
    the controller takes d/dt xhat_i1 from layer 1 (the default reference velocity).

    Args:
        nominal: (n,) centre of the motion [rad].
        amplitude: (n,) or scalar amplitudes [rad].
        frequency: base angular frequency omega [rad/s].
        harmonics: (n,) positive integers h_j (default 1, 1, 2, 2, 3, ...).
        phase: (n,) phases [rad] (default 0, pi/2, 0, pi/2, ...).
    """
    c = np.asarray(nominal, dtype=float)
    n = c.size
    a = np.broadcast_to(np.asarray(amplitude, dtype=float), (n,))
    h = default_harmonics(n) if harmonics is None else np.asarray(harmonics)
    ph = (np.array([0.0 if j % 2 == 0 else np.pi / 2 for j in range(n)]) if phase is None
          else np.broadcast_to(np.asarray(phase, dtype=float), (n,)))
    if h.shape != (n,) or np.any(h < 1) or np.any(h != np.round(h)):
        raise LeaderError(f"leader.harmonics must be {n} positive integers, got {h.tolist()}")
    if not frequency > 0:
        raise LeaderError(f"leader.frequency must be > 0, got {frequency}")
    h = h.astype(int)
    K = int(h.max())
    use_constant = bool(np.any(c != 0))
    modes = (1 if use_constant else 0) + 2 * K
    if modes > 2 * n:
        raise LeaderError(f"leader: harmonics up to {K} with a non-zero nominal need "
                          f"{modes} states but 2n = {2 * n}; use lower leader.harmonics")
    off = 1 if use_constant else 0
    C = np.zeros((n, 2 * n))
    Lam = np.zeros((2 * n, 2 * n))
    z0 = np.zeros(2 * n)
    if use_constant:
        C[:, 0] = c
        z0[0] = 1.0
    for k in range(1, K + 1):
        s, co = off + 2 * (k - 1), off + 2 * (k - 1) + 1
        Lam[s, co], Lam[co, s] = k * frequency, -k * frequency
        z0[co] = 1.0
    for j in range(n):
        s = off + 2 * (h[j] - 1)
        C[j, s] = a[j] * np.cos(ph[j])
        C[j, s + 1] = a[j] * np.sin(ph[j])
    if np.linalg.matrix_rank(C) < n:
        raise LeaderError("leader: the joints' reference motions are linearly dependent "
                          "(each needs its own harmonic/phase); change leader.harmonics or "
                          "leader.phase, or give a non-zero amplitude to every joint")
    _, _, Vt = np.linalg.svd(C)
    T = np.vstack([C, Vt[n:]])
    A0 = T @ Lam @ np.linalg.inv(T)
    return A0, T @ z0
