"""Gaussian radial-basis-function network on a regular lattice.

    s_k(Z) = exp(-sum_d ((Z_d - mu_kd) / eta_d)^2),     Hhat(Z) = W^T S(Z)

with centres mu_k on the full lattice ``nodes`` points per dimension over
[lower_d, upper_d] (the paper: 4 nodes on [-1.2, 1.2] in each of the 2n dimensions of
Z = (q, q'), width eta = 0.8, 256 neurons for n = 2).

On a full lattice the Gaussian factorises, so S(Z) is the outer product of ``dim``
one-dimensional vectors ``g_d[c] = exp(-((Z_d - c_d) / eta_d)^2)``: ``dim * nodes``
exponentials instead of ``nodes ** dim``. Neuron k has the multi-index
(k_0, ..., k_{dim-1}) in C order (first dimension most significant), the same order as
:meth:`LatticeRBF.centers`.

This module is part of the learner: it never sees the plant.
"""

from __future__ import annotations

import numpy as np
from numba import int64, njit, types, uint64
from numba.extending import intrinsic
from numpy.typing import ArrayLike, NDArray

from cdl_el.errors import ConfigError
from cdl_el.learner.features import gaussian_features, pack_z  # noqa: F401 (re-exported)

#: Largest full lattice accepted (neurons per agent).
MAX_NEURONS = 2**22


@njit(cache=True)
def lattice_features(z: NDArray, grid: NDArray, inv_eta2: NDArray, out: NDArray) -> None:
    """Write S(z) of a full lattice into ``out`` (nodes ** dim,), by the factorised product.

    Args:
        z: (dim,) network input.
        grid: (dim, nodes) lattice coordinates per dimension.
        inv_eta2: (dim,) 1 / eta_d^2.
        out: (nodes ** dim,) output buffer.
    """
    g = np.empty(grid.shape)
    lattice_factors(z, grid, inv_eta2, g)
    lattice_product(g, out)


@njit(cache=True, inline="always")
def lattice_factors(z, grid, inv_eta2, g):
    """g[d, c] = exp(-(z_d - grid[d, c])^2 / eta_d^2): S(z) is the outer product of the rows.

    The exponential is :func:`exp_neg`, as for a trajectory network's features: within 2 ulp
    of NumPy's and, unlike a call of libm's exp per factor, compiled into the loop. The
    paper's 16 factors per agent and stage take a third of the time they took with libm's
    exp, when they cost as much as the 256-neuron outer product.
    """
    dim, k = grid.shape
    for d in range(dim):
        for c in range(k):
            u = z[d] - grid[d, c]
            g[d, c] = exp_neg(u * u * inv_eta2[d])


@njit(cache=True, inline="always")
def lattice_product(g, out):
    """out = g[0] (x) g[1] (x) ... (x) g[dim-1], the last dimension fastest (neuron order)."""
    dim, k = g.shape
    out[0] = 1.0
    # Build from the least significant dimension up, so every inner loop runs forward
    # over a contiguous block: out[c * size + idx] = g[d, c] * out[idx]. Unsigned indices
    # spare numba's negative-index wraparound, which keeps these loops from vectorising
    # (about 2x for the paper's lattice).
    size = uint64(1)
    for d in range(dim - 1, -1, -1):
        for c in range(k - 1, -1, -1):
            gc = g[d, c]
            base = uint64(c) * size
            for idx in range(size):
                out[base + idx] = out[idx] * gc
        size *= uint64(k)


class LatticeRBF:
    """A Gaussian RBF network whose centres are a full regular lattice (the paper's).

    Args:
        dim: Input dimension (2n for Z = (q, q')).
        nodes: Lattice points per dimension (>= 2).
        lower, upper: Lattice bounds, scalars or (dim,) arrays [rad, rad/s].
        eta: Gaussian width, scalar or (dim,) [same units as Z].
    """

    kind = "lattice"

    def __init__(
        self,
        dim: int,
        nodes: int = 4,
        lower: ArrayLike = -1.2,
        upper: ArrayLike = 1.2,
        eta: ArrayLike = 0.8,
    ) -> None:
        if int(dim) != dim or dim < 1:
            raise ConfigError("network", f"input dimension must be a positive integer, got {dim}")
        if int(nodes) != nodes or nodes < 2:
            raise ConfigError("network.nodes", f"must be an integer >= 2, got {nodes}")
        self.dim = int(dim)
        self.nodes = int(nodes)
        if self.nodes**self.dim > MAX_NEURONS:
            raise ConfigError("network.nodes", f"a full lattice of {self.nodes}^{self.dim} = "
                                               f"{self.nodes**self.dim:.3g} neurons exceeds "
                                               f"{MAX_NEURONS}; use fewer nodes")
        self.lower = np.broadcast_to(np.asarray(lower, dtype=float), (self.dim,)).copy()
        self.upper = np.broadcast_to(np.asarray(upper, dtype=float), (self.dim,)).copy()
        self.eta = np.broadcast_to(np.asarray(eta, dtype=float), (self.dim,)).copy()
        if np.any(self.upper <= self.lower):
            raise ConfigError("network.upper", "must exceed network.lower in every dimension")
        if np.any(self.eta <= 0):
            raise ConfigError("network.eta", f"must be > 0, got {self.eta.tolist()}")
        self.grid = np.linspace(self.lower, self.upper, self.nodes, axis=1)
        self.inv_eta2 = 1.0 / self.eta**2

    @property
    def num_neurons(self) -> int:
        """P = nodes ** dim."""
        return self.nodes**self.dim

    def initial_state(self, num_agents: int) -> tuple[NDArray, NDArray]:
        """Per-agent centres (unused by the lattice kernel: a (N, 1, dim) placeholder) and
        active counts (all P)."""
        return (np.zeros((num_agents, 1, self.dim)),
                np.full(num_agents, self.num_neurons, dtype=np.int64))

    def centers(self) -> NDArray:
        """(P, dim) lattice centres in the network's neuron order."""
        mesh = np.meshgrid(*self.grid, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def features(self, z: ArrayLike) -> NDArray:
        """S(z), shape (P,), for one input (dim,)."""
        out = np.empty(self.num_neurons)
        lattice_features(np.ascontiguousarray(z, dtype=float), self.grid, self.inv_eta2, out)
        return out


@intrinsic
def _float_from_bits(typingctx, bits):
    """The float64 whose IEEE 754 bit pattern is the int64 ``bits`` (a register move)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))

    return sig, codegen


# Cody-Waite split of ln 2 (fdlibm's): LN2_HI has 32 trailing zero bits, so k LN2_HI is exact
# for every k the reduction meets, and r keeps its full precision.
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
#: Largest a for which :func:`exp_neg` is not 0: e^-708 = 3.3e-308 is about the smallest
#: normal float64.
EXP_NEG_MAX = 708.0


@njit(cache=True, inline="always")
def exp_neg(a):
    """e^-a for 0 <= a <= EXP_NEG_MAX, within 2 ulp (NumPy's exp as the reference); 0
    beyond, NaN for NaN. (Negative a below -709 would overflow the exponent's bits; the
    features' exponents are sums of squares.)

    e^-a = 2^k e^r with k = round(-a / ln 2), so |r| <= ln(2) / 2; e^r is its Taylor
    polynomial of degree 13 (truncation error < 4.3e-18, far below an ulp) and 2^k is built
    from its bit pattern. Unlike a call of libm's exp, a loop of these compiles to SIMD
    instructions: no call, no branch (about 2.4x faster per feature here).
    """
    x = -min(a, EXP_NEG_MAX)
    k = np.floor(x * _INV_LN2 + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    e_r = 1.0 + r * (1.0 + r * (1.0 / 2 + r * (1.0 / 6 + r * (1.0 / 24 + r * (
        1.0 / 120 + r * (1.0 / 720 + r * (1.0 / 5040 + r * (1.0 / 40320 + r * (
            1.0 / 362880 + r * (1.0 / 3628800 + r * (1.0 / 39916800 + r * (
                1.0 / 479001600 + r * (1.0 / 6227020800)))))))))))))
    # 2^k for -1022 <= k <= 0: biased exponent k + 1023 in bits 52-62, zero mantissa.
    return 0.0 if a > EXP_NEG_MAX else e_r * _float_from_bits((int64(k) + 1023) << 52)


@njit(cache=True, inline="always")
def trajectory_features(z, centers_t, active, inv_eta2, cutoff2, out):
    """S_k(z) for the first ``active`` centres, truncated: 0 where the exponent > cutoff2.

    ``centers_t`` holds the centres as columns, (dim, >= active). Truncation changes every
    feature by less than exp(-cutoff2). The exponents are summed one coordinate at a time
    over all centres and then exponentiated by :func:`exp_neg`: both loops run over
    contiguous memory in SIMD registers. (A loop centre by centre that stops once the sum
    passes the cutoff cannot: it was 3x slower on a 7-DOF arm's 264 centres, all of them
    within the cutoff.)
    """
    dim = centers_t.shape[0]
    for p in range(active):
        out[p] = 0.0
    for d in range(dim):
        zd, w = z[d], inv_eta2[d]
        c = centers_t[d]
        for p in range(active):
            u = zd - c[p]
            out[p] += u * u * w
    for p in range(active):
        a = out[p]
        out[p] = exp_neg(a) if a <= cutoff2 else 0.0


@njit(cache=True, inline="always")
def agent_input(i, q, dq, z):
    """z = Z_i = (q_i, q_i') into the (2n,) buffer z: the compiled twin of
    :func:`~cdl_el.learner.features.pack_z`."""
    n = q.shape[1]
    for j in range(n):
        z[j] = q[i, j]
        z[n + j] = dq[i, j]


@njit(cache=True)
def allocate_centres(q, dq, centers_t, active, inv_scale2, spacing2, z):
    """Add z_i = (q_i, dq_i) as a new centre of agent i when no centre of i lies within
    ``spacing`` (in scaled units). ``centers_t`` (N, 2n, pmax) holds each agent's centres
    as columns (the layout :func:`trajectory_features` reads). Newest centres are searched
    first: the orbit returns to where it was, so a near centre is usually found after a
    few comparisons. ``z`` is a (2n,) scratch buffer."""
    N, n = q.shape
    pmax = centers_t.shape[2]
    for i in range(N):
        agent_input(i, q, dq, z)
        near = False
        for p in range(active[i] - 1, -1, -1):
            acc = 0.0
            for d in range(2 * n):
                u = z[d] - centers_t[i, d, p]
                acc += u * u * inv_scale2[d]
                if acc > spacing2:
                    break
            if acc <= spacing2:
                near = True
                break
        if not near and active[i] < pmax:
            for d in range(2 * n):
                centers_t[i, d, active[i]] = z[d]
            active[i] += 1


class TrajectoryRBF:
    """Gaussian RBF network whose centres are allocated along each agent's visited path.

    A dense lattice needs nodes^(2n) neurons (16.7 M for a 6-DOF arm); the Gaussians are
    local, so only neurons near the orbit matter (the paper's partial-PE argument). Here an
    agent gains a centre at its current Z whenever no centre lies within ``spacing`` (in
    units of ``scale``), up to ``max_neurons``; features are evaluated only where
    ``|(Z - mu) / eta|^2 <= cutoff^2`` (error per feature < exp(-cutoff^2)). Time and
    memory per step are bounded by ``max_neurons`` whatever the DOF.

    Args:
        dim: Input dimension 2n.
        scale: (dim,) per-dimension scale [rad, rad/s] (e.g. the leader orbit's half-range).
        width: Gaussian width in units of ``scale``; eta_d = width * scale_d.
        spacing: Allocation distance in units of ``scale``.
        max_neurons: Centres per agent at most.
        cutoff: Truncation radius in widths.
        initial_centers: Optional (P0, dim) centres every agent starts with.
        allocate: Allocate new centres while running (False: keep the initial ones).
    """

    kind = "trajectory"

    def __init__(self, dim: int, scale: ArrayLike, width: float = 0.5, spacing: float = 0.25,
                 max_neurons: int = 1000, cutoff: float = 4.0,
                 initial_centers: ArrayLike | None = None, allocate: bool = True) -> None:
        self.dim = int(dim)
        self.scale = np.broadcast_to(np.asarray(scale, dtype=float), (self.dim,)).copy()
        if np.any(~np.isfinite(self.scale)) or np.any(self.scale <= 0):
            raise ConfigError("network.scale", f"must be finite and > 0, got "
                                               f"{self.scale.tolist()}")
        for key, value in (("network.width", width), ("network.spacing", spacing),
                           ("network.cutoff", cutoff)):
            if not value > 0:
                raise ConfigError(key, f"must be > 0, got {value}")
        if int(max_neurons) != max_neurons or max_neurons < 1:
            raise ConfigError("network.max_neurons", f"must be a positive integer, got "
                                                     f"{max_neurons}")
        self.width, self.spacing, self.cutoff = float(width), float(spacing), float(cutoff)
        self.max_neurons = int(max_neurons)
        self.eta = self.width * self.scale
        self.inv_eta2 = 1.0 / self.eta**2
        self.inv_scale2 = 1.0 / self.scale**2
        self.allocate = bool(allocate)
        self.initial_centers = (np.zeros((0, self.dim)) if initial_centers is None
                                else np.atleast_2d(np.asarray(initial_centers, dtype=float)))
        if self.initial_centers.shape[1] != self.dim:
            raise ConfigError("network", f"initial centres are {self.initial_centers.shape[1]}-D"
                                         f", the network input is {self.dim}-D")
        if len(self.initial_centers) > self.max_neurons:
            raise ConfigError("network.max_neurons", f"{len(self.initial_centers)} initial "
                                                     f"centres exceed max_neurons = "
                                                     f"{self.max_neurons}")

    @property
    def num_neurons(self) -> int:
        """Neuron slots per agent (the state holds this many weights per joint)."""
        return self.max_neurons

    @property
    def truncation_bound(self) -> float:
        """Largest change of any single feature caused by the cutoff."""
        return float(np.exp(-self.cutoff**2))

    def initial_state(self, num_agents: int) -> tuple[NDArray, NDArray]:
        """Per-agent centres (N, max_neurons, dim) and active counts (N,)."""
        centers = np.zeros((num_agents, self.max_neurons, self.dim))
        p0 = len(self.initial_centers)
        centers[:, :p0] = self.initial_centers
        return centers, np.full(num_agents, p0, dtype=np.int64)

    def features(self, z: ArrayLike, centers: ArrayLike | None = None) -> NDArray:
        """S(z) over ``centers`` (default: the initial centres), truncated at the cutoff."""
        c = self.initial_centers if centers is None else np.asarray(centers, dtype=float)
        out = np.zeros(len(c))
        trajectory_features(np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(c.T),
                            len(c), self.inv_eta2, self.cutoff**2, out)
        return out
