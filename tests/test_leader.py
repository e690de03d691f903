"""The leader is solved exactly and Assumption 1 is enforced."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.errors import LeaderError
from cdl_el.leader import Leader

A0 = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.eye(2), np.zeros((2, 2))]])


def test_paper_leader_closed_form():
    """q_ref = [0.8 sin t, 0.8 cos t] and its derivatives, exactly."""
    leader = Leader(A0, [0, 0.8, 0.8, 0])
    t = np.linspace(0, 300, 3001)
    q, dq, ddq = leader.reference(leader.state(t))
    np.testing.assert_allclose(q, np.c_[0.8 * np.sin(t), 0.8 * np.cos(t)], atol=1e-12)
    np.testing.assert_allclose(dq, np.c_[0.8 * np.cos(t), -0.8 * np.sin(t)], atol=1e-12)
    np.testing.assert_allclose(ddq, -q, atol=1e-12)
    assert leader.slowest_period == pytest.approx(2 * np.pi)


def test_grid_states_equal_pointwise_exponential():
    """states_on_grid(t0, h, k) equals expm(A0 t) chi0 at every grid time."""
    rng = np.random.default_rng(1)
    S = rng.normal(size=(6, 6))
    leader = Leader(S - S.T, rng.normal(size=6))  # skew-symmetric: imaginary spectrum
    grid = leader.states_on_grid(123.4, 0.0005, 300)
    t = 123.4 + 0.0005 * np.arange(300)
    np.testing.assert_allclose(grid, leader.state(t), atol=1e-11)


@pytest.mark.parametrize(
    "A, phrase",
    [
        (np.array([[0.1, 1.0], [-1.0, 0.0]]), "imaginary axis"),
        (np.array([[0.0, 1.0], [0.0, 0.0]]), "defective"),
        (np.eye(3), "square 2n x 2n"),
        (np.ones((2, 3)), "square 2n x 2n"),
    ],
)
def test_assumption_1_violations_are_refused(A, phrase):
    """Eigenvalues off the imaginary axis, a Jordan block, or a bad shape are LeaderErrors."""
    with pytest.raises(LeaderError, match=phrase):
        Leader(A, np.ones(A.shape[0]))


def test_eigenvalues_are_listed_in_the_message():
    """The error lists the eigenvalues so the user sees what is wrong."""
    with pytest.raises(LeaderError, match=r"-0\.5"):
        Leader(np.array([[-0.5, 1.0], [-1.0, -0.5]]), [1.0, 0.0])


def test_periodic_leader_reads_off_the_absolute_reference():
    """x01 of the generated leader is nominal + amplitude sin(h omega t + phase) exactly, and
    A0 satisfies Assumption 1 with period 2 pi / omega."""
    from cdl_el.leader import periodic_leader

    nominal = np.array([0.1, -1.2, 1.2, -1.57, -1.57, 0.3])
    amp = np.array([0.4, 0.4, 0.2, 0.2, 0.13, 0.13])
    A0, chi0 = periodic_leader(nominal, amp, 0.7)
    leader = Leader(A0, chi0)
    t = np.linspace(0, 30, 301)
    q = leader.reference(leader.state(t))[0]
    h = np.array([1, 1, 2, 2, 3, 3])
    phase = np.array([0, np.pi / 2] * 3)
    expected = nominal + amp * np.sin(np.outer(t, 0.7 * h) + phase)
    np.testing.assert_allclose(q, expected, atol=1e-10)
    assert leader.slowest_period == pytest.approx(2 * np.pi / 0.7)


def test_dependent_joint_motions_are_refused():
    """Two joints with the same harmonic and phase cannot be read off independent states."""
    from cdl_el.leader import periodic_leader

    with pytest.raises(LeaderError, match="linearly dependent"):
        periodic_leader([0.0, 0.0, 0.0], 0.3, 1.0, harmonics=[1, 1, 1], phase=[0.0, 0.0, 1.0])
