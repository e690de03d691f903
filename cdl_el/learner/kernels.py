"""The compiled half of the closed loop: layer 1 and layer 2 of every agent per RK4 stage.

Everything the hot loop touches lives in one float64 buffer ``fw`` and one int64 buffer
``iw`` (:func:`pack_workspace`); :func:`stage_kernel` evaluates one RK4 stage of every
agent's estimator and controller there, given the plant's q'' of the previous stage. The
plant itself is not visible here: its q'' comes in as an argument, like a measurement.

The weights, most of the state, are integrated by RK4 in closed form (their ODE is linear
in What, :func:`rk4_weight_coefficients`): one read of What per stage and one update per
step, instead of four stored stage derivatives.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import carray, njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

from cdl_el.learner.controller import agent_errors, agent_features, dot, torque, weight_drive
from cdl_el.learner.estimator import (
    agent_estimator,
    agent_estimator_messages,
    estimator_second_derivative,
    estimator_second_derivative_messages,
)
from cdl_el.learner.rbf import agent_input, allocate_centres, lattice_factors, lattice_product

#: Steps between allocation checks of a trajectory network (10 ms at dt = 1e-3).
ALLOCATE_EVERY = 10
#: Steps per precomputed block of leader states, and the rows the workspace holds for them
#: (the exact states on the half-step grid of a block).
LEADER_BLOCK = 2048
LEADER_ROWS = 2 * LEADER_BLOCK + 1


# --- the workspace -------------------------------------------------------------------------
# Every array the hot loop touches lives in one float64 buffer fw or one int64 buffer iw, at
# offsets stored in iw. A compiled call then unboxes five arguments (fw, iw, the plant's q''
# and two integers) instead of thirty: numba's argument dispatch costs about 0.1 us per
# array, as much as the arithmetic of a whole stage of the paper's network. The field ids
# are compile-time constants in the kernel. The fields (N agents, n joints, m = 2n, P neuron
# slots):
#   x          the state [q | q' | chihat | Ahat | What^T (N, n, P)]
#   k0..k3     RK4 stage derivatives of x without What; xs: the stage state without What
#   noise      the sensors' error of this step [n_q (N n) | n_dq (N n)] (zero without noise)
#   meas       what the controller measures at this stage: [q | q'] of xs plus noise
#   S, S_full  features per stage (4, N, SP): a lattice's factors (SP = m nodes) or S itself
#              (SP = P); S_full: a lattice's full features per stage, kept for the step's
#              weight update: of every agent (4, N, P) up to FULL_FEATURES_BYTES, else one
#              agent's (4, P), stages 0-2 then rebuilt from its factors (1000 agents of a
#              5^6 lattice would need 500 MB)
#   G          -Gamma_j r per stage (4, N, n); rk: rk4_weight_coefficients per joint (n, 4, 6)
#   tau, e, r, y, dxhat, d2xhat   per-agent signals of the last stage; z: per-agent scratch
#   par        float scalars (P_*); K (n,), A0 (m, m), chi (leader states, rows of m)
#   grid, inv_eta2, inv_scale2, centers   the network (a trajectory network's centres as
#              columns, (N, m, Pmax), the layout its feature loops read); in_w (and in_ptr,
#              in_src, active in iw) the graph's CSR in-edges and the active neurons per agent
#   W_sum      the running sum of What over the learning window; rec_*: the records
#   held, held_A   per in-edge e, the last message delivered (sampled messages, SPEC 8);
#              held_s: the held values at the stage; held_k: their RK4 stage derivatives
#              (4, E, m); with the int fields deliver (this exchange's deliveries),
#              last_rx (step of the last delivery, -1: none) and use (the edges in the
#              law this step)
_FLOAT_FIELDS = (
    "x", "k0", "k1", "k2", "k3", "xs", "noise", "meas", "tau", "S", "S_full", "G", "rk", "e",
    "r", "y", "dxhat", "d2xhat", "z",
    "par", "K", "Gam", "A0", "chi", "grid", "inv_eta2", "inv_scale2", "centers", "in_w", "W_sum",
    "held", "held_A", "held_s", "held_k",
    "rec_q", "rec_dq", "rec_tau", "rec_e", "rec_r", "rec_H_nn", "rec_dqr", "rec_ddqr",
    "rec_xhat1", "rec_W_norm", "rec_chi_error", "rec_A_error",
)
_INT_FIELDS = ("in_ptr", "in_src", "active", "deliver", "last_rx", "use")
#: The (T, N, n) records, in field order.
RECORDED_SIGNALS = ("q", "dq", "tau", "e", "r", "H_nn", "dqr", "ddqr", "xhat1", "W_norm")
(F_X, F_K0, F_K1, F_K2, F_K3, F_XS, F_NOISE, F_MEAS, F_TAU, F_S, F_SFULL, F_G, F_RK, F_E, F_R,
 F_Y, F_DX, F_D2X, F_Z, F_PAR, F_K, F_GAM, F_A0, F_CHI, F_GRID, F_IETA, F_ISCALE, F_CENT, F_INW,
 F_WSUM, F_HELD, F_HELD_A, F_HELD_S, F_HELD_K, F_RQ, F_RDQ, F_RTAU, F_RE, F_RR, F_RH, F_RDQR,
 F_RDDQR, F_RXH, F_RWN, F_RCHI, F_RA) = range(len(_FLOAT_FIELDS))
J_PTR, J_SRC, J_ACT, J_DELIVER, J_LAST_RX, J_USE = range(len(_INT_FIELDS))
# Integer scalars at the head of iw; the kernel itself advances K_REC and N_WIN, and names
# the first diverged agent (1-based) in BAD_AGENT.
(I_N, I_n, I_P, I_ADAPT, I_XHAT2, I_KIND, I_REC_EVERY, I_GROW, I_BLOCK, I_K_REC, I_N_WIN,
 I_N_REC, I_PMAX, I_NODES, I_EDGES, I_SP, I_BAD_AGENT, I_COMM, I_PERIOD, I_PREDICT,
 I_TIMEOUT, I_EXCHANGE, I_OWN_LO, I_OWN_HI) = range(24)
# Then the offsets of the float fields (one more: the end of the last field), and of the
# int fields, which follow in iw.
# I_COMM: layer 1 over the channel of SPEC 8 (0: the paper's ideal network); I_PERIOD: steps
# between exchanges (0: continuous); I_PREDICT: the "predict" hold; I_TIMEOUT: steps a held
# value stays usable; I_EXCHANGE: set by the caller for a step at which messages go out.
# I_OWN_LO, I_OWN_HI: the agents [lo, hi) whose arms this workspace integrates (layer 2,
# weights, the plant's q''); layer 1, which needs every agent's estimate, runs for all.
# The whole network by default; one share of it when agents are split over processes.
I_FOFF = 25
I_IOFF = I_FOFF + len(_FLOAT_FIELDS) + 1
I_HEAD = I_IOFF + len(_INT_FIELDS) + 1
# Float scalars of the "par" field.
(P_H, P_BETA1, P_BETA2, P_LAM, P_CUTOFF2, P_WIN_LO, P_WIN_HI, P_BOUND, P_SPACING2) = range(9)
N_PAR = 9
#: Largest S_full that keeps every agent's full lattice features [bytes] (about 2 us per
#: paper step saved; beyond, one agent's scratch and the factors rebuilt).
FULL_FEATURES_BYTES = 16 * 2**20
#: Codes returned by a stage-0 call.
STEPPED, RECORDED, DIVERGED = 0, 1, 2


def _pointer_cast(dtype):
    """An intrinsic (int address) -> dtype*, so that :func:`numba.carray` can wrap a block
    of a workspace buffer."""

    @intrinsic
    def cast(typingctx, address):
        sig = types.CPointer(dtype)(types.intp)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    return cast


_address_to_pointer = _pointer_cast(types.float64)
_address_to_int_pointer = _pointer_cast(types.int64)


# Views of fw and iw for the kernels. numba.carray views carry no reference count: a slice or
# reshape of fw would cost an atomic incref/decref pair (and a reshape a C call) each, and a
# stage creates dozens of views. They are valid while fw and iw are, i.e. within one call.
@njit(cache=True)
def _at(fw, offset, shape):
    """fw[offset : offset + prod(shape)] as a C-ordered array of ``shape``."""
    return carray(_address_to_pointer(fw.ctypes.data + 8 * offset), shape)


@njit(cache=True)
def _f(fw, iw, field):
    """Field ``field`` of fw, flat (its extent ends at the next field's offset)."""
    o = iw[I_FOFF + field]
    return _at(fw, o, (iw[I_FOFF + field + 1] - o,))


@njit(cache=True)
def _i(iw, field):
    o = iw[I_IOFF + field]
    return carray(_address_to_int_pointer(iw.ctypes.data + 8 * o), (iw[I_IOFF + field + 1] - o,))


@njit(cache=True, inline="always")
def _keeps_all_features(iw):
    """Whether S_full holds every agent's features (4, N, P) or one agent's (4, P)."""
    return iw[I_FOFF + F_SFULL + 1] - iw[I_FOFF + F_SFULL] == 4 * iw[I_N] * iw[I_P]


@njit(cache=True)
def state_offsets(N, n):
    """Offsets of q', chihat, Ahat and What in the state x = [q | q' | chihat | Ahat | What]."""
    m = 2 * n
    odq, och = N * n, 2 * N * n
    oA = och + N * m
    return odq, och, oA, oA + N * m * m


@njit(cache=True, fastmath={"reassoc"})
def _rhs(fw, iw, stage, step, kprev, kout):
    """One RK4 stage without the plant, for every agent.

    The state except the weights: xs = x + c kprev, kout = f(xs) except q''. ``kprev``
    and ``kout`` are field ids (k0..k3).

    The weights: What_j' = G_j S^T - lambda_j What_j with G_j = -Gamma_j r_j and leakage
    lambda_j = Gamma_j sigma_j (joint j's column), is linear in What, so RK4's stage weights
    are What_s = A_s What + sum_{t<s} B_st G_t S_t^T (:func:`rk4_weight_coefficients`, one
    table per joint). The control law needs only What_s^T S_s, i.e.
    A_s What^T S_s + sum_t B_st G_t (S_t . S_s): one read of What per stage, and the k's of
    What (most of the state) are never stored.

    Agents are independent within a stage: layer 1 reads the neighbours' stage state xs,
    written before the agent loop, never their derivatives.
    """
    N, n = iw[I_N], iw[I_n]
    m = 2 * n
    h = _f(fw, iw, F_PAR)[P_H]
    c = 0.0 if stage == 0 else (h if stage == 3 else 0.5 * h)
    odq, och, _, oW = state_offsets(N, n)
    x, xs, kp, ko = _f(fw, iw, F_X), _f(fw, iw, F_XS), _f(fw, iw, kprev), _f(fw, iw, kout)
    if c != 0.0:
        for k in range(oW):
            xs[k] = x[k] + c * kp[k]
    else:
        for k in range(oW):
            xs[k] = x[k]
    for k in range(N * n):
        ko[k] = xs[odq + k]
    if iw[I_COMM] != 0 and iw[I_PERIOD] > 0:
        held, held_s = _f(fw, iw, F_HELD), _f(fw, iw, F_HELD_S)
        if c != 0.0:
            hk = _at(fw, iw[I_FOFF + F_HELD_K] + (stage - 1) * held.size, (held.size,))
            for k in range(held.size):
                held_s[k] = held[k] + c * hk[k]
        else:
            for k in range(held.size):
                held_s[k] = held[k]
    _measure(fw, iw, F_XS)
    for i in range(N):
        _agent(fw, iw, stage, step, kout, i)
    dxhat = _f(fw, iw, F_DX)
    for k in range(N * m):
        dxhat[k] = ko[och + k]


@njit(cache=True)
def _measure(fw, iw, field):
    """meas = [q | q'] of state field ``field`` (x or xs) plus this step's sensor noise:
    the only q, q' the controller sees (SPEC 7); the plant integrates the true state."""
    size = 2 * iw[I_N] * iw[I_n]
    src, noise, meas = _f(fw, iw, field), _f(fw, iw, F_NOISE), _f(fw, iw, F_MEAS)
    for k in range(size):
        meas[k] = src[k] + noise[k]


# Only "reassoc" (never fastmath=True): with "nsz" too, LLVM may fold exp_neg's Cody-Waite
# reduction, which the features inline here, and lose 200 ulp (tests/test_rbf.py).
@njit(cache=True, fastmath={"reassoc"}, inline="always")
def _agent(fw, iw, stage, step, kout, i):
    """Layer 1 and layer 2 of agent i at the stage state xs: writes its rows of kout
    (chihat', Ahat'), its stored features and G of this stage, tau, e, r and
    y = What_s^T S_s.

    A lattice's features are stored as their (2n, nodes) factors, S = g_0 (x) ... (x) g_2n-1,
    so S_t . S_s = prod_d g_t,d . g_s,d costs 2n nodes flops and the stored features
    stay in cache for any N; a trajectory network's truncated features are stored whole.
    """
    N, n, P, SP = iw[I_N], iw[I_n], iw[I_P], iw[I_SP]
    m = 2 * n
    _, och, oA, oW = state_offsets(N, n)
    oxs, oko = iw[I_FOFF + F_XS], iw[I_FOFF + kout]
    par = _f(fw, iw, F_PAR)
    chihat = _at(fw, oxs + och, (N, m))
    Ahat = _at(fw, oxs + oA, (N, m, m))
    kchi = _at(fw, oko + och, (N, m))
    kA = _at(fw, oko + oA, (N, m, m))
    # The leader's state at this stage: row 2 (step - block) + (0, 1, 1, 2)[stage] of the
    # exact states on the half-step grid (refilled per block).
    row = 2 * (step - iw[I_BLOCK]) + (stage + 1) // 2
    chi0 = _at(fw, iw[I_FOFF + F_CHI] + row * m, (m,))
    A0 = _at(fw, iw[I_FOFF + F_A0], (m, m))
    if iw[I_COMM] == 0:
        agent_estimator(i, chihat, Ahat, chi0, A0, _i(iw, J_PTR), _i(iw, J_SRC),
                        _f(fw, iw, F_INW), par[P_BETA1], par[P_BETA2], kchi, kA)
    else:
        E = iw[I_EDGES]
        agent_estimator_messages(
            i, chihat, Ahat, chi0, A0, _i(iw, J_PTR), _i(iw, J_SRC), _f(fw, iw, F_INW),
            par[P_BETA1], par[P_BETA2], _i(iw, J_USE), iw[I_PERIOD] > 0, iw[I_PREDICT] != 0,
            _at(fw, iw[I_FOFF + F_HELD_S], (E, m)), _at(fw, iw[I_FOFF + F_HELD_A], (E, m, m)),
            kchi, kA, _at(fw, iw[I_FOFF + F_HELD_K] + stage * E * m, (E, m)))
    if i < iw[I_OWN_LO] or i >= iw[I_OWN_HI]:
        return  # another process integrates this arm
    # Layer 2's views only for an arm this process integrates (another's stops at layer 1).
    # The controller's q, q': measured (with the sensors' noise), not the plant's state.
    omeas = iw[I_FOFF + F_MEAS]
    q = _at(fw, omeas, (N, n))
    dq = _at(fw, omeas + N * n, (N, n))
    W = _at(fw, iw[I_FOFF + F_X] + oW, (N, n, P))
    nodes = iw[I_NODES]
    grid = _at(fw, iw[I_FOFF + F_GRID], (m, nodes))
    inv_eta2 = _f(fw, iw, F_IETA)
    active = _i(iw, J_ACT)
    S_all = _at(fw, iw[I_FOFF + F_S], (4, N, SP))
    G_all = _at(fw, iw[I_FOFF + F_G], (4, N, n))
    G = G_all[stage]
    rk = _at(fw, iw[I_FOFF + F_RK], (n, 4, 6))
    tau = _at(fw, iw[I_FOFF + F_TAU], (N, n))
    e = _at(fw, iw[I_FOFF + F_E], (N, n))
    r = _at(fw, iw[I_FOFF + F_R], (N, n))
    y = _at(fw, iw[I_FOFF + F_Y], (N, n))
    K = _f(fw, iw, F_K)
    Gam = _f(fw, iw, F_GAM)
    scratch = _at(fw, iw[I_FOFF + F_Z] + i * (m + 4), (m + 4,))  # this agent's own
    z, D = scratch[:m], scratch[m:]
    Pi = active[i]
    adapt = iw[I_ADAPT] != 0
    if iw[I_KIND] == 0:
        agent_input(i, q, dq, z)
        oS = iw[I_FOFF + F_S]
        g = _at(fw, oS + (stage * N + i) * SP, (m, nodes))
        lattice_factors(z, grid, inv_eta2, g)
        S = _at(fw, iw[I_FOFF + F_SFULL] + (stage * N + i if _keeps_all_features(iw)
                                             else stage) * P, (P,))
        lattice_product(g, S)
        if adapt:
            for t in range(stage):
                gt = _at(fw, oS + (t * N + i) * SP, (m, nodes))
                prod = 1.0
                for d in range(m):
                    prod *= dot(gt[d], g[d], nodes)
                D[t] = prod
    else:
        centers = _at(fw, iw[I_FOFF + F_CENT], (N, m, iw[I_PMAX]))
        agent_features(i, q, dq, 1, grid, inv_eta2, centers, active, par[P_CUTOFF2],
                       S_all[stage], z)
        S = S_all[stage, i]
        if adapt:
            for t in range(stage):
                D[t] = dot(S_all[t, i], S, Pi)
    agent_errors(i, q, dq, chihat, kchi, par[P_LAM], iw[I_XHAT2] != 0, e, r)
    for j in range(n):
        acc = rk[j, stage, 0] * dot(W[i, j], S, Pi)
        if adapt:
            for t in range(stage):
                acc += rk[j, stage, 1 + t] * D[t] * G_all[t, i, j]
            G[i, j] = weight_drive(Gam[j], r[i, j])
        y[i, j] = acc
        tau[i, j] = torque(acc, K[j], r[i, j])
    if adapt and stage == 3:
        # The step's last use of agent i's What is above: advance it now, while its
        # weights and features are in cache (no other agent reads them).
        _advance_agent_weights(fw, iw, i)


@njit(cache=True, fastmath={"reassoc"}, inline="always")
def _advance_agent_weights(fw, iw, i):
    """Agent i's What <- A_end What + sum_t C_t G_t S_t^T: RK4's weight update at the end
    of a step (see :func:`_rhs`), from the four stages' features and G."""
    N, n, P = iw[I_N], iw[I_n], iw[I_P]
    oW = state_offsets(N, n)[3]
    W = _at(fw, iw[I_FOFF + F_X] + oW + i * n * P, (n, P))
    G_all = _at(fw, iw[I_FOFF + F_G], (4, N, n))
    rk = _at(fw, iw[I_FOFF + F_RK], (n, 4, 6))
    Pi = _i(iw, J_ACT)[i]
    if iw[I_KIND] == 0 and _keeps_all_features(iw):
        S_all = _at(fw, iw[I_FOFF + F_SFULL], (4, N, P))
        s0, s1, s2, s3 = S_all[0, i], S_all[1, i], S_all[2, i], S_all[3, i]
    elif iw[I_KIND] == 0:
        # One agent's scratch: stage 3's features are still there; stages 0-2's are
        # rebuilt from the agent's stored factors.
        full = _at(fw, iw[I_FOFF + F_SFULL], (4, P))
        m, nodes, SP = 2 * n, iw[I_NODES], iw[I_SP]
        oS = iw[I_FOFF + F_S]
        for t in range(3):
            lattice_product(_at(fw, oS + (t * N + i) * SP, (m, nodes)), full[t])
        s0, s1, s2, s3 = full[0], full[1], full[2], full[3]
    else:
        S_all = _at(fw, iw[I_FOFF + F_S], (4, N, P))
        s0, s1, s2, s3 = S_all[0, i], S_all[1, i], S_all[2, i], S_all[3, i]
    for j in range(n):
        a = rk[j, 0, 5]
        g0 = rk[j, 1, 5] * G_all[0, i, j]
        g1 = rk[j, 2, 5] * G_all[1, i, j]
        g2 = rk[j, 3, 5] * G_all[2, i, j]
        g3 = rk[j, 3, 4] * G_all[3, i, j]
        w = W[j]
        for p in range(Pi):
            w[p] = a * w[p] + (g0 * s0[p] + g1 * s1[p]) + (g2 * s2[p] + g3 * s3[p])


def weight_tables(h: float, Gamma: NDArray, sigma: NDArray, adapt: bool, n: int) -> NDArray:
    """The (n, 4, 6) RK4 weight tables of the workspace: joint j's weights leak at
    Gamma_j sigma_j (none when they do not adapt)."""
    leaks = np.broadcast_to(np.asarray(Gamma, dtype=float) * np.asarray(sigma, dtype=float),
                            (n,))
    return np.stack([rk4_weight_coefficients(h, leak if adapt else 0.0) for leak in leaks])


def rk4_weight_coefficients(h: float, lam: float) -> NDArray:
    """Classical RK4 applied to W' = F(t) - lam W, written in terms of W and the F_t.

    With k_s = F_s - lam (W + c_s k_{s-1}), c = (0, h/2, h/2, h), every k_s is
    u_s W + sum_t V_st F_t, so

        stage weights  W_s   = A_s W + sum_{t<s} B_st F_t,
        next step      W_new = A_end W + sum_t C_t F_t.

    Returns a (4, 6) table: row s holds A_s, B_s0..B_s2 in columns 0-3; the free slots
    hold A_end (row 0, column 5), C_0..C_2 (rows 1-3, column 5) and C_3 (row 3, column 4).
    Identical to RK4 on the full state up to rounding (``tests/test_reference.py``).
    """
    c = (0.0, 0.5 * h, 0.5 * h, h)
    b = np.array([1.0, 2.0, 2.0, 1.0]) * (h / 6.0)
    u = np.zeros(4)
    V = np.zeros((4, 4))
    table = np.zeros((4, 6))
    for s in range(4):
        u_prev = u[s - 1] if s else 0.0
        V_prev = V[s - 1] if s else np.zeros(4)
        table[s, 0] = 1.0 + c[s] * u_prev
        table[s, 1:4] = (c[s] * V_prev)[:3]
        u[s] = -lam - lam * c[s] * u_prev
        V[s] = -lam * c[s] * V_prev
        V[s, s] = 1.0
    C = b @ V
    table[0, 5] = 1.0 + b @ u
    table[1, 5], table[2, 5], table[3, 5] = C[0], C[1], C[2]
    table[3, 4] = C[3]
    return table


@njit(cache=True)
def first_bad_agent(x, N, n, P, active, bound, own_lo, own_hi) -> int:
    """The first agent (1-based) whose state is non-finite or has |q|, |q'| > bound; 0 if
    none. Layer 1 (chihat, Ahat) of every agent; the arm and the weights of agents
    own_lo..own_hi-1 only, the ones this workspace integrates (another process's arms stand
    still here, with zero weights). Only the ``active`` weight slots of each agent are read:
    the others are 0."""
    odq, och, oA, oW = state_offsets(N, n)
    m = 2 * n
    for i in range(N):
        for k in range(och + i * m, och + (i + 1) * m):
            if not np.isfinite(x[k]):
                return i + 1
        for k in range(oA + i * m * m, oA + (i + 1) * m * m):
            if not np.isfinite(x[k]):
                return i + 1
        if i < own_lo or i >= own_hi:
            continue
        for a in range(n):
            for v in (x[i * n + a], x[odq + i * n + a]):
                if not abs(v) <= bound:  # also catches NaN
                    return i + 1
        # Without an exit inside, the loop over the weights vectorises (a run of 1000
        # agents reads 4 MB of them at every record).
        finite = True
        for j in range(n):
            row = oW + (i * n + j) * P
            for k in range(row, row + active[i]):
                finite &= np.isfinite(x[k])
        if not finite:
            return i + 1
    return 0


@njit(cache=True)
def _record(fw, iw, step) -> bool:
    """Record the signals at x (stage 0 just ran there); False if the state diverged.

    Also adds What to the learning window's running sum when t = step h lies in it.
    """
    N, n, P = iw[I_N], iw[I_n], iw[I_P]
    m = 2 * n
    par = _f(fw, iw, F_PAR)
    x = _f(fw, iw, F_X)
    ox = iw[I_FOFF + F_X]
    _, _, oA, oW = state_offsets(N, n)
    # Weight slots beyond an agent's active neurons stay 0 (no feature reaches them): the
    # checks, norms and window sums read the active ones only (a trajectory network's
    # Pmax slots may be mostly empty).
    active = _i(iw, J_ACT)
    # The arms' signals of the agents this workspace integrates; another process's arms
    # (standing still here) are recorded by that process. Layer 1's errors of every agent.
    own_lo, own_hi = iw[I_OWN_LO], iw[I_OWN_HI]
    bad = first_bad_agent(x, N, n, P, active, par[P_BOUND], own_lo, own_hi)
    if bad:
        iw[I_BAD_AGENT] = bad
        return False
    kr = iw[I_K_REC]
    dq = _at(fw, ox + N * n, (N, n))
    chihat = _at(fw, ox + 2 * N * n, (N, m))
    Ahat = _at(fw, ox + oA, (N, m, m))
    W = _at(fw, ox + oW, (N, n, P))
    dxhat = _at(fw, iw[I_FOFF + F_DX], (N, m))
    d2xhat = _at(fw, iw[I_FOFF + F_D2X], (N, m))
    e = _at(fw, iw[I_FOFF + F_E], (N, n))
    row = 2 * (step - iw[I_BLOCK])
    chi0 = _at(fw, iw[I_FOFF + F_CHI] + row * m, (m,))
    A0 = _at(fw, iw[I_FOFF + F_A0], (m, m))
    lam = par[P_LAM]
    if iw[I_XHAT2] == 0:
        dchi0 = _f(fw, iw, F_Z)[:m]
        for a in range(m):
            s = 0.0
            for b in range(m):
                s += A0[a, b] * chi0[b]
            dchi0[a] = s
        kA = _at(fw, iw[I_FOFF + F_K0] + oA, (N, m, m))
        if iw[I_COMM] == 0:
            estimator_second_derivative(chihat, Ahat, dxhat, kA, dchi0, _i(iw, J_PTR),
                                        _i(iw, J_SRC), _f(fw, iw, F_INW), par[P_BETA1],
                                        d2xhat)
        else:
            E = iw[I_EDGES]
            estimator_second_derivative_messages(
                chihat, Ahat, dxhat, kA, dchi0, _i(iw, J_PTR), _i(iw, J_SRC),
                _f(fw, iw, F_INW), par[P_BETA1], _i(iw, J_USE), iw[I_PERIOD] > 0,
                _at(fw, iw[I_FOFF + F_HELD_K], (E, m)), d2xhat)
    size = N * n
    lo = kr * size
    for dst_id, src_id in ((F_RQ, F_X), (F_RTAU, F_TAU), (F_RE, F_E), (F_RR, F_R), (F_RH, F_Y)):
        dst, s_ = _f(fw, iw, dst_id), _f(fw, iw, src_id)
        for k in range(own_lo * n, own_hi * n):
            dst[lo + k] = s_[k]
    rdq = _f(fw, iw, F_RDQ)
    for k in range(own_lo * n, own_hi * n):
        rdq[lo + k] = x[size + k]
    rdqr = _at(fw, iw[I_FOFF + F_RDQR] + lo, (N, n))
    rddqr = _at(fw, iw[I_FOFF + F_RDDQR] + lo, (N, n))
    rxh = _at(fw, iw[I_FOFF + F_RXH] + lo, (N, n))
    rwn = _at(fw, iw[I_FOFF + F_RWN] + lo, (N, n))
    rchi = _at(fw, iw[I_FOFF + F_RCHI] + kr * N, (N,))
    rA = _at(fw, iw[I_FOFF + F_RA] + kr * N, (N,))
    for i in range(N):
        if own_lo <= i < own_hi:
            for j in range(n):
                if iw[I_XHAT2] != 0:
                    v, dv = chihat[i, n + j], dxhat[i, n + j]
                else:
                    v, dv = dxhat[i, j], d2xhat[i, j]
                rdqr[i, j] = v - lam * e[i, j]
                # qr'' = d/dt(v) - lambda e', with e' = q' - d/dt xhat_i1 in both variants.
                rddqr[i, j] = dv - lam * (dq[i, j] - dxhat[i, j])
                rxh[i, j] = chihat[i, j]
            # |What_ij|, two joints per pass: each joint's sum runs over p in order (the
            # same rounding as one joint at a time), the two side by side, so that an
            # addition need not wait for the previous one of its own joint.
            for j in range(0, n - 1, 2):
                s0 = 0.0
                s1 = 0.0
                for p in range(active[i]):
                    w0, w1 = W[i, j, p], W[i, j + 1, p]
                    s0 += w0 * w0
                    s1 += w1 * w1
                rwn[i, j], rwn[i, j + 1] = np.sqrt(s0), np.sqrt(s1)
            if n % 2:
                s = 0.0
                for p in range(active[i]):
                    s += W[i, n - 1, p] * W[i, n - 1, p]
                rwn[i, n - 1] = np.sqrt(s)
        s = 0.0
        for a in range(m):
            s += (chihat[i, a] - chi0[a]) ** 2
        rchi[i] = np.sqrt(s)
        s = 0.0
        for a in range(m):
            for b in range(m):
                s += (Ahat[i, a, b] - A0[a, b]) ** 2
        rA[i] = np.sqrt(s)
    t = step * par[P_H]
    if par[P_WIN_LO] - 1e-9 <= t <= par[P_WIN_HI] + 1e-9:
        W_sum = _f(fw, iw, F_WSUM)
        for i in range(own_lo, own_hi):
            for j in range(n):
                row = (i * n + j) * P
                for p in range(row, row + active[i]):
                    W_sum[p] += x[oW + p]
        iw[I_N_WIN] += 1
    iw[I_K_REC] = kr + 1
    return True


@njit(cache=True)
def _messages(fw, iw, step):
    """At the start of a step (the state at t = step h): this exchange's deliveries (when
    I_EXCHANGE is set, per the ``deliver`` mask the channel drew), then the edges the law
    uses this step: with continuous messages those the channel has up (``use``, written
    by the caller), with sampled ones those whose held value is at most I_TIMEOUT steps
    old."""
    N, n = iw[I_N], iw[I_n]
    m = 2 * n
    E = iw[I_EDGES]
    if iw[I_PERIOD] == 0:
        return
    use, last = _i(iw, J_USE), _i(iw, J_LAST_RX)
    if iw[I_EXCHANGE] != 0:
        deliver, src = _i(iw, J_DELIVER), _i(iw, J_SRC)
        ox = iw[I_FOFF + F_X]
        _, och, oA, _ = state_offsets(N, n)
        held = _at(fw, iw[I_FOFF + F_HELD], (E, m))
        held_A = _at(fw, iw[I_FOFF + F_HELD_A], (E, m, m))
        chihat = _at(fw, ox + och, (N, m))
        Ahat = _at(fw, ox + oA, (N, m, m))
        chi0 = _at(fw, iw[I_FOFF + F_CHI] + 2 * (step - iw[I_BLOCK]) * m, (m,))
        A0 = _at(fw, iw[I_FOFF + F_A0], (m, m))
        for e in range(E):
            if deliver[e] == 0:
                continue
            j = src[e]
            for a in range(m):
                held[e, a] = chi0[a] if j == 0 else chihat[j - 1, a]
                for b in range(m):
                    held_A[e, a, b] = A0[a, b] if j == 0 else Ahat[j - 1, a, b]
            last[e] = step
    for e in range(E):
        use[e] = 1 if last[e] >= 0 and step - last[e] <= iw[I_TIMEOUT] else 0


#: The one signature the simulation calls :func:`stage_kernel` with: (fw, iw, q'', stage,
#: step), C-contiguous float64 / int64 buffers and two integers.
STAGE_SIGNATURE = (types.float64[::1], types.int64[::1], types.float64[::1], types.int64,
                   types.int64)


def compile_stage_kernel() -> float:
    """Make :func:`stage_kernel` ready for :data:`STAGE_SIGNATURE`: loaded from numba's cache
    (tens of milliseconds) or, after an edit or on a new machine, compiled (about ten
    seconds); at once if it is ready. Returns the time it took [s]."""
    import time

    started = time.perf_counter()
    stage_kernel.compile(STAGE_SIGNATURE)  # (numba's compile returns if it is ready)
    return time.perf_counter() - started


def _fits_stage_signature(array: object, dtype: type) -> bool:
    """Whether ``array`` is what STAGE_SIGNATURE's arrays say: a 1-D, C-contiguous,
    aligned, writeable ndarray of ``dtype`` (numba types a read-only array apart)."""
    return (isinstance(array, np.ndarray) and array.dtype == dtype and array.ndim == 1
            and array.flags.c_contiguous and array.flags.aligned and array.flags.writeable)


def stage_entry(fw: NDArray, iw: NDArray, acc: NDArray) -> Callable[..., int]:
    """:func:`stage_kernel` for the hot loop: its compiled entry point for
    :data:`STAGE_SIGNATURE` (compiled or loaded if need be), called without numba's
    dispatcher, which resolves the five arguments' types anew at every call (about 0.25 us a
    call, 5 % of a paper stage); the dispatcher itself if ``fw``, ``iw`` or ``acc`` (a
    sample of the plant's q'') do not fit the signature.

    The entry point does not check its arguments (an int64 array would be read as float64,
    strides ignored): the caller passes the workspace buffers ``fw`` and ``iw`` it was
    given, and q'' of the same kind as ``acc``, the plant's fresh vectors.
    """
    entry = stage_kernel.compile(STAGE_SIGNATURE)  # its entry point, compiled or loaded once
    if not (_fits_stage_signature(fw, np.float64) and _fits_stage_signature(iw, np.int64)
            and _fits_stage_signature(acc, np.float64)):
        return stage_kernel
    return entry


@njit(cache=True)
def stage_kernel(fw, iw, acc, stage, step) -> int:
    """Everything one RK4 stage needs besides the plant, for every agent.

    ``acc`` is the plant's q'' at the previous stage (stage 0: at the previous step's last
    stage) of the agents the workspace owns (I_OWN_LO..I_OWN_HI), which completes that
    stage's derivative. Stage 0 also finishes the previous
    step (x <- x + h/6 (k0 + 2 k1 + 2 k2 + k3); each agent's weights were advanced at the
    end of its stage 3, :func:`_advance_agent_weights`),
    allocates centres of a trajectory network,
    and records every ``record_every`` steps. Returns RECORDED, DIVERGED or STEPPED.
    """
    N, n = iw[I_N], iw[I_n]
    lo = N * n
    own = lo + iw[I_OWN_LO] * n  # where the owned agents' q'' go
    if stage == 0:
        if step > 0:
            k3 = _f(fw, iw, F_K3)
            for k in range(acc.size):
                k3[own + k] = acc[k]
            x = _f(fw, iw, F_X)
            k0, k1, k2 = _f(fw, iw, F_K0), _f(fw, iw, F_K1), _f(fw, iw, F_K2)
            w = _f(fw, iw, F_PAR)[P_H] / 6.0
            for k in range(k0.size):
                x[k] += w * (k0[k] + 2.0 * k1[k] + 2.0 * k2[k] + k3[k])
            if iw[I_COMM] != 0 and iw[I_PERIOD] > 0 and iw[I_PREDICT] != 0:
                held = _f(fw, iw, F_HELD)
                E_m = held.size
                hk = _at(fw, iw[I_FOFF + F_HELD_K], (4, E_m))
                for k in range(E_m):
                    held[k] += w * (hk[0, k] + 2.0 * hk[1, k] + 2.0 * hk[2, k] + hk[3, k])
        if iw[I_COMM] != 0:
            _messages(fw, iw, step)
        if iw[I_GROW] != 0 and step % ALLOCATE_EVERY == 0:
            # Centres go where the controller sees the arm (its measured Z).
            _measure(fw, iw, F_X)
            om, m = iw[I_FOFF + F_MEAS], 2 * n
            centers = _at(fw, iw[I_FOFF + F_CENT], (N, m, iw[I_PMAX]))
            allocate_centres(_at(fw, om, (N, n)), _at(fw, om + lo, (N, n)), centers,
                             _i(iw, J_ACT), _f(fw, iw, F_ISCALE), _f(fw, iw, F_PAR)[P_SPACING2],
                             _f(fw, iw, F_Z)[:m])
        kprev_id = F_K3
    else:
        kprev_id = F_K0 + stage - 1
        kprev = _f(fw, iw, kprev_id)
        for k in range(acc.size):
            kprev[own + k] = acc[k]
    # One call site: LLVM inlines _rhs (layers 1 and 2 of every agent) wherever it is called,
    # and a second call site for stage 0 compiled all of it twice: 29 % more machine code
    # and 45 % more compile time (36 s against 25 s on a slow machine), for the same
    # arithmetic, bit for bit.
    _rhs(fw, iw, stage, step, kprev_id, F_K0 + stage)
    if stage == 0 and step % iw[I_REC_EVERY] == 0 and iw[I_K_REC] < iw[I_N_REC]:
        return RECORDED if _record(fw, iw, step) else DIVERGED
    return STEPPED


def pack_workspace(floats: dict, ints: dict) -> tuple[NDArray, NDArray, dict, dict]:
    """Pack the fields into (fw, iw) and return flat views of each.

    A field's value is its initial content (an array), its size (zeros), or (size, fill).
    """
    assert tuple(floats) == _FLOAT_FIELDS and tuple(ints) == _INT_FIELDS

    def sizes(fields):
        out = []
        for v in fields.values():
            if isinstance(v, tuple):
                out.append(int(v[0]))
            elif np.ndim(v) == 0:
                out.append(int(v))
            else:
                out.append(int(np.size(v)))
        return np.concatenate([[0], np.cumsum(out)]).astype(np.int64)

    foff, ioff = sizes(floats), sizes(ints)
    fw = np.zeros(foff[-1])
    iw = np.zeros(I_HEAD + ioff[-1], dtype=np.int64)
    iw[I_FOFF : I_FOFF + foff.size] = foff
    iw[I_IOFF : I_IOFF + ioff.size] = ioff + I_HEAD
    fv = {k: fw[foff[j] : foff[j + 1]] for j, k in enumerate(floats)}
    iv = {k: iw[I_HEAD + ioff[j] : I_HEAD + ioff[j + 1]] for j, k in enumerate(ints)}
    for k, v in floats.items():
        if isinstance(v, tuple):
            fv[k][:] = v[1]
        elif np.ndim(v) > 0:
            fv[k][:] = np.asarray(v, dtype=float).ravel()
    for k, v in ints.items():
        iv[k][:] = np.asarray(v).ravel()
    return fw, iw, fv, iv


@dataclass
class Workspace:
    """The packed buffers and named flat views of their fields."""

    fw: NDArray
    iw: NDArray
    floats: dict[str, NDArray]
    ints: dict[str, NDArray]


def workspace_sizes(N: int, n: int, P: int, *, lattice: bool, grid_size: int, pmax: int,
                    edges: int, n_rec: int, leader_rows: int) -> dict[str, int]:
    """The size (float64 entries) of every float field of the workspace: the one declaration
    of its layout, used to build it (:func:`build_workspace`) and to plan memory."""
    m = 2 * n
    oW = int(state_offsets(N, n)[3])
    SP = grid_size if lattice else P  # stored features: a lattice's factors, or S itself
    rec = n_rec * N * n
    full_features = (4 * N * P if 32 * N * P <= FULL_FEATURES_BYTES else 4 * P) if lattice else 0
    sizes = {
        "x": oW + N * n * P, "k0": oW, "k1": oW, "k2": oW, "k3": oW, "xs": oW,
        "noise": 2 * N * n, "meas": 2 * N * n,
        "tau": N * n, "S": 4 * N * SP, "S_full": full_features, "G": 4 * N * n,
        "rk": n * 24, "e": N * n, "r": N * n, "y": N * n, "dxhat": N * m,
        "d2xhat": N * m, "z": N * (m + 4), "par": N_PAR, "K": n, "Gam": n, "A0": m * m,
        "chi": leader_rows * m, "grid": grid_size if lattice else m,
        "inv_eta2": m, "inv_scale2": m, "centers": N * pmax * m, "in_w": edges,
        "W_sum": N * n * P,
        "held": edges * m, "held_A": edges * m * m, "held_s": edges * m,
        "held_k": 4 * edges * m,
        **{f"rec_{k}": rec for k in RECORDED_SIGNALS},
        "rec_chi_error": n_rec * N, "rec_A_error": n_rec * N,
    }
    assert tuple(sizes) == _FLOAT_FIELDS
    return sizes


def workspace_bytes(sizes: dict[str, int]) -> tuple[int, int]:
    """(state and per-step buffers, records) [bytes] of a workspace of these sizes."""
    records = sum(v for k, v in sizes.items() if k.startswith("rec_"))
    return 8 * (sum(sizes.values()) - records), 8 * records


def build_workspace(x0: NDArray, N: int, n: int, P: int, *, h: float, gains, network, graph,
                    A0: NDArray, centers: NDArray, active: NDArray, adapt: bool,
                    record_every: int, n_rec: int, window: tuple[float, float], bound: float,
                    leader_rows: int,
                    messages: tuple[int, bool, int] | None = None) -> Workspace:
    """The workspace of one run: initial state ``x0``, the gains and network design
    (:class:`~cdl_el.learner.gains.Gains`, a lattice or trajectory network), the graph's
    CSR in-edges, the initial centres (N, Pmax, 2n) and active counts, and room for ``n_rec``
    records and ``leader_rows`` leader states. ``messages``: (steps between exchanges, 0 for
    continuous; the "predict" hold; steps a held value stays usable) for layer 1 over an
    imperfect network (SPEC 8); None: the paper's ideal one."""
    g, net = gains, network
    m = 2 * n
    kind = 0 if net.kind == "lattice" else 1
    if kind == 0:
        grid, spacing2, inv_scale2 = net.grid, 0.0, np.ones(m)
    else:
        grid, spacing2, inv_scale2 = np.zeros((m, 1)), net.spacing**2, net.inv_scale2
    par = np.zeros(N_PAR)
    par[[P_H, P_BETA1, P_BETA2, P_LAM, P_CUTOFF2, P_WIN_LO, P_WIN_HI, P_BOUND,
         P_SPACING2]] = (
        h, g.beta1, g.beta2, g.lam, net.cutoff**2 if kind else 0.0,
        window[0], window[1], bound, spacing2)
    sizes = workspace_sizes(N, n, P, lattice=kind == 0, grid_size=grid.size,
                            pmax=centers.shape[1], edges=graph.in_weight.size, n_rec=n_rec,
                            leader_rows=leader_rows)
    SP = sizes["S"] // (4 * N)
    # Fields with an initial content; every other field starts at zero, the records at NaN.
    floats: dict = dict(sizes)
    floats.update({
        "x": x0, "par": par, "A0": A0, "grid": grid, "inv_eta2": net.inv_eta2,
        "inv_scale2": inv_scale2, "centers": centers.transpose(0, 2, 1),
        "in_w": graph.in_weight,
        "rk": weight_tables(h, g.Gamma, g.sigma, adapt, n),
        "K": np.broadcast_to(np.asarray(g.K, dtype=float), (n,)),
        "Gam": np.broadcast_to(np.asarray(g.Gamma, dtype=float), (n,)),
        **{k: (v, np.nan) for k, v in sizes.items() if k.startswith("rec_")},
    })
    for key, value in floats.items():
        if not np.isscalar(value) and not isinstance(value, tuple):
            assert np.size(value) == sizes[key], (key, np.size(value), sizes[key])
    E = graph.in_src.size
    ints = {"in_ptr": graph.in_ptr, "in_src": graph.in_src, "active": active,
            "deliver": np.zeros(E, dtype=np.int64), "last_rx": np.full(E, -1, dtype=np.int64),
            "use": np.ones(E, dtype=np.int64)}
    fw, iw, fv, iv = pack_workspace(floats, ints)
    iw[[I_N, I_n, I_P, I_ADAPT, I_XHAT2, I_KIND, I_REC_EVERY, I_GROW, I_N_REC, I_PMAX,
       I_NODES, I_EDGES, I_SP, I_OWN_LO, I_OWN_HI]] = (
        N, n, P, int(adapt), int(g.use_xhat2), kind, record_every,
        int(kind == 1 and net.allocate and adapt), n_rec, centers.shape[1],
        grid.shape[1], graph.in_src.size, SP, 0, N)
    if messages is not None:
        period, predict, timeout = messages
        iw[[I_COMM, I_PERIOD, I_PREDICT, I_TIMEOUT]] = (1, int(period), int(predict),
                                                        int(timeout))
    return Workspace(fw, iw, fv, iv)


# An edit to any learner module (the kernel inlines controller, estimator and rbf code) must
# take effect on the next run: drop compiled code from older sources before it is loaded.
def _ensure_fresh_kernels() -> None:
    import sys

    from cdl_el.learner import cache

    cache.ensure_fresh([sys.modules[name] for name in (
        "cdl_el.learner.controller", "cdl_el.learner.estimator", "cdl_el.learner.rbf",
        __name__)])


_ensure_fresh_kernels()
