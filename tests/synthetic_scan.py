"""Exact, vectorised 2-D ray caster for perception tests (test helper, lab frame on purpose).

The boundary is a closed polyline sampling an analytic curve finely (≥ 20k vertices, chord sag
~1e-7 m for the curves used); other robots are discs. Each ray's first hit wins. Labels follow the
scan convention of docs/design/processes.md: −1 no return, −2 boundary, k ≥ 0 robot k.

Also the analytic ground truth: closest point, outward normal and signed curvature of the curves.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Scan:
    ranges_m: np.ndarray
    labels: np.ndarray
    angle_min_rad: float
    angle_increment_rad: float


# ---------------------------------------------------------------- curves (CCW parametrisations)

@dataclass(frozen=True)
class Curve:
    """Closed smooth curve P(t), t ∈ [0, 2π), counter-clockwise; derivatives analytic."""

    p: Callable[[np.ndarray], np.ndarray]    # (n,) -> (n, 2)
    dp: Callable[[np.ndarray], np.ndarray]
    ddp: Callable[[np.ndarray], np.ndarray]

    def polyline(self, n: int = 20_000) -> np.ndarray:
        return self.p(np.linspace(0.0, TWO_PI, n, endpoint=False))


def ellipse(a: float, b: float) -> Curve:
    return Curve(
        p=lambda t: np.column_stack((a * np.cos(t), b * np.sin(t))),
        dp=lambda t: np.column_stack((-a * np.sin(t), b * np.cos(t))),
        ddp=lambda t: np.column_stack((-a * np.cos(t), -b * np.sin(t))),
    )


def polar(r0: float, amp: float, lobes: int) -> Curve:
    """r(θ) = r0 + amp cos(lobes θ) (non-convex when amp·(lobes²−1) > r0 roughly)."""
    k = lobes

    def parts(t):
        r = r0 + amp * np.cos(k * t)
        r1 = -amp * k * np.sin(k * t)
        r2 = -amp * k * k * np.cos(k * t)
        return r, r1, r2

    def p(t):
        r, _, _ = parts(t)
        return np.column_stack((r * np.cos(t), r * np.sin(t)))

    def dp(t):
        r, r1, _ = parts(t)
        return np.column_stack((r1 * np.cos(t) - r * np.sin(t), r1 * np.sin(t) + r * np.cos(t)))

    def ddp(t):
        r, r1, r2 = parts(t)
        return np.column_stack((
            r2 * np.cos(t) - 2 * r1 * np.sin(t) - r * np.cos(t),
            r2 * np.sin(t) + 2 * r1 * np.cos(t) - r * np.sin(t),
        ))

    return Curve(p, dp, ddp)


@dataclass(frozen=True)
class Truth:
    point_m: np.ndarray      # closest point
    distance_m: float
    normal: np.ndarray       # unit, from the boundary toward the query
    curvature_1_m: float     # signed relative to normal (convex from outside < 0)


def exact_closest(curve: Curve, query: np.ndarray, n_dense: int = 20_000) -> Truth:
    """Closest point of the analytic curve to ``query`` (dense sampling, then Newton on t)."""
    q = np.asarray(query, float)
    t = np.linspace(0.0, TWO_PI, n_dense, endpoint=False)
    d2 = np.sum((curve.p(t) - q) ** 2, axis=1)
    tk = np.array([t[np.argmin(d2)]])
    for _ in range(50):
        diff = curve.p(tk)[0] - q
        d1 = curve.dp(tk)[0]
        d2v = curve.ddp(tk)[0]
        g = diff @ d1
        h = d1 @ d1 + diff @ d2v
        step = g / h
        tk = tk - step
        if abs(step) < 1e-16:
            break
    p = curve.p(tk)[0]
    d1 = curve.dp(tk)[0]
    d2v = curve.ddp(tk)[0]
    k_ccw = (d1[0] * d2v[1] - d1[1] * d2v[0]) / np.hypot(*d1) ** 3   # > 0 bending left (inward)
    diff = q - p
    dist = float(np.hypot(*diff))
    normal = diff / dist
    # Outward normal of a CCW curve is the tangent rotated by −90°; κ relative to it is −k_ccw.
    out = np.array([d1[1], -d1[0]]) / np.hypot(*d1)
    kappa = -k_ccw if normal @ out > 0 else k_ccw
    return Truth(p, dist, normal, float(kappa))


# ---------------------------------------------------------------- ray caster

def cast_scan(
    sensor_lab_m,
    boundary_lab_m: np.ndarray,
    robots_lab_m: dict[int, np.ndarray] | None = None,
    *,
    heading_rad: float = 0.0,
    radius_m: float = 0.1,
    n_rays: int = 360,
    angle_min_rad: float = 0.0,
    max_range_m: float = 30.0,
    noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
) -> Scan:
    """Exact 360° scan from ``sensor_lab_m`` with body x-axis at ``heading_rad`` in the lab.

    ``boundary_lab_m`` (K, 2) is a closed polyline (last vertex joins the first). Each polyline
    segment is matched only to the rays whose bearing lies within its angular span as seen from the
    sensor, so the cast is O(K + M) rather than O(K·M); intersections are solved exactly.
    """
    s = np.asarray(sensor_lab_m, float)
    inc = TWO_PI / n_rays
    bearing_lab = heading_rad + angle_min_rad + inc * np.arange(n_rays)
    u = np.column_stack((np.cos(bearing_lab), np.sin(bearing_lab)))
    best = np.full(n_rays, np.inf)
    label = np.full(n_rays, -1, dtype=int)

    # Boundary polyline.
    a = np.asarray(boundary_lab_m, float) - s
    b = np.roll(a, -1, axis=0)
    phi_a = np.arctan2(a[:, 1], a[:, 0]) - heading_rad - angle_min_rad
    dphi = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, axis=1))
    ia = phi_a / inc
    ib = ia + dphi / inc
    lo = np.ceil(np.minimum(ia, ib) - 1e-9).astype(np.int64)
    hi = np.floor(np.maximum(ia, ib) + 1e-9).astype(np.int64)
    count = np.maximum(hi - lo + 1, 0)
    seg = np.repeat(np.arange(a.shape[0]), count)
    offs = np.arange(seg.size) - np.repeat(np.cumsum(count) - count, count)
    ray = (lo[seg] + offs) % n_rays
    # Ray s + t u meets segment a + w (b − a): solve [u, a − b] [t, w]ᵀ = a.
    uu = u[ray]
    aa = a[seg]
    ab = aa - b[seg]
    det = uu[:, 0] * ab[:, 1] - uu[:, 1] * ab[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (aa[:, 0] * ab[:, 1] - aa[:, 1] * ab[:, 0]) / det
        w = (uu[:, 0] * aa[:, 1] - uu[:, 1] * aa[:, 0]) / det
    ok = np.isfinite(t) & (t > 0) & (w >= -1e-9) & (w <= 1 + 1e-9)
    np.minimum.at(best, ray[ok], t[ok])
    label[np.isfinite(best)] = -2

    # Robot discs.
    for k, c in (robots_lab_m or {}).items():
        cc = np.asarray(c, float) - s
        along = u @ cc
        perp2 = cc @ cc - along**2
        disc = radius_m**2 - perp2
        hit = (disc >= 0) & (along > 0)
        tk = np.where(hit, along - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        closer = tk < best
        best[closer] = tk[closer]
        label[closer] = k

    if noise_m > 0.0:
        rng = rng or np.random.default_rng(0)
        fin = np.isfinite(best)
        best[fin] += rng.normal(0.0, noise_m, fin.sum())
    far = best > max_range_m
    best[far] = np.inf
    label[far] = -1
    return Scan(best, label, angle_min_rad, inc)


def to_body(vec_lab, heading_rad: float) -> np.ndarray:
    """Rotate a lab-frame vector into the body frame of a sensor with the given heading."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    v = np.asarray(vec_lab, float)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])
