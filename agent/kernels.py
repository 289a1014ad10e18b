"""Compiled inner loops of the perception core (numba, ``cache=True``).

These are the scalar loops of :mod:`agent.perception` that numpy cannot vectorise: the per-robot circle
fits (Gauss–Newton, then Levenberg–Marquardt on the ray model), the walk along a boundary run, and the
Newton solve for the closest point of a fitted polynomial. Each is the same algorithm, step for step, as
the numpy reference it replaced (``tests/unit/agent/test_perception.py`` holds them to it); compiled, a tick's
perception costs a fraction of what numpy's per-call overhead on 2-vectors did (docs/performance/index.md, "Cost per stage").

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
    """Centre of a disc of known radius from its hit rays (``tests/reference/perception.py: fit_one_robot``).

    It stays one function: one compiled kernel, called for every disc candidate and every located robot;
    split, it would add calls in those hot loops (numba's inlining of them is not guaranteed)."""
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
    """The boundary run through ray ``m0`` (``tests/reference/perception.py: contiguous_run``): ray indices
    in ray order, signed arc lengths, and whether each side was cut before reaching ``max_arc_m``."""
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
    65-point grid, then Newton (``tests/reference/perception.py: closest_on_poly``)."""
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


@njit(cache=True)
def _invert(m, n):
    """The inverse of the leading n × n block of ``m`` (Gauss–Jordan, partial pivoting); ok False when a
    pivot is not above 1e-13 of the largest diagonal entry (the block is singular at working precision)."""
    a = np.zeros((n, 2 * n))
    big = 0.0
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j]
        a[i, n + i] = 1.0
        big = max(big, abs(m[i, i]))
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if not abs(a[p, c]) > 1e-13 * big:
            return a[:, n:], False
        if p != c:
            for j in range(2 * n):
                a[c, j], a[p, j] = a[p, j], a[c, j]
        inv_p = 1.0 / a[c, c]
        for j in range(2 * n):
            a[c, j] *= inv_p
        for r in range(n):
            if r != c and a[r, c] != 0.0:
                f = a[r, c]
                for j in range(2 * n):
                    a[r, j] -= f * a[c, j]
    return a[:, n:].copy(), True


@njit(cache=True)
def _poly_lsq(x, y, scale, deg):
    """Least squares y ≈ Σ_k coef_k (x/scale)^k, k ≤ deg, by the normal equations: (coef, their inverse =
    the coefficients' covariance per unit variance of y). A degree the points cannot carry (a singular
    system) is lowered until they can; at degree 0 the covariance of a singular system is inf."""
    while True:
        nc = deg + 1
        m = np.zeros((nc, nc))
        b = np.zeros(nc)
        v = np.empty(nc)
        for i in range(x.size):
            u = x[i] / scale
            v[0] = 1.0
            for k in range(1, nc):
                v[k] = v[k - 1] * u
            for j in range(nc):
                b[j] += v[j] * y[i]
                for k in range(nc):
                    m[j, k] += v[j] * v[k]
        cov, ok = _invert(m, nc)
        if ok or deg == 0:
            coef = np.zeros(nc)
            for j in range(nc):
                for k in range(nc):
                    coef[j] += cov[j, k] * b[k]
            if not ok:
                cov[:, :] = np.inf
            return coef, cov
        deg -= 1


@njit(cache=True)
def _gains(cov, u, scale):
    """vᵀ cov v for v = ∂^d/∂x^d of the monomials (x/scale)^k at x = u·scale, d = 0, 1, 2: the variances
    of y, y′ and y″ per unit variance of the points' y."""
    nc = cov.shape[0]
    v0 = np.zeros(nc)
    v1 = np.zeros(nc)
    v2 = np.zeros(nc)
    for k in range(nc):
        v0[k] = u ** k
        if k >= 1:
            v1[k] = k * u ** (k - 1) / scale
        if k >= 2:
            v2[k] = k * (k - 1) * u ** (k - 2) / (scale * scale)
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for j in range(nc):
        for k in range(nc):
            g0 += v0[j] * cov[j, k] * v0[k]
            g1 += v1[j] * cov[j, k] * v1[k]
            g2 += v2[j] * cov[j, k] * v2[k]
    return g0, g1, g2


@njit(cache=True)
def _fit_local(px, py, ox, oy, eyx, eyy, qx, qy, half_m, extent, max_degree, out):
    """The local fit of ``agent.perception.closest_boundary_point`` (``tests/reference/perception.py:
    fit_local``): y(x) by least squares in the frame at (ox, oy) with y along (eyx, eyy), its closest point
    to q, the normal toward q, κ and the variance gains. ``out``: point x, y, normal x, y, κ, gains 0–2.
    The fit is :func:`_poly_lsq`'s, the gains :func:`_gains`'."""
    exx, exy = eyy, -eyx
    n = px.size
    x = np.empty(n)
    y = np.empty(n)
    for i in range(n):
        rx, ry = px[i] - ox, py[i] - oy
        x[i] = rx * exx + ry * exy
        y[i] = rx * eyx + ry * eyy
    scale = max(half_m, 1e-9)
    coef, cov = _poly_lsq(x, y, scale, min(max_degree, 3 if n >= 7 else 2))
    nc = coef.size
    qlx = (qx - ox) * exx + (qy - oy) * exy
    qly = (qx - ox) * eyx + (qy - oy) * eyy
    lo = x.min() - extent
    hi = x.max() + extent
    xs = closest_on_poly(coef, scale, qlx, qly, lo, hi)
    c1 = np.zeros(max(nc - 1, 1))
    for k in range(1, nc):
        c1[k - 1] = k * coef[k]
    c2 = np.zeros(max(nc - 2, 1))
    for k in range(1, nc - 1):
        c2[k - 1] = k * c1[k]
    u = xs / scale
    ys = _horner(coef, u)
    y1 = _horner(c1, u) / scale
    y2 = _horner(c2, u) / (scale * scale)
    norm = math.sqrt(1.0 + y1 * y1)
    nlx, nly = -y1 / norm, 1.0 / norm
    kappa = y2 / norm ** 3
    ptx = ox + xs * exx + ys * eyx
    pty = oy + xs * exy + ys * eyy
    nx = nlx * exx + nly * eyx
    ny = nlx * exy + nly * eyy
    g0, g1, g2 = _gains(cov, u, scale)
    g1 /= norm ** 4
    g2 /= norm ** 6
    dx, dy = qx - ptx, qy - pty
    if dx * nx + dy * ny < 0.0 and math.hypot(dx, dy) > 1e-9:   # orient toward the query
        nx, ny, kappa = -nx, -ny, -kappa
    out[0], out[1], out[2], out[3], out[4] = ptx, pty, nx, ny, kappa
    out[5], out[6], out[7] = g0, g1, g2


@njit(cache=True)
def _window(run_pts, along, half, enough, min_points):
    """The run points of the window, in run order: those with ``along`` ≤ h, or, when not ``enough`` of
    them (oblique or sparse hits), the ``min_points`` nearest the centre (ties by run order)."""
    n = along.size
    if enough:
        sel = along <= half
    else:
        sel = np.zeros(n, dtype=np.bool_)
        order = np.argsort(along, kind="mergesort")
        for i in range(min(min_points, n)):
            sel[order[i]] = True
    used = 0
    for i in range(n):
        if sel[i]:
            used += 1
    px = np.empty(used)
    py = np.empty(used)
    j = 0
    for i in range(n):
        if sel[i]:
            px[j], py[j] = run_pts[i, 0], run_pts[i, 1]
            j += 1
    return px, py


@njit(cache=True)
def fit_run(run_pts, arc, ox, oy, range_m, qx, qy, half, spacing_m, min_points, range_noise_m, fixed_window,
            max_turn_rad, min_half_window_rays):
    """Step 10 of ``agent.perception.closest_boundary_point`` on one boundary run, whole
    (``agent.perception._fit_run`` documents it; ``tests/reference/perception.py: fit_run`` is its numpy
    reference): two passes of the local fit, the window shrunk where the tangent turns too fast.
    Returns an array: point x, y, normal x, y, κ, gains 0–2, the points used, the half-window h."""
    max_degree = 2 if range_noise_m > 0.0 else 3
    tx, ty = qx - ox, qy - oy
    d0 = math.hypot(tx, ty)
    if d0 > 1e-9 * (1.0 + range_m):
        eyx, eyy = tx / d0, ty / d0
    else:
        eyx, eyy = -ox / range_m, -oy / range_m
    n = run_pts.shape[0]
    res = np.empty(10)
    res[0], res[1], res[2], res[3], res[4] = ox, oy, eyx, eyy, 0.0
    res[5] = res[6] = res[7] = np.inf
    res[8] = 0.0
    fit = np.empty(8)
    arc_c = 0.0
    along = np.empty(n)
    for _pass in range(2):
        for _shrink in range(3):
            count = 0
            for i in range(n):       # the tangent coordinate; the arc-length guard: no re-entry
                a = (run_pts[i, 0] - ox) * eyy - (run_pts[i, 1] - oy) * eyx
                along[i] = abs(a) if abs(arc[i] - arc_c) <= 2.0 * half + spacing_m else np.inf
                if along[i] <= half:
                    count += 1
            px, py = _window(run_pts, along, half, count >= min_points, min_points)
            used = px.size
            _fit_local(px, py, ox, oy, eyx, eyy, qx, qy, half, spacing_m, max_degree, fit)
            res[:8] = fit
            res[8] = used
            kappa = fit[4]
            if fixed_window or abs(kappa) * half <= max_turn_rad:
                break
            new_half = max(max_turn_rad / abs(kappa), min_half_window_rays * spacing_m)
            if new_half >= half:
                break
            half = new_half
        ox, oy, eyx, eyy = res[0], res[1], res[2], res[3]
        best = np.inf
        for i in range(n):
            d = math.hypot(run_pts[i, 0] - ox, run_pts[i, 1] - oy)
            if d < best:
                best = d
                arc_c = arc[i]
    res[9] = half
    return res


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
    run = np.array([[-0.2, 1.0], [-0.1, 1.0], [0.0, 1.0], [0.1, 1.0], [0.2, 1.0]])
    fit_run(run, np.arange(5) * 0.1, 0.0, 1.0, 1.0, 0.0, 0.0, 0.25, 0.1, 3, 0.0, False, 0.35, 3.5)
    b = np.linspace(-np.pi, np.pi, 8, endpoint=False)       # an unlabelled scan's segmentation, association
    segment_scan(np.full(8, 2.0), b, True, 0.1, 0.0, 4.0, 6.0, 3.0, 2e-3, 1e-12, 1e-9)
    greedy_pairs(np.ones((2, 2)), np.full(2, 2.0), 0.1)
    cva = np.zeros((2, 3, 2))                # the association's tracks (agent.association)
    discs = np.array([[1.0, 0.0], [0.0, 1.0]])
    gate_near_discs(np.array([-2, -2], dtype=np.int64), np.ones(2), np.ones(2), np.zeros(2), discs, 0.1, -2, -3)
    pred, _, pairs, _, _ = track_match(cva, np.full(2, 0.02), discs, 0.1, 1.0, 0.5, 0.05)
    track_update(pred, discs, np.full(2, 0.02), cva, np.array([0, 1], dtype=np.int64), np.array([0, 1], dtype=np.int64),
                 0.5, 0.1)
    filter_kernels.warm()                 # the shared filter's (agent.fusion)
    shape_kernels.warm()                  # the shape decomposition's and the law's (agent.shape, agent.control)


# -- segmentation of an unlabelled scan (agent.perception.segment_scan) ------------------------------------

@njit(cache=True)
def _wrap_pi(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _disc_test(rr, ux, uy, radius, sigma, res_k, res_floor, step_tol, reject_tol):
    """Fit a disc of known radius to the points (rr·u); (centre x, centre y, rms residual, in front):
    rms of |P − c| − ρ, and whether the centre lies behind the points as seen from the sensor (the
    mean of (c − P)·P̂ ≥ 0: a disc seen from outside, not a concave piece of curve)."""
    n = rr.size
    cx, cy = fit_disc(rr, ux, uy, radius, step_tol, reject_tol)
    sse = 0.0
    behind = 0.0
    for m in range(n):
        px = rr[m] * ux[m]
        py = rr[m] * uy[m]
        d = math.hypot(px - cx, py - cy) - radius
        sse += d * d
        behind += (cx - px) * ux[m] + (cy - py) * uy[m]
    rms = math.sqrt(sse / n)
    return cx, cy, rms, behind / n >= 0.0


@njit(cache=True)
def _expected_rays(cx, cy, radius, bearings):
    """How many rays of the scan a whole disc of radius ρ centred at c would return (bearing within
    asin(ρ/|c|) of the centre's bearing): the integers in an interval of ray indices (rays are uniform)."""
    d = math.hypot(cx, cy)
    M = bearings.size
    if d <= radius or M < 2:
        return M
    half = math.asin(radius / d)
    inc = bearings[1] - bearings[0]
    rel = _wrap_pi(math.atan2(cy, cx) - bearings[0]) / inc     # the centre's bearing in ray indices
    w = half / abs(inc)
    lo = math.floor(rel - w) + 1                                # first index strictly inside
    hi = math.ceil(rel + w) - 1                                 # last index strictly inside
    return min(max(hi - lo + 1, 0), M)


@njit(cache=True)
def segment_scan(r, bearings, wraps, radius, sigma, jump_factor, jump_sigma_k, res_k, res_floor,
                 step_tol, reject_tol):
    """Split a scan into boundary returns and robot discs of known radius, from the ranges alone.

    1. Breakpoints: consecutive returns further apart than ``jump_factor`` ray spacings at their range
       (+ ``jump_sigma_k``·σ) start a new segment (a full scan wraps across its seam).
    2. Each segment: a chord (first to last point) no longer than a disc's diameter (+ 6σ) is a disc
       candidate: a circle fit of radius ρ (``fit_disc``) with rms residual ≤ res_k·σ + res_floor, the
       centre behind the points, and the arc test — the segment has no more rays than a whole disc there
       would return, and (unless a nearer return hides one end) no fewer than that minus one (two returns
       only count for a disc so far away that it returns at most three). A segment
       up to two diameters long is tried as two discs touching in range (the best split with both fits
       passing). Anything longer is boundary. A segment up to two diameters that fails is boundary when a
       nearer return hides one of its ends (a sliver seen past robots) and it has ≥ 5 returns; otherwise
       (too few returns to tell, or in front of both neighbours like a robot) it is gated out.

    Returns ``(cls (M,), centres (D, 2), info (D, 4))``: cls −1 no return, −2 boundary, −3 gated out, d ≥ 0
    disc d; info rows (rays, rms residual m, complete (neither end hidden by a nearer return), first ray).

    It stays one function: one compiled kernel runs every scan, and splitting its segment loop would cost
    calls in that hot loop (numba's inlining of them is not guaranteed).
    """
    M = r.size
    valid = np.zeros(M, dtype=np.bool_)
    ux = np.empty(M)
    uy = np.empty(M)
    for m in range(M):
        valid[m] = math.isfinite(r[m])
        ux[m] = math.cos(bearings[m])
        uy[m] = math.sin(bearings[m])
    inc = abs(bearings[1] - bearings[0]) if M > 1 else 2.0 * math.pi
    linked = np.zeros(M, dtype=np.bool_)          # ray m and m + 1 in one segment
    for m in range(M):
        nxt = m + 1
        if nxt == M:
            if not wraps:
                continue
            nxt = 0
        if not (valid[m] and valid[nxt]):
            continue
        chord = math.hypot(r[m] * ux[m] - r[nxt] * ux[nxt], r[m] * uy[m] - r[nxt] * uy[nxt])
        thr = jump_factor * min(r[m], r[nxt]) * inc + jump_sigma_k * sigma
        linked[m] = chord <= thr
    cls = np.full(M, -1, dtype=np.int64)
    centres = np.empty((2 * M, 2))
    info = np.empty((2 * M, 4))
    nd = 0
    # start right after a break (or at 0 when every ray links to the next: one closed segment)
    s0 = 0
    for m in range(M):
        if not linked[m]:
            s0 = (m + 1) % M
            break
    idx = np.empty(M, dtype=np.int64)
    i = 0
    diam_tol = 2.0 * radius + 6.0 * sigma + 1e-3
    while i < M:
        m0 = (s0 + i) % M
        if not valid[m0]:
            i += 1
            continue
        L = 0
        while True:
            m = (s0 + i + L) % M
            idx[L] = m
            L += 1
            if not linked[m] or L >= M:
                break
        i += L
        first = idx[0]
        last = idx[L - 1]
        ext = math.hypot(r[first] * ux[first] - r[last] * ux[last], r[first] * uy[first] - r[last] * uy[last])
        # ends hidden by a nearer return (the neighbour outside the segment is valid and nearer)
        before = (first - 1) % M
        after = (last + 1) % M
        hid_lo = (wraps or first > 0) and valid[before] and r[before] < r[first]
        hid_hi = (wraps or last < M - 1) and valid[after] and r[after] < r[last]
        kind = -2
        if L < M and ext <= diam_tol:
            if L >= 2:
                rr = np.empty(L)
                uxs = np.empty(L)
                uys = np.empty(L)
                for a in range(L):
                    rr[a] = r[idx[a]]
                    uxs[a] = ux[idx[a]]
                    uys[a] = uy[idx[a]]
                cx, cy, rms, front = _disc_test(rr, uxs, uys, radius, sigma, res_k, res_floor, step_tol, reject_tol)
                ok = front and rms <= res_k * sigma + res_floor
                if ok:
                    n_exp = _expected_rays(cx, cy, radius, bearings)
                    if L > n_exp + 1 or (not (hid_lo or hid_hi) and L < n_exp - 1) or (L == 2 and n_exp > 3):
                        ok = False
                if ok:
                    centres[nd, 0] = cx
                    centres[nd, 1] = cy
                    info[nd, 0] = L
                    info[nd, 1] = rms
                    info[nd, 2] = 0.0 if (hid_lo or hid_hi) else 1.0
                    info[nd, 3] = first
                    for a in range(L):
                        cls[idx[a]] = nd
                    nd += 1
                    continue
            # not a disc: a sliver of boundary seen past nearer returns, or something sticking out in front
            # of its surroundings (a disc the tests could not confirm): gated out
            kind = -2 if L >= 5 and (hid_lo or hid_hi) else -3
        elif L < M and ext <= 2.0 * diam_tol and L >= 6:
            best = np.inf
            bk = -1
            bc = np.zeros(6)
            for k in range(3, L - 2):
                ok2 = True
                sse = 0.0
                out = np.zeros(6)
                for side in range(2):
                    a0 = 0 if side == 0 else k
                    a1 = k if side == 0 else L
                    n = a1 - a0
                    rr = np.empty(n)
                    uxs = np.empty(n)
                    uys = np.empty(n)
                    for a in range(n):
                        rr[a] = r[idx[a0 + a]]
                        uxs[a] = ux[idx[a0 + a]]
                        uys[a] = uy[idx[a0 + a]]
                    cx, cy, rms, front = _disc_test(rr, uxs, uys, radius, sigma, res_k, res_floor, step_tol,
                                                    reject_tol)
                    if not front or rms > res_k * sigma + res_floor or n > _expected_rays(cx, cy, radius, bearings) + 1:
                        ok2 = False
                        break
                    sse += rms * rms * n
                    out[3 * side] = cx
                    out[3 * side + 1] = cy
                    out[3 * side + 2] = rms
                if ok2 and sse < best:
                    best = sse
                    bk = k
                    bc[:] = out
            if bk >= 0:
                for side in range(2):
                    a0 = 0 if side == 0 else bk
                    a1 = bk if side == 0 else L
                    centres[nd, 0] = bc[3 * side]
                    centres[nd, 1] = bc[3 * side + 1]
                    info[nd, 0] = a1 - a0
                    info[nd, 1] = bc[3 * side + 2]
                    info[nd, 2] = 0.0
                    info[nd, 3] = idx[a0]
                    for a in range(a0, a1):
                        cls[idx[a]] = nd
                    nd += 1
                continue
            if not (hid_lo or hid_hi):
                kind = -3    # in front of both neighbours and no pair of discs: not boundary either
        for a in range(L):
            cls[idx[a]] = kind
    return cls, centres[:nd].copy(), info[:nd].copy()


@njit(cache=True)
def greedy_pairs(dist, gate, margin):
    """``agent.association.greedy_pairs``: rows (predictions) paired with columns (discs) by increasing distance
    within each row's gate; a pairing that another free column or row takes within ``margin`` of it is left
    ambiguous. Returns (pairs (P, 2) int64, ambiguous rows (R,) bool, ambiguous columns (C,) bool)."""
    R, C = dist.shape
    d = np.empty((R, C))
    for i in range(R):
        for j in range(C):
            d[i, j] = dist[i, j] if dist[i, j] <= gate[i] else np.inf
    pairs = np.empty((min(R, C), 2), dtype=np.int64)
    amb_r = np.zeros(R, dtype=np.bool_)
    amb_c = np.zeros(C, dtype=np.bool_)
    n = 0
    for _ in range(min(R, C)):
        best = np.inf
        bi = -1
        bj = -1
        for i in range(R):
            for j in range(C):
                if d[i, j] < best:
                    best = d[i, j]
                    bi = i
                    bj = j
        if bi < 0:
            break
        rmin = np.inf
        rarg = -1
        for j in range(C):
            if j != bj and d[bi, j] < rmin:
                rmin = d[bi, j]
                rarg = j
        cmin = np.inf
        carg = -1
        for i in range(R):
            if i != bi and d[i, bj] < cmin:
                cmin = d[i, bj]
                carg = i
        if rmin < best + margin or cmin < best + margin:
            amb_r[bi] = True
            amb_c[bj] = True
            if cmin < best + margin:
                amb_r[carg] = True
            if rmin < best + margin:
                amb_c[rarg] = True
        else:
            pairs[n, 0] = bi
            pairs[n, 1] = bj
            n += 1
        for j in range(C):
            d[bi, j] = np.inf
        for i in range(R):
            d[i, bj] = np.inf
    return pairs[:n].copy(), amb_r, amb_c


@njit(cache=True)
def gate_near_discs(lab, r, cos_b, sin_b, centres, limit, boundary, gated):
    """``agent.association``: every ray labelled ``boundary`` whose return lies within ``limit`` of one of
    ``centres`` (body frame) is relabelled ``gated``, in place; returns how many were."""
    n = 0
    for i in range(lab.size):
        if lab[i] != boundary:
            continue
        px = r[i] * cos_b[i]
        py = r[i] * sin_b[i]
        g = np.inf
        for k in range(centres.shape[0]):
            h = math.hypot(px - centres[k, 0], py - centres[k, 1])
            if h < g:
                g = h
        if g < limit:
            lab[i] = gated
            n += 1
    return n


@njit(cache=True)
def track_match(cva, dt, discs, gate0, growth, gate_max, margin):
    """``agent.association``'s track step: each track's disc predicted (centre + velocity·dt + ½·a·dt², from
    ``cva`` (T, 3, 2) = centre, velocity, acceleration), its gate (``gate0`` + ``growth``·dt², at most
    ``gate_max``) and the predictions paired with ``discs`` (:func:`greedy_pairs`). Returns (pred, gate,
    pairs, ambiguous rows, ambiguous columns)."""
    T = cva.shape[0]
    K = discs.shape[0]
    pred = np.empty((T, 2))
    gate = np.empty(T)
    dist = np.empty((T, K))
    for i in range(T):
        h = dt[i]
        hh = h * h
        for c in range(2):
            pred[i, c] = cva[i, 0, c] + cva[i, 1, c] * h + 0.5 * cva[i, 2, c] * hh
        gate[i] = min(gate0 + growth * h * h, gate_max)
        for d in range(K):
            dist[i, d] = math.hypot(pred[i, 0] - discs[d, 0], pred[i, 1] - discs[d, 1])
    pairs, amb_r, amb_c = greedy_pairs(dist, gate, margin)
    return pred, gate, pairs, amb_r, amb_c


@njit(cache=True)
def track_update(pred, discs, dt, cva, rows, cols, alpha, beta):
    """``agent.association``'s α-β update of the tracks ``rows`` on their discs ``cols``: the centre moves
    ``alpha`` of the residual; the velocity, when time has passed, takes the acceleration and ``beta`` of
    the residual over the time. Returns (centres, velocities), one row per pair."""
    m = rows.size
    cen = np.empty((m, 2))
    vel = np.empty((m, 2))
    for k in range(m):
        i = rows[k]
        h = dt[i]
        for c in range(2):
            res = discs[cols[k], c] - pred[i, c]
            cen[k, c] = pred[i, c] + alpha * res
            v = cva[i, 1, c]
            if h > 0:
                v = v + cva[i, 2, c] * h + (beta / h) * res
            vel[k, c] = v
    return cen, vel
