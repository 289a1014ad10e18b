"""Numpy twins of the firmware's compiled perception loops (``agent.kernels``), for the tests that hold
the kernels to them (tests/unit/agent/test_perception.py): the disc fit (``kernels.fit_disc``), the
boundary run (``kernels.contiguous_run``), the closest point of a fitted polynomial
(``kernels.closest_on_poly``) and the fit of a boundary run (``kernels.fit_run``). Same steps, same stop
tests, numpy instead of scalar loops (and LAPACK's least squares where the kernel solves the normal
equations)."""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.perception import CENTRE_REJECT_TOL_M, CENTRE_STEP_TOL_M, MAX_TURN_RAD, MIN_HALF_WINDOW_RAYS

E = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotation by +90°


def _solve2(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """x with a x = b for a 2×2 system (Cramer's rule: no LAPACK call overhead); None if singular."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    if not abs(det) > 1e-300:
        return None
    return np.array([(b[0] * a[1, 1] - b[1] * a[0, 1]) / det, (a[0, 0] * b[1] - a[1, 0] * b[0]) / det])


def _circle_geometric_gn(
    pts: NDArray[np.float64], c0: NDArray[np.float64], radius_m: float, iters: int = 30
) -> NDArray[np.float64]:
    """Gauss–Newton on the centre c minimising Σ (|P_m − c| − ρ)² (point-to-circle residuals)."""
    c = c0.copy()
    for _ in range(iters):
        diff = pts - c
        dist = np.hypot(diff[:, 0], diff[:, 1])
        dist = np.maximum(dist, 1e-12)
        res = dist - radius_m
        jac = -diff / dist[:, None]          # ∂res/∂c
        step = _solve2(jac.T @ jac, -(jac.T @ res))
        if step is None:
            break
        c = c + step
        if np.hypot(*step) < CENTRE_STEP_TOL_M:
            break
    return c


def _ray_model(
    u: NDArray[np.float64], c: NDArray[np.float64], radius_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Predicted range of each unit ray ``u`` to the circle (c, ρ), its gradient wrt c, and hit mask.

    t(c) = u·c − √(ρ² − (u×c)²); ∂t/∂c = u + (u×c)/√(…) · E u. Missing rays get the closest-approach
    range u·c (continuous at tangency) and hit = False.
    """
    along = u @ c
    perp = u[:, 0] * c[1] - u[:, 1] * c[0]
    disc = radius_m**2 - perp**2
    hit = disc > 0.0
    s = np.sqrt(np.maximum(disc, 0.0))
    t = along - s
    s_eff = np.maximum(s, 0.05 * radius_m)   # bounded gradient near grazing
    eu = u @ E.T
    grad = u + (perp / s_eff)[:, None] * eu
    return t, grad, hit


def fit_one_robot(
    r: NDArray[np.float64], u: NDArray[np.float64], radius_m: float
) -> NDArray[np.float64]:
    """Centre of a disc of known radius from its hit rays (ranges ``r``, unit directions ``u``)."""
    if r.size == 1:
        return (r[0] + radius_m) * u[0]
    mean_dir = u.sum(axis=0)                 # vector mean: no seam at 0/2π
    norm = np.hypot(*mean_dir)
    mean_dir = mean_dir / norm if norm > 1e-12 else u[np.argmin(r)]
    c = (r.min() + radius_m) * mean_dir
    pts = r[:, None] * u
    c = _circle_geometric_gn(pts, c, radius_m)
    # Polish with the ray/circle intersection model: the ML estimate under Gaussian *range* noise.
    # Levenberg–Marquardt style: only steps that keep every ray on the disc and lower the cost.
    t, grad, hit = _ray_model(u, c, radius_m)
    if not hit.all():
        return c
    cost = float(np.sum((r - t) ** 2))
    lam = 1e-6
    for _ in range(30):
        jtj = grad.T @ grad
        g = grad.T @ (r - t)
        step = _solve2(jtj + lam * (jtj[0, 0] + jtj[1, 1]) * np.eye(2), g)
        if step is None:
            break
        if np.hypot(*step) < CENTRE_STEP_TOL_M:
            break   # at the optimum to far below any range noise (steps beyond are round-off)
        t_new, grad_new, hit_new = _ray_model(u, c + step, radius_m)
        cost_new = float(np.sum((r - t_new) ** 2))
        if hit_new.all() and cost_new <= cost:
            converged = np.hypot(*step) < 1e-14 * (1.0 + np.hypot(*c))
            c, t, grad, cost = c + step, t_new, grad_new, cost_new
            lam = max(lam * 0.3, 1e-12)
            if converged:
                break
        else:
            if np.hypot(*step) < CENTRE_REJECT_TOL_M:
                break   # a rejected step this small: at the optimum up to round-off in the cost
            lam *= 10.0
            if lam > 1e6:
                break
    return c


def contiguous_run(
    is_b: NDArray[np.bool_],
    pts: NDArray[np.float64],
    m0: int,
    max_arc_m: float,
    jump_m: NDArray[np.float64],
    wraps: bool,
) -> tuple[NDArray[np.int64], NDArray[np.float64], bool, bool]:
    """Ray indices of the boundary run through ``m0``, in ray order, out to arc length ``max_arc_m``.

    Returns ``(indices, signed_arc_m, blocked_before, blocked_after)``; ``blocked_*`` is True when the
    run on that side ended on a non-boundary ray, a depth jump or the end of a partial scan, before
    reaching ``max_arc_m``.
    """
    m_total = is_b.size
    sides: list[tuple[list[int], list[float], bool]] = []
    for step in (-1, +1):
        idx: list[int] = []
        arc: list[float] = []
        s = 0.0
        prev = m0
        blocked = False
        for _ in range(1, m_total):
            nxt = prev + step
            if wraps:
                nxt %= m_total
            elif not 0 <= nxt < m_total:
                blocked = True
                break
            if nxt == m0:
                break
            if not is_b[nxt]:
                blocked = True
                break
            chord = float(np.hypot(*(pts[nxt] - pts[prev])))
            if chord > max(jump_m[nxt], jump_m[prev]):
                blocked = True
                break
            s += chord
            idx.append(nxt)
            arc.append(s * step)
            prev = nxt
            if s > max_arc_m:
                break
        sides.append((idx, arc, blocked))
    before, after = sides
    indices = np.array(before[0][::-1] + [m0] + after[0], dtype=np.int64)
    arcs = np.array(before[1][::-1] + [0.0] + after[1])
    return indices, arcs, before[2], after[2]


def closest_on_poly(
    coef: NDArray[np.float64], scale: float, q: NDArray[np.float64], lo: float, hi: float
) -> float:
    """x in [lo, hi] minimising (x − qx)² + (y(x) − qy)² for y(x) = Σ coef_k (x/scale)^k."""
    c0 = [float(c) for c in coef]
    c1 = [k * c0[k] for k in range(1, len(c0))]
    c2 = [k * c1[k] for k in range(1, len(c1))]

    def y(x):
        return _horner(c0, x / scale)

    def y1(x):
        return _horner(c1, x / scale) / scale

    def y2(x):
        return _horner(c2, x / scale) / scale**2

    grid = np.linspace(lo, hi, 65)
    f = (grid - q[0]) ** 2 + (y(grid) - q[1]) ** 2
    x = float(grid[np.argmin(f)])
    for _ in range(30):
        g = (x - q[0]) + (y(x) - q[1]) * y1(x)
        h = 1.0 + y1(x) ** 2 + (y(x) - q[1]) * y2(x)
        if h <= 0.0:
            break  # query beyond the centre of curvature: keep the grid minimum
        x_new = min(max(x - g / h, lo), hi)
        if abs(x_new - x) < 1e-15 * (1.0 + abs(x)):
            x = x_new
            break
        x = x_new
    return x


def _horner(c: list[float], u):
    """Σ c_k u^k (u a float or an array); plain Horner, no numpy.polynomial object overhead."""
    acc = 0.0 * u
    for ck in reversed(c):
        acc = acc * u + ck
    return acc



def fit_local(
    pts_w: NDArray[np.float64],
    origin: NDArray[np.float64],
    ey: NDArray[np.float64],
    query: NDArray[np.float64],
    half_m: float,
    extent: float,
    max_degree: int = 3,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, tuple[float, float, float]]:
    """The numpy twin of ``kernels._fit_local``: fit y(x) in the local frame (x along −E·ey, y along ey,
    origin ``origin``) and solve. Returns (point, unit normal toward the query, signed curvature, gains),
    body frame; ``gains`` are the least-squares variances of y, y′ and y″ at the solution per unit
    variance of the points' y."""
    ex = np.array([ey[1], -ey[0]])                   # ey = E ex
    rel = pts_w - origin
    x = rel @ ex
    y = rel @ ey
    n = x.size
    deg = min(max_degree, 3 if n >= 7 else 2)
    scale = max(half_m, 1e-9)
    vander = np.vander(x / scale, deg + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(vander, y, rcond=None)
    try:
        cov = np.linalg.inv(vander.T @ vander)
    except np.linalg.LinAlgError:
        cov = np.full((deg + 1, deg + 1), np.inf)
    q = np.array([(query - origin) @ ex, (query - origin) @ ey])
    lo = float(x.min()) - extent
    hi = float(x.max()) + extent
    xs = closest_on_poly(np.ascontiguousarray(coef, dtype=float), scale, q, lo, hi)
    c0 = [float(c) for c in coef]
    c1 = [k * c0[k] for k in range(1, len(c0))]
    c2 = [k * c1[k] for k in range(1, len(c1))]
    u = xs / scale
    ys = _horner(c0, u)
    y1 = _horner(c1, u) / scale
    y2 = _horner(c2, u) / scale**2
    norm = np.sqrt(1.0 + y1 * y1)
    n_loc = np.array([-y1, 1.0]) / norm               # +y side: toward the query
    kappa = y2 / norm**3
    point = origin + xs * ex + ys * ey
    normal = n_loc[0] * ex + n_loc[1] * ey
    powers = np.arange(deg + 1, dtype=float)
    v0 = u ** powers
    v1 = np.where(powers >= 1, powers * u ** np.maximum(powers - 1, 0), 0.0) / scale
    v2 = np.where(powers >= 2, powers * (powers - 1) * u ** np.maximum(powers - 2, 0), 0.0) / scale**2
    gains = (float(v0 @ cov @ v0), float(v1 @ cov @ v1) / norm**4, float(v2 @ cov @ v2) / norm**6)
    # Orient toward the query (the provisional frame already does, unless the query is on the curve).
    if (query - point) @ normal < 0.0 and np.hypot(*(query - point)) > 1e-9:
        normal, kappa = -normal, -kappa
    return point, normal, float(kappa), gains



def fit_run(
    run_pts: NDArray[np.float64],
    arc: NDArray[np.float64],
    origin: NDArray[np.float64],
    range_m: float,
    q: NDArray[np.float64],
    half: float,
    spacing_m: float,
    min_points: int,
    range_noise_m: float,
    fixed_window: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, int, tuple[float, float, float], float]:
    """The numpy twin of ``kernels.fit_run`` (``agent.perception._fit_run`` documents the steps), with
    LAPACK's least squares (``np.linalg.lstsq``) for the local fits."""
    max_degree = 2 if range_noise_m > 0.0 else 3
    to_q = q - origin
    d0 = float(np.hypot(*to_q))
    ey = to_q / d0 if d0 > 1e-9 * (1.0 + range_m) else -origin / range_m

    point, normal, kappa, used, gains = origin, ey, 0.0, 0, (np.inf, np.inf, np.inf)
    arc_c = 0.0
    for _pass in range(2):
        # Pass 1: frame at the discrete minimum; pass 2: frame at the refined point, so that the
        # window is centred on the closest point rather than on the nearest ray.
        tangent = np.array([ey[1], -ey[0]])
        along_all = (run_pts - origin) @ tangent             # tangent coordinate (m)
        for _shrink in range(3):
            # arc-length guard: a run that curls back cannot re-enter the window
            along = np.where(np.abs(arc - arc_c) <= 2.0 * half + spacing_m, along_all, np.inf)
            sel = np.abs(along) <= half
            if np.count_nonzero(sel) < min_points:
                # oblique or sparse hits: take the min_points run points nearest the centre
                sel = np.zeros(run_pts.shape[0], dtype=bool)
                sel[np.argsort(np.abs(along))[:min_points]] = True
            point, normal, kappa, gains = fit_local(run_pts[sel], origin, ey, q, half, spacing_m, max_degree)
            used = int(np.count_nonzero(sel))
            if fixed_window or abs(kappa) * half <= MAX_TURN_RAD:
                break
            new_half = max(MAX_TURN_RAD / abs(kappa), MIN_HALF_WINDOW_RAYS * spacing_m)
            if new_half >= half:
                break
            half = new_half
        origin, ey = point, normal
        arc_c = float(arc[np.argmin(np.hypot(*(run_pts - point).T))])
    return point, normal, kappa, used, gains, half
