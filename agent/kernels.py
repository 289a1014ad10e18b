"""Compiled inner loops of the perception core (numba, ``cache=True``).

These are the scalar loops of :mod:`agent.perception` that numpy cannot vectorise: the per-robot circle
fits (Gauss–Newton, then Levenberg–Marquardt on the ray model), the walk along a boundary run, and the
Newton solve for the closest point of a fitted polynomial. Each is the same algorithm, step for step, as
the numpy reference it replaced (``tests/test_perception.py`` holds them to it); compiled, a tick's
perception costs a fraction of what numpy's per-call overhead on 2-vectors did (README, "Cost per tick").

Pure functions of arrays and floats: no I/O, no clock. The machine code is cached next to this file
(``__pycache__``), so only the first process after an edit compiles (about 2 s).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from agent import filter_kernels, shape_kernels

# (constants passed in by agent.perception, which owns them)


@njit(cache=True)
def _solve2(a00, a01, a10, a11, b0, b1):
    """Cramer's rule for a 2×2 system; ok False when singular."""
    det = a00 * a11 - a01 * a10
    if not abs(det) > 1e-300:
        return 0.0, 0.0, False
    return (b0 * a11 - b1 * a01) / det, (a00 * b1 - a10 * b0) / det, True


@njit(cache=True)
def _ray_cost(r, ux, uy, cx, cy, radius):
    """Σ (r − t)² of the ray/circle model and whether every ray hits the disc."""
    cost = 0.0
    all_hit = True
    rr = radius * radius
    for m in range(r.size):
        along = ux[m] * cx + uy[m] * cy
        perp = ux[m] * cy - uy[m] * cx
        disc = rr - perp * perp
        if not disc > 0.0:
            all_hit = False
        s = math.sqrt(max(disc, 0.0))
        d = r[m] - (along - s)
        cost += d * d
    return cost, all_hit


@njit(cache=True)
def _ray_normal_eq(r, ux, uy, cx, cy, radius):
    """JᵀJ and Jᵀ(r − t) of the ray model at c (J = ∂t/∂c, gradient bounded near grazing)."""
    j00 = 0.0
    j01 = 0.0
    j11 = 0.0
    g0 = 0.0
    g1 = 0.0
    rr = radius * radius
    for m in range(r.size):
        along = ux[m] * cx + uy[m] * cy
        perp = ux[m] * cy - uy[m] * cx
        disc = rr - perp * perp
        s = math.sqrt(max(disc, 0.0))
        t = along - s
        s_eff = max(s, 0.05 * radius)
        k = perp / s_eff
        # E u = (−u_y, u_x)
        gx = ux[m] - k * uy[m]
        gy = uy[m] + k * ux[m]
        j00 += gx * gx
        j01 += gx * gy
        j11 += gy * gy
        res = r[m] - t
        g0 += gx * res
        g1 += gy * res
    return j00, j01, j11, g0, g1


@njit(cache=True)
def fit_disc(r, ux, uy, radius, step_tol, reject_tol):
    """Centre of a disc of known radius from its hit rays (``agent.perception._fit_one_robot``)."""
    n = r.size
    if n == 1:
        return (r[0] + radius) * ux[0], (r[0] + radius) * uy[0]
    mx = 0.0
    my = 0.0
    rmin = np.inf
    imin = 0
    for m in range(n):
        mx += ux[m]
        my += uy[m]
        if r[m] < rmin:
            rmin = r[m]
            imin = m
    norm = math.hypot(mx, my)
    if norm > 1e-12:
        mx /= norm
        my /= norm
    else:
        mx, my = ux[imin], uy[imin]
    cx = (rmin + radius) * mx
    cy = (rmin + radius) * my
    # Gauss–Newton on the point-to-circle distance
    for _ in range(30):
        a00 = 0.0
        a01 = 0.0
        a11 = 0.0
        b0 = 0.0
        b1 = 0.0
        for m in range(n):
            dx = r[m] * ux[m] - cx
            dy = r[m] * uy[m] - cy
            dist = max(math.hypot(dx, dy), 1e-12)
            res = dist - radius
            jx = -dx / dist
            jy = -dy / dist
            a00 += jx * jx
            a01 += jx * jy
            a11 += jy * jy
            b0 -= jx * res
            b1 -= jy * res
        sx, sy, ok = _solve2(a00, a01, a01, a11, b0, b1)
        if not ok:
            break
        cx += sx
        cy += sy
        if math.hypot(sx, sy) < step_tol:
            break
    # Levenberg–Marquardt polish on the ray/circle intersection model
    cost, all_hit = _ray_cost(r, ux, uy, cx, cy, radius)
    if not all_hit:
        return cx, cy
    lam = 1e-6
    j00, j01, j11, g0, g1 = _ray_normal_eq(r, ux, uy, cx, cy, radius)
    for _ in range(30):
        damp = lam * (j00 + j11)
        sx, sy, ok = _solve2(j00 + damp, j01, j01, j11 + damp, g0, g1)
        if not ok:
            break
        step = math.hypot(sx, sy)
        if step < step_tol:
            break
        cost_new, hit_new = _ray_cost(r, ux, uy, cx + sx, cy + sy, radius)
        if hit_new and cost_new <= cost:
            converged = step < 1e-14 * (1.0 + math.hypot(cx, cy))
            cx += sx
            cy += sy
            cost = cost_new
            j00, j01, j11, g0, g1 = _ray_normal_eq(r, ux, uy, cx, cy, radius)
            lam = max(lam * 0.3, 1e-12)
            if converged:
                break
        else:
            if step < reject_tol:
                break
            lam *= 10.0
            if lam > 1e6:
                break
    return cx, cy


@njit(cache=True)
def locate_all(r, lab, bearings, radius, step_tol, reject_tol):
    """Every robot label ≥ 0 seen (sorted) and its fitted centre: (labels (K,), centres (K, 2))."""
    seen = np.zeros(r.size, dtype=np.bool_)
    for m in range(r.size):
        seen[m] = lab[m] >= 0 and math.isfinite(r[m])
    ks = np.unique(lab[seen])
    out = np.empty((ks.size, 2))
    for i in range(ks.size):
        k = ks[i]
        cnt = 0
        for m in range(r.size):
            if seen[m] and lab[m] == k:
                cnt += 1
        rr = np.empty(cnt)
        ux = np.empty(cnt)
        uy = np.empty(cnt)
        j = 0
        for m in range(r.size):
            if seen[m] and lab[m] == k:
                rr[j] = r[m]
                ux[j] = math.cos(bearings[m])
                uy[j] = math.sin(bearings[m])
                j += 1
        cx, cy = fit_disc(rr, ux, uy, radius, step_tol, reject_tol)
        out[i, 0] = cx
        out[i, 1] = cy
    return ks, out


@njit(cache=True)
def contiguous_run(is_b, pts, m0, max_arc_m, jump_m, wraps):
    """The boundary run through ray ``m0`` (``agent.perception._contiguous_run``): ray indices in ray order,
    signed arc lengths, and whether each side was cut before reaching ``max_arc_m``."""
    m_total = is_b.size
    idx = np.empty(2 * m_total, dtype=np.int64)
    arc = np.empty(2 * m_total)
    counts = np.zeros(2, dtype=np.int64)
    blocked = np.zeros(2, dtype=np.bool_)
    for side in range(2):
        step = -1 if side == 0 else 1
        base = side * m_total
        s = 0.0
        prev = m0
        for _ in range(1, m_total):
            nxt = prev + step
            if wraps:
                nxt %= m_total
            elif not (0 <= nxt < m_total):
                blocked[side] = True
                break
            if nxt == m0:
                break
            if not is_b[nxt]:
                blocked[side] = True
                break
            chord = math.hypot(pts[nxt, 0] - pts[prev, 0], pts[nxt, 1] - pts[prev, 1])
            if chord > max(jump_m[nxt], jump_m[prev]):
                blocked[side] = True
                break
            s += chord
            idx[base + counts[side]] = nxt
            arc[base + counts[side]] = s * step
            counts[side] += 1
            prev = nxt
            if s > max_arc_m:
                break
    nb, na = counts[0], counts[1]
    indices = np.empty(nb + 1 + na, dtype=np.int64)
    arcs = np.empty(nb + 1 + na)
    for i in range(nb):
        indices[i] = idx[nb - 1 - i]
        arcs[i] = arc[nb - 1 - i]
    indices[nb] = m0
    arcs[nb] = 0.0
    for i in range(na):
        indices[nb + 1 + i] = idx[m_total + i]
        arcs[nb + 1 + i] = arc[m_total + i]
    return indices, arcs, blocked[0], blocked[1]


@njit(cache=True)
def _horner(c, u):
    acc = 0.0
    for k in range(c.size - 1, -1, -1):
        acc = acc * u + c[k]
    return acc


@njit(cache=True)
def closest_on_poly(coef, scale, qx, qy, lo, hi):
    """x in [lo, hi] minimising (x − qx)² + (y(x) − qy)² for y(x) = Σ coef_k (x/scale)^k: the minimum of a
    65-point grid, then Newton (``agent.perception._closest_on_poly``)."""
    nc = coef.size
    c1 = np.empty(max(nc - 1, 1))
    c1[0] = 0.0
    for k in range(1, nc):
        c1[k - 1] = k * coef[k]
    n1 = max(nc - 1, 1)
    c2 = np.empty(max(n1 - 1, 1))
    c2[0] = 0.0
    for k in range(1, n1):
        c2[k - 1] = k * c1[k]
    best = np.inf
    x = lo
    for i in range(65):
        g = lo + i * ((hi - lo) / 64.0)
        if i == 64:
            g = hi
        d = _horner(coef, g / scale) - qy
        f = (g - qx) ** 2 + d * d
        if f < best:
            best = f
            x = g
    for _ in range(30):
        y = _horner(coef, x / scale)
        y1 = _horner(c1, x / scale) / scale
        y2 = _horner(c2, x / scale) / (scale * scale)
        g = (x - qx) + (y - qy) * y1
        h = 1.0 + y1 * y1 + (y - qy) * y2
        if h <= 0.0:
            break
        x_new = min(max(x - g / h, lo), hi)
        if abs(x_new - x) < 1e-15 * (1.0 + abs(x)):
            x = x_new
            break
        x = x_new
    return x


def warm() -> None:
    """Compile (or load from the cache) every kernel once. The launcher calls it before it starts the
    agents, so that a fresh checkout compiles once, not once per agent process at the run's start."""
    r = np.array([1.0, 1.0, 1.0])
    u = np.array([0.0, 0.1, -0.1])
    ux, uy = np.cos(u), np.sin(u)
    fit_disc(r, ux, uy, 0.1, 1e-12, 1e-9)
    locate_all(r, np.array([0, 0, 0], dtype=np.int64), u, 0.1, 1e-12, 1e-9)
    pts = np.column_stack((r * ux, r * uy))
    contiguous_run(np.ones(3, dtype=np.bool_), pts, 1, 1.0, np.full(3, 1.0), True)
    closest_on_poly(np.array([0.0, 0.0, 1.0]), 1.0, 0.0, 1.0, -1.0, 1.0)
    filter_kernels.warm()                 # the shared filter's (agent.fusion)
    shape_kernels.warm()                  # the shape decomposition's and the law's (agent.shape, agent.control)
