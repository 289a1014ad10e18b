"""Compiled shape decomposition (numba, ``cache=True``): the loops behind ``agent.shape``.

The formation's decomposition r_i = r_c + R(ψ) ρ_i(s) — the fan's shape variables, the body positions and
their derivatives, the locked inertia, the vector potentials, the shape metric, the Jacobian and the
velocity split — runs several times per agent tick (the fused state, its chart, the law, the monitor). In
numpy it is some thirty calls on arrays of a few elements each, whose overhead dominated; here it is one
call. The formulas are ``agent.shape``'s, documented there.

Pure functions of arrays: no I/O, no clock.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def shape_of(r):
    """Shape variables s (2N − 3,) of positions r (N, 2) (``agent.shape.shape_from_positions``)."""
    n = r.shape[0]
    s = np.empty(2 * n - 3)
    d0x = r[1, 0] - r[0, 0]
    d0y = r[1, 1] - r[0, 1]
    s[0] = math.hypot(d0x, d0y)
    a0 = math.atan2(d0y, d0x)
    for k in range(2, n):
        dx = r[k, 0] - r[0, 0]
        dy = r[k, 1] - r[0, 1]
        s[2 * k - 3] = math.hypot(dx, dy)
        a = math.atan2(dy, dx) - a0
        s[2 * k - 2] = np.mod(a, TWO_PI)             # into [0, 2π), as numpy's
    return s


@njit(cache=True)
def body(s):
    """ρ (N, 2) and D = ∂ρ/∂s (N, 2, 2N − 3), COM-centred, gauge frame (``agent.shape.body_positions``)."""
    n_s = s.shape[0]
    n = (n_s + 3) // 2
    p = np.zeros((n, 2))
    dp = np.zeros((n, 2, n_s))
    p[1, 0] = s[0]
    dp[1, 0, 0] = 1.0
    for k in range(2, n):
        dist = s[2 * k - 3]
        ang = s[2 * k - 2]
        c = math.cos(ang)
        sn = math.sin(ang)
        p[k, 0] = dist * c
        p[k, 1] = dist * sn
        dp[k, 0, 2 * k - 3] = c
        dp[k, 1, 2 * k - 3] = sn
        dp[k, 0, 2 * k - 2] = -dist * sn
        dp[k, 1, 2 * k - 2] = dist * c
    mx = 0.0
    my = 0.0
    for i in range(n):
        mx += p[i, 0]
        my += p[i, 1]
    mx /= n
    my /= n
    rho = np.empty((n, 2))
    for i in range(n):
        rho[i, 0] = p[i, 0] - mx
        rho[i, 1] = p[i, 1] - my
    D = np.empty((n, 2, n_s))
    for a in range(2):
        for m in range(n_s):
            mean = 0.0
            for i in range(n):
                mean += dp[i, a, m]
            mean /= n
            for i in range(n):
                D[i, a, m] = dp[i, a, m] - mean
    return rho, D


@njit(cache=True)
def geometry_of(s):
    """(ρ, D, I, A, G, Z, ∂Z/∂s) at shape s (``agent.shape.geometry``)."""
    rho, D = body(s)
    n = rho.shape[0]
    n_s = s.shape[0]
    inertia = 0.0
    for i in range(n):
        inertia += rho[i, 0] * rho[i, 0] + rho[i, 1] * rho[i, 1]
    A = np.zeros(n_s)
    dI = np.zeros(n_s)
    for m in range(n_s):
        ia = 0.0
        di = 0.0
        for i in range(n):
            ia += rho[i, 0] * D[i, 1, m] - rho[i, 1] * D[i, 0, m]
            di += rho[i, 0] * D[i, 0, m] + rho[i, 1] * D[i, 1, m]
        A[m] = ia / inertia
        dI[m] = 2.0 * di
    G = np.empty((n_s, n_s))
    for a in range(n_s):
        for b in range(a, n_s):
            acc = 0.0
            for i in range(n):
                acc += D[i, 0, a] * D[i, 0, b] + D[i, 1, a] * D[i, 1, b]
            v = acc - inertia * A[a] * A[b]
            G[a, b] = v
            G[b, a] = v
    Z = math.sqrt(inertia)
    return rho, D, inertia, A, G, Z, dI / (2.0 * Z)


@njit(cache=True)
def jacobian_of(rho, D, psi):
    """J = ∂(r₀ … r_{N−1}) / ∂(r_c, ψ, s), 2N × 2N (``agent.shape.jacobian``)."""
    n = rho.shape[0]
    n_s = D.shape[2]
    c = math.cos(psi)
    s = math.sin(psi)
    J = np.zeros((2 * n, 2 * n))
    for i in range(n):
        J[2 * i, 0] = 1.0
        J[2 * i + 1, 1] = 1.0
        # R E ρ = R (−ρ_y, ρ_x)
        ex = -rho[i, 1]
        ey = rho[i, 0]
        J[2 * i, 2] = c * ex - s * ey
        J[2 * i + 1, 2] = s * ex + c * ey
        for m in range(n_s):
            dx = D[i, 0, m]
            dy = D[i, 1, m]
            J[2 * i, 3 + m] = c * dx - s * dy
            J[2 * i + 1, 3 + m] = s * dx + c * dy
    return J


@njit(cache=True)
def solve(A, b):
    """x with A x = b (Gaussian elimination, partial pivoting); NaNs when A is singular."""
    m = A.shape[0]
    M = A.copy()
    x = b.copy()
    for col in range(m):
        piv = col
        big = abs(M[col, col])
        for r in range(col + 1, m):
            if abs(M[r, col]) > big:
                big = abs(M[r, col])
                piv = r
        if not big > 0.0:
            return np.full(m, np.nan)
        if piv != col:
            for c in range(m):
                t = M[col, c]
                M[col, c] = M[piv, c]
                M[piv, c] = t
            t = x[col]
            x[col] = x[piv]
            x[piv] = t
        inv = 1.0 / M[col, col]
        for r in range(col + 1, m):
            f = M[r, col] * inv
            if f != 0.0:
                for c in range(col, m):
                    M[r, c] -= f * M[col, c]
                x[r] -= f * x[col]
    for r in range(m - 1, -1, -1):
        acc = x[r]
        for c in range(r + 1, m):
            acc -= M[r, c] * x[c]
        x[r] = acc / M[r, r]
    return x


@njit(cache=True)
def decompose_of(r, v):
    """(s, ρ, D, I, A, G, Z, ∂Z/∂s, ψ, q̇ = J⁻¹ v) for positions r (N, 2) and inertial velocities v
    (``agent.shape.decompose``)."""
    s = shape_of(r)
    rho, D, inertia, A, G, Z, dZ = geometry_of(s)
    psi = math.atan2(r[1, 1] - r[0, 1], r[1, 0] - r[0, 0])
    J = jacobian_of(rho, D, psi)
    qdot = solve(J, v.copy().reshape(-1))
    return s, rho, D, inertia, A, G, Z, dZ, psi, qdot


@njit(cache=True)
def potential(s, s0, rho, D, pj, pk, pair_d0, contact, k_s, k_pair):
    """(U(s), ∂U/∂s) of ``agent.control.shape_potential``: per-variable barriers (distances at odd
    indices and s[0], angles at even indices ≥ 2) plus every listed pair's barrier; U = +inf (and the
    variables' part of the gradient) outside the admissible set."""
    n_s = s.shape[0]
    F = np.zeros(n_s)
    U = 0.0
    for m in range(n_s):
        ang = m >= 2 and m % 2 == 0
        x = s[m]
        if not x > 0.0 or (ang and x >= TWO_PI):
            return np.inf, np.zeros(n_s)
        x0 = s0[m]
        if ang:
            g = x * (TWO_PI - x)
            U += k_s * TWO_PI * (x - x0) ** 2 / g
            q = 2.0 * g - (x - x0) * (TWO_PI - 2.0 * x)
            F[m] = k_s * TWO_PI * (x - x0) * q / (g * g)
        else:
            U += k_s * (x - x0) ** 2 / x
            F[m] = k_s * (x - x0) * (x + x0) / (x * x)
    if k_pair > 0.0:
        for p in range(pj.size):
            if math.hypot(rho[pj[p], 0] - rho[pk[p], 0], rho[pj[p], 1] - rho[pk[p], 1]) <= contact:
                return np.inf, F
        for p in range(pj.size):
            j = pj[p]
            k = pk[p]
            dx = rho[j, 0] - rho[k, 0]
            dy = rho[j, 1] - rho[k, 1]
            dist = math.hypot(dx, dy)
            g = dist - contact
            d0 = pair_d0[p]
            U += k_pair * (dist - d0) ** 2 / g
            du = k_pair * (dist - d0) * (dist + d0 - 2.0 * contact) / (g * g) / dist
            for m in range(n_s):
                F[m] += du * (dx * (D[j, 0, m] - D[k, 0, m]) + dy * (D[j, 1, m] - D[k, 1, m]))
    return U, F


def warm() -> None:
    """Compile (or load from the cache) every kernel once."""
    r = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 0.8]])
    s, rho, D = decompose_of(r, np.ones((3, 2)))[:3]
    shape_of(r)                        # (the ones the firmware also calls from Python, not only from kernels)
    body(s)
    geometry_of(s)
    jacobian_of(rho, D, 0.1)
    potential(s, s, rho, D, np.array([0, 0, 1]), np.array([1, 2, 2]), np.ones(3), 0.2, 1.0, 1.0)
    solve(np.eye(2), np.ones(2))
