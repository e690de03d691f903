"""Layer 1: the distributed cooperative estimator (SPEC section 3).

For every agent i = 1..N, from its in-neighbours j only (node 0 is the leader, with
chihat_0 = chi0 and Ahat_0 = A0):

    chihat_i' = Ahat_i chihat_i + beta1 * sum_j a_ij (chihat_j - chihat_i)
    Ahat_i'   = beta2 * sum_j a_ij (Ahat_j - Ahat_i)

chihat_i in R^{2n}, Ahat_i in R^{2n x 2n}. Theorem 1: under Assumptions 1 and 2 both
errors chihat_i - chi0 and Ahat_i - A0 vanish exponentially; the A-error obeys exactly
``vec(Atilde)' = -beta2 (H kron I) vec(Atilde)`` with H = :meth:`Graph.leader_laplacian`.

The graph enters as CSR in-edges (``in_ptr``, ``in_src``, ``in_weight``), so one
evaluation costs O(edges * (2n)^2). This module is part of the learner: it never sees
the plant.
"""

from __future__ import annotations

from numba import njit
from numpy.typing import NDArray


@njit(cache=True)
def estimator_rhs(
    chihat: NDArray,
    Ahat: NDArray,
    chi0: NDArray,
    A0: NDArray,
    in_ptr: NDArray,
    in_src: NDArray,
    in_weight: NDArray,
    beta1: float,
    beta2: float,
    dchihat: NDArray,
    dAhat: NDArray,
) -> None:
    """Write chihat' (N, 2n) and Ahat' (N, 2n, 2n) for all agents into the output buffers."""
    for i in range(chihat.shape[0]):
        agent_estimator(i, chihat, Ahat, chi0, A0, in_ptr, in_src, in_weight, beta1, beta2,
                        dchihat, dAhat)


@njit(cache=True, inline="always")
def _own_prediction(i, chihat, Ahat, dchihat, dAhat):
    """Agent i's own term, chihat_i' = Ahat_i chihat_i and Ahat_i' = 0, before the
    neighbours' consensus terms are added."""
    m = chihat.shape[1]
    for a in range(m):
        s = 0.0
        for b in range(m):
            s += Ahat[i, a, b] * chihat[i, b]
        dchihat[i, a] = s
        for b in range(m):
            dAhat[i, a, b] = 0.0


@njit(cache=True, inline="always")
def agent_estimator(i, chihat, Ahat, chi0, A0, in_ptr, in_src, in_weight, beta1, beta2,
                    dchihat, dAhat):
    """:func:`estimator_rhs` for agent i alone: reads its neighbours, writes row i only."""
    m = chihat.shape[1]
    _own_prediction(i, chihat, Ahat, dchihat, dAhat)
    for e in range(in_ptr[i], in_ptr[i + 1]):
        j = in_src[e]
        w1 = beta1 * in_weight[e]
        w2 = beta2 * in_weight[e]
        if j == 0:
            for a in range(m):
                dchihat[i, a] += w1 * (chi0[a] - chihat[i, a])
                for b in range(m):
                    dAhat[i, a, b] += w2 * (A0[a, b] - Ahat[i, a, b])
        else:
            for a in range(m):
                dchihat[i, a] += w1 * (chihat[j - 1, a] - chihat[i, a])
                for b in range(m):
                    dAhat[i, a, b] += w2 * (Ahat[j - 1, a, b] - Ahat[i, a, b])


@njit(cache=True, inline="always")
def _own_second_derivative(i, chihat, Ahat, dchihat, dAhat, out):
    """Agent i's own term of chihat_i'': Ahat_i' chihat_i + Ahat_i chihat_i'."""
    m = chihat.shape[1]
    for a in range(m):
        s = 0.0
        for b in range(m):
            s += dAhat[i, a, b] * chihat[i, b] + Ahat[i, a, b] * dchihat[i, b]
        out[i, a] = s


@njit(cache=True)
def estimator_second_derivative(
    chihat: NDArray,
    Ahat: NDArray,
    dchihat: NDArray,
    dAhat: NDArray,
    dchi0: NDArray,
    in_ptr: NDArray,
    in_src: NDArray,
    in_weight: NDArray,
    beta1: float,
    out: NDArray,
) -> None:
    """Write chihat_i'' (N, 2n), the time derivative of :func:`estimator_rhs`'s chihat'.

    chihat_i'' = Ahat_i' chihat_i + Ahat_i chihat_i' + beta1 sum_j a_ij (chihat_j' - chihat_i'),
    with chihat_0' = chi0' = A0 chi0. Used for qr'' when evaluating the true H only.
    """
    N, m = chihat.shape
    for i in range(N):
        _own_second_derivative(i, chihat, Ahat, dchihat, dAhat, out)
        for e in range(in_ptr[i], in_ptr[i + 1]):
            j = in_src[e]
            w1 = beta1 * in_weight[e]
            if j == 0:
                for a in range(m):
                    out[i, a] += w1 * (dchi0[a] - dchihat[i, a])
            else:
                for a in range(m):
                    out[i, a] += w1 * (dchihat[j - 1, a] - dchihat[i, a])


@njit(cache=True, inline="always")
def agent_estimator_messages(i, chihat, Ahat, chi0, A0, in_ptr, in_src, in_weight, beta1,
                             beta2, use, sampled, predict, held, held_A, dchihat, dAhat,
                             dheld):
    """:func:`agent_estimator` over an imperfect network (SPEC section 8), for agent i.

    Only in-edges with ``use[e]`` contribute. Continuous messages (``sampled`` false): the
    neighbour's current state, as in the paper. Sampled messages: the value held from the
    last delivery on that edge, ``held[e]`` (chihat_j) and ``held_A[e]`` (Ahat_j), whose own
    derivative is written to ``dheld[e]``: Ahat_i held[e] (``predict``: propagated with the
    receiver's estimate of A0, exact once Ahat_i = A0) or 0 (zero-order hold). A held value
    keeps being propagated while it is stale; it is just not used.
    """
    m = chihat.shape[1]
    _own_prediction(i, chihat, Ahat, dchihat, dAhat)
    for e in range(in_ptr[i], in_ptr[i + 1]):
        if sampled:
            for a in range(m):
                s = 0.0
                if predict:
                    for b in range(m):
                        s += Ahat[i, a, b] * held[e, b]
                dheld[e, a] = s
        if use[e] == 0:
            continue
        w1 = beta1 * in_weight[e]
        w2 = beta2 * in_weight[e]
        j = in_src[e]
        if sampled:
            src, src_A = held[e], held_A[e]
        elif j == 0:
            src, src_A = chi0, A0
        else:
            src, src_A = chihat[j - 1], Ahat[j - 1]
        for a in range(m):
            dchihat[i, a] += w1 * (src[a] - chihat[i, a])
            for b in range(m):
                dAhat[i, a, b] += w2 * (src_A[a, b] - Ahat[i, a, b])


@njit(cache=True)
def estimator_second_derivative_messages(chihat, Ahat, dchihat, dAhat, dchi0, in_ptr, in_src,
                                         in_weight, beta1, use, sampled, dheld, out):
    """:func:`estimator_second_derivative` over an imperfect network: only the edges in use,
    each contributing its source's derivative: the neighbour's chihat_j' (continuous) or the
    held value's own derivative ``dheld[e]`` (sampled)."""
    N, m = chihat.shape
    for i in range(N):
        _own_second_derivative(i, chihat, Ahat, dchihat, dAhat, out)
        for e in range(in_ptr[i], in_ptr[i + 1]):
            if use[e] == 0:
                continue
            j = in_src[e]
            w1 = beta1 * in_weight[e]
            if sampled:
                src = dheld[e]
            elif j == 0:
                src = dchi0
            else:
                src = dchihat[j - 1]
            for a in range(m):
                out[i, a] += w1 * (src[a] - dchihat[i, a])
