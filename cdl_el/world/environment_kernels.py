"""The compiled sums of :mod:`cdl_el.world.environment` (numba and NumPy only, no Pinocchio):
tau_env = sum_l J_l^T (f_b,l + f_d,l) + tau_f over every agent and sample, from the
kinematic tree the environment module reads off the Pinocchio models (SPEC section 7)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

#: Width of the free surface's smooth step [m] (SPEC 7).
SURFACE_WIDTH = 0.05
#: Velocity scale of the Coulomb friction's smooth sign [rad/s or m/s] (SPEC 7).
FRICTION_VELOCITY = 0.01


# Per agent and joint j (its child link j), floats: the axis in the joint frame (3), the
# joint placement in its parent's frame (rotation 9, translation 3), the link's mass,
# centre of mass in the joint frame (3), volume, area, damping and Coulomb friction.
(AX, ROT, POS, MASS, COM, VOL, AREA, DAMP, COUL) = (0, 3, 12, 15, 16, 19, 20, 21, 22)
N_FLOATS = 23
# Scalars: gravity (3), fluid density, surface (NaN: none), drag coefficient, fluid on,
# friction on.
N_PARAMS = 8


@njit(cache=True)
def generalized_forces(kinds, parents, table, params, q, dq, out):
    """tau_env (T, N, n) = sum_l J_l^T (f_b,l + f_d,l) + tau_f for samples (T, N, n).

    Forward kinematics per agent (parents before children, as Pinocchio orders joints):
    R_j = R_parent R_place_j R(axis_j, q_j), p_j = p_parent + R_parent t_place_j (+ R_j
    axis_j q_j for a prismatic joint); a revolute joint k moves a point c with
    J_k = w_k x (c - p_k) (w_k its world axis), a prismatic one with J_k = w_k.
    """
    T, N, n = q.shape
    g = params[0:3]
    rho, zs, cd = params[3], params[4], params[5]
    fluid, friction = params[6] != 0.0, params[7] != 0.0
    R = np.empty((n + 1, 3, 3))
    p = np.empty((n + 1, 3))
    w = np.empty((n + 1, 3))
    c = np.empty(3)
    f = np.empty(3)
    vel = np.empty(3)
    B = np.empty((3, 3))
    E = np.empty((3, 3))
    for t in range(T):
        for i in range(N):
            o = out[t, i]
            for j in range(n):
                o[j] = 0.0
            if fluid:
                for a in range(3):
                    p[0, a] = 0.0
                    for b in range(3):
                        R[0, a, b] = 1.0 if a == b else 0.0
                for j in range(1, n + 1):
                    row = table[i, j - 1]
                    par = parents[i, j - 1]
                    qj = q[t, i, j - 1]
                    ax0, ax1, ax2 = row[AX], row[AX + 1], row[AX + 2]
                    # B = R_place R(axis, q) (Rodrigues: I + sin K + (1 - cos) K^2), or
                    # R_place for a prismatic joint
                    if kinds[i, j - 1] == 0:
                        cs, sn = math.cos(qj), math.sin(qj)
                        u = 1.0 - cs
                        E[0, 0] = cs + u * ax0 * ax0
                        E[0, 1] = u * ax0 * ax1 - sn * ax2
                        E[0, 2] = u * ax0 * ax2 + sn * ax1
                        E[1, 0] = u * ax1 * ax0 + sn * ax2
                        E[1, 1] = cs + u * ax1 * ax1
                        E[1, 2] = u * ax1 * ax2 - sn * ax0
                        E[2, 0] = u * ax2 * ax0 - sn * ax1
                        E[2, 1] = u * ax2 * ax1 + sn * ax0
                        E[2, 2] = cs + u * ax2 * ax2
                        for a in range(3):
                            for b in range(3):
                                B[a, b] = (row[ROT + 3 * a] * E[0, b]
                                           + row[ROT + 3 * a + 1] * E[1, b]
                                           + row[ROT + 3 * a + 2] * E[2, b])
                    else:
                        for a in range(3):
                            for b in range(3):
                                B[a, b] = row[ROT + 3 * a + b]
                    for a in range(3):
                        p[j, a] = p[par, a] + (R[par, a, 0] * row[POS] + R[par, a, 1]
                                               * row[POS + 1] + R[par, a, 2] * row[POS + 2])
                        for b in range(3):
                            R[j, a, b] = (R[par, a, 0] * B[0, b] + R[par, a, 1] * B[1, b]
                                          + R[par, a, 2] * B[2, b])
                    for a in range(3):
                        w[j, a] = R[j, a, 0] * ax0 + R[j, a, 1] * ax1 + R[j, a, 2] * ax2
                    if kinds[i, j - 1] != 0:
                        for a in range(3):
                            p[j, a] += w[j, a] * qj
                for link in range(1, n + 1):
                    row = table[i, link - 1]
                    mass = row[MASS]
                    if mass <= 0.0:
                        continue
                    for a in range(3):
                        c[a] = p[link, a] + (R[link, a, 0] * row[COM]
                                             + R[link, a, 1] * row[COM + 1]
                                             + R[link, a, 2] * row[COM + 2])
                    # v_l = sum over the joints k that support link link of J_k q_k'
                    vel[:] = 0.0
                    k = link
                    while k > 0:
                        dqk = dq[t, i, k - 1]
                        if kinds[i, k - 1] == 0:
                            d0, d1, d2 = c[0] - p[k, 0], c[1] - p[k, 1], c[2] - p[k, 2]
                            vel[0] += (w[k, 1] * d2 - w[k, 2] * d1) * dqk
                            vel[1] += (w[k, 2] * d0 - w[k, 0] * d2) * dqk
                            vel[2] += (w[k, 0] * d1 - w[k, 1] * d0) * dqk
                        else:
                            for a in range(3):
                                vel[a] += w[k, a] * dqk
                        k = parents[i, k - 1]
                    s = 1.0 if math.isnan(zs) else 0.5 * (1.0 + math.tanh(
                        (zs - c[2]) / SURFACE_WIDTH))
                    speed = math.sqrt(vel[0] ** 2 + vel[1] ** 2 + vel[2] ** 2)
                    vb = s * rho * row[VOL]
                    vd = 0.5 * s * rho * cd * row[AREA] * speed
                    for a in range(3):
                        f[a] = -vb * g[a] - vd * vel[a]
                    k = link
                    while k > 0:
                        if kinds[i, k - 1] == 0:
                            d0, d1, d2 = c[0] - p[k, 0], c[1] - p[k, 1], c[2] - p[k, 2]
                            o[k - 1] += ((w[k, 1] * d2 - w[k, 2] * d1) * f[0]
                                         + (w[k, 2] * d0 - w[k, 0] * d2) * f[1]
                                         + (w[k, 0] * d1 - w[k, 1] * d0) * f[2])
                        else:
                            o[k - 1] += w[k, 0] * f[0] + w[k, 1] * f[1] + w[k, 2] * f[2]
                        k = parents[i, k - 1]
            if friction:
                for j in range(n):
                    v = dq[t, i, j]
                    row = table[i, j]
                    o[j] += -row[DAMP] * v - row[COUL] * math.tanh(v / FRICTION_VELOCITY)


@njit(cache=True)
def applied_torque(kinds, parents, table, params, limit, q, dq, tau, out):
    """out = clip(tau, -limit, limit) + tau_env(q, q') for one sample (1, N, n) (the plant's
    input at one RK4 stage)."""
    generalized_forces(kinds, parents, table, params, q, dq, out)
    N, n = tau.shape[1], tau.shape[2]
    for i in range(N):
        for j in range(n):
            u = tau[0, i, j]
            lim = limit[i, j]
            if u > lim:
                u = lim
            elif u < -lim:
                u = -lim
            out[0, i, j] += u



_I2, _F1, _F2, _F3 = types.int64[:, ::1], types.float64[::1], types.float64[:, ::1], \
    types.float64[:, :, ::1]
#: The signatures the plant calls them with (C-contiguous int64 / float64 arrays).
SIGNATURES = {
    "generalized_forces": (_I2, _I2, _F3, _F1, _F3, _F3, _F3),
    "applied_torque": (_I2, _I2, _F3, _F1, _F2, _F3, _F3, _F3, _F3),
}


def compile_kernels() -> None:
    """Compile (or load from numba's cache) both sums for :data:`SIGNATURES`."""
    for name, sig in SIGNATURES.items():
        globals()[name].compile(sig)  # (numba's compile returns if it is ready)
