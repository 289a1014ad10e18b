"""Obstacle geometry in the LAB frame (ground truth; only world/ and oracles use it).

An :class:`Obstacle` carries two descriptions of the same closed boundary curve:

* ``vertices_m`` (K, 2): a closed polyline, counter-clockwise, last vertex != first. It is what the
  physics (pymunk static segments) and the ray cast see. Its vertices lie ON the exact curve, so on
  convex parts the chords lie inside by at most ``max_sagitta_m``.
* an exact-as-possible evaluation used by the oracle / recorder: :meth:`closest_point`,
  :meth:`closest_points`, :meth:`distances`, :meth:`signed_distance`, :meth:`contains`.

  - ellipse: the exact ellipse (Newton on the ellipse parameter, started from a coarse grid on the
    quadrant that holds the closest point).
  - curve: a periodic (C2) cubic spline through the given points, chord-length parameterised
    (no scipy here; the cyclic system is solved densely). Closest point: nearest vertex of a dense
    sampling, then Newton on the spline parameter.
  - polygon: the polyline itself is exact.

Conventions (docs/design/processes.md): outward normal ``n``; for the counter-clockwise unit tangent ``T``,
``n = -E T``. ``signed_curvature`` is relative to the outward normal: NEGATIVE on convex parts
(``-1/R`` for a circle of radius R), positive on concave parts. Signed distance is positive outside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_CHUNK = 256  # points per block in the brute-force nearest-vertex / nearest-edge searches


def _rot(theta_rad: float) -> np.ndarray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s], [s, c]])


def _signed_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ccw_closed(points_m) -> np.ndarray:
    """(K,2) float array, duplicate closing vertex dropped, counter-clockwise."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 2)
    if len(p) > 1 and np.allclose(p[0], p[-1]):
        p = p[:-1]
    if len(p) < 3:
        raise ValueError("a closed boundary needs at least 3 distinct points")
    if _signed_area(p) < 0.0:
        p = p[::-1].copy()
    return p


def _points_in_polygon(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Crossing-number test, vectorised over points P (n,2) and edges of the closed polyline V."""
    x, y = P[:, 0:1], P[:, 1:2]
    x0, y0 = V[:, 0][None, :], V[:, 1][None, :]
    x1, y1 = np.roll(V[:, 0], -1)[None, :], np.roll(V[:, 1], -1)[None, :]
    straddle = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    crossings = straddle & (x < x_cross)
    return (np.count_nonzero(crossings, axis=1) % 2) == 1


def _nearest_vertex(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Index of the nearest row of V (K,2) for every point of P (n,2), chunked brute force."""
    out = np.empty(len(P), dtype=np.intp)
    v2 = np.sum(V * V, axis=1)
    for s in range(0, len(P), _CHUNK):
        blk = P[s:s + _CHUNK]
        # |p - v|^2 = |p|^2 - 2 p.v + |v|^2 ; the |p|^2 term does not change the argmin
        d2 = v2[None, :] - 2.0 * (blk @ V.T)
        out[s:s + _CHUNK] = np.argmin(d2, axis=1)
    return out


@dataclass(frozen=True)
class _Ellipse:
    center_m: np.ndarray
    a_m: float
    b_m: float
    rotation_rad: float


class _PeriodicSpline:
    """Closed C2 cubic spline x(u), y(u), u in [0, L), chord-length knots u_i."""

    def __init__(self, points: np.ndarray):
        n = len(points)
        d = np.roll(points, -1, axis=0) - points
        h = np.hypot(d[:, 0], d[:, 1])
        if np.any(h <= 0.0):
            raise ValueError("curve points must be distinct consecutive points")
        self.knots = np.concatenate([[0.0], np.cumsum(h)])  # (n+1,)
        self.period = float(self.knots[-1])
        hm = np.roll(h, 1)  # h_{i-1}
        A = np.zeros((n, n))
        idx = np.arange(n)
        A[idx, idx] = 2.0 * (hm + h)
        A[idx, (idx + 1) % n] += h
        A[idx, (idx - 1) % n] += hm
        slope = d / h[:, None]
        rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
        M = np.linalg.solve(A, rhs)  # second derivatives at the knots, (n,2)
        M1 = np.roll(M, -1, axis=0)
        self.c0 = points.copy()
        self.c1 = slope - h[:, None] * (2.0 * M + M1) / 6.0
        self.c2 = M / 2.0
        self.c3 = (M1 - M) / (6.0 * h[:, None])
        self.n = n

    def eval(self, u: np.ndarray):
        """Return S, S', S'' at parameters u (any real; wrapped by the period)."""
        u = np.mod(u, self.period)
        i = np.clip(np.searchsorted(self.knots, u, side="right") - 1, 0, self.n - 1)
        t = (u - self.knots[i])[:, None]
        c1, c2, c3 = self.c1[i], self.c2[i], self.c3[i]
        S = self.c0[i] + t * (c1 + t * (c2 + t * c3))
        dS = c1 + t * (2.0 * c2 + 3.0 * t * c3)
        ddS = 2.0 * c2 + 6.0 * t * c3
        return S, dS, ddS


class Obstacle:
    """A stationary obstacle bounded by a closed curve (lab frame). Build with the constructors."""

    def __init__(self, kind: str, vertices_m: np.ndarray, *, ellipse: _Ellipse | None = None,
                 spline: _PeriodicSpline | None = None):
        self.kind = kind
        self.vertices_m = np.ascontiguousarray(vertices_m, dtype=float)
        self._ellipse = ellipse
        self._spline = spline
        if spline is not None:
            # dense parameter sampling for the initial guess of the closest-point Newton
            n_dense = max(2048, 8 * spline.n, 2 * len(vertices_m))
            self._dense_u = np.linspace(0.0, spline.period, n_dense, endpoint=False)
            self._dense_p = spline.eval(self._dense_u)[0]
        self.max_sagitta_m = self._measure_sagitta()

    # ------------------------------------------------------------------ constructors
    @classmethod
    def ellipse(cls, center_m, semi_axes_m, rotation_rad: float = 0.0, segments: int = 2000) -> "Obstacle":
        """Ellipse; polyline vertices at uniform ellipse parameter t (denser, in arc length, where the
        curvature is highest), all ON the ellipse."""
        a, b = (float(v) for v in semi_axes_m)
        if a <= 0.0 or b <= 0.0:
            raise ValueError("semi_axes_m must be positive")
        if segments < 3:
            raise ValueError("segments must be >= 3")
        c = np.asarray(center_m, dtype=float).reshape(2)
        t = np.linspace(0.0, 2.0 * math.pi, int(segments), endpoint=False)
        local = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
        verts = local @ _rot(rotation_rad).T + c
        return cls("ellipse", verts, ellipse=_Ellipse(c, a, b, float(rotation_rad)))

    @classmethod
    def curve(cls, points_m, segments: int = 2000) -> "Obstacle":
        """Closed smooth curve through ``points_m``: periodic cubic spline, chord-length
        parameterised; polyline = ``segments`` samples uniform in the spline parameter.
        The point order is made counter-clockwise."""
        pts = _ccw_closed(points_m)
        spline = _PeriodicSpline(pts)
        u = np.linspace(0.0, spline.period, int(segments), endpoint=False)
        verts = spline.eval(u)[0]
        if _signed_area(verts) < 0.0:  # cannot happen for a sane curve, but keep the contract
            raise ValueError("spline through the points is not a simple counter-clockwise curve")
        return cls("curve", verts, spline=spline)

    @classmethod
    def polygon(cls, points_m) -> "Obstacle":
        """Polygon; the polyline is exact. Curvature 0 on edges, -inf at a convex vertex and +inf at
        a reflex vertex (a Dirac in the curvature)."""
        return cls("polygon", _ccw_closed(points_m))

    # ------------------------------------------------------------------ oracle queries
    def closest_point(self, p_lab):
        """(point (2,), distance >= 0, outward_normal (2,), signed_curvature) of the boundary point
        closest to ``p_lab``."""
        pts, d, n, k = self.closest_points(np.asarray(p_lab, dtype=float).reshape(1, 2))
        return pts[0], float(d[0]), n[0], float(k[0])

    def closest_points(self, P_lab):
        """Vectorised :meth:`closest_point`: points (n,2), distances (n,), normals (n,2),
        signed curvatures (n,)."""
        P = np.asarray(P_lab, dtype=float).reshape(-1, 2)
        if self._ellipse is not None:
            return self._closest_ellipse(P)
        if self._spline is not None:
            return self._closest_spline(P)
        return self._closest_polygon(P)

    def distances(self, P_lab) -> np.ndarray:
        """Unsigned distance (n,) from each point of ``P_lab`` (n,2) to the exact boundary."""
        return self.closest_points(P_lab)[1]

    def signed_distances(self, P_lab) -> np.ndarray:
        """Signed distance (n,), positive outside the obstacle."""
        P = np.asarray(P_lab, dtype=float).reshape(-1, 2)
        c, d, n, _ = self.closest_points(P)
        if self._spline is not None:  # same side test as contains_many, without a second search
            inside = np.einsum("ij,ij->i", P - c, n) < 0.0
        else:
            inside = self.contains_many(P)
        return np.where(inside, -d, d)

    def signed_distance(self, p_lab) -> float:
        return float(self.signed_distances(np.asarray(p_lab, dtype=float).reshape(1, 2))[0])

    def contains_many(self, P_lab) -> np.ndarray:
        """Boolean (n,): strictly inside the exact boundary."""
        P = np.asarray(P_lab, dtype=float).reshape(-1, 2)
        if self._ellipse is not None:
            e = self._ellipse
            q = (P - e.center_m) @ _rot(e.rotation_rad)
            return (q[:, 0] / e.a_m) ** 2 + (q[:, 1] / e.b_m) ** 2 < 1.0
        if self._spline is not None:
            # side of the exact spline: sign of (p - c).n at the closest point (consistent with the
            # exact distance, unlike the polyline, which differs within the sagitta)
            c, d, n, _ = self._closest_spline(P)
            return np.einsum("ij,ij->i", P - c, n) < 0.0
        return _points_in_polygon(P, self.vertices_m)

    def contains(self, p_lab) -> bool:
        return bool(self.contains_many(np.asarray(p_lab, dtype=float).reshape(1, 2))[0])

    # ------------------------------------------------------------------ implementations
    def _closest_ellipse(self, P):
        e = self._ellipse
        a, b = e.a_m, e.b_m
        R = _rot(e.rotation_rad)
        q = (P - e.center_m) @ R  # local frame
        sx = np.where(q[:, 0] < 0.0, -1.0, 1.0)
        sy = np.where(q[:, 1] < 0.0, -1.0, 1.0)
        x, y = np.abs(q[:, 0]), np.abs(q[:, 1])  # the closest point lies in the same quadrant
        # coarse grid on [0, pi/2] picks the basin of the global minimum (inside points near the
        # major axis have two stationary points in the quadrant)
        grid = np.linspace(0.0, 0.5 * math.pi, 33)
        cg, sg = np.cos(grid), np.sin(grid)
        d2 = (a * cg[None, :] - x[:, None]) ** 2 + (b * sg[None, :] - y[:, None]) ** 2
        t = grid[np.argmin(d2, axis=1)]
        step_max = grid[1] - grid[0]
        ab2 = b * b - a * a
        for _ in range(12):
            c, s = np.cos(t), np.sin(t)
            g = ab2 * s * c + a * x * s - b * y * c            # (e(t) - q) . e'(t)
            gp = ab2 * (c * c - s * s) + a * x * c + b * y * s  # d/dt of g
            speed2 = a * a * s * s + b * b * c * c
            # Newton where the stationary point is a minimum (gp > 0), else a gradient step
            dt = np.where(gp > 1e-12 * speed2, -g / np.where(gp > 0, gp, 1.0), -g / speed2)
            t = np.clip(t + np.clip(dt, -step_max, step_max), 0.0, 0.5 * math.pi)
        c, s = np.cos(t), np.sin(t)
        loc = np.stack([sx * a * c, sy * b * s], axis=1)
        nrm_loc = np.stack([sx * b * c, sy * a * s], axis=1)
        nrm_loc /= np.linalg.norm(nrm_loc, axis=1, keepdims=True)
        pts = loc @ R.T + e.center_m
        nrm = nrm_loc @ R.T
        dist = np.hypot(*(P - pts).T)
        kappa = -a * b / (a * a * s * s + b * b * c * c) ** 1.5
        return pts, dist, nrm, kappa

    def _closest_spline(self, P):
        sp = self._spline
        u = self._dense_u[_nearest_vertex(P, self._dense_p)]
        du_max = self._dense_u[1] - self._dense_u[0]
        for _ in range(8):
            S, dS, ddS = sp.eval(u)
            r = S - P
            g = np.einsum("ij,ij->i", r, dS)
            sp2 = np.einsum("ij,ij->i", dS, dS)
            gp = sp2 + np.einsum("ij,ij->i", r, ddS)
            du = np.where(gp > 1e-12 * sp2, -g / np.where(gp > 0, gp, 1.0), -g / sp2)
            u = u + np.clip(du, -du_max, du_max)
        S, dS, ddS = sp.eval(u)
        sp2 = np.einsum("ij,ij->i", dS, dS)
        tan = dS / np.sqrt(sp2)[:, None]
        nrm = np.stack([tan[:, 1], -tan[:, 0]], axis=1)  # -E T : outward for a ccw curve
        k_ccw = (dS[:, 0] * ddS[:, 1] - dS[:, 1] * ddS[:, 0]) / sp2 ** 1.5
        dist = np.hypot(*(P - S).T)
        return S, dist, nrm, -k_ccw

    def _closest_polygon(self, P):
        V = self.vertices_m
        W = np.roll(V, -1, axis=0)
        D = W - V
        L2 = np.sum(D * D, axis=1)
        edge_n = np.stack([D[:, 1], -D[:, 0]], axis=1) / np.sqrt(L2)[:, None]
        # vertex convexity: turn from the incoming to the outgoing edge (ccw: left turn = convex)
        Din = np.roll(D, 1, axis=0)
        turn = Din[:, 0] * D[:, 1] - Din[:, 1] * D[:, 0]
        n_pts = len(P)
        pts = np.empty((n_pts, 2))
        dist = np.empty(n_pts)
        nrm = np.empty((n_pts, 2))
        kappa = np.empty(n_pts)
        for s in range(0, n_pts, _CHUNK):
            blk = P[s:s + _CHUNK]
            rel = blk[:, None, :] - V[None, :, :]
            tt = np.clip(np.einsum("pkj,kj->pk", rel, D) / L2[None, :], 0.0, 1.0)
            diff = rel - tt[..., None] * D[None, :, :]
            d2 = np.einsum("pkj,pkj->pk", diff, diff)
            k = np.argmin(d2, axis=1)
            r = np.arange(len(blk))
            tk = tt[r, k]
            c = V[k] + tk[:, None] * D[k]
            pts[s:s + _CHUNK] = c
            dist[s:s + _CHUNK] = np.sqrt(d2[r, k])
            at_vertex = (tk <= 0.0) | (tk >= 1.0)
            vi = np.where(tk >= 1.0, (k + 1) % len(V), k)
            # at a vertex the normal is the direction to the point, oriented outward
            rv = blk - c
            rn = np.linalg.norm(rv, axis=1)
            inside = _points_in_polygon(blk, V)
            with np.errstate(invalid="ignore", divide="ignore"):
                vn = np.where(inside[:, None], -rv, rv) / rn[:, None]
            vn = np.where((rn > 0)[:, None], vn, edge_n[k])
            nrm[s:s + _CHUNK] = np.where(at_vertex[:, None], vn, edge_n[k])
            kv = np.where(turn[vi] > 0.0, -np.inf, np.where(turn[vi] < 0.0, np.inf, 0.0))
            kappa[s:s + _CHUNK] = np.where(at_vertex, kv, 0.0)
        return pts, dist, nrm, kappa

    def _measure_sagitta(self) -> float:
        """Largest distance between a polyline chord midpoint and the exact curve [m]."""
        if self._ellipse is None and self._spline is None:
            return 0.0
        V = self.vertices_m
        mid = 0.5 * (V + np.roll(V, -1, axis=0))
        return float(np.max(self.closest_points(mid)[1]))
