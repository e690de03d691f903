"""Layer 1's messages over an imperfect network (SPEC section 8).

The estimator of SPEC section 3 assumes every agent reads its in-neighbours' states
continuously. Here the graph's edges (:class:`~cdl_el.graph.Graph`, CSR in-edge order
``e``) carry messages:

* ``graph.period = h > 0`` [s]: every h (a whole number of steps) each edge j -> i that is
  up delivers (chihat_j, Ahat_j) (the leader's: chi0, A0) with probability
  1 - ``graph.loss``, independently per edge and exchange (seeded). The receiver holds the
  last delivery: ``"predict"`` propagates it with its own estimate,
  d/dt chihat_j|held = Ahat_i chihat_j|held, ``"zero_order"`` keeps it constant. A held value
  older than ``graph.timeout`` is absent: that edge's term drops out of the law until the
  next delivery. ``h = 0`` is the paper's continuous estimator.
* The topology changes over time: ``graph.schedule`` cycles through edge sets with dwell
  times (switching topologies); ``link_down`` / ``link_up`` events take an edge out / back;
  ``agent_down`` / ``agent_up`` stop / resume everything an agent sends. An edge is *up*
  when its schedule set is current, it is not down, and its source is not down.

This module is the channel, not the estimator: it decides per step which edges are up and
which deliver, and the kernels (:mod:`cdl_el.learner.kernels`, reading only those masks)
apply the law. It also keeps, for the report, each agent's *freshest leader information*:
tau_i(t), the latest leader time whose state can have reached agent i by time t along the
edges that were up (delivered), propagated as tau_i = max(tau_i, tau_j) over each
(delivering) edge j -> i, tau_0(t) = t. An agent whose tau stops advancing has lost the
leader; ``t - tau_i`` is the age of what it knows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cdl_el.errors import ConfigError
from cdl_el.graph import Graph

#: The sender-loss stream of a run's seed (distinct from heterogeneity and sensor noise).
LOSS_STREAM = 11


@dataclass
class CommunicationSettings:
    """The resolved ``graph`` keys of SPEC 8, in steps."""

    period_steps: int  # 0: continuous
    loss: float
    predict: bool
    timeout_steps: int
    schedule: list[tuple[NDArray, int]]  # (edge mask (E,), dwell in steps), cycled
    seed: int
    dt: float

    @property
    def ideal(self) -> bool:
        """The paper's estimator: continuous, every edge always up (the kernels' fast path
        when no event changes the graph either)."""
        return self.period_steps == 0 and not self.schedule


def settings(cfg: dict[str, Any], graph: Graph) -> CommunicationSettings:
    """From a resolved config and its graph (the schedule's sets as masks over its edges)."""
    g, sim = cfg["graph"], cfg["simulation"]
    dt = sim["dt"]
    sched = []
    for k, item in enumerate(g["schedule"] or []):
        mask = np.zeros(len(graph.in_src), dtype=bool)
        for edge in item["edges"]:
            mask[graph.in_edge(int(edge[0]), int(edge[1]))] = True
        dwell = int(round(item["dwell"] / dt))
        if dwell < 1 or abs(dwell * dt - item["dwell"]) > 1e-9 * max(1.0, item["dwell"]):
            raise ConfigError(f"graph.schedule[{k}].dwell", f"{item['dwell']:g} s is not a "
                                                            f"whole number of steps dt = "
                                                            f"{dt:g} s")
        sched.append((mask, dwell))
    return CommunicationSettings(
        period_steps=int(round(g["period"] / dt)), loss=float(g["loss"]),
        predict=g["hold"] == "predict", timeout_steps=int(np.floor(g["timeout"] / dt + 1e-9)),
        schedule=sched, seed=int(sim["seed"]), dt=dt)


@dataclass
class Channel:
    """The network's state during one run: which edges are up, which deliver, and the
    freshest leader information of each agent.

    Args:
        graph: The graph (the union of a schedule's sets).
        config: :func:`settings`.
    """

    graph: Graph
    config: CommunicationSettings
    links_down: set[int] = field(default_factory=set)
    agents_down: set[int] = field(default_factory=set)
    #: The current step (set by the simulation loop; events apply at it).
    now: int = 0

    def __post_init__(self) -> None:
        E = len(self.graph.in_src)
        self.E = E
        self.rng = np.random.default_rng(np.random.SeedSequence([self.config.seed,
                                                                  LOSS_STREAM]))
        self.up = np.ones(E, dtype=bool)
        self.changed = True
        N = self.graph.num_agents
        # tau over nodes 0..N; inf: "live" (connected to the leader right now, continuous).
        self.tau = np.full(N + 1, -np.inf)
        self.tau[0] = np.inf
        self._cycle = sum(d for _, d in self.config.schedule)
        #: per agent, the intervals [lost, regained] (regained None: to the end) during
        #: which the graph of up edges had no path from the leader to it
        self.outages: list[list[list[float | None]]] = [[] for _ in range(N)]
        #: (time, up mask) at every change of the topology
        self.up_log: list[tuple[float, NDArray]] = []

    # --- the topology --------------------------------------------------------------------

    def _schedule_mask(self, step: int) -> NDArray | None:
        if not self.config.schedule:
            return None
        k = step % self._cycle
        for mask, dwell in self.config.schedule:
            if k < dwell:
                return mask
            k -= dwell
        raise AssertionError  # pragma: no cover

    def begin_step(self, step: int) -> None:
        """The loop is at ``step``: events apply now, and a schedule set that starts now
        takes over (called before the step's timeline actions)."""
        self.now = step
        if self.schedule_switches(step):
            self.update(step)

    def schedule_switches(self, step: int) -> bool:
        """A schedule set starts at this step."""
        if not self.config.schedule:
            return False
        k, acc = step % self._cycle, 0
        for _, dwell in self.config.schedule:
            if k == acc:
                return True
            acc += dwell
        return False

    def update(self, step: int) -> None:
        """Recompute which edges are up at this step (schedule, links, agents)."""
        up = np.ones(self.E, dtype=bool)
        mask = self._schedule_mask(step)
        if mask is not None:
            up &= mask
        for e in self.links_down:
            up[e] = False
        if self.agents_down:
            up &= ~np.isin(self.graph.in_src, list(self.agents_down))
        t = step * self.config.dt
        self.up = up
        self.changed = True
        if self.up_log and self.up_log[-1][0] == t:
            self.up_log[-1] = (t, up.copy())
        else:
            self.up_log.append((t, up.copy()))
        reach = self.reachable()
        self._log_outages(t, reach)
        if self.config.period_steps == 0:
            self._propagate_continuous(t, reach)

    def reachable(self, up: NDArray | None = None) -> NDArray:
        """Nodes 0..N with a path from the leader over the edges up now (or in ``up``)."""
        return self.graph.reachable(self.up if up is None else up)

    def _log_outages(self, t: float, reach: NDArray) -> None:
        for i, ok in enumerate(reach[1:]):
            spans = self.outages[i]
            lost = bool(spans) and spans[-1][1] is None
            if not ok and not lost:
                spans.append([t, None])
            elif ok and lost:
                spans[-1][1] = t

    def link(self, source: int, target: int, up: bool) -> None:
        """The edge source -> target goes down / comes back up now."""
        e = self.graph.in_edge(source, target)
        if e is None:
            raise KeyError((source, target))
        (self.links_down.discard if up else self.links_down.add)(e)
        self.update(self.now)

    def agent(self, agent: int, up: bool) -> None:
        """Agent ``agent`` (1-based) stops / resumes sending now."""
        (self.agents_down.discard if up else self.agents_down.add)(agent)
        self.update(self.now)

    # --- deliveries ----------------------------------------------------------------------
    def exchange_now(self, step: int) -> bool:
        p = self.config.period_steps
        return p > 0 and step % p == 0

    def deliveries(self, step: int) -> NDArray:
        """At an exchange: which edges deliver (up, and not lost), drawn from the run's
        loss stream (one draw per edge and exchange, up or not, so the draws do not depend
        on the topology). Also advances the freshest-information record."""
        draw = self.rng.random(self.E)
        deliver = self.up & (draw >= self.config.loss)
        t = step * self.config.dt
        old = self.tau.copy()
        old[0] = t
        src, dst = self.graph.in_src[deliver], self.graph.in_dst[deliver]
        np.maximum.at(self.tau, dst, old[src])
        self.tau[0] = np.inf
        return deliver

    # --- freshest leader information (continuous messages) -------------------------------
    def _freeze(self, t: float) -> None:
        """Live agents (tau = inf) hold the leader's state of time t."""
        live = np.isinf(self.tau[1:]) & (self.tau[1:] > 0)
        self.tau[1:][live] = t

    def _propagate_continuous(self, t: float, reach: NDArray) -> None:
        """At time t the up edges changed: live agents hold the leader's state of t; those
        ``reach`` able from the leader now are live, the others keep the freshest value
        reachable from their (frozen) neighbours."""
        self._freeze(t)
        N = self.graph.num_agents
        src, dst = self.graph.in_src[self.up], self.graph.in_dst[self.up]
        self.tau[reach] = np.inf
        for _ in range(N):
            before = self.tau.copy()
            np.maximum.at(self.tau, dst, self.tau[src])
            if np.array_equal(before, self.tau):
                break

    def freshest(self, t_end: float) -> NDArray:
        """tau_i at the end of the run [s] for agents 1..N (-inf: never heard the leader)."""
        tau = self.tau[1:].copy()
        tau[np.isposinf(tau)] = t_end
        return tau

    def cut_off(self, t_end: float) -> list[int]:
        """Agents (1-based) cut off from the leader for good: no path from it in the union
        of the edges that were up at any time during the final window of ``graph.timeout``
        plus one schedule cycle (a jointly connected switching topology has one there). Packet
        loss does not cut an agent off: a lossy edge is up."""
        c = self.config
        window = (c.timeout_steps + self._cycle) * c.dt
        union = np.zeros(self.E, dtype=bool)
        for k, (t, up) in enumerate(self.up_log):
            ends = self.up_log[k + 1][0] if k + 1 < len(self.up_log) else np.inf
            if ends > t_end - window - 1e-12 and t <= t_end + 1e-12:
                union |= up
        reach = self.reachable(union)[1:]
        return [i + 1 for i, ok in enumerate(reach) if not ok]


def build_channel(cfg: dict[str, Any], graph: Graph) -> Channel | None:
    """The run's channel, or None for the paper's ideal network with no graph events."""
    from cdl_el.events import GRAPH_KINDS

    config = settings(cfg, graph)
    if config.ideal and not any(e["kind"] in GRAPH_KINDS for e in cfg["events"]):
        return None
    return Channel(graph, config)


def check_graph_events(events: Sequence[dict[str, Any]], graph: Graph) -> None:
    """A link event must name an edge of the graph (one line naming the event)."""
    for k, event in enumerate(events):
        if event["kind"] in ("link_down", "link_up"):
            src, dst = event["edge"]
            if graph.in_edge(src, dst) is None:
                edges = zip(graph.in_src.tolist(), graph.in_dst.tolist(), strict=True)
                raise ConfigError(f"events[{k}].edge", f"{src} -> {dst} is not an edge of the "
                                                       f"graph (edges: "
                                                       + ", ".join(f"{a}->{b}" for a, b in
                                                                   sorted(edges)) + ")")


__all__ = ["Channel", "CommunicationSettings", "build_channel", "check_graph_events",
           "settings"]
