"""The directed communication graph between the leader (node 0) and agents 1..N.

An edge ``(j, i, a_ij)`` means agent i receives from node j with weight a_ij > 0.
Assumption 2 (checked on construction): the graph contains a directed spanning tree
rooted at node 0, i.e. every agent is reachable from the leader along edges j -> i.

For the estimator the in-edges are stored in CSR form (``in_ptr``, ``in_src``,
``in_weight``), so one consensus step costs O(edges), linear in N for sparse graphs.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from cdl_el.errors import GraphError


def paper_tree_edges() -> list[tuple[int, int, float]]:
    """Our choice for the paper's 5-agent topology (its figure is missing): SPEC section 2."""
    return [(0, 1, 1.0), (1, 2, 1.0), (1, 3, 1.0), (3, 4, 1.0), (4, 5, 1.0)]


def default_edges(num_agents: int) -> list[tuple[int, int, float]]:
    """Default topology: the paper tree for N = 5, else the binary tree parent(i) = i // 2."""
    if num_agents == 5:
        return paper_tree_edges()
    return [(i // 2, i, 1.0) for i in range(1, num_agents + 1)]


class Graph:
    """Weighted digraph over nodes 0..N (0 = leader).

    Args:
        num_agents: N, the number of follower agents.
        edges: (source, target, weight) triples; target receives from source.
    """

    def __init__(self, num_agents: int, edges: Iterable[Sequence[float]]) -> None:
        if int(num_agents) != num_agents or num_agents < 1:
            raise GraphError(f"the graph needs at least one agent, got {num_agents}")
        self.num_agents = N = int(num_agents)
        triples: list[tuple[int, int, float]] = []
        seen: set[tuple[int, int]] = set()
        for k, edge in enumerate(edges):
            if len(edge) not in (2, 3):
                raise GraphError(
                    f"graph.edges[{k}] = {list(edge)} must be [source, target] or "
                    "[source, target, weight]"
                )
            src, dst = edge[0], edge[1]
            weight = float(edge[2]) if len(edge) == 3 else 1.0
            for node in (src, dst):
                if int(node) != node or not 0 <= node <= N:
                    raise GraphError(
                        f"graph.edges[{k}] names node {node}, but nodes are 0 (leader) to {N}"
                    )
            src, dst = int(src), int(dst)
            if src == dst:
                raise GraphError(f"graph.edges[{k}] is a self-loop on node {src}; remove it")
            if dst == 0:
                raise GraphError(
                    f"graph.edges[{k}] sends to the leader (node 0), which listens to nobody"
                )
            if not (np.isfinite(weight) and weight > 0):
                raise GraphError(
                    f"graph.edges[{k}] has weight {weight}; weights must be finite and > 0"
                )
            if (src, dst) in seen:
                raise GraphError(f"graph.edges[{k}] repeats the edge {src} -> {dst}")
            seen.add((src, dst))
            triples.append((src, dst, weight))
        self.edges = triples
        order = sorted(triples, key=lambda e: (e[1], e[0]))
        self.in_src = np.array([e[0] for e in order], dtype=np.int64)
        self.in_dst = np.array([e[1] for e in order], dtype=np.int64)
        self.in_weight = np.array([e[2] for e in order], dtype=float)
        counts = np.bincount([e[1] for e in order], minlength=N + 1)[1:]
        self.in_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._check_assumption_2()

    def _check_assumption_2(self) -> None:
        reach = self.reachable()
        missing = [i for i in range(1, self.num_agents + 1) if not reach[i]]
        if missing:
            raise GraphError(
                f"graph violates Assumption 2: agent(s) {missing} cannot hear the leader "
                f"(reachable from node 0: {np.nonzero(reach)[0].tolist()}); add an edge into "
                "them"
            )

    def reachable(self, up: NDArray | None = None) -> NDArray:
        """(N + 1,) bool: the nodes with a directed path from the leader (node 0 included),
        over every edge, or over the in-edges (CSR order) where the mask ``up`` is true."""
        src, dst = (self.in_src, self.in_dst) if up is None else (self.in_src[up],
                                                                   self.in_dst[up])
        reach = np.zeros(self.num_agents + 1, dtype=bool)
        reach[0] = True
        for _ in range(self.num_agents):
            new = reach.copy()
            new[dst[reach[src]]] = True
            if (new == reach).all():
                break
            reach = new
        return reach

    def in_edge(self, source: int, target: int) -> int | None:
        """The CSR index of the edge source -> target, or None if the graph has none."""
        lo, hi = self.in_ptr[target - 1], self.in_ptr[target]
        hits = np.nonzero(self.in_src[lo:hi] == source)[0] if 1 <= target <= \
            self.num_agents else []
        return int(lo + hits[0]) if len(hits) else None

    def adjacency(self) -> NDArray:
        """Dense (N, N+1) matrix [a_ij], row i-1 = agent i, column j = node j."""
        A = np.zeros((self.num_agents, self.num_agents + 1))
        for src, dst, w in self.edges:
            A[dst - 1, src] = w
        return A

    def leader_laplacian(self) -> NDArray:
        """H = L_agents + diag(a_i0): the (N, N) block whose eigenvalues set Theorem 1's rate."""
        A = self.adjacency()
        return np.diag(A.sum(axis=1)) - A[:, 1:]

    def neighbours(self, agent: int) -> list[int]:
        """Nodes agent ``agent`` (1-based) receives from."""
        lo, hi = self.in_ptr[agent - 1], self.in_ptr[agent]
        return [int(j) for j in self.in_src[lo:hi]]
