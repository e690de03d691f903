"""The graph checks Assumption 2 and stores in-edges for the estimator."""

from __future__ import annotations

import numpy as np
import pytest

from cdl_el.errors import GraphError
from cdl_el.graph import Graph, default_edges, paper_tree_edges


def test_paper_tree_adjacency_and_laplacian():
    """a_ij and H = L + diag(a_i0) of the default tree."""
    g = Graph(5, paper_tree_edges())
    A = g.adjacency()
    assert A[0, 0] == 1 and A[1, 1] == 1 and A[2, 1] == 1 and A[3, 3] == 1 and A[4, 4] == 1
    assert A.sum() == 5
    H = g.leader_laplacian()
    np.testing.assert_allclose(np.diag(H), 1.0)
    assert np.all(np.linalg.eigvals(H).real > 0)
    assert g.neighbours(4) == [3]


def test_unreachable_agent_is_named_with_reachable_set():
    """An agent the leader cannot reach is named, with the set that is reachable."""
    with pytest.raises(GraphError, match=r"agent\(s\) \[3\].*reachable from node 0: \[0, 1, 2\]"):
        Graph(3, [(0, 1, 1.0), (1, 2, 1.0)])


@pytest.mark.parametrize(
    "edges, phrase",
    [
        ([(0, 1, 1.0), (1, 1, 1.0)], "self-loop"),
        ([(0, 1, 1.0), (0, 7, 1.0)], "names node 7"),
        ([(0, 1, -1.0)], "weight"),
        ([(0, 1, 1.0), (1, 0, 1.0)], "sends to the leader"),
        ([(0, 1, 1.0), (0, 1, 2.0)], "repeats"),
    ],
)
def test_malformed_edges(edges, phrase):
    """Self-loops, unknown nodes, non-positive weights, edges into the leader, duplicates."""
    with pytest.raises(GraphError, match=phrase):
        Graph(1 if phrase != "names node 7" else 2, edges)


@pytest.mark.parametrize("N", [1, 2, 5, 17, 100])
def test_default_topology_is_a_spanning_tree(N):
    """Every default topology satisfies Assumption 2 with exactly N edges."""
    g = Graph(N, default_edges(N))
    assert len(g.edges) == N
