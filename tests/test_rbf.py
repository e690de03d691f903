"""The factorised lattice features equal the direct Gaussian formula of the saved format."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.errors import ConfigError
from cdl_el.rbf import LatticeRBF, gaussian_features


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
