"""The ground-truth plant: N arms integrated with Pinocchio's ABA (hidden from the learner).

    M_i(q) q'' + C_i(q, q') q' + g_i(q) = tau_i      =>      q'' = aba(model_i, q, q', tau)

The arms are also merged into Pinocchio models with several independent kinematic trees
(:func:`pinocchio.appendModel`), so one ``aba`` call serves many agents: the same
equations, a fraction of the Python overhead. A merged model holds at most
:data:`MAX_MERGED_DOF` joints, because Pinocchio's Data carries (nv, nv, nv) tensors whose
memory grows with the cube of nv (512 MB at nv = 200).

The environment (SPEC section 7, :mod:`cdl_el.world.environment`) acts here and nowhere
else: space sets g = 0 in the models, buoyancy, drag and joint friction add their
generalized force tau_env(q, q') to the torque, and torque limits clip the controller's
torque before it reaches the arm:

    M_i(q) q'' + C_i(q, q') q' + g_i(q) = clip(tau_i) + tau_env,i(q, q').

The true ``H_i = M_i qr'' + C_i qr' + g_i - tau_env,i`` is computed here for evaluation only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from cdl_el.errors import RobotError
from cdl_el.world.environment import (
    AIR,
    Environment,
    EnvironmentForces,
    friction_torque,
    pinocchio_external_forces,
)
from cdl_el.world.robots import Robot

#: ABA in the WORLD convention is about 20 % faster here than the default (same result to
#: round-off); older Pinocchio without conventions uses its only variant.
_CONVENTION = (pin.Convention.WORLD,) if hasattr(pin, "Convention") else ()

#: Largest number of joints in one merged model (bounds Pinocchio Data's O(nv^3) memory).
MAX_MERGED_DOF = 64
#: Samples per Coriolis product of :meth:`Plant.true_H`: each chunk is computed on its own,
#: so any run of whole chunks gives the same numbers as the call over all samples.
TRUE_H_CHUNK = 256


def _prefixed(model: pin.Model, prefix: str) -> pin.Model:
    """A copy of ``model`` whose joint and frame names carry ``prefix`` (for appendModel).

    Frame names are also made unique (a link and a fixed joint may share a name, e.g. the
    z1's ``gripperStator``): appendModel finds frames by name and refuses ambiguous ones.
    The merged models serve only the dynamics, so the renamed frames are never looked up.
    """
    model = pin.Model(model)
    for j in range(1, model.njoints):
        model.names[j] = prefix + model.names[j]
    seen: set[str] = set()
    for k in range(model.nframes):
        frame = model.frames[k]
        name = prefix + frame.name
        if name in seen:
            name = f"{name}#{k}"
        seen.add(name)
        frame.name = name
        model.frames[k] = frame
    return model


#: Continuous joints (unbounded revolute, q = (cos, sin)) and the revolute joint of the same
#: axis each becomes in a merged model.
_REVOLUTE_OF_UNBOUNDED = {"JointModelRUBX": pin.JointModelRX, "JointModelRUBY": pin.JointModelRY,
                          "JointModelRUBZ": pin.JointModelRZ}


def revolute_coordinates(model: pin.Model) -> pin.Model:
    """``model`` with every continuous joint as a revolute joint of the same axis and no
    position limit: the same dynamics in the joint angle theta, with q = theta instead of
    (cos theta, sin theta), so nq = nv.

    The merged models serve the dynamics only, and the controller's coordinate is the angle:
    their ABA calls then need no conversion of q first (``pin.integrate`` and a
    concatenation cost a third of a 6-DOF arm's ABA). Joints other than continuous ones,
    joint names, placements, inertias, armature and gravity are kept; frames and limits are
    not (nothing reads them from a merged model). A model without continuous joints, or
    with another joint whose configuration is not its angle, is returned as it is.
    """
    if model.nq == model.nv:
        return model
    out = pin.Model()
    out.name = model.name
    for j in range(1, model.njoints):
        joint = model.joints[j]
        kind = joint.shortname()
        if kind in _REVOLUTE_OF_UNBOUNDED:
            joint = _REVOLUTE_OF_UNBOUNDED[kind]()
        elif kind == "JointModelRevoluteUnboundedUnaligned":
            # Its binding hides the axis: it is the angular part of the motion subspace.
            data = joint.createData()
            joint.calc(data, np.array([1.0, 0.0]))
            joint = pin.JointModelRevoluteUnaligned(np.asarray(data.S).reshape(6)[3:].copy())
        index = out.addJoint(model.parents[j], joint, model.jointPlacements[j], model.names[j])
        out.inertias[index] = model.inertias[j]
    if out.nq != out.nv:
        return model  # another joint with nq != nv: the merged model keeps pin.integrate
    out.armature = model.armature.copy()
    out.gravity = model.gravity
    return out


def symmetric(M: NDArray) -> NDArray:
    """The full mass matrix from CRBA's output, which fills only the upper triangle
    (a single (nv, nv) matrix or a stack of them)."""
    return np.triu(M) + np.swapaxes(np.triu(M, 1), -1, -2)


class Plant:
    """N arms with the same number of joints n.

    Args:
        robots: One :class:`~cdl_el.world.robots.Robot` per agent.
        environment: The world they move in (default: air).
        torque_limit: (N, n) or (n,) largest |tau| per joint [N m] the actuators deliver
            (``inf``: none), or None: no limits.
    """

    def __init__(self, robots: Sequence[Robot], environment: Environment = AIR,
                 torque_limit: NDArray | None = None) -> None:
        if not robots:
            raise RobotError("the network needs at least one robot")
        dofs = {r.dof for r in robots}
        if len(dofs) != 1:
            detail = ", ".join(f"agent {i + 1}: {r.dof}" for i, r in enumerate(robots))
            raise RobotError(f"all agents must have the same number of joints, got {detail}")
        self.robots = list(robots)
        self.N = len(robots)
        self.n = robots[0].dof
        # Own copies: identical agents share one Robot, and a payload event changes one.
        self.models = [pin.Model(r.model) for r in robots]
        self.environment = environment
        if environment.preset == "space":
            for model in self.models:
                model.gravity = pin.Motion.Zero()
        self.datas = [m.createData() for m in self.models]
        # Payload events change a tip link's inertia in place, in the agent's own model and
        # in every merged model that holds the agent, so bound ABA calls see them. Per agent:
        # its tip joint, that joint's inertia as built, and (merged model, the joint's id
        # there) of each merged model holding it.
        self._tips = [self._tip_joint(i) for i in range(self.N)]
        self._base_inertia = [self.models[i].inertias[j].copy()
                              for i, j in enumerate(self._tips)]
        self._in_merged: list[list[tuple[pin.Model, int]]] = [[] for _ in range(self.N)]
        self.payload = [0.0] * self.N
        self.groups = self._merge(0, self.N)
        self._shares: dict[tuple[int, int], list] = {}  # merged models per share (bind)
        self.forces = (EnvironmentForces(self.models, environment) if environment.forces
                       else None)
        self.torque_limit = (None if torque_limit is None else np.ascontiguousarray(
            np.broadcast_to(np.asarray(torque_limit, dtype=float), (self.N, self.n))))

    def _tip_joint(self, agent: int) -> int:
        """The agent's tip joint in its own model: the deepest movable joint, whose child is
        the tip link."""
        model = self.models[agent]
        return max(range(1, model.njoints), key=lambda j: (len(model.supports[j]), j))

    def _merge(self, lo: int, hi: int) -> list[tuple[int, int, pin.Model, pin.Data, NDArray]]:
        """Agents [lo, hi) in merged models of at most MAX_MERGED_DOF joints, as (first DOF,
        end DOF, model, data, neutral configuration), registered for payload events."""
        per_group = max(1, MAX_MERGED_DOF // self.n)
        groups = []
        for a in range(lo, hi, per_group):
            b = min(hi, a + per_group)
            # Every agent appended to an empty model, the first one too: an agent's
            # placements then go through the same arithmetic in every merged model, so its
            # q'' does not depend on which agents share its model (bit for bit).
            merged = pin.Model()
            for i in range(a, b):
                arm = revolute_coordinates(self.models[i])
                merged = pin.appendModel(merged, _prefixed(arm, f"agent{i + 1}/"), 0,
                                         pin.SE3.Identity())
            # appendModel leaves Pinocchio's defaults (standard gravity, no armature): take
            # them from the agents' own models (gravity zero in space).
            merged.gravity = self.models[a].gravity
            merged.armature = np.concatenate([self.models[i].armature for i in range(a, b)])
            for i in range(a, b):
                self._in_merged[i].append((merged, merged.getJointId(
                    f"agent{i + 1}/" + self.models[i].names[self._tips[i]])))
            groups.append((a * self.n, b * self.n, merged, merged.createData(),
                           pin.neutral(merged)))
        return groups

    def set_payload(self, agent: int, mass: float) -> None:
        """From now on agent ``agent`` (0-based) carries a point mass ``mass`` [kg] at the
        origin of its tip link (which is its tip joint's frame), besides anything its URDF
        already holds; 0 removes it."""
        extra = pin.Inertia(float(mass), np.zeros(3), np.zeros((3, 3)))
        # A joint's inertia is in its own frame, the same in the agent's model and in a
        # merged one (appendModel moves no body).
        inertia = self._base_inertia[agent] + extra
        self.models[agent].inertias[self._tips[agent]] = inertia
        for merged, joint in self._in_merged[agent]:
            merged.inertias[joint] = inertia
        self.payload[agent] = float(mass)
        if self.forces is not None:
            self.forces.refresh(agent)

    def _config(self, agent: int, theta: NDArray) -> NDArray:
        return self.robots[agent].configuration(theta)

    def bind(self, q: NDArray, dq: NDArray, tau: NDArray,
             agents: tuple[int, int] | None = None) -> Callable[[], NDArray]:
        """A zero-argument callable returning q'' (N n,) of every agent for the current
        contents of the flat buffers ``q``, ``dq``, ``tau`` (N n,) (they are read at each
        call); with ``agents = (lo, hi)``, q'' ((hi - lo) n,) of agents lo..hi-1 only (one
        share of the network, when its arms are integrated by several processes).

        For the simulator's hot loop: the views into the buffers are made once, so a call
        is only the ABA calls (one per merged group) and, with several groups, a
        concatenation; each Python-level indirection costs about as much as the ABA of one
        small arm. With an environment term or torque limits, one compiled call first
        writes the torque the arms feel, clip(tau) + tau_env(q, q'), into a buffer of its
        own.
        """
        prepare = None
        if self.forces is not None or self.torque_limit is not None:
            applied = np.zeros_like(tau)
            limit = (np.full((self.N, self.n), np.inf) if self.torque_limit is None
                     else self.torque_limit)
            forces = self.forces if self.forces is not None else EnvironmentForces(
                self.models, self.environment)
            prepare = forces.bind(q, dq, tau, limit, applied)
            tau = applied
        groups = self.groups
        if agents is not None and tuple(agents) != (0, self.N):
            lo, hi = agents
            if not 0 <= lo < hi <= self.N:
                raise ValueError(f"agents {agents} is not a range of 0..{self.N}")
            if (lo, hi) not in self._shares:
                self._shares[lo, hi] = self._merge(lo, hi)
            groups = self._shares[lo, hi]
        if len(groups) == 1 and groups[0][2].nq == groups[0][2].nv:
            lo, hi, merged, merged_data, _ = groups[0]
            aba = partial(pin.aba, merged, merged_data, q[lo:hi], dq[lo:hi], tau[lo:hi],
                          *_CONVENTION)
            if prepare is None:
                return aba

            def with_environment() -> NDArray:
                prepare()
                return aba()

            return with_environment
        parts = [(model, data, neutral, q[lo:hi], dq[lo:hi], tau[lo:hi], model.nq != model.nv)
                 for lo, hi, model, data, neutral in groups]
        aba, integrate, concatenate = pin.aba, pin.integrate, np.concatenate

        def acceleration() -> NDArray:
            if prepare is not None:
                prepare()
            return concatenate([
                aba(m, d, integrate(m, nu, qg) if cont else qg, dqg, taug, *_CONVENTION)
                for m, d, nu, qg, dqg, taug, cont in parts])

        return acceleration

    def acceleration(self, q: NDArray, dq: NDArray, tau: NDArray) -> NDArray:
        """q'' of all agents, flat (N n,), from flat q, q', tau: one ABA call per merged
        group (a single call when N n <= MAX_MERGED_DOF)."""
        return self.bind(np.asarray(q, dtype=float), np.asarray(dq, dtype=float),
                         np.asarray(tau, dtype=float))()

    def acceleration_per_agent(self, q: NDArray, dq: NDArray, tau: NDArray) -> NDArray:
        """q'' (N, n) from (N, n) inputs, one ABA call per agent (reference path): the
        torque clipped in NumPy, friction added in NumPy, buoyancy and drag as Pinocchio
        external forces (:func:`~cdl_el.world.environment.pinocchio_external_forces`)."""
        env = self.environment
        out = []
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            u = np.asarray(tau[i], dtype=float)
            if self.torque_limit is not None:
                u = np.clip(u, -self.torque_limit[i], self.torque_limit[i])
            if env.joint_friction:
                u = u + friction_torque(m, dq[i])
            qi = self._config(i, q[i])
            if env.fluid:
                fext = pinocchio_external_forces(m, d, qi, dq[i], env)
                out.append(pin.aba(m, d, qi, dq[i], u, fext))
            else:
                out.append(pin.aba(m, d, qi, dq[i], u))
        return np.stack(out)

    def environment_torque(self, q: NDArray, dq: NDArray) -> NDArray | None:
        """tau_env (..., N, n) of samples (..., N, n) [N m], or None in a world without one
        (air or space, no friction)."""
        return None if self.forces is None else self.forces(q, dq)

    def mass_matrix(self, agent: int, q: NDArray) -> NDArray:
        """M_i(q) (n, n), symmetrised (CRBA fills only the upper triangle); agent is 0-based."""
        return symmetric(pin.crba(self.models[agent], self.datas[agent],
                                   self._config(agent, q)))

    def coriolis_matrix(self, agent: int, q: NDArray, dq: NDArray) -> NDArray:
        """C_i(q, q') with M' - 2C skew-symmetric."""
        return pin.computeCoriolisMatrix(self.models[agent], self.datas[agent],
                                         self._config(agent, q), dq).copy()

    def gravity(self, agent: int, q: NDArray) -> NDArray:
        return pin.computeGeneralizedGravity(self.models[agent], self.datas[agent],
                                             self._config(agent, q)).copy()

    def true_H(self, q: NDArray, dq: NDArray, dqr: NDArray, ddqr: NDArray,
               chunk: int = TRUE_H_CHUNK) -> NDArray:
        """H = M(q) qr'' + C(q, q') qr' + g(q) - tau_env(q, q') for samples (..., N, n);
        same shape out.

        Per merged group and sample, two Pinocchio calls serve every agent of the group:
        RNEA at zero velocity, M(q) qr'' + g(q), and the Coriolis matrix C(q, q'), whose
        product with qr' is then taken for a chunk of samples at once.
        """
        q, dq, dqr, ddqr = (np.asarray(a, dtype=float) for a in (q, dq, dqr, ddqr))
        shape = q.shape
        flat = [a.reshape(-1, self.N * self.n) for a in (q, dq, dqr, ddqr)]
        T = flat[0].shape[0]
        out = np.empty((T, self.N * self.n))
        for lo, hi, m, d, neutral in self.groups:
            nv = hi - lo
            continuous = m.nq != m.nv
            at_rest = np.zeros(nv)
            for t0 in range(0, T, chunk):
                t1 = min(T, t0 + chunk)
                C = np.empty((t1 - t0, nv, nv))
                for k in range(t1 - t0):
                    qg = flat[0][t0 + k, lo:hi]
                    if continuous:
                        qg = pin.integrate(m, neutral, qg)
                    # M qr'' + g, written into this sample's row of the output.
                    out[t0 + k, lo:hi] = pin.rnea(m, d, qg, at_rest, flat[3][t0 + k, lo:hi])
                    C[k] = pin.computeCoriolisMatrix(m, d, qg, flat[1][t0 + k, lo:hi])
                out[t0:t1, lo:hi] += (C @ flat[2][t0:t1, lo:hi, None])[..., 0]
        out = out.reshape(shape)
        env = self.environment_torque(q, dq)
        return out if env is None else out - env

    def inverse_dynamics_all(self, q: NDArray, dq: NDArray, ddq: NDArray) -> NDArray:
        """RNEA tau = M q'' + C q' + g - tau_env of every agent at the same samples (T, n)
        (e.g. the leader's orbit), (T, N, n): one Pinocchio call per merged group and
        sample, instead of one per agent and sample (:meth:`inverse_dynamics`)."""
        q, dq, ddq = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, dq, ddq))
        T, n = q.shape
        out = np.empty((T, self.N, n))
        for lo, hi, m, d, neutral in self.groups:
            a, b = lo // n, hi // n
            k = b - a
            continuous = m.nq != m.nv
            # Every agent of the group at the same sample: the samples repeated k times
            # along the joints, for all samples at once (np.tile per sample cost more than
            # the RNEA calls).
            qk, dqk, ddqk = (np.tile(v, (1, k)) for v in (q, dq, ddq))
            for t in range(T):
                qg = pin.integrate(m, neutral, qk[t]) if continuous else qk[t]
                out[t, a:b] = pin.rnea(m, d, qg, dqk[t], ddqk[t]).reshape(k, n)
        if self.forces is not None:
            shape = (T, self.N, n)
            out -= self.forces(np.broadcast_to(q[:, None, :], shape).copy(),
                               np.broadcast_to(dq[:, None, :], shape).copy())
        return out

    def inverse_dynamics(self, agent: int, q: NDArray, dq: NDArray, ddq: NDArray,
                         environment: bool = True) -> NDArray:
        """RNEA tau = M q'' + C q' + g - tau_env for samples (T, n) of one agent (0-based).

        ``environment = False`` gives the same arm (payload included) in air: the
        dynamics a learner that ignored the environment would have to match.
        """
        q, dq, ddq = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, dq, ddq))
        m, d = self.models[agent], self.datas[agent]
        if not environment and self.environment.preset == "space":
            m = pin.Model(m)
            m.gravity = self.robots[agent].model.gravity
            d = m.createData()
        tau = np.stack([pin.rnea(m, d, self._config(agent, q[t]), dq[t], ddq[t]).copy()
                        for t in range(len(q))])
        if environment and self.forces is not None:
            tau -= self.forces(q[:, None, :], dq[:, None, :],
                               slice(agent, agent + 1))[:, 0]
        return tau
