"""The design step: from an arm's nominal description to the scenario's ``"auto"`` settings.

A control engineer tunes a controller from the arm's datasheet: its inertias, its joint
limits, the motion the task asks for. This module does the same from the *nominal* model
(the URDF as given, before heterogeneity, payload or environment), once, before the run.
The resolved values are written into the run's ``config.toml``; while the run lasts the
learner sees nothing but its own q, q' and its neighbours' messages.

The rules (SPEC section 9: one scalar K cannot serve inertias that span four orders of
magnitude; K roughly proportional to the joint's inertia works on every arm tried):

* **Feedback** ``K_j = max(BANDWIDTH * Mbar_jj, tau_j / (lambda DROOP))`` [N m s/rad]
  (raised where gravity's stiffness would win, :func:`stiffen_gains`),
  ``Mbar_jj`` the joint's diagonal inertia [kg m^2] averaged over the leader's orbit and
  ``tau_j`` the largest torque the orbit asks of the joint (RNEA of the nominal arm). Before
  the network has learned anything the arm is held by ``K r`` alone, with a steady error
  ``e = tau / (K lambda)``: the second term bounds that droop by :data:`DROOP` (short,
  light links have much gravity for their inertia: g / M ~ 9.81 / l). Near the reference
  the filtered error obeys ``M r' = -K r``, whose fastest mode has the rate
  ``max eig(K^1/2 M^-1 K^1/2)``; RK4
  resolves it at step h while ``h * rate <= 2.785``. Joints whose own rate
  ``K_j (M^-1)_jj`` makes that mode too fast (a light wrist, coupled joints) are softened
  one at a time (:func:`soften_gains`), never the whole arm uniformly and never below
  ``hold_j = tau_j / (lambda HOLD_DROOP)``, so the shoulders keep the stiffness that holds
  the arm up; where that is not enough, the step shrinks, and the joints are softened only
  as far as that smaller step needs.
* **Filter** ``lambda = min(LAMBDA, BANDWIDTH / 10)`` [1/s]: ``e`` follows ``r`` an order of
  magnitude slower than ``r`` follows ``K``.
* **Adaptation** ``Gamma_j = gamma K_j`` with ``gamma = LEARNING_RATE / <|S|^2>`` (the mean
  squared feature norm of the network along the orbit). With ``r ~ What~^T S / K_j`` the
  weight error of joint j obeys ``What~_j' ~ -(Gamma_j / K_j) <S S^T> What~_j``: every joint
  learns at the same rate, whatever its inertia.
* **Leakage** ``sigma_j = RIDGE / K_j``: at steady state the sigma term acts as a ridge
  penalty ``sigma_j K_j`` on the least-squares fit along the orbit (SPEC section 6), equal on
  every joint; the weights leak at ``Gamma_j sigma_j = gamma RIDGE`` [1/s].
* **Step** the largest whole divisor of the record period, at most :data:`MAX_DT`, for which
  ``h * rate`` over the orbit stays below :data:`RK4_DESIGN_MARGIN` (a factor of 2.8 below
  RK4's limit: room for heterogeneity and poses off the orbit during the transient).
* **Leader** amplitudes inside the joint limits (80 % of the room around the nominal pose)
  and joint speeds at most :data:`VELOCITY_FRACTION` of the URDF's velocity limits.

This is design-time code on the world side: it reads the nominal Pinocchio model. The
learner (:mod:`cdl_el.learner`) never imports it.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from cdl_el.errors import RobotError
from cdl_el.world.plant import symmetric
from cdl_el.world.robots import Robot

#: Closed-loop bandwidth of the filtered error, K_j / M_jj [1/s].
BANDWIDTH = 50.0
#: Largest designed lambda [1/s].
LAMBDA = 5.0
#: Steady error [rad] of the feedback alone against the orbit's torques: the design target,
#: and the most that softening for RK4 may allow before the step shrinks instead.
DROOP = 0.05
HOLD_DROOP = 0.25
#: The feedback's static stiffness keeps at least this fraction against gravity's.
STIFFNESS_FLOOR = 0.5
#: Rate at which the weights' error decays along the orbit, Gamma_j <|S|^2> / K_j [1/s].
LEARNING_RATE = 5.0
#: sigma_j K_j, the ridge penalty of the steady-state fit (dimensionless).
RIDGE = 1e-3
#: Largest designed step [s] (RK4 at 1 ms is converged for every arm tried, SPEC section 6).
MAX_DT = 1e-3
#: Smallest designed step [s]; below it the run would take too long to be useful.
MIN_DT = 1e-4
#: RK4 is stable for y' = -a y while h a <= 2.785 (its stability limit on the real axis).
RK4_REAL_AXIS_LIMIT = 2.785
#: The design keeps h * (fastest feedback rate over the orbit) below this.
RK4_DESIGN_MARGIN = 1.0
#: Where no step is within the margin, the chosen gains' rate is at most this factor above
#: the slowest of the softenings tried at the smallest step.
FALLBACK_RATE_SLACK = 1.1
#: Leader joint speeds at most this fraction of the URDF's velocity limit.
VELOCITY_FRACTION = 0.5
#: Trajectory network: Gaussian width and allocation distance, in units of the orbit's
#: half-range (network.scale). Finer than the hand-tuned UR5/Panda configs' 1.5 / 0.3: the
#: dynamics of short, light arms vary faster along the orbit than those widths resolve.
WIDTH = 1.0
SPACING = 0.2
#: Default leader amplitude [rad] (before the per-harmonic division) and frequency [rad/s].
AMPLITUDE = 0.4
FREQUENCY = 1.0


def require_inertia(robot: Robot, M: NDArray, where: str) -> None:
    """Refuse a mass matrix that is singular: a movable joint that moves (almost) no mass
    cannot be controlled or simulated. The error names the joint and a fix to paste."""
    inertia = np.linalg.eigvalsh(M)
    if inertia[0] > 1e-12 * max(inertia[-1], 1e-300):
        return
    if not np.any(M):
        raise RobotError(f"{robot.name}: no moving link of the URDF has a mass (no <inertial> "
                         "data): the dynamics are undefined; add each link's <inertial> "
                         "(mass, centre of mass, inertia) to the URDF")
    j = int(np.argmin(np.diag(M)))
    name = robot.joint_names[j]
    # A tree (a humanoid, say) usually meant one of its arms: say so, with its --chain.
    tree = robot.branch_note()
    raise RobotError(f"{robot.name}: the mass matrix is singular {where} (joint '{name}' moves "
                     f"almost no mass, M_jj = {M[j, j]:.3g}); give its child link a mass and "
                     f"inertia in the URDF, or lock the joint: --set 'robots.lock={{{name} = "
                     "0.0}'" + ("" if tree is None else f"; or: {tree}"))


def mass_matrices(robot: Robot, q: NDArray) -> NDArray:
    """M(q) (T, n, n) of the nominal model at the poses q (T, n), symmetrised (CRBA fills
    only the upper triangle)."""
    model = robot.model
    data = model.createData()
    out = np.empty((len(q), robot.dof, robot.dof))
    for k, qk in enumerate(q):
        out[k] = pin.crba(model, data, robot.configuration(qk))
    return symmetric(out)


def feedback_rate(K: NDArray, M_inv: NDArray) -> float:
    """Fastest rate [1/s] of M r' = -K r over the poses: max eig(K^1/2 M^-1 K^1/2)."""
    s = np.sqrt(np.asarray(K, dtype=float))
    return float(np.linalg.eigvalsh(s[:, None] * M_inv * s[None, :])[..., -1].max())


def soften_gains(K: NDArray, M_inv: NDArray, max_rate: float) -> NDArray:
    """Lower only the stiffest joints of K until ``feedback_rate(K, M_inv) <= max_rate``.

    Each pass caps every joint's own rate ``K_j (M^-1)_jj`` (its largest over the poses) at
    80 % of the current largest one, so the joints that make the fastest mode are softened
    first and a shoulder is touched only if it is itself among the stiffest.

    Args:
        K: (n,) feedback gains [N m s/rad].
        M_inv: (T, n, n) inverse mass matrices at the poses the arm will visit.
        max_rate: Largest admissible rate [1/s].

    Returns:
        The softened (n,) gains (a new array; K where nothing needs softening).
    """
    K = np.array(K, dtype=float)
    diag = np.diagonal(M_inv, axis1=-2, axis2=-1).max(axis=0)
    for _ in range(200):
        if feedback_rate(K, M_inv) <= max_rate:
            return K
        own = K * diag
        K = K * np.minimum(1.0, 0.8 * own.max() / own)
    return K * (max_rate / feedback_rate(K, M_inv))  # pragma: no cover - uniform fallback


def step_candidates(record_period: float, largest: float = MAX_DT,
                    smallest: float = MIN_DT) -> list[float]:
    """Whole divisors record_period / k of the record period in [smallest, largest], largest
    first: those that are short decimals (1, 2, 2.5, 4, 5 times a power of ten, as a user
    would write them), or every divisor when the record period has none in range."""
    out = []
    k = max(1, int(np.ceil(record_period / largest - 1e-9)))
    while True:
        h = float(f"{record_period / k:.12g}")
        if h < smallest - 1e-15:
            break
        if h <= largest + 1e-15:
            out.append(h)
        k += 1
    short = [h for h in out if float(f"{h:.2g}") == h]
    return short or out


def orbit_indices(samples: int, count: int = 48) -> NDArray:
    """About ``count`` indices evenly spread over ``samples`` orbit samples."""
    return np.unique(np.linspace(0, samples - 1, count).round().astype(int))


def orbit_poses(q_orbit: NDArray, count: int = 48) -> NDArray:
    """About ``count`` poses evenly spread over the orbit samples (T, n)."""
    return np.asarray(q_orbit)[orbit_indices(len(q_orbit), count)]


def gravity_stiffness(robot: Robot, q: NDArray) -> NDArray:
    """Symmetric part of dg/dq (T, n, n) [N m/rad] of the nominal arm at the poses q (T, n).

    Around a pose the gravity torque acts as a stiffness: negative where the arm is near an
    unstable equilibrium (an upright link), which the feedback must overcome."""
    model = robot.model
    data = model.createData()
    out = np.empty((len(q), robot.dof, robot.dof))
    for k, qk in enumerate(q):
        G = pin.computeGeneralizedGravityDerivatives(model, data, robot.configuration(qk))
        out[k] = 0.5 * (G + G.T)
    return out


def stiffen_gains(K: NDArray, lam: float, G: NDArray, floor: float = STIFFNESS_FLOOR
                  ) -> NDArray:
    """K raised (never lowered) until the feedback's static stiffness dominates gravity's on
    every pose: ``lambda diag(K) + G >= floor lambda diag(K)``.

    Before anything is learned, the arm is a spring ``lambda K`` (from ``K r`` with
    ``r = e' + lambda e``) against gravity's stiffness ``G = dg/dq``; near an unstable
    equilibrium (an inverted chain) that can be negative in a coupled direction no joint's
    own ``K`` sees, and the arm falls. With ``D = lambda diag(K)`` the condition is
    ``min eig(D^-1/2 G D^-1/2) >= floor - 1``. Each pass raises the joints of the weakest
    direction in proportion to their share of it (by at most 25 %), so a joint that takes no
    part keeps its K.
    """
    K = np.array(K, dtype=float)
    for _ in range(400):
        inv = 1.0 / np.sqrt(lam * K)
        w, v = np.linalg.eigh(inv[:, None] * G * inv[None, :])
        k = int(np.argmin(w[:, 0]))
        if w[k, 0] >= floor - 1.0:
            break
        share = v[k, :, 0] ** 2
        K *= 1.0 + 0.25 * share / share.max()
    return K


def soften_for_step(K: NDArray, hold: NDArray, M_inv: NDArray, record_period: float
                    ) -> tuple[NDArray, float, float]:
    """The largest candidate step (:func:`step_candidates`) and the gains softened for it:
    ``(soft, h, rate)`` with ``soft = max(soften_gains(K, M_inv, target), hold)`` and
    ``h * feedback_rate(soft) <= RK4_DESIGN_MARGIN``.

    Args:
        K: (n,) designed gains [N m s/rad] before softening.
        hold: (n,) the least gains that hold the arm up; softening never goes below them.
        M_inv: (T, n, n) inverse mass matrices at the poses the arm will visit.
        record_period: The step divides it [s].

    Returns:
        The gains, the step [s] and their fastest feedback rate [1/s]. If even the smallest
        step misses the margin, that step and the stiffest gains tried whose rate is within
        :data:`FALLBACK_RATE_SLACK` of the slowest tried.
    """
    # Soften for the step that will be used, not for MAX_DT: where the step must shrink
    # anyway (the hold gains alone are too fast for 1 ms), a smaller step resolves a stiffer
    # arm, and the wrists keep the K that bounds their droop by DROOP rather than
    # HOLD_DROOP (iCub's 10-joint chain: wrist K at their hold values for 1 ms, but the step
    # was 0.1 ms regardless; held that softly, the wrists' errors burst whenever the
    # network's estimate lagged). Arms that run at MAX_DT are designed as before.
    # At a step h the target rate starts at margin / h; where raising the softened joints
    # back to their hold gains overshoots it, the others are softened further (down to the
    # 1 ms target at most), so no step is given up that softening for 1 ms would keep.
    lowest = RK4_DESIGN_MARGIN / MAX_DT
    for h in step_candidates(record_period) or [MIN_DT]:
        target = RK4_DESIGN_MARGIN / h
        tried = []  # stiffest first
        while True:
            soft = np.maximum(soften_gains(K, M_inv, target), hold)
            rate = feedback_rate(soft, M_inv)
            if h * rate <= RK4_DESIGN_MARGIN:
                return soft, h, rate
            tried.append((soft, rate))
            if target <= lowest:
                break
            target = max(0.8 * target, lowest)
    # Even the smallest step misses the margin (the hold gains alone are that fast). Where
    # softening further barely lowers the rate (iCub's chain: 1.66 of the margin either
    # way), it would only loosen the wrists: keep the stiffest gains within
    # :data:`FALLBACK_RATE_SLACK` of the slowest rate tried.
    slowest = min(rate for _, rate in tried)
    soft, rate = next(t for t in tried if t[1] <= FALLBACK_RATE_SLACK * slowest)
    return soft, h, rate


def orbit_torques(robot: Robot, q: NDArray, dq: NDArray, ddq: NDArray) -> NDArray:
    """RNEA torques (T, n) of the nominal arm along the reference samples."""
    model = robot.model
    data = model.createData()
    return np.stack([pin.rnea(model, data, robot.configuration(a), b, c).copy()
                     for a, b, c in zip(q, dq, ddq, strict=True)])


def design_feedback(robots: list[Robot], orbit: tuple[NDArray, NDArray, NDArray],
                    record_period: float) -> tuple[NDArray, float, float]:
    """Designed K (n,), step dt [s] and the fastest feedback rate [1/s] over the orbit
    ``(q, dq, ddq)`` (each (T, n), the leader's reference).

    ``K_j = max(BANDWIDTH * Mbar_jj, tau_j / (lambda DROOP))`` over the orbit's poses (and
    over the distinct nominal arms, when the agents are different URDFs). Where RK4 could
    not resolve the fastest mode at :data:`MAX_DT` with the design margin, the stiffest
    joints are softened (:func:`soften_gains`, never below the hold gains) rather than the
    step shrunk by orders of magnitude: the shoulders keep their K, and what is lost is
    wrist bandwidth. The step is the largest candidate (:func:`step_candidates`) at which
    the gains softened *for that step* keep ``h * rate`` within the margin; if none does,
    the smallest, with the gains softened for it.
    """
    idx = orbit_indices(len(orbit[0]))
    q, dq, ddq = (np.asarray(a)[idx] for a in orbit)
    M = np.concatenate([mass_matrices(robot, q) for robot in robots])
    for k, robot in enumerate(robots):
        for Mk in M[k * len(q):(k + 1) * len(q)]:
            require_inertia(robot, Mk, "on the leader's orbit")
    M_inv = np.linalg.inv(M)
    tau = np.max([np.abs(orbit_torques(robot, q, dq, ddq)).max(axis=0) for robot in robots],
                 axis=0)
    G = np.concatenate([gravity_stiffness(robot, q) for robot in robots])
    lam = design_lambda()
    # The least K that holds the arm up before anything is learned (a looser droop, and the
    # static stiffness against gravity's): softening for RK4 never goes below it; where it
    # would have to, the step shrinks instead (a heavy chain with light, coupled links).
    inertial = BANDWIDTH * np.diagonal(M, axis1=-2, axis2=-1).mean(axis=0)
    floor = 1e-6 * inertial  # a joint that needs no torque on the orbit
    K = stiffen_gains(np.maximum(inertial, tau / (lam * DROOP)), lam, G)
    hold = stiffen_gains(np.maximum(tau / (lam * HOLD_DROOP), floor), lam, G)
    return soften_for_step(K, hold, M_inv, record_period)


def design_adaptation(K: NDArray, mean_feature_norm2: float) -> tuple[NDArray, NDArray]:
    """Gamma_j = gamma K_j with gamma = LEARNING_RATE / <|S|^2>, and sigma_j = RIDGE / K_j."""
    K = np.asarray(K, dtype=float)
    gamma = LEARNING_RATE / max(mean_feature_norm2, 1e-6)
    return gamma * K, RIDGE / K


def design_lambda() -> float:
    """lambda = min(LAMBDA, BANDWIDTH / 10) [1/s]."""
    return float(min(LAMBDA, BANDWIDTH / 10.0))


def leader_amplitude(robot: Robot, amplitude: NDArray, frequency: float,
                     harmonics: NDArray) -> NDArray:
    """Per-joint leader amplitudes [rad] that respect the URDF's speed limits.

    ``amplitude`` holds the amplitudes after the per-harmonic division (joint j moves as
    ``a_j sin(h_j omega t + phi_j)``, speed ``a_j h_j omega``), already inside the position
    limits (the scenario clips every leader to 80 % of the room around its nominal pose);
    they are clipped to :data:`VELOCITY_FRACTION` of the velocity limit, where the URDF
    gives one.
    """
    a = np.asarray(amplitude, dtype=float)
    vmax = velocity_limits(robot)
    speed_cap = VELOCITY_FRACTION * vmax / (np.asarray(harmonics, dtype=float) * frequency)
    return np.where(np.isfinite(speed_cap), np.minimum(a, speed_cap), a)


def velocity_limits(robot: Robot) -> NDArray:
    """The URDF's joint velocity limits [rad/s or m/s]; inf where none is given (0)."""
    v = np.asarray(robot.model.velocityLimit, dtype=float).copy()
    return np.where(v > 0, v, np.inf)





def mean_feature_norm2(network, Z: NDArray) -> float:
    """<|S(Z)|^2> over the orbit samples Z (T, 2n) for the network as it will be on the
    orbit: a lattice's own centres, or a trajectory network's centres allocated along the
    samples by its own rule (a new centre wherever none lies within ``spacing``)."""
    from cdl_el.learner.rbf import gaussian_features

    Z = np.asarray(Z, dtype=float)
    if network.kind == "lattice":
        centers = network.centers()
    else:
        scaled = Z / network.scale
        kept = [scaled[0]]
        for z in scaled[1:]:
            if np.min(np.sum((np.asarray(kept) - z) ** 2, axis=1)) > network.spacing**2:
                kept.append(z)
        centers = np.asarray(kept) * network.scale
    S = gaussian_features(Z, centers, network.eta)
    return float(np.mean(np.sum(S**2, axis=1)))


__all__ = [
    "AMPLITUDE",
    "BANDWIDTH",
    "FREQUENCY",
    "RK4_DESIGN_MARGIN",
    "RK4_REAL_AXIS_LIMIT",
    "design_adaptation",
    "design_feedback",
    "design_lambda",
    "feedback_rate",
    "gravity_stiffness",
    "leader_amplitude",
    "mass_matrices",
    "mean_feature_norm2",
    "orbit_poses",
    "soften_for_step",
    "soften_gains",
    "step_candidates",
    "stiffen_gains",
    "velocity_limits",
]
