"""The compiled stage kernel: its closed-form RK4 of the weights is classical RK4, and the hot
loop calls its compiled entry point only with arrays of its signature."""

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


def _paper_options(**kw):
    from cdl_el.api import RunOptions

    return RunOptions(duration=0.3, figures=False, **kw)


def test_stage_entry_bypasses_the_dispatcher_only_for_arrays_of_the_signature():
    """The hot loop calls the compiled entry point only where the arrays are exactly what
    STAGE_SIGNATURE declares (the entry point does not check them: an int64 array would be
    read as float64, a strided one as contiguous); anything else gets numba's dispatcher,
    which checks and converts."""
    from cdl_el.learner import kernels as kn

    fw, iw, acc = np.zeros(64), np.zeros(64, dtype=np.int64), np.zeros(6)
    entry = kn.stage_entry(fw, iw, acc)
    assert entry is kn.stage_kernel.get_overload(kn.STAGE_SIGNATURE)
    assert entry is not kn.stage_kernel
    unaligned = np.zeros(8 * 6 + 1, dtype=np.uint8)[1:].view(np.float64)
    assert not unaligned.flags.aligned
    readonly = np.zeros(6)
    readonly.flags.writeable = False
    for bad_acc in (np.zeros(12)[::2], np.zeros(6, dtype=np.int64), np.zeros((2, 3)),
                    np.zeros(6, dtype=np.float32), unaligned, readonly, [0.0] * 6):
        assert kn.stage_entry(fw, iw, bad_acc) is kn.stage_kernel
    assert kn.stage_entry(np.zeros(64, dtype=np.int64), iw, acc) is kn.stage_kernel
    assert kn.stage_entry(fw, np.zeros(64), acc) is kn.stage_kernel


@pytest.mark.parametrize("options", [
    {}, {"robot": "ur5", "agents": 2, "environment": "underwater"},
    {"robot": "double_pendulum_continuous", "agents": 3, "heterogeneity": 0.2},
    {"agents": 40}])
def test_the_plants_q_dd_takes_the_entry_point_and_gives_the_dispatchers_numbers(
        options, monkeypatch):
    """The plant's q'' fits the stage signature (one merged model; an environment's
    torque; continuous joints; 40 paper arms in two merged models, concatenated), so the
    loop takes the entry point; and a run through it has the dispatcher's records and
    weights, bit for bit."""
    from cdl_el.api import prepare
    from cdl_el.learner import kernels as kn

    if "agents" in options and "robot" not in options:
        from cdl_el import config

        options = {**options, "urdf": config.bundled_config_path().parent.parent / "urdf"
                   / "paper_robot_1.urdf"}
    scn = prepare(_paper_options(**options))
    chosen = []
    original = kn.stage_entry

    def recording(fw, iw, acc):
        chosen.append(original(fw, iw, acc))
        return chosen[-1]

    monkeypatch.setattr(kn, "stage_entry", recording)
    fast = scn.closed_loop().run(0.3, scn.config["simulation"]["dt"], 10)
    assert chosen == [kn.stage_kernel.get_overload(kn.STAGE_SIGNATURE)]
    monkeypatch.setattr(kn, "stage_entry", lambda fw, iw, acc: kn.stage_kernel)
    checked = scn.closed_loop().run(0.3, scn.config["simulation"]["dt"], 10)
    assert fast.steps == checked.steps > 0
    for key in ("q", "dq", "tau", "H_nn", "chi_error"):
        np.testing.assert_array_equal(getattr(fast, key), getattr(checked, key))
    np.testing.assert_array_equal(fast.W_final, checked.W_final)
    assert np.abs(fast.W_final).max() > 0
