"""The compiled stage kernel's closed-form RK4 of the weights is classical RK4."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.learner.kernels import rk4_weight_coefficients


@pytest.mark.parametrize("lam", [0.0, 1e-2, 3.0])
def test_rk4_weight_coefficients_reproduce_classical_rk4(lam):
    """RK4 on W' = F_s - lam W, stage by stage, equals the closed form the kernel uses:
    W_s = A_s W + sum_{t<s} B_st F_t and W_new = A_end W + sum_t C_t F_t (to 1e-14)."""
    rng = np.random.default_rng(5)
    h = 0.01
    W = rng.normal(size=(3, 7))
    Fs = rng.normal(size=(4, 3, 7))  # the forcing at each stage (G_t S_t^T in the kernel)
    table = rk4_weight_coefficients(h, lam)
    c = (0.0, h / 2, h / 2, h)
    k_prev = np.zeros_like(W)
    ks = []
    for s in range(4):
        W_s = W + c[s] * k_prev
        closed = table[s, 0] * W + sum(table[s, 1 + t] * Fs[t] for t in range(s))
        np.testing.assert_allclose(closed, W_s, rtol=0, atol=1e-14)
        k_prev = Fs[s] - lam * W_s
        ks.append(k_prev)
    W_new = W + h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
    C = (table[1, 5], table[2, 5], table[3, 5], table[3, 4])
    closed = table[0, 5] * W + sum(C[t] * Fs[t] for t in range(4))
    np.testing.assert_allclose(closed, W_new, rtol=0, atol=1e-14)
    # Not trivial: the leakage changes the coefficients.
    assert (table[0, 5] == 1.0) == (lam == 0.0)
