"""From a resolved config to the objects of one run (config -> robots/plant -> network ...).

Checks that need the robots loaded live here: A0 must be 2n x 2n for the robots' n,
one initial condition per agent, per-joint gains of length n.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cdl_el import config as config_mod
from cdl_el import design
from cdl_el.blas import one_blas_thread
from cdl_el.communication import Channel, build_channel, check_graph_events
from cdl_el.communication import settings as communication_settings
from cdl_el.config import AUTO
from cdl_el.errors import ConfigError, GraphError
from cdl_el.events import GRAPH_KINDS, event_steps
from cdl_el.graph import Graph, default_edges
from cdl_el.leader import Leader, default_harmonics, periodic_leader
from cdl_el.learner.features import pack_z
from cdl_el.learner.gains import Gains
from cdl_el.learner.rbf import LatticeRBF, TrajectoryRBF
from cdl_el.simulation.closed_loop import ClosedLoop
from cdl_el.simulation.shares import available_processes
from cdl_el.world.environment import Environment, SensorNoise
from cdl_el.world.heterogeneity import scale_urdf
from cdl_el.world.plant import Plant
from cdl_el.world.robots import (
    ROBOTS,
    Robot,
    load_urdf,
    load_urdf_text,
    parse_chain,
    robot_urdf_path,
)


@dataclass
class Scenario:
    """Everything one run needs, built and validated from a config."""

    config: dict[str, Any]
    robots: list[Robot]
    plant: Plant
    leader: Leader
    graph: Graph
    network: LatticeRBF | TrajectoryRBF
    gains: Gains
    q0: np.ndarray
    dq0: np.ndarray
    window: tuple[float, float]
    record_every: int

    @property
    def N(self) -> int:
        return self.plant.N

    @property
    def events(self) -> list[dict[str, Any]]:
        """The run's timeline (validated ``events``, in time order)."""
        return self.config["events"]

    def event_times(self) -> list[float]:
        """When each event takes effect [s]: its step times, t = step dt."""
        dt = self.config["simulation"]["dt"]
        return [k * dt for k in event_steps(self.events, dt)]

    def channel(self) -> Channel | None:
        """A fresh channel for one run (None: the paper's ideal network, no graph events)."""
        return build_channel(self.config, self.graph)

    def timeline(self, channel: Channel | None = None) -> list[tuple[int, Any]]:
        """The (step, action) pairs for :meth:`ClosedLoop.run`, with the world reset to its
        state at t = 0 first; graph events act on ``channel`` (that run's)."""
        self.world_at(-1.0)
        steps = event_steps(self.events, self.config["simulation"]["dt"])
        out = []
        for k, e in zip(steps, self.events, strict=True):
            if e["kind"] in GRAPH_KINDS:
                if channel is None:
                    raise ValueError("graph events need the run's channel")
                out.append((k, partial(_apply_graph_event, channel, e)))
            else:
                out.append((k, partial(self._apply, e)))
        return out

    def world_at(self, t: float) -> None:
        """Put the world (the plant) in its state at time t: every event that took effect at
        or before t applied, none after (for the evaluation of records and models)."""
        for agent in range(self.N):
            self.plant.set_payload(agent, 0.0)
        for when, event in zip(self.event_times(), self.events, strict=True):
            if when <= t + 1e-12:
                self._apply(event)

    def _apply(self, event: dict[str, Any]) -> None:
        if event["kind"] in GRAPH_KINDS:
            return  # the network, not the world: applied to the run's channel
        if event["kind"] == "payload":
            agents = range(self.N) if event["agent"] is None else [event["agent"] - 1]
            for agent in agents:
                self.plant.set_payload(agent, event["mass"])
        else:  # pragma: no cover - validate_events admits only known kinds
            raise AssertionError(event["kind"])

    @property
    def n(self) -> int:
        return self.plant.n

    @property
    def environment(self) -> Environment:
        return self.plant.environment

    def sensor_noise(self) -> SensorNoise | None:
        """A fresh draw of the run's sensor errors (None without noise): the same sequence
        for every run of this config and seed."""
        env = self.environment
        if not env.noisy:
            return None
        return SensorNoise(self.N, self.n, env.noise_q, env.noise_dq,
                           self.config["simulation"]["seed"])

    def processes(self) -> int:
        """How many processes integrate the arms (``simulation.processes``; "auto": one per
        CPU this process may use, :func:`cdl_el.simulation.shares.available_processes`), at
        most one per agent. The numbers do not depend on it beyond round-off."""
        wanted = self.config["simulation"]["processes"]
        available = available_processes()
        return min(self.N, available if wanted == AUTO else min(int(wanted), available))

    def closed_loop(self, W0: list[np.ndarray] | np.ndarray | None = None, adapt: bool = True,
                    centers0: list[np.ndarray] | None = None) -> ClosedLoop:
        chihat0 = None
        if self.config["estimator"]["initial"] == "own_position":
            # Each agent starts believing the leader is where the agent itself is (local
            # information only); Ahat_i(0) = 0 as in the paper.
            chihat0 = np.zeros((self.N, 2 * self.n))
            chihat0[:, : self.n] = self.q0
        return ClosedLoop(self.plant, self.leader, self.graph, self.network, self.gains,
                          self.q0, self.dq0, W0=W0, adapt=adapt, centers0=centers0,
                          chihat0=chihat0)


def _apply_graph_event(channel: Channel, event: dict[str, Any]) -> None:
    kind = event["kind"]
    if kind in ("link_down", "link_up"):
        channel.link(*event["edge"], up=kind == "link_up")
    else:
        channel.agent(event["agent"], up=kind == "agent_up")


def _graph(cfg: dict[str, Any], N: int) -> Graph:
    """The graph: ``graph.edges`` (default topology if none), or, with a schedule, the union
    of its edge sets (it replaces ``graph.edges``, which the resolved config then lists),
    which must contain a spanning tree rooted at the leader."""
    g = cfg["graph"]
    if g["schedule"] is None:
        if g["edges"] is None:
            g["edges"] = [list(e) for e in default_edges(N)]
        return Graph(N, g["edges"])
    union: dict[tuple[int, int], float] = {}
    for k, item in enumerate(g["schedule"]):
        for j, (src, dst, w) in enumerate(item["edges"]):
            key = (int(src), int(dst))
            if key in union and union[key] != w:
                raise ConfigError(f"graph.schedule[{k}].edges[{j}]", f"edge {src} -> {dst} has "
                                                                     f"weight {w:g} here and "
                                                                     f"{union[key]:g} in an "
                                                                     "earlier set")
            for node in key:
                if not 0 <= node <= N:
                    raise ConfigError(f"graph.schedule[{k}].edges[{j}]", f"names node {node}, "
                                                                         f"but nodes are 0 "
                                                                         f"(leader) to {N}")
            union[key] = w
    g["edges"] = [[s, t, w] for (s, t), w in union.items()]
    try:
        return Graph(N, g["edges"])
    except GraphError as exc:
        raise ConfigError("graph.schedule", "the union of its edge sets has no spanning tree "
                                            f"rooted at the leader: {exc}") from None


def _per_agent(key: str, value: Any, N: int, n: int, default: Any = 0.0) -> np.ndarray:
    if value is None:
        return np.tile(np.broadcast_to(np.asarray(default, dtype=float), (n,)), (N, 1))
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1:
        if arr.shape != (n,):
            raise ConfigError(key, f"must have {n} entries (one per joint), got {arr.shape[0]}")
        return np.tile(arr, (N, 1))
    if arr.shape != (N, n):
        raise ConfigError(key, f"must be one row of {n} joint values per agent ({N} x {n}), "
                               f"got {arr.shape[0]} x {arr.shape[1]}")
    return arr


def _per_joint(key: str, value: Any, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(size, float(arr))
    if arr.shape != (size,):
        raise ConfigError(key, f"must be a number or a list of {size} numbers, got {arr.size}")
    return arr


#: Largest memory a run may plan to hold (state, buffers, records) [bytes].
MEMORY_BUDGET = 8 * 2**30


def _check_memory(N: int, n: int, network: LatticeRBF | TrajectoryRBF, graph: Graph,
                  duration: float, dt: float, record_every: int) -> None:
    """Refuse, before any work, a run whose arrays would not fit in memory: the simulator's
    workspace (:func:`cdl_el.learner.kernels.workspace_sizes`), the result's copies of the
    weights, and the records twice (the result, then the evaluation)."""
    from cdl_el.learner.kernels import LEADER_ROWS, workspace_bytes, workspace_sizes

    P = network.num_neurons
    lattice = network.kind == "lattice"
    sizes = workspace_sizes(
        N, n, P, lattice=lattice, grid_size=network.grid.size if lattice else 2 * n,
        pmax=1 if lattice else network.max_neurons, edges=len(graph.edges),
        n_rec=int(round(duration / dt)) // record_every + 1, leader_rows=LEADER_ROWS)
    state, records = workspace_bytes(sizes)
    state += 2 * 8 * N * n * P  # W_final and W_bar of the result
    records *= 2
    if state > MEMORY_BUDGET:
        raise ConfigError("network.nodes", f"the network has {P} neurons per agent, "
                                           f"{state / 2**30:.1f} GiB of state for {N} agents; "
                                           "use fewer network.nodes")
    if records > MEMORY_BUDGET:
        raise ConfigError("simulation.record_rate", f"recording {duration:g} s at this rate "
                                                    f"needs {records / 2**30:.1f} GiB; lower "
                                                    "simulation.record_rate or the duration")


def _floor2(x: float) -> float:
    """x rounded down to two significant digits (a bound the user can copy safely)."""
    e = np.floor(np.log10(x)) - 1
    return float(np.floor(x / 10**e) * 10**e)


def _check_step_size(plant: Plant, K: NDArray, q0: NDArray, dt: float, q_orbit: NDArray,
                     nominal: list[Robot], record_period: float, duration: float) -> None:
    """Refuse a step the feedback alone makes numerically unstable, with fixes that work.

    Near the reference the filtered error obeys M r' ~ -K r, whose fastest mode decays at
    the largest eigenvalue a of M^-1 K (that of K^1/2 M^-1 K^1/2); RK4 then needs
    dt a <= 2.785. Light links (a wrist) with the gains of a heavy arm exceed it, and the
    run would blow up within milliseconds. Every agent is checked at its initial pose and
    the worst is named. The fixes are computed over every agent and the nominal arms on the
    leader's orbit, with the design's margin (:mod:`cdl_el.design`): per-joint K that
    softens only the stiffest joints, or a step that is a whole divisor of the record period
    and of the duration. This is the simulator's check, on the true plant: the controller
    never sees M.
    """
    if np.any(K < 0):
        return  # a destabilising gain is the user's experiment; the run reports divergence
    M_inv = []
    worst = (0.0, 0)
    for i, robot in enumerate(plant.robots):
        M = plant.mass_matrix(i, q0[i])
        design.require_inertia(robot, M, f"for agent {i + 1} at the initial pose")
        M_inv.append(np.linalg.inv(M))
        rate = design.feedback_rate(K, M_inv[-1][None])
        if rate > worst[0]:
            worst = (rate, i)
    rate, i = worst
    if rate * dt <= design.RK4_REAL_AXIS_LIMIT:
        return
    robot = plant.robots[i]
    poses = design.orbit_poses(q_orbit)
    stack = np.concatenate([np.asarray(M_inv)] + [
        np.linalg.inv(design.mass_matrices(r, poses)) for r in nominal])
    # The stiffest joints: their own rates K_j (M^-1)_jj, fastest first.
    own = K * np.diag(M_inv[i])
    order = [int(j) for j in np.argsort(-own)]
    stiff = [j for j in order if own[j] * dt > 0.5 * design.RK4_REAL_AXIS_LIMIT] or order[:1]
    names = ", ".join(f"'{robot.joint_names[j]}'" for j in stiff)
    soft = design.soften_gains(K, stack, design.RK4_DESIGN_MARGIN / dt)
    fixed = ", ".join(f"{_floor2(k) if k < K[j] else float(K[j]):g}" for j, k in enumerate(soft))
    fixes = f"--set 'controller.K=[{fixed}]'"
    steps = [h for h in design.step_candidates(record_period)
             if h * design.feedback_rate(K, stack) <= design.RK4_DESIGN_MARGIN
             and abs(duration / h - round(duration / h)) <= 1e-6 * duration / h]
    if steps:
        fixes += f" (softens those joints only), or --set simulation.dt={steps[0]:g}"
    raise ConfigError(
        "simulation.dt",
        f"dt = {dt:g} s is too large for the feedback gains: agent {i + 1} ({robot.name}), "
        f"the worst of {plant.N}, has a feedback mode (M^-1 K at the initial pose) of rate "
        f"{rate:.3g} 1/s and RK4 needs dt <= {_floor2(design.RK4_REAL_AXIS_LIMIT / rate):g} "
        f"s (stiffest joints: {names}); fix: {fixes}")


def _load_robots(cfg: dict[str, Any]) -> tuple[list[Robot], list[tuple[float, ...] | None],
                                               list[Robot]]:
    """One Robot per agent, varied by robots.heterogeneity/payload with simulation.seed, the
    ready poses, and the distinct nominal arms (as given, for the design step)."""
    rc = cfg["robots"]
    N = rc["agents"]
    if rc["urdf"] is not None:
        sources = [("urdf", p) for p in rc["urdf"]]
    else:
        sources = [("name", n) for n in rc["name"]]
    sources = sources * N if len(sources) == 1 else sources
    base: dict[tuple[str, str], Robot] = {}
    for src in sources:
        if src not in base:
            path = Path(src[1]) if src[0] == "urdf" else robot_urdf_path(src[1])
            chain = parse_chain(rc["chain"]) if rc["chain"] is not None else (
                ROBOTS[src[1]].chain if src[0] == "name" else None)
            base[src] = load_urdf(path, lock=rc["lock_pattern"] or None,
                                  lock_values=rc["lock"], chain=chain)
    vary = rc["heterogeneity"] > 0 or rc["payload"] > 0
    rng = np.random.default_rng(cfg["simulation"]["seed"])
    robots, ready = [], []
    for src in sources:
        robot = base[src]
        ready.append(ROBOTS[src[1]].ready if src[0] == "name" else None)
        if vary:
            text, params = scale_urdf(robot.urdf_text, rc["heterogeneity"], rc["payload"], rng)
            # The base text already has its locked joints fixed.
            locked = robot.locked
            robot = load_urdf_text(text, str(robot.source), robot.source, lock=None,
                                   package_dirs=robot.package_dirs)
            robot.locked = locked
            robot.parameters.update(params)
        robots.append(robot)
    return robots, ready, list(base.values())


def _leader(cfg: dict[str, Any], robot: Robot, ready: tuple[float, ...] | None,
            n: int) -> Leader:
    lc = cfg["leader"]
    if lc["A0"] is not None:
        A0 = np.asarray(lc["A0"], dtype=float)
        if A0.shape != (2 * n, 2 * n):
            raise ConfigError("leader.A0", f"must be 2n x 2n = {2 * n} x {2 * n} for robots "
                                           f"with n = {n} joints, got {A0.shape[0]} x "
                                           f"{A0.shape[1]}")
        if len(lc["chi0"]) != 2 * n:
            raise ConfigError("leader.chi0", f"must have 2n = {2 * n} entries, got "
                                             f"{len(lc['chi0'])}")
        return _shifted(Leader(A0, lc["chi0"]), lc["time_offset"])
    nominal = (robot.nominal(ready) if lc["nominal"] == "ready"
               else _per_joint("leader.nominal", lc["nominal"], n))
    auto_amplitude = lc["amplitude"] == AUTO
    if lc["frequency"] == AUTO:
        lc["frequency"] = design.FREQUENCY
    amplitude = _per_joint("leader.amplitude", design.AMPLITUDE if auto_amplitude
                           else lc["amplitude"], n)
    if lc["harmonics"] is None:
        harmonics = default_harmonics(n).astype(float)
        amplitude = amplitude / harmonics  # the same velocity amplitude on every joint
    else:
        harmonics = _per_joint("leader.harmonics", lc["harmonics"], n)
    phase = None if lc["phase"] is None else _per_joint("leader.phase", lc["phase"], n)
    lo, hi = robot.angle_limits()
    room = np.minimum(nominal - lo, hi - nominal)
    if np.any(room <= 0):
        bad = int(np.argmin(room))
        raise ConfigError("leader.nominal", f"joint {bad + 1} ({robot.joint_names[bad]}) is "
                                            f"at or beyond its limits [{lo[bad]:g}, "
                                            f"{hi[bad]:g}]")
    amplitude = np.minimum(amplitude, 0.8 * room)  # stay inside the joint limits
    if auto_amplitude:  # and below half the URDF's speed limits
        amplitude = design.leader_amplitude(robot, amplitude, lc["frequency"], harmonics)
    A0, chi0 = periodic_leader(nominal, amplitude, lc["frequency"], harmonics, phase)
    lc["nominal"], lc["amplitude"] = nominal.tolist(), amplitude.tolist()
    lc["harmonics"] = [int(h) for h in harmonics]
    return _shifted(Leader(A0, chi0), lc["time_offset"])


def _shifted(leader: Leader, t0: float) -> Leader:
    """The same leader started t0 seconds into its motion: chi0(0) <- expm(A0 t0) chi0(0)
    (the same orbit from another phase, e.g. to reuse a learned model after a restart)."""
    return leader if t0 == 0 else Leader(leader.A0, leader.state(t0))


def _orbit(leader: Leader, samples: int = 720) -> tuple[NDArray, NDArray, NDArray]:
    """The leader's reference (q, dq, ddq), each (samples, n), over one slowest period (or
    20 s if it is not periodic)."""
    T = leader.slowest_period if np.isfinite(leader.slowest_period) else 20.0
    return leader.reference(leader.state(np.linspace(0.0, T, samples)))


def _pack_orbit(orbit: tuple[NDArray, NDArray, NDArray]) -> NDArray:
    """(samples, 2n) network inputs Z = (q, dq) of the orbit."""
    return pack_z(orbit[0], orbit[1])


def _network(cfg: dict[str, Any], orbit: tuple[NDArray, NDArray, NDArray],
             n: int) -> LatticeRBF | TrajectoryRBF:
    nc = cfg["network"]
    dim = 2 * n
    kind = nc["type"]
    if kind == "auto":
        # A full lattice while it fits the per-agent neuron budget (the paper's 256 for
        # 2 DOF); beyond, centres along the path.
        kind = "lattice" if nc["nodes"] ** dim <= nc["max_neurons"] else "trajectory"
        nc["type"] = kind
    Z = _pack_orbit(orbit)
    if nc["spacing"] == AUTO:
        nc["spacing"] = design.SPACING
    if nc["width"] == AUTO:
        nc["width"] = design.WIDTH
    if kind == "lattice":
        lo, hi = Z.min(axis=0), Z.max(axis=0)
        pad = nc["margin"] * np.maximum(hi - lo, 1e-3) + 1e-3
        lower = lo - pad if nc["lower"] == "orbit" else _per_joint("network.lower",
                                                                   nc["lower"], dim)
        upper = hi + pad if nc["upper"] == "orbit" else _per_joint("network.upper",
                                                                   nc["upper"], dim)
        # Width "auto": the lattice spacing per dimension (the paper's 0.8 on 4 nodes over
        # [-1.2, 1.2]), so neighbouring Gaussians overlap the same way on every axis.
        eta = ((np.asarray(upper, float) - np.asarray(lower, float)) / (nc["nodes"] - 1)
               if nc["eta"] == AUTO else _per_joint("network.eta", nc["eta"], dim))
        net = LatticeRBF(dim, nc["nodes"], lower, upper, eta)
        nc["lower"], nc["upper"], nc["eta"] = (net.lower.tolist(), net.upper.tolist(),
                                               net.eta.tolist())
        return net
    if nc["scale"] == "orbit":
        half = 0.5 * (Z.max(axis=0) - Z.min(axis=0))
        s_q, s_dq = max(half[:n].max(), 1e-3), max(half[n:].max(), 1e-3)
        scale = np.r_[np.full(n, s_q), np.full(n, s_dq)]
        nc["scale"] = scale.tolist()
    else:
        scale = _per_joint("network.scale", nc["scale"], dim)
    return TrajectoryRBF(dim, scale, nc["width"], nc["spacing"], nc["max_neurons"],
                         nc["cutoff"])


def _resolve_gains(cfg: dict[str, Any], nominal: list[Robot], leader: Leader,
                   orbit: tuple[NDArray, NDArray, NDArray],
                   network: LatticeRBF | TrajectoryRBF, n: int) -> Gains:
    """Layer-1 and layer-2 gains: explicit values win, "auto" ones are designed from the
    nominal arms (:mod:`cdl_el.design`); the resolved values are written back into cfg."""
    c, sim = cfg["controller"], cfg["simulation"]
    auto = {k for k in ("K", "lambda", "Gamma", "sigma") if c[k] == AUTO}
    if sim["dt"] == AUTO or auto:
        Z = _pack_orbit(orbit)
        K, dt, _ = design.design_feedback(nominal, orbit, 1.0 / sim["record_rate"])
        if c["K"] == AUTO:
            c["K"] = _rounded(K)
        if sim["dt"] == AUTO:
            sim["dt"] = dt
            config_mod.check_timing(cfg)
        K = _per_joint("controller.K", c["K"], n)
        if c["lambda"] == AUTO:
            c["lambda"] = design.design_lambda()
        if "Gamma" in auto or "sigma" in auto:
            Gamma, sigma = design.design_adaptation(K, design.mean_feature_norm2(network, Z))
            if c["Gamma"] == AUTO:
                c["Gamma"] = _rounded(Gamma)
            if c["sigma"] == AUTO:
                c["sigma"] = _rounded(sigma)
    if c["reference_velocity"] == "xhat2" and not np.allclose(
            leader.A0[:n], np.hstack([np.zeros((n, n)), np.eye(n)])):
        raise ConfigError("controller.reference_velocity", "'xhat2' needs a leader whose "
                                                           "x02 = x01' (A0 = [[0, I], ...]); "
                                                           "use 'estimator_derivative'")
    if cfg["estimator"]["initial"] == AUTO:
        # Each agent starts believing the leader is where it stands: no violent start
        # towards a zero estimate (SPEC section 9).
        cfg["estimator"]["initial"] = "own_position"
    return Gains(
        beta1=cfg["estimator"]["beta1"], beta2=cfg["estimator"]["beta2"], lam=c["lambda"],
        K=_per_joint("controller.K", c["K"], n),
        Gamma=_per_joint("controller.Gamma", c["Gamma"], n),
        sigma=_per_joint("controller.sigma", c["sigma"], n),
        use_xhat2=c["reference_velocity"] == "xhat2",
    )


def _torque_limit(value: Any, robots: list[Robot]) -> NDArray | None:
    """``controller.torque_limit`` as (N, n) [N m] (inf: unlimited), or None (off).

    "urdf" takes each joint's ``<limit effort>``; a joint whose URDF gives none (0, or no
    limit tag) stays unlimited, and if none has one the key is refused.
    """
    if value == "none":
        return None
    n = robots[0].dof
    if value == "urdf":
        limits = np.array([np.asarray(r.model.effortLimit, dtype=float) for r in robots])
        limits[~(limits > 0) | ~np.isfinite(limits)] = np.inf
        if not np.isfinite(limits).any():
            raise ConfigError("controller.torque_limit", f"'urdf': {robots[0].name}'s URDF "
                                                         "gives no effort limits; give them "
                                                         "in N m, e.g. controller."
                                                         f"torque_limit = {[50.0] * n}")
        return limits
    return np.tile(_per_joint("controller.torque_limit", value, n), (len(robots), 1))


def _rounded(x: NDArray) -> list[float]:
    """Designed values to 4 significant digits: config.toml stays readable, and the run uses
    exactly what it records."""
    return [float(f"{v:.4g}") for v in np.asarray(x, dtype=float)]


@one_blas_thread
def build(cfg: dict[str, Any]) -> Scenario:
    """Load the robots and build leader, graph, network and gains (with one BLAS thread:
    :data:`cdl_el.blas.one_blas_thread`).

    ``cfg`` is not modified: the scenario holds a resolved copy (every default and every
    "auto" value filled in), which is what a run records in config.toml.
    """
    cfg = copy.deepcopy(cfg)
    N = cfg["robots"]["agents"]
    robots, ready, nominal = _load_robots(cfg)
    plant = Plant(robots, Environment.from_config(cfg["environment"]),
                  _torque_limit(cfg["controller"]["torque_limit"], robots))
    n = plant.n
    leader = _leader(cfg, robots[0], ready[0], n)
    graph = _graph(cfg, N)
    check_graph_events(cfg["events"], graph)
    orbit = _orbit(leader)  # the leader's reference over a period, for every design step
    network = _network(cfg, orbit, n)
    gains = _resolve_gains(cfg, nominal, leader, orbit, network, n)
    q_start = leader.reference(leader.chi0)[0]
    q0 = _per_agent("initial.q", cfg["initial"]["q"], N, n, default=q_start)
    dq0 = _per_agent("initial.dq", cfg["initial"]["dq"], N, n)
    cfg["initial"]["q"], cfg["initial"]["dq"] = q0.tolist(), dq0.tolist()
    sim = cfg["simulation"]
    duration = sim["duration"]
    win = cfg["learning"]["window"]
    window = config_mod.learning_window(win, duration)
    cfg["learning"]["window"] = list(window)
    record_every = int(round(1.0 / (sim["record_rate"] * sim["dt"])))
    _check_memory(N, n, network, graph, duration, sim["dt"], record_every)
    communication_settings(cfg, graph)  # the schedule's dwell times in whole steps
    _check_step_size(plant, gains.K, q0, sim["dt"], orbit[0], nominal,
                     1.0 / sim["record_rate"], duration)
    return Scenario(cfg, robots, plant, leader, graph, network, gains, q0, dq0, window,
                    record_every)


__all__ = ["Scenario", "build"]
