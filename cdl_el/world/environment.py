"""The world the arms live in: air, space or water, joint friction and sensor noise (SPEC 7).

These act on the plant only; the learner is never told. With the arm's links l (the
bodies of the Pinocchio model: links joined by fixed or locked joints merged into one),
each of mass m_l > 0 with its centre of mass c_l at world position p_l and world linear
velocity v_l, and J_l the world-aligned linear Jacobian of c_l:

* **air**: nothing added (g = 9.81 m/s^2 down, as in the URDF's world, z up).
* **space**: g = 0.
* **underwater**: a fluid of density rho_f [kg/m^3] with its free surface at z = z_s [m]
  (or none: fully submerged). Each link has volume V_l = m_l / rho_l [m^3] (a uniform link
  density rho_l), submerged fraction s_l = 1/2 (1 + tanh((z_s - p_l,z) / 0.05 m)) (1 with
  no surface), and feels

      buoyancy  f_b,l = -s_l rho_f V_l g                    [N]  (upward),
      drag      f_d,l = -1/2 s_l rho_f C_d A_l |v_l| v_l    [N], A_l = V_l^(2/3) [m^2],

  both at c_l, so the plant is M q'' + C q' + g(q) = tau + sum_l J_l^T (f_b,l + f_d,l).
* **joint friction**: the URDF's ``<dynamics damping="b" friction="f_c">`` of each joint,
  tau_f = -b q' - f_c tanh(q' / 0.01 rad/s) [N m], added to tau.
* **sensor noise**: the controller sees q + n_q, q' + n_dq (Gaussian, standard deviations
  ``noise_q`` [rad], ``noise_dq`` [rad/s]); applied by the simulation, not here.

The generalized environment force tau_env(q, q') = sum_l J_l^T (f_b,l + f_d,l) + tau_f is
what the plant adds to tau, and what the true H loses: H = M qr'' + C qr' + g - tau_env.

Two implementations of tau_env, one definition of the model:

* :func:`pinocchio_external_forces`: the readable one, Pinocchio's forward kinematics and
  the forces as ``fext`` for ``aba`` / ``rnea`` (each joint's local frame). One Python loop
  over the links: about 280 us per call for a UR5, 140 times its ABA.
* :class:`EnvironmentForces`: the same sums compiled, over every agent (and every sample
  of a record) at once, from the kinematic tree read off the Pinocchio models; a few
  microseconds per RK4 stage. The fast path uses it; ``tests/test_environment.py`` checks
  it against Pinocchio frame Jacobians written from this page, and ``tests/test_reference``
  checks the fast path against the reference path (which uses the readable one).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numba
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from cdl_el.config import ENVIRONMENT_PRESETS as PRESETS
from cdl_el.errors import ConfigError, RobotError
from cdl_el.world.environment_kernels import (
    AREA,
    AX,
    COM,
    COUL,
    DAMP,
    FRICTION_VELOCITY,
    MASS,
    N_FLOATS,
    POS,
    ROT,
    SURFACE_WIDTH,
    VOL,
    applied_torque,
    generalized_forces,
)


@dataclass(frozen=True)
class Environment:
    """The parameters of SPEC section 7 (the config's ``environment`` table).

    Attributes:
        preset: "air", "space" (g = 0) or "underwater".
        fluid_density: rho_f [kg/m^3] (underwater).
        surface: Free-surface height z_s [m] in the world frame (the URDF's root frame, z
            up), or None: fully submerged (underwater).
        link_density: rho_l [kg/m^3], giving each link's volume m_l / rho_l (underwater).
        drag_coefficient: C_d (underwater).
        joint_friction: Apply the URDF's joint damping and Coulomb friction.
        noise_q: Standard deviation of the position noise the controller sees [rad].
        noise_dq: Standard deviation of the velocity noise [rad/s].
    """

    preset: str = "air"
    fluid_density: float = 1000.0
    surface: float | None = None
    link_density: float = 2700.0
    drag_coefficient: float = 1.0
    joint_friction: bool = False
    noise_q: float = 0.0
    noise_dq: float = 0.0

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError("environment.preset", f"must be one of {', '.join(PRESETS)}; "
                                                    f"got {self.preset!r}")
        for key, lo in (("fluid_density", 0.0), ("link_density", 0.0)):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > lo):
                raise ConfigError(f"environment.{key}", f"must be a density > 0 [kg/m^3], "
                                                        f"got {v!r}")
        for key in ("drag_coefficient", "noise_q", "noise_dq"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"environment.{key}", f"must be >= 0, got {v!r}")
        if self.surface is not None and not math.isfinite(self.surface):
            raise ConfigError("environment.surface", f"must be a height [m], got "
                                                     f"{self.surface!r}")

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> Environment:
        """From a resolved ``environment`` table (``surface = "none"``: no surface)."""
        surface = section.get("surface", "none")
        return cls(**{**section, "surface": None if surface == "none" else float(surface)})

    @property
    def fluid(self) -> bool:
        """Buoyancy and drag act."""
        return self.preset == "underwater"

    @property
    def noisy(self) -> bool:
        return self.noise_q > 0 or self.noise_dq > 0

    @property
    def forces(self) -> bool:
        """tau_env is not identically zero (fluid or friction)."""
        return self.fluid or self.joint_friction

    @property
    def is_air(self) -> bool:
        """The paper's world: no environment term, no noise."""
        return self.preset == "air" and not self.joint_friction and not self.noisy

    def gravity(self, model: pin.Model) -> NDArray:
        """The gravity vector of the world [m/s^2]: the model's, or zero in space."""
        return np.zeros(3) if self.preset == "space" else np.array(model.gravity.linear)

    def link_volume(self, mass: float) -> tuple[float, float]:
        """(V_l, A_l) of a link of ``mass`` [kg]: m / rho_l [m^3] and V^(2/3) [m^2]; zero for
        a massless body."""
        volume = mass / self.link_density if mass > 0 else 0.0
        return volume, volume ** (2.0 / 3.0)

    def describe(self) -> dict[str, Any]:
        """What ``metrics.json`` records: the parameters that act in this preset."""
        out = asdict(self)
        if not self.fluid:
            for key in ("fluid_density", "surface", "link_density", "drag_coefficient"):
                out.pop(key)
        return out


AIR = Environment()


def submerged_fraction(z: NDArray | float, surface: float | None) -> NDArray | float:
    """s = 1/2 (1 + tanh((z_s - z) / 0.05 m)): 1 deep below the surface, 0 above it."""
    if surface is None:
        return np.ones_like(z) if isinstance(z, np.ndarray) else 1.0
    return 0.5 * (1.0 + np.tanh((surface - z) / SURFACE_WIDTH))


#: The sensor-noise stream of a run's seed (distinct from the heterogeneity draws).
NOISE_STREAM = 7


class SensorNoise:
    """Fresh Gaussian sensor errors [n_q (N n) | n_dq (N n)] once per control step, held
    over the step's RK4 stages (SPEC 7), from ``simulation.seed``: the fast and the
    reference paths draw the same sequence.

    Args:
        N, n: Agents and joints.
        noise_q: Standard deviation of the position error [rad].
        noise_dq: Standard deviation of the velocity error [rad/s].
        seed: The run's seed.
    """

    def __init__(self, N: int, n: int, noise_q: float, noise_dq: float, seed: int) -> None:
        self.scale = np.r_[np.full(N * n, float(noise_q)), np.full(N * n, float(noise_dq))]
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), NOISE_STREAM]))

    def draw(self, out: NDArray) -> None:
        """Write the next step's errors into ``out`` (2 N n,)."""
        np.multiply(self.rng.standard_normal(self.scale.size), self.scale, out=out)


def friction_torque(model: pin.Model, dq: NDArray) -> NDArray:
    """tau_f = -b q' - f_c tanh(q' / 0.01) [N m] from the URDF's joint ``<dynamics>``
    (Pinocchio reads them into ``model.damping`` and ``model.friction``)."""
    dq = np.asarray(dq, dtype=float)
    return -np.asarray(model.damping) * dq - np.asarray(model.friction) * np.tanh(
        dq / FRICTION_VELOCITY)


def pinocchio_external_forces(model: pin.Model, data: pin.Data, q: NDArray, v: NDArray,
                              env: Environment) -> pin.StdVec_Force:
    """Buoyancy and drag of every link as Pinocchio external forces: one
    :class:`pinocchio.Force` per joint, in that joint's local frame (the convention of
    ``aba(model, data, q, v, tau, fext)`` and ``rnea(..., fext)``).

    Reads the link masses from ``model.inertias`` (a payload included), and runs
    ``forwardKinematics(model, data, q, v)``. ``q`` is Pinocchio's configuration.
    """
    fext = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext.append(pin.Force.Zero())
    if not env.fluid:
        return fext
    pin.forwardKinematics(model, data, q, v)
    g = env.gravity(model)
    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        mass = inertia.mass
        if mass <= 0:
            continue
        c = np.array(inertia.lever)
        placement = data.oMi[j]
        R = placement.rotation
        p = placement.translation + R @ c
        twist = data.v[j]  # local frame
        # pin.skew(a) @ b is a x b: np.cross costs ten times as much on 3-vectors.
        velocity = R @ (twist.linear + pin.skew(twist.angular) @ c)
        volume, area = env.link_volume(mass)
        s = submerged_fraction(float(p[2]), env.surface)
        f_world = (-s * env.fluid_density * volume * g
                   - 0.5 * s * env.fluid_density * env.drag_coefficient * area
                   * np.linalg.norm(velocity) * velocity)
        f_local = R.T @ f_world
        fext[j] = pin.Force(f_local, pin.skew(c) @ f_local)
    return fext


# The compiled sums live in their own module (numba and NumPy only), so that they can be
# compiled when the package is installed, without Pinocchio (cdl_el/precompile.py).
def _joint_axis(model: pin.Model, data: pin.Data, j: int) -> tuple[int, NDArray]:
    """(0 revolute | 1 prismatic, unit axis in joint j's frame), read from the joint's
    motion subspace (its column of the local Jacobian), for any 1-DOF joint type."""
    J = pin.computeJointJacobian(model, data, pin.neutral(model), j)[:, model.idx_vs[j]]
    linear, angular = J[:3], J[3:]
    if np.linalg.norm(angular) > 0.5 and np.linalg.norm(linear) < 1e-9:
        return 0, angular / np.linalg.norm(angular)
    if np.linalg.norm(linear) > 0.5 and np.linalg.norm(angular) < 1e-9:
        return 1, linear / np.linalg.norm(linear)
    raise RobotError(f"joint '{model.names[j]}' ({model.joints[j].shortname()}) is neither "
                     "revolute nor prismatic; the environment model needs 1-DOF joints")


class EnvironmentForces:
    """tau_env of N arms with n joints each (see the module docstring), compiled.

    Args:
        models: One Pinocchio model per agent (n joints of one DOF each, as the plant
            builds them); their inertias are read again by :meth:`refresh`.
        env: The environment.
    """

    def __init__(self, models: Sequence[pin.Model], env: Environment) -> None:
        self.env = env
        self.models = list(models)
        N, n = len(models), models[0].nv
        self.kinds = np.zeros((N, n), dtype=np.int64)
        self.parents = np.zeros((N, n), dtype=np.int64)
        self.table = np.zeros((N, n, N_FLOATS))
        for i, model in enumerate(self.models):
            if model.njoints - 1 != n or any(model.nvs[j] != 1 or model.idx_vs[j] != j - 1
                                             for j in range(1, model.njoints)):
                raise RobotError(f"agent {i + 1}'s model is not a chain of {n} one-DOF joints; "
                                 "the environment model needs one")
            data = model.createData()
            for j in range(1, model.njoints):
                kind, axis = _joint_axis(model, data, j)
                row = self.table[i, j - 1]
                self.kinds[i, j - 1] = kind
                self.parents[i, j - 1] = model.parents[j]
                row[AX:AX + 3] = axis
                placement = model.jointPlacements[j]
                row[ROT:ROT + 9] = placement.rotation.ravel()
                row[POS:POS + 3] = placement.translation
                row[DAMP] = model.damping[j - 1]
                row[COUL] = model.friction[j - 1]
            self.refresh(i)
        g = env.gravity(self.models[0])
        self.params = np.array([*g, env.fluid_density,
                                np.nan if env.surface is None else env.surface,
                                env.drag_coefficient, float(env.fluid),
                                float(env.joint_friction)])

    def refresh(self, agent: int) -> None:
        """Re-read agent ``agent``'s (0-based) link masses and centres of mass from its
        model (after a payload change: the payload is part of the tip link)."""
        model = self.models[agent]
        for j in range(1, model.njoints):
            row = self.table[agent, j - 1]
            inertia = model.inertias[j]
            row[MASS] = inertia.mass
            row[COM:COM + 3] = inertia.lever
            row[VOL], row[AREA] = self.env.link_volume(inertia.mass)

    def __call__(self, q: NDArray, dq: NDArray, agents: slice = slice(None)) -> NDArray:
        """tau_env for samples (..., N, n) of q, q' (the controller's angles) [N m]; with
        ``agents``, for those agents only (samples (..., len, n))."""
        q = np.asarray(q, dtype=float)
        shape = q.shape
        n = self.kinds.shape[1]
        q3 = np.ascontiguousarray(q.reshape(-1, shape[-2], n))
        dq3 = np.ascontiguousarray(np.asarray(dq, dtype=float).reshape(q3.shape))
        out = np.empty_like(q3)
        generalized_forces(self.kinds[agents], self.parents[agents],
                            np.ascontiguousarray(self.table[agents]), self.params, q3, dq3,
                            out)
        return out.reshape(shape)

    def bind(self, q: NDArray, dq: NDArray, tau: NDArray, limit: NDArray,
             out: NDArray) -> Any:
        """A zero-argument callable writing clip(tau, +-limit) + tau_env(q, q') into
        ``out`` from the current contents of the flat (N n,) buffers (the plant's input at
        an RK4 stage)."""
        N, n = self.kinds.shape
        views = [np.asarray(a).reshape(1, N, n) for a in (q, dq, tau, out)]
        for v, a in zip(views, (q, dq, tau, out), strict=True):
            assert np.shares_memory(v, a)  # views, not copies: the buffers are read per call
        # A writable copy: a broadcast view is read-only, a type of its own to numba, which
        # would compile applied_torque again at a run's start instead of loading the
        # signature precompiled at install (SIGNATURES).
        limit = np.array(np.broadcast_to(limit, (N, n)), dtype=float, order="C")
        args = (self.kinds, self.parents, self.table, self.params, limit, *views)
        # The compiled entry point for these arguments' exact types, called without numba's
        # dispatcher, which would resolve the nine types again at every call (about 12 % of
        # the call): every call passes these same arrays. (numba's compile loads or
        # compiles that signature once and returns its entry point.)
        entry = applied_torque.compile(tuple(numba.typeof(a) for a in args))

        def apply() -> None:
            entry(*args)

        return apply


__all__ = [
    "AIR",
    "PRESETS",
    "Environment",
    "EnvironmentForces",
    "SensorNoise",
    "friction_torque",
    "pinocchio_external_forces",
    "submerged_fraction",
]
