"""The factorised lattice features equal the direct Gaussian formula of the saved format."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.errors import ConfigError
from cdl_el.learner.rbf import LatticeRBF, gaussian_features


@pytest.mark.parametrize("dim, nodes", [(1, 5), (2, 3), (4, 4), (6, 2)])
def test_factorised_equals_direct(dim, nodes):
    """S(Z) by the outer-product factorisation equals exp(-|Z - mu|^2 / eta^2) to round-off,
    in the order of centers()."""
    net = LatticeRBF(dim, nodes, -1.2, 1.2, np.linspace(0.5, 0.9, dim))
    rng = np.random.default_rng(dim)
    for _ in range(20):
        z = rng.uniform(-1.5, 1.5, dim)
        np.testing.assert_allclose(net.features(z), gaussian_features(z, net.centers(), net.eta),
                                   rtol=1e-13, atol=1e-300)


def test_paper_lattice():
    """4 nodes per dimension on [-1.2, 1.2], 256 neurons, peak 1 at a centre."""
    net = LatticeRBF(4)
    assert net.num_neurons == 256
    np.testing.assert_allclose(net.grid[0], [-1.2, -0.4, 0.4, 1.2])
    c = net.centers()
    assert c.shape == (256, 4)
    assert net.features(c[77])[77] == pytest.approx(1.0)


def test_lattice_can_represent_smooth_function():
    """A least-squares fit of the 256 neurons reproduces a smooth function on an orbit."""
    net = LatticeRBF(4)
    t = np.linspace(0, 2 * np.pi, 400)
    Z = np.c_[0.8 * np.sin(t), 0.8 * np.cos(t), 0.8 * np.cos(t), -0.8 * np.sin(t)]
    f = 3 * np.cos(Z[:, 0]) + np.cos(Z[:, 0] + Z[:, 1])
    S = np.array([net.features(z) for z in Z])
    w, *_ = np.linalg.lstsq(S, f, rcond=None)
    assert np.sqrt(np.mean((S @ w - f) ** 2)) < 1e-6 * np.sqrt(np.mean(f**2)) + 1e-6


def test_bad_lattice_parameters():
    """eta <= 0 and upper <= lower are ConfigErrors naming the key."""
    with pytest.raises(ConfigError, match=r"network\.eta"):
        LatticeRBF(2, eta=0.0)
    with pytest.raises(ConfigError, match=r"network\.upper"):
        LatticeRBF(2, lower=1.0, upper=1.0)


def test_trajectory_network_with_lattice_centres_matches_dense_within_bound():
    """The truncated network holding the paper lattice's centres gives the dense lattice's
    features to within its stated truncation bound exp(-cutoff^2)."""
    from cdl_el.learner.rbf import TrajectoryRBF

    dense = LatticeRBF(4)
    for cutoff in (2.0, 3.0, 4.0):
        sparse = TrajectoryRBF(4, scale=0.8, width=1.0, max_neurons=256, cutoff=cutoff,
                               initial_centers=dense.centers(), allocate=False)
        np.testing.assert_allclose(sparse.eta, dense.eta)
        rng = np.random.default_rng(1)
        worst = 0.0
        for _ in range(50):
            z = rng.uniform(-1.3, 1.3, 4)
            worst = max(worst, np.abs(sparse.features(z) - dense.features(z)).max())
        assert worst <= sparse.truncation_bound
        assert worst > 0 or cutoff > 3.0


def test_allocation_follows_the_path_and_respects_the_cap():
    """Centres are added only when no centre lies within the spacing; never beyond the cap."""
    from cdl_el.learner.rbf import TrajectoryRBF, allocate_centres

    net = TrajectoryRBF(2, scale=1.0, spacing=0.1, max_neurons=30)
    centers, active = net.initial_state(1)
    columns = np.ascontiguousarray(centers.transpose(0, 2, 1))  # the kernels' layout
    t = np.linspace(0, 2 * np.pi, 2000)
    for k in range(len(t)):  # one lap of a unit circle
        allocate_centres(np.array([[np.cos(t[k])]]), np.array([[np.sin(t[k])]]), columns,
                         active, net.inv_scale2, net.spacing**2, np.empty(2))
    first_lap = int(active[0])
    assert 25 <= first_lap <= 30  # circumference 2 pi / spacing 0.1 ~ 63, capped at 30
    c = columns[0, :, :first_lap].T
    assert np.allclose(np.hypot(c[:, 0], c[:, 1]), 1.0)  # on the path, as (q, dq) pairs
    d = np.linalg.norm(c[:, None] - c[None], axis=2) + np.eye(first_lap)
    assert d.min() > 0.1 - 1e-12


def test_exp_neg_is_within_two_ulp_of_numpy_in_plain_and_reassociated_loops():
    """exp_neg (the features' SIMD exponential) against NumPy's exp on a dense grid of
    [0, 708] and random exponents in the features' range: within 2 ulp, also when inlined
    into a loop compiled with the kernels' reassociation flag (which must not undo the
    Cody-Waite reduction); 0 beyond 708; NaN stays NaN."""
    from numba import njit

    from cdl_el.learner.rbf import EXP_NEG_MAX, exp_neg

    @njit
    def plain(a, out):
        for k in range(a.size):
            out[k] = exp_neg(a[k])

    @njit(fastmath={"reassoc"})
    def reassociated(a, out):
        for k in range(a.size):
            out[k] = exp_neg(a[k])

    rng = np.random.default_rng(3)
    a = np.concatenate([np.linspace(0.0, EXP_NEG_MAX, 400_001), rng.uniform(0.0, 30.0, 100_000)])
    for loop in (plain, reassociated):
        out = np.empty_like(a)
        loop(a, out)
        ulps = np.abs(out - np.exp(-a)) / np.spacing(np.exp(-a))
        assert ulps.max() <= 2.0, (loop, a[np.argmax(ulps)])
        edge = np.array([EXP_NEG_MAX + 1e-9, 800.0, np.inf, np.nan])
        out = np.empty_like(edge)
        loop(edge, out)
        assert np.all(out[:3] == 0.0) and np.isnan(out[3])


@pytest.mark.parametrize("dim", [2, 6, 14])
def test_trajectory_features_equal_the_gaussian_formula_and_truncate_at_the_cutoff(dim):
    """Random centres: the compiled truncated features equal the saved format's NumPy formula
    to 1e-13 relative wherever the exponent is within cutoff^2, and are exactly 0 beyond."""
    from cdl_el.learner.rbf import TrajectoryRBF

    rng = np.random.default_rng(dim)
    centers = rng.uniform(-1.0, 1.0, (300, dim))
    net = TrajectoryRBF(dim, scale=rng.uniform(0.3, 1.0, dim), width=0.7, cutoff=2.5,
                        max_neurons=300, initial_centers=centers, allocate=False)
    truncated = 0
    for _ in range(20):
        z = rng.uniform(-1.0, 1.0, dim)
        exponent = (((z - centers) / net.eta) ** 2).sum(axis=1)
        S = net.features(z)
        inside = exponent <= net.cutoff**2
        np.testing.assert_allclose(S[inside], gaussian_features(z, centers, net.eta)[inside],
                                   rtol=1e-13, atol=0)
        assert np.all(S[~inside] == 0.0)
        truncated += int((~inside).sum())
    assert truncated > 0
