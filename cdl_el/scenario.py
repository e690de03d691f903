"""From a resolved config to the objects of one run (config -> robots/plant -> network ...).

Checks that need the robots loaded live here: A0 must be 2n x 2n for the robots' n,
one initial condition per agent, per-joint gains of length n.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, LeaderError, RobotError
from .graph import Graph, default_edges
from .leader import Leader
from .plant import Plant
from .rbf import LatticeRBF
from .robots import Robot, load_urdf
from .simulator import ClosedLoop, Gains


@dataclass
class Scenario:
    """Everything one run needs, built and validated from a config."""

    config: dict[str, Any]
    robots: list[Robot]
    plant: Plant
    leader: Leader
    graph: Graph
    network: LatticeRBF
    gains: Gains
    q0: np.ndarray
    dq0: np.ndarray
    window: tuple[float, float]
    record_every: int

    @property
    def N(self) -> int:
        return self.plant.N

    @property
    def n(self) -> int:
        return self.plant.n

    def closed_loop(self, W0: np.ndarray | None = None, adapt: bool = True) -> ClosedLoop:
        return ClosedLoop(self.plant, self.leader, self.graph, self.network, self.gains,
                          self.q0, self.dq0, W0=W0, adapt=adapt)


def _per_agent(key: str, value: Any, N: int, n: int, default: float = 0.0) -> np.ndarray:
    if value is None:
        return np.full((N, n), default)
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


def _check_memory(N: int, n: int, P: int, duration: float, dt: float, record_every: int) -> None:
    """Refuse, before any work, a run whose arrays would not fit in memory."""
    state = N * (2 * n + 2 * n + 4 * n * n + P * n) * 8 * 7  # x, stage buffers, W sum
    records = (duration / dt / record_every + 1) * N * (10 * n + 2) * 8 * 2  # + evaluation
    if state > MEMORY_BUDGET:
        raise ConfigError("network.nodes", f"the network has {P} neurons per agent, "
                                           f"{state / 2**30:.1f} GiB of state for {N} agents; "
                                           "use fewer network.nodes")
    if records > MEMORY_BUDGET:
        raise ConfigError("simulation.record_rate", f"recording {duration:g} s at this rate "
                                                    f"needs {records / 2**30:.1f} GiB; lower "
                                                    "simulation.record_rate or the duration")


def build(cfg: dict[str, Any]) -> Scenario:
    """Load the robots and build leader, graph, network and gains; fills defaults into cfg."""
    N = cfg["robots"]["agents"]
    urdfs = cfg["robots"]["urdf"]
    paths = urdfs * N if len(urdfs) == 1 else urdfs
    cache: dict[str, Robot] = {}
    robots = []
    for p in paths:
        if p not in cache:
            cache[p] = load_urdf(p)
        robots.append(cache[p])
    plant = Plant(robots)
    n = plant.n
    A0 = np.asarray(cfg["leader"]["A0"], dtype=float)
    if A0.shape != (2 * n, 2 * n):
        raise ConfigError("leader.A0", f"must be 2n x 2n = {2 * n} x {2 * n} for robots with "
                                       f"n = {n} joints, got {A0.shape[0]} x {A0.shape[1]}")
    if len(cfg["leader"]["chi0"]) != 2 * n:
        raise ConfigError("leader.chi0", f"must have 2n = {2 * n} entries, got "
                                         f"{len(cfg['leader']['chi0'])}")
    leader = Leader(A0, cfg["leader"]["chi0"])
    if cfg["graph"]["edges"] is None:
        cfg["graph"]["edges"] = [list(e) for e in default_edges(N)]
    graph = Graph(N, cfg["graph"]["edges"])
    net_cfg = cfg["network"]
    dim = 2 * n
    network = LatticeRBF(
        dim, net_cfg["nodes"],
        _per_joint("network.lower", net_cfg["lower"], dim),
        _per_joint("network.upper", net_cfg["upper"], dim),
        _per_joint("network.eta", net_cfg["eta"], dim),
    )
    c = cfg["controller"]
    gains = Gains(
        beta1=cfg["estimator"]["beta1"], beta2=cfg["estimator"]["beta2"], lam=c["lambda"],
        K=_per_joint("controller.K", c["K"], n), Gamma=c["Gamma"], sigma=c["sigma"],
        use_xhat2=c["reference_velocity"] == "xhat2",
    )
    q0 = _per_agent("initial.q", cfg["initial"]["q"], N, n)
    dq0 = _per_agent("initial.dq", cfg["initial"]["dq"], N, n)
    cfg["initial"]["q"], cfg["initial"]["dq"] = q0.tolist(), dq0.tolist()
    sim = cfg["simulation"]
    duration = sim["duration"]
    win = cfg["learning"]["window"]
    window = (2.0 * duration / 3.0, duration) if win is None else (win[0], win[1])
    cfg["learning"]["window"] = list(window)
    record_every = int(round(1.0 / (sim["record_rate"] * sim["dt"])))
    _check_memory(N, n, network.num_neurons, duration, sim["dt"], record_every)
    return Scenario(cfg, robots, plant, leader, graph, network, gains, q0, dq0, window,
                    record_every)


__all__ = ["ConfigError", "LeaderError", "RobotError", "Scenario", "build"]
