"""Analytic, vectorised 2-D ray cast (lab frame) that reproduces pymunk's per-ray
``Space.segment_query_first`` on a WorldSim scene: N robot discs + one closed obstacle polyline.

The scene, as pymunk holds it (world/sim.py):
- the obstacle: K static ``pymunk.Segment`` of radius 0 from vertex i to vertex i+1 (mod K) of
  ``Obstacle.vertices_m`` (lab frame, metres, counter-clockwise);
- robot j: a ``pymunk.Circle`` of radius ``radius_m`` centred on body j's position (lab frame, m).

The query, as WorldSim makes it: from the centre p of robot k to the end point e_m = p + R u_m of ray m
(R = ``max_range_m``, u_m = (cos, sin) of the lab bearing ``bearings_rad[m] + heading``), robot k's own
disc excluded. pymunk returns the first shape hit, with alpha in [0, 1) along p→e_m; the range is
alpha * R. This module returns the same ranges [m] and labels (-2 boundary, j robot j, -1 nothing)
without calling pymunk, for all M rays of a robot at once.

How (cost per scan ~ K + M, not K * M):
- polyline: angular binning around the query point. The K+1 vertices' directions seen from p are
  mapped to fractional ray indices W_i (one ``arctan2``); segment i can only be crossed by the rays
  whose index lies between W_i and W_i+1 (the shorter way round: a segment subtends < 180 degrees from a
  point not on it). Those few (ray, segment) pairs -- about one per ray and crossing -- are the exact
  candidates; each is solved in closed form, t = ((v_i - p).n_i) / ((e_m - p).n_i) with n_i the
  segment normal, and the smallest t per ray wins. The index intervals are widened by
  ``_EPS_IDX`` (1e-8 of a ray spacing, far above the rounding of the angles): a candidate inside
  that margin of a vertex is decided by pymunk's own end-point test (``_exact_segments``, bit for bit
  Chipmunk's arithmetic), so rays through or grazing a vertex get the segment pymunk gets.
- robots: closed-form ray-circle for every (ray, other robot): s = (c - p).u (projection, one small
  matrix product), disc = s^2 - (|c - p|^2 - r^2), range = s - sqrt(disc) where disc >= 0 and s > 0.
  Rays within ~1e-7 rad of a disc's tangent (where any two float formulas may disagree on
  hit/miss or by more than 1e-9 m) are recomputed with Chipmunk's CircleSegmentQuery arithmetic.
- order: pymunk queries the static segments first and keeps a robot only if strictly closer
  (``info.alpha < out->alpha``), so on an exact tie the boundary wins; here too.

Agreement with pymunk: labels equal and ranges equal to ~1e-13 m (closed forms are algebraically
pymunk's; they differ only in rounding). Known, measure-zero differences (documented in the tests):
- a hit at range exactly max_range_m (alpha within ~1e-15 of 1): pymunk's t < 1 test may fall the
  other way;
- two robot discs at exactly the same range on one ray: the lowest robot index wins here, pymunk's
  bounding-volume-tree order there;
- the ray origin exactly on the polyline or inside another robot's disc: pymunk (Munk2D) answers
  alpha = 0 from a point query first. The disc case is reproduced; the polyline case (a robot centre
  ON the boundary, physically impossible for radius > 0) is not.
Pure numpy; the per-world precomputation is the normals (Chipmunk's formula) and the vertex arrays.
"""

from __future__ import annotations

import math
import sys

import numpy as np

LABEL_NONE = -1
LABEL_BOUNDARY = -2

_TAU = 2.0 * math.pi
_EPS_IDX = 1e-8        # candidate margin round each vertex direction [ray spacings]
_TANGENT_RAD = 1e-7    # rays this close to a disc tangent are recomputed exactly [rad]


class RayCaster:
    """Per-world precomputation + the vectorised cast (lab frame, metres, radians).

    ``vertices_m`` (K,2): the closed polyline (last vertex != first). ``bearings_rad`` (M,): body
    bearings of the rays, ``angle_min_rad + m * angle_increment_rad`` (the very array WorldSim uses, so
    the ray end points are bit-identical to the ones it gives pymunk). ``radius_m``: robot disc radius.
    """

    def __init__(self, vertices_m, bearings_rad, angle_min_rad: float, angle_increment_rad: float,
                 max_range_m: float, radius_m: float):
        V = np.asarray(vertices_m, dtype=float).reshape(-1, 2)
        if len(V) < 3:
            raise ValueError("the polyline needs at least 3 vertices")
        self.bearings_rad = np.asarray(bearings_rad, dtype=float).copy()
        M = self.rays = len(self.bearings_rad)
        self.angle_min_rad = float(angle_min_rad)
        self.angle_increment_rad = float(angle_increment_rad)
        if M < 1 or not abs(M * self.angle_increment_rad - _TAU) < 1e-9:
            raise ValueError("the rays must cover 360 degrees uniformly (M * increment = 2 pi)")
        if not np.allclose(self.bearings_rad, self.angle_min_rad + self.angle_increment_rad * np.arange(M),
                           rtol=0.0, atol=1e-9):
            raise ValueError("bearings_rad must be angle_min_rad + m * angle_increment_rad")
        self.max_range_m = float(max_range_m)
        self.radius_m = float(radius_m)
        self._inv_inc = 1.0 / self.angle_increment_rad
        self.n_segments = K = len(V)
        W = np.roll(V, -1, axis=0)
        # closed vertex list: vertex K == vertex 0, so segment i runs from entry i to entry i+1
        self._vx = np.ascontiguousarray(np.append(V[:, 0], V[0, 0]))
        self._vy = np.ascontiguousarray(np.append(V[:, 1], V[0, 1]))
        self._vc = self._vx + 1j * self._vy
        # segment normals exactly as Chipmunk: n = rperp(normalize(b - a)),
        # normalize(v) = v * (1 / (|v| + DBL_MIN)), rperp(x, y) = (y, -x)
        dx = W[:, 0] - V[:, 0]
        dy = W[:, 1] - V[:, 1]
        s = 1.0 / (np.sqrt(dx * dx + dy * dy) + sys.float_info.min)
        self._nx = np.ascontiguousarray(dy * s)
        self._ny = np.ascontiguousarray(-(dx * s))
        self._nconj = self._nx - 1j * self._ny   # conj(n): Re(z * conj(n)) = z . n
        self._dirs_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._batch_cache: dict[tuple, tuple] = {}
        self._inf = np.full(M, math.inf)
        assert K == len(self._nx)

    # ------------------------------------------------------------------ rays
    def ray_offsets(self, heading_rad: float) -> np.ndarray:
        """(M,) complex: R * (cos, sin) of the lab bearings ``bearings_rad + heading_rad`` [m]. The end point
        of ray m from p is ``p + offsets[m]`` -- the same floats WorldSim hands pymunk."""
        return self._dirs(float(heading_rad))[0]

    def _dirs(self, heading_rad: float):
        """(R e^(i theta), e^(i theta)) of the M lab bearings, complex (M,) each; cached per heading."""
        d = self._dirs_cache.get(heading_rad)
        if d is None:
            if len(self._dirs_cache) >= 512:
                self._dirs_cache.clear()
            ang = self.bearings_rad + heading_rad
            c, s = np.cos(ang), np.sin(ang)
            off = np.empty(self.rays, dtype=complex)
            off.real = self.max_range_m * c
            off.imag = self.max_range_m * s
            unit = np.empty(self.rays, dtype=complex)
            unit.real = c
            unit.imag = s
            d = self._dirs_cache[heading_rad] = (off, unit)
        return d

    def _batch(self, ks: tuple, hs: tuple, N: int):
        """Per (robots, headings) constants: stacked ray offsets (B*M,), unit directions (B,M), the
        index shift of each robot's ray 0 (B,), and the other robots of each (B, N-1)."""
        key = (ks, hs, N)
        v = self._batch_cache.get(key)
        if v is None:
            if len(self._batch_cache) >= 256:
                self._batch_cache.clear()
            dirs = [self._dirs(h) for h in hs]
            off = np.concatenate([d[0] for d in dirs])
            unit = np.stack([d[1] for d in dirs])
            shift = np.array([((self.angle_min_rad + h) % _TAU) * self._inv_inc + _EPS_IDX for h in hs])
            oth = np.array([[j for j in range(N) if j != k] for k in ks], dtype=np.intp).reshape(len(ks), N - 1)
            v = self._batch_cache[key] = (off, unit, shift, oth)
        return v

    # ------------------------------------------------------------------ the cast
    def cast(self, centres_m, ks, headings_rad):
        """Scans of robots ``ks`` (sequence of B robot indices) with sensor headings ``headings_rad`` (B,)
        [rad, lab], in a scene of robots centred at ``centres_m`` (N,2) [m, lab].

        Returns ``(ranges_m (B,M) float, labels (B,M) int8)``: range [m] from the robot centre to the first
        hit along each ray (inf = nothing within max_range_m), label -2 boundary, j robot j (the scanning
        robot's own disc excluded), -1 nothing. No blind zone, no noise (WorldSim adds those).
        The result for a robot does not depend on which other robots are cast with it (elementwise
        arithmetic only), so one batched call equals B single calls bit for bit.
        """
        C = np.asarray(centres_m, dtype=float).reshape(-1, 2)
        N = len(C)
        ks = tuple(int(k) for k in ks)
        hs = tuple(float(h) for h in headings_rad)
        B = len(ks)
        M = self.rays
        K = self.n_segments
        off, unit, shift, oth = self._batch(ks, hs, N)
        P = C[ks, :]
        pc = P[:, 0] + 1j * P[:, 1]                               # (B,) scan origins
        alpha = np.full(B * M, math.inf)
        # ---- polyline: fractional ray index of every vertex direction (less _EPS_IDX), all robots at once
        if B == 1:
            W = np.arctan2(self._vy - P[0, 1], self._vx - P[0, 0])
            W *= self._inv_inc
            W -= shift[0]
        else:
            W = np.arctan2(self._vy - P[:, 1:2], self._vx - P[:, 0:1])     # (B, K+1)
            W *= self._inv_inc
            W -= shift[:, None]
        lo = np.floor(W)
        D = lo[..., 1:] - lo[..., :-1]
        # a vertex within 2 * _EPS_IDX below an integer is within _EPS_IDX of that ray's direction:
        # that robot's candidates get pymunk's end-point test, in exact arithmetic
        near = np.atleast_1d((W - lo).max(axis=-1) >= 1.0 - 2.0 * _EPS_IDX)
        if near.any():
            D = D.reshape(B, K)
            for b in near.nonzero()[0]:
                cand = self._near_candidates(W.reshape(B, -1)[b], lo.reshape(B, -1)[b])
                if cand is not None:
                    self._exact_segments(alpha[b * M:(b + 1) * M], P[b, 0], P[b, 1], hs[b], *cand)
                D[b] = 0.0
        f = (D.reshape(-1) != 0.0).nonzero()[0]
        if f.size:
            self._lean_segments(alpha, W.reshape(-1), lo.reshape(-1), D.reshape(-1), f, pc, off, B)
        ranges = alpha.reshape(B, M)
        ranges *= self.max_range_m                                 # alpha -> metres (inf stays inf)
        labels = np.subtract(-1, np.isfinite(ranges).view(np.int8))  # -2 boundary, -1 nothing
        if N > 1:
            self._robots(ranges, labels, C, pc, oth, unit, ks, hs)
        return ranges, labels

    # ------------------------------------------------------------------ polyline
    def _lean_segments(self, alpha, W, lo, D, f, pc, off, B):
        """Candidates away from every vertex direction: segment i holds the rays strictly between its end
        points' indices, D_i = lo_i+1 - lo_i of them; the hit of each is t = ((v_i - p).n_i) / ((e_m - p).n_i),
        kept if 0 < t < 1 (pymunk: strictly before the ray end). Flat index f = b*K + i over the robots."""
        M = self.rays
        K = self.n_segments
        if B == 1:
            b = 0
            i = f
            v = f                                    # vertex index in the flat (B, K+1) arrays
        else:
            b, i = np.divmod(f, K)
            v = f + b
        Df = D[f]
        first = lo[v] + np.minimum(Df, 0.0)          # min(lo_i, lo_i+1); the rays are first+1 ...
        cnt = np.abs(Df)
        cmax = cnt.max()
        if cmax >= M / 2 - 2:                        # across the arctan2 cut (direction -x from p)
            big = (cnt >= M / 2 - 2).nonzero()[0]
            vb = v[big] if B > 1 else f[big]
            cut = np.abs(W[vb + 1] - W[vb]) > M / 2
            if cut.any():
                vb = vb[cut]
                idx = big[cut]
                top = np.maximum(lo[vb], lo[vb + 1])
                first[idx] = top
                cnt[idx] = np.minimum(lo[vb], lo[vb + 1]) + M - top
            cmax = cnt.max()
        first = first.astype(np.intp)
        if cmax != 1.0:                              # segments holding several rays: one pair per ray
            ci = cnt.astype(np.intp)
            i = np.repeat(i, ci)
            if B > 1:
                b = np.repeat(b, ci)
            first = np.repeat(first - np.cumsum(ci) + ci, ci) + np.arange(len(i))
        ray = (first + 1) % M
        if B > 1:
            ray += b * M
            z = self._vc[i] - pc[b]
        else:
            z = self._vc[i] - pc[0]
        nc = self._nconj[i]
        t = (z * nc).real / (off[ray] * nc).real
        t[~(t < 1.0)] = math.inf          # at or beyond the ray end (pymunk: alpha < 1)
        t[t <= 0.0] = math.inf            # behind the origin
        np.minimum.at(alpha, ray, t)

    def _near_candidates(self, W, lo):
        """One robot's candidates with a margin of _EPS_IDX on both sides of every vertex direction
        (W: its shifted fractional indices, lo = floor(W)): (segments, rays) for ``_exact_segments``."""
        M = self.rays
        hi = np.floor(W + 2.0 * _EPS_IDX)
        L = np.minimum(lo[:-1], lo[1:])
        H = np.maximum(hi[:-1], hi[1:])
        cnt = H - L
        f = (cnt != 0.0).nonzero()[0]
        if not f.size:
            return None
        first = L[f]
        cnt = cnt[f]
        big = (cnt >= M / 2 - 2).nonzero()[0]
        if big.size:
            sg = f[big]
            cut = np.abs(W[sg + 1] - W[sg]) > M / 2
            sg = sg[cut]
            idx = big[cut]
            top = np.maximum(lo[sg], lo[sg + 1])
            first[idx] = top
            cnt[idx] = np.minimum(hi[sg], hi[sg + 1]) + M - top
        ci = cnt.astype(np.intp)
        seg = np.repeat(f, ci)
        ray = (np.repeat(first.astype(np.intp) + 1 - np.cumsum(ci) + ci, ci) + np.arange(len(seg))) % M
        return seg, ray

    def _exact_segments(self, alpha, px, py, heading, seg, ray):
        """Chipmunk's cpSegmentShapeSegmentQuery (r = 0) on one robot's candidate pairs, bit for bit:
        the end-point test cross(delta, a - p) * cross(delta, b - p) <= 0, the side test ad * bd < 0,
        t = ad / (ad - bd); into ``alpha`` (M,)."""
        px = float(px)
        py = float(py)
        off = self._dirs(heading)[0]
        ddx = (px + off.real[ray]) - px              # delta = e - p, as pymunk gets it
        ddy = (py + off.imag[ray]) - py
        s1 = seg + 1
        ax = self._vx[seg] - px
        ay = self._vy[seg] - py
        bx = self._vx[s1] - px
        by = self._vy[s1] - py
        nx = self._nx[seg]
        ny = self._ny[seg]
        d = ax * nx + ay * ny
        ad = -d
        bd = (ddx * nx + ddy * ny) - d
        ok = ((ddx * ay - ddy * ax) * (ddx * by - ddy * bx) <= 0.0) & (ad * bd < 0.0)
        k = ok.nonzero()[0]
        t = ad[k] / (ad[k] - bd[k])
        t[~(t < 1.0)] = math.inf
        np.minimum.at(alpha, ray[k], t)

    # ------------------------------------------------------------------ robots
    def _robots(self, ranges, labels, C, pc, oth, unit, ks, hs):
        """Closed-form ray-disc hits for every (scanning robot b, other robot j, ray m):
        s = (c_j - p_b).u_m, disc = s^2 - (|c_j - p_b|^2 - r^2), range = s - sqrt(disc) if disc >= 0, s > 0.
        A disc hit replaces the boundary hit only if strictly nearer and before max_range_m (pymunk
        queries the static shapes first and keeps a dynamic one only if alpha < the best so far)."""
        R = self.max_range_m
        r = self.radius_m
        B, n = oth.shape
        Cc = C[:, 0] + 1j * C[:, 1]
        F = Cc[oth] - pc[:, None]                                   # (B, n) centre offsets c - p
        g = F.real * F.real + F.imag * F.imag - r * r                # |c - p|^2 - r^2
        s = (np.conj(F)[:, :, None] * unit[:, None, :]).real        # (B, n, M) projections
        s = np.maximum(s, 0.0)                                      # behind the origin: no hit
        disc = s * s
        disc -= g[:, :, None]
        # rays within ~_TANGENT_RAD of a tangent, |disc| < 2 r |c - p| _TANGENT_RAD: Chipmunk's arithmetic
        tight = np.abs(disc).min() < (2.0 * _TANGENT_RAD * r) * math.sqrt(g.max() + r * r)
        disc[disc < 0.0] = math.nan                                 # sqrt(nan) is quiet: no hit
        rng = s - np.sqrt(disc)
        if tight:
            self._tangent_fix(rng, C, pc, oth, hs)
        if g.min() < 1e-9:                                          # an origin (nearly) inside a disc
            self._origin_inside(rng, C, pc, oth)
        if n == 1:
            rmin = rng[:, 0]
        elif n == 2:
            rmin = np.fmin(rng[:, 0], rng[:, 1])
        else:
            rmin = np.fmin.reduce(rng, axis=1)                      # (B, M), nan = no disc
        win = (rmin < np.minimum(ranges, R)).nonzero()
        if win[0].size:
            ranges[win] = rmin[win]
            if n == 1:
                labels[win] = oth[win[0], 0]
            else:
                sub = rng[win[0], :, win[1]]                        # (hits, n)
                sub[np.isnan(sub)] = math.inf
                labels[win] = oth[win[0], sub.argmin(axis=1)]

    def _tangent_fix(self, rng, C, pc, oth, hs):
        """Recompute the rays near a disc tangent with Chipmunk's CircleSegmentQuery arithmetic:
        da = p - c, db = e - c, qa = da.da - 2 da.db + db.db, qb = da.db - da.da,
        det = qb^2 - qa (da.da - r^2), t = (-qb - sqrt(det)) / qa, hit if det >= 0 and 0 <= t <= 1."""
        r = self.radius_m
        R = self.max_range_m
        B, n, M = rng.shape
        for b in range(B):
            px, py = float(pc[b].real), float(pc[b].imag)
            off = self._dirs(hs[b])[0]
            for jj in range(n):
                cx, cy = float(C[oth[b, jj], 0]), float(C[oth[b, jj], 1])
                # the two tangent directions of disc jj from p, as fractional ray indices
                fx, fy = cx - px, cy - py
                dist = math.hypot(fx, fy)
                if dist <= r:
                    continue
                phi = math.atan2(fy, fx)
                half = math.asin(r / dist)
                for th in (phi - half, phi + half):
                    u = ((th - self.angle_min_rad - hs[b]) % _TAU) * self._inv_inc
                    m = int(round(u)) % M
                    if abs(u - round(u)) * self.angle_increment_rad > 4.0 * _TANGENT_RAD:
                        continue
                    ex, ey = px + off.real[m], py + off.imag[m]
                    dax, day = px - cx, py - cy
                    dbx, dby = ex - cx, ey - cy
                    aa = dax * dax + day * day
                    ab = dax * dbx + day * dby
                    qa = aa - 2.0 * ab + (dbx * dbx + dby * dby)
                    qb = ab - aa
                    det = qb * qb - qa * (aa - r * r)
                    v = math.nan
                    if det >= 0.0:
                        t = (-qb - math.sqrt(det)) / qa
                        if 0.0 <= t <= 1.0:
                            v = t * R
                    rng[b, jj, m] = v

    def _origin_inside(self, rng, C, pc, oth):
        """pymunk (Munk2D) answers alpha = 0 when the ray origin is inside a shape (a point query comes
        first): a disc that contains the scanning robot's centre is hit at range 0 by every ray."""
        r = self.radius_m
        for b in range(oth.shape[0]):
            for jj in range(oth.shape[1]):
                dx = float(pc[b].real) - float(C[oth[b, jj], 0])
                dy = float(pc[b].imag) - float(C[oth[b, jj], 1])
                if math.sqrt(dx * dx + dy * dy) - r <= 0.0:      # cpvlength(p - c) - r <= 0
                    rng[b, jj, :] = 0.0
