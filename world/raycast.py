"""Analytic, vectorised 2-D ray cast (lab frame) that reproduces pymunk's per-ray
``Space.segment_query_first`` on a WorldSim scene: N robot discs + one closed obstacle polyline.

The scene, as pymunk holds it (world/sim.py):
- the obstacle: K static ``pymunk.Segment`` of radius 0 from vertex i to vertex i+1 (mod K) of
  ``Obstacle.vertices_m`` (lab frame, metres, counter-clockwise);
- robot j: a ``pymunk.Circle`` of radius ``radius_m`` centred on body j's position (lab frame, m).

The query, as WorldSim makes it: from the centre p of robot k to the end point e_m = p + R u_m of ray m
(R = ``max_range_m``, u_m = (cos, sin) of the lab bearing ``bearings_rad[m] + heading``), robot k's own
disc excluded. pymunk returns the first shape hit and alpha in [0, 1) along p -> e_m; the range is
alpha * R. This module returns the same ranges [m] and labels (-2 boundary, j robot j, -1 nothing) for
all M rays of one or several robots at once, without pymunk.

How (per scan ~ K + M work, never K * M):
- polyline, angular binning around the query point: the vertices' directions seen from p, as
  fractional ray indices W_i (one ``arctan2``); segment (i, i+1) can only be crossed by the rays whose
  index lies strictly between W_i and W_i+1 (the shorter way round: a segment subtends < 180 degrees from
  a point not on it). Those few (ray, segment) pairs -- about one per ray and crossing -- are solved in
  closed form, t = ((v_i - p).n_i) / ((e_m - p).n_i) (n_i the segment normal), smallest t per ray.
  A vertex direction within ``_EPS_IDX`` of a ray (1e-8 ray spacings: above the rounding of the angles,
  ~1e-10 for vertices farther than 0.1 mm and |heading| < 1e5 rad) sends that robot's pairs through
  Chipmunk's own end-point and side tests, bit for bit (``_exact_segments``): a ray through or
  grazing a vertex gets the segment pymunk gets.
- convex polylines (the ellipse): seen from a point outside, a ray enters the obstacle through a
  front-facing segment ((v_i - p).n_i < 0) before it can reach any other, so only the contiguous chain
  of front-facing segments (+-2 either side, for the ties at the silhouette vertices) is binned. The
  chain is tracked from scan to scan per robot and its ends re-verified every time.
- robots: for each other robot, the rays of its angular window (between the tangents from p) in closed
  form, s = (c - p).u_m, disc = s^2 - (|c - p|^2 - r^2), range = s - sqrt(disc). A ray within
  4e-7 rad of a tangent, where any two float formulas may disagree on hit or miss (or by > 1e-9 m),
  uses Chipmunk's CircleSegmentQuery arithmetic instead.
- order: pymunk queries the static segments first and keeps a robot only if strictly closer
  (``info.alpha < out->alpha``), so on an exact tie the boundary wins; here too.

Agreement with pymunk: labels equal, ranges equal to ~1e-11 m (the closed forms are pymunk's, up to
rounding). Known, measure-zero differences:
- a hit at range exactly max_range_m (alpha within ~1e-15 of 1): pymunk's t < 1 may fall the other way;
- two discs at exactly the same range on one ray: either label (pymunk: its bounding-tree order);
- a ray origin exactly ON the polyline (a robot centre on the boundary, impossible for radius > 0):
  Munk2D answers alpha = 0 from a point query first; not reproduced. A ray origin inside another
  robot's disc (overlapping robots) is: every ray hits that disc at range 0.
Pure numpy; per world it precomputes the vertex arrays, the normals (Chipmunk's formula), convexity.
"""

from __future__ import annotations

import math
import sys

import numpy as np

_TAU = 2.0 * math.pi
_EPS_IDX = 1e-8        # candidate margin round each vertex direction [ray spacings]
_TANGENT_RAD = 4e-7    # a ray this close to a disc tangent is decided in Chipmunk's arithmetic [rad]
_CHAIN_MARGIN = 2      # extra segments binned either side of a convex polyline's front chain
_CHAIN_WALK = 48       # longest walk of a chain end from its last position before a full search


class RayCaster:
    """Per-world precomputation + the vectorised cast (lab frame, metres, radians).

    ``vertices_m`` (K,2): the closed polyline, counter-clockwise (``Obstacle.vertices_m``).
    ``bearings_rad`` (M,): body bearings of the rays, ``angle_min_rad + m * angle_increment_rad``, covering
    360 degrees (the very array WorldSim uses, so the ray end points equal the ones it gives pymunk).
    ``max_range_m``: ray length R. ``radius_m``: robot disc radius.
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
        # segment normals exactly as Chipmunk: n = rperp(normalize(b - a)),
        # normalize(v) = v * (1 / (|v| + DBL_MIN)), rperp(x, y) = (y, -x)
        dx = W[:, 0] - V[:, 0]
        dy = W[:, 1] - V[:, 1]
        s = 1.0 / (np.sqrt(dx * dx + dy * dy) + sys.float_info.min)
        self._nx = dy * s
        self._ny = -(dx * s)
        # vertex / segment arrays twice round (+ the closing vertex): any run of up to K segments is a
        # slice; doubled index q <-> vertex q mod K, segment (q, q+1)
        self._vx2 = np.concatenate([V[:, 0], V[:, 0], V[:1, 0]])
        self._vy2 = np.concatenate([V[:, 1], V[:, 1], V[:1, 1]])
        self._vc2 = self._vx2 + 1j * self._vy2
        self._nx2 = np.concatenate([self._nx, self._nx])
        self._ny2 = np.concatenate([self._ny, self._ny])
        self._nconj2 = self._nx2 - 1j * self._ny2        # Re(z * conj(n)) = z . n
        # convex (every turn to the left or straight, turning once round): the front-chain shortcut
        turn = dx * np.roll(dy, -1) - dy * np.roll(dx, -1)
        total = float(np.sum(np.arctan2(turn, dx * np.roll(dx, -1) + dy * np.roll(dy, -1))))
        self.convex = bool(np.all(turn >= 0.0) and abs(total - _TAU) < 1e-6)
        self._pyv = (V[:, 0].tolist(), V[:, 1].tolist(), self._nx.tolist(), self._ny.tolist())
        self._chains: dict[int, tuple[int, int]] = {}
        self._dirs_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._batch_cache: dict[tuple, tuple] = {}
        self._inf_cache: dict[int, np.ndarray] = {}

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
        """Per (robots, headings): stacked ray offsets (B*M,) and unit directions (B*M,) complex, the
        index shift of each robot's ray 0 (B,), and the (scanning b, other robot j) pairs with the lab
        bearing of b's ray 0 per pair."""
        key = (ks, hs, N)
        v = self._batch_cache.get(key)
        if v is None:
            if len(self._batch_cache) >= 256:
                self._batch_cache.clear()
            dirs = [self._dirs(h) for h in hs]
            off = np.concatenate([d[0] for d in dirs])
            unit = np.concatenate([d[1] for d in dirs])
            # W = arctan2(...) / increment - shift: the fractional ray index of a vertex direction, plus 1,
            # less _EPS_IDX, so that floor(W) is the first ray at or above it (ray m == m mod M)
            shift = [((self.angle_min_rad + h) % _TAU) * self._inv_inc + _EPS_IDX - 1.0 for h in hs]
            oth = [[j for j in range(N) if j != k] for k in ks]
            pair_b = np.array([b for b, o in enumerate(oth) for _ in o], dtype=np.intp)
            pair_j = np.array([j for o in oth for j in o], dtype=np.intp)
            base = self.angle_min_rad + np.asarray(hs, dtype=float)[pair_b]
            v = self._batch_cache[key] = (off, unit, shift, (pair_b, pair_j, base))
        return v

    def _inf_rows(self, B: int) -> np.ndarray:
        """A fresh (B*M,) array of inf."""
        t = self._inf_cache.get(B)
        if t is None:
            t = self._inf_cache[B] = np.full(B * self.rays, math.inf)
        return t.copy()

    # ------------------------------------------------------------------ the cast
    def cast(self, centres_m, ks, headings_rad):
        """Scans of robots ``ks`` (sequence of B robot indices) with sensor headings ``headings_rad`` (B,)
        [rad, lab], in a scene of robots centred at ``centres_m`` (N,2) [m, lab].

        Returns ``(ranges_m (B,M) float, labels (B,M) int8)``: range [m] from the robot centre to the first
        hit along each ray (inf = nothing within max_range_m), label -2 boundary, j robot j (the scanning
        robot's own disc excluded), -1 nothing. No blind zone, no noise (WorldSim adds those).
        A robot's result does not depend on which other robots are cast with it (elementwise arithmetic
        only): one call for B robots equals B calls for one, bit for bit.
        """
        C = np.ascontiguousarray(centres_m, dtype=float).reshape(-1, 2)
        N = len(C)
        Cc = C.view(np.complex128).reshape(N)                     # robot centres as complex
        ks = tuple(map(int, ks))
        hs = tuple(map(float, headings_rad))
        B = len(ks)
        M = self.rays
        off, unit, shift, oth = self._batch(ks, hs, N)
        pcs = [complex(Cc[k]) for k in ks]                         # scan origins
        alpha = self._inf_rows(B)
        self._cast_polyline(alpha, ks, hs, pcs, off, shift)
        alpha *= self.max_range_m                                  # alpha -> metres (inf stays inf)
        labels = np.subtract(-1, np.isfinite(alpha).view(np.int8))  # -2 boundary, -1 nothing
        if N > 1:
            self._robots(alpha, labels, Cc, pcs, oth, unit, hs)
        return alpha.reshape(B, M), labels.reshape(B, M)

    # ------------------------------------------------------------------ polyline
    def _cast_polyline(self, alpha, ks, hs, pcs, off, shift) -> None:
        """The polyline hits of robots ``ks`` (origins ``pcs``, headings ``hs``) as the fraction of the ray
        before the hit, into ``alpha`` (B*M,): each robot bins a run of vertices (``_run``); a segment holds
        the rays between its vertices' directions; a robot with a vertex direction on a ray gets Chipmunk's
        arithmetic (``_exact_segments``), the others the closed form (``_lean_segments``)."""
        B = len(ks)
        M = self.rays
        runs = [self._run(k, p) for k, p in zip(ks, pcs)]
        W, starts, ends = self._vertex_directions(runs, pcs, shift)
        lo = np.floor(W)                          # the first ray at or above each vertex direction
        D = lo[1:] - lo[:-1]                      # the segment from flat vertex q to q+1 holds |D_q| rays
        chg = D != 0.0
        if B > 1:
            chg[np.array(ends[:-1]) - 1] = False  # no segment across robots
        # a vertex within 2 * _EPS_IDX below an integer is within _EPS_IDX of that ray's direction:
        # that robot's pairs get pymunk's end-point test, in exact arithmetic
        if (W - lo).max() >= 1.0 - 2.0 * _EPS_IDX:
            for b in range(B):
                q0, q1 = starts[b], ends[b]
                if (W[q0:q1] - lo[q0:q1]).max() >= 1.0 - 2.0 * _EPS_IDX:
                    cand = self._near_candidates(W[q0:q1], lo[q0:q1])
                    if cand is not None:
                        seg, ray = cand
                        self._exact_segments(alpha[b * M:(b + 1) * M], pcs[b], hs[b], seg + runs[b][0], ray)
                    chg[q0:q1 - 1] = False
        f = chg.nonzero()[0]
        if f.size:
            self._lean_segments(alpha, W, lo, D, f, pcs, runs, starts, off, B)

    def _vertex_directions(self, runs, pcs, shift):
        """W: the directions of the binned vertices seen from each robot's origin, as fractional ray indices
        less the robot's ``shift`` (one ``arctan2``), the robots' runs one after another; with each robot's
        slice of W as ``(starts, ends)`` (B,) each."""
        B = len(runs)
        if B == 1:
            (a, n), p = runs[0], pcs[0]
            W = np.arctan2(self._vy2[a:a + n] - p.imag, self._vx2[a:a + n] - p.real)
            W *= self._inv_inc
            W -= shift[0]
            return W, [0], [n]
        ns = [n for _, n in runs]
        starts = [0] * B
        for b in range(1, B):
            starts[b] = starts[b - 1] + ns[b - 1]
        ends = starts[1:] + [starts[-1] + ns[-1]]
        rx = np.empty(ends[-1])
        ry = np.empty(ends[-1])
        for (a, n), q0, q1, p in zip(runs, starts, ends, pcs):
            np.subtract(self._vx2[a:a + n], p.real, out=rx[q0:q1])
            np.subtract(self._vy2[a:a + n], p.imag, out=ry[q0:q1])
        W = np.arctan2(ry, rx)
        W *= self._inv_inc
        for q0, q1, sh in zip(starts, ends, shift):
            W[q0:q1] -= sh
        return W, starts, ends

    def _run(self, k: int, p: complex) -> tuple[int, int]:
        """The vertices robot k bins, as (first doubled index, count): the whole closed polyline, or for a
        convex one seen from outside its front chain -- segments with d = (v_i - p).n_i < 0 (Chipmunk's
        d), contiguous -- widened by _CHAIN_MARGIN. The chain's ends are walked from robot k's last
        chain and re-verified (``_walk_chain``); a full search (``_find_chain``) when that fails."""
        K = self.n_segments
        full = (0, K + 1)
        if not self.convex:
            return full
        px, py = p.real, p.imag
        chain = self._chains.get(k)
        if chain is not None:
            chain = self._walk_chain(chain, px, py)
        if chain is None:
            chain = self._find_chain(px, py)
            if chain is None:                        # inside (no front chain), or not one chain
                self._chains.pop(k, None)
                return full
        s, e = chain
        self._chains[k] = (s % K, s % K + (e - s))
        n_seg = e - s + 1 + 2 * _CHAIN_MARGIN
        if n_seg >= K:
            return full
        return (s - _CHAIN_MARGIN) % K, n_seg + 1

    def _walk_chain(self, chain: tuple[int, int], px: float, py: float) -> tuple[int, int] | None:
        """The front chain (s, e) seen from (px, py), walked from the last scan's ``chain``, each end at
        most _CHAIN_WALK segments in all (2 * _CHAIN_WALK for both); None unless both ends verify
        (d < 0 inside, d >= 0 just outside) and the chain is shorter than the polyline less one."""
        K = self.n_segments
        vx, vy, nx, ny = self._pyv
        s, e = chain
        i = s % K
        ds = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
        i = (s - 1) % K
        dp = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]        # d(s - 1)
        steps = 0
        while not (ds < 0.0 <= dp) and steps < _CHAIN_WALK:
            if ds < 0.0:                         # s - 1 is front too: the chain starts earlier
                s -= 1
                ds = dp
                i = (s - 1) % K
                dp = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
            else:                                # s is not front: the chain starts later
                s += 1
                dp = ds
                i = s % K
                ds = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
            steps += 1
        i = e % K
        de = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
        i = (e + 1) % K
        dn = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]        # d(e + 1)
        while not (de < 0.0 <= dn) and steps < 2 * _CHAIN_WALK:
            if de < 0.0:                         # e + 1 is front too: the chain ends later
                e += 1
                de = dn
                i = (e + 1) % K
                dn = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
            else:                                # e is not front: the chain ends earlier
                e -= 1
                dn = de
                i = e % K
                de = (vx[i] - px) * nx[i] + (vy[i] - py) * ny[i]
            steps += 1
        if not (ds < 0.0 <= dp and de < 0.0 <= dn and s <= e < s + K - 1):
            return None
        return s, e

    def _find_chain(self, px: float, py: float) -> tuple[int, int] | None:
        """The front chain (s, e) seen from (px, py) by a full search (0 <= s < K, e >= s); None if there
        are no front segments (the point is inside) or they are not one contiguous chain."""
        K = self.n_segments
        dd = (self._vx2[:K] - px) * self._nx + (self._vy2[:K] - py) * self._ny
        front = dd < 0.0
        first = (front & ~np.roll(front, 1)).nonzero()[0]
        if len(first) != 1:
            return None
        s = int(first[0])
        return s, s + int(np.count_nonzero(front)) - 1

    def _lean_segments(self, alpha, W, lo, D, f, pcs, runs, starts, off, B):
        """Pairs away from every vertex direction (``f``: flat vertex indices of the segments that hold
        rays): the segment from flat vertex q to q+1 holds the rays min(lo_q, lo_q+1) .. max(...) - 1 (mod M),
        |D_q| of them, or -- across the arctan2 cut -- the rays from the larger index up through M. The hit
        of each pair is t = ((v - p).n) / ((e_m - p).n) > 0, kept if t < 1 (pymunk: strictly before the ray
        end); the smallest per ray goes into ``alpha`` (B*M,)."""
        M = self.rays
        Df = D[f]
        first = lo[f] + np.minimum(Df, 0.0)          # min(lo_q, lo_q+1): the first ray of the segment
        cnt = np.abs(Df)
        cmax = cnt.max()
        single = cmax == 1.0                         # every candidate segment holds one ray
        if cmax >= M / 2 - 2:                        # across the arctan2 cut (direction -x from p)?
            single = False
            big = (cnt >= M / 2 - 2).nonzero()[0]
            vb = f[big]
            cut = np.abs(W[vb + 1] - W[vb]) > M / 2
            if cut.any():                            # its rays run from the larger index up through M
                vb = vb[cut]
                idx = big[cut]
                top = np.maximum(lo[vb], lo[vb + 1])
                first[idx] = top
                cnt[idx] = np.minimum(lo[vb], lo[vb + 1]) + M - top     # may be 0
        first = first.astype(np.intp)
        if not single:                               # one pair per (segment, ray)
            ci = cnt.astype(np.intp)
            f = np.repeat(f, ci)
            first = np.repeat(first - np.cumsum(ci) + ci, ci) + np.arange(len(f))
        ray = first % M
        if B == 1:
            a = runs[0][0]                           # run-relative vertex index f: doubled index a + f
            z = self._vc2[a:][f] - pcs[0]
            nc = self._nconj2[a:][f]
        else:
            sa = np.array(starts)
            b = np.searchsorted(sa, f, side="right") - 1
            q = f + (np.array([a for a, _ in runs]) - sa)[b]
            z = self._vc2[q] - np.array(pcs)[b]
            nc = self._nconj2[q]
            ray += b * M
        t = (z * nc).real / (off[ray] * nc).real     # > 0: the ray crosses the segment ahead
        t[t >= 1.0] = math.inf                       # at or beyond the ray end (pymunk: alpha < 1)
        np.minimum.at(alpha, ray, t)

    def _near_candidates(self, W, lo):
        """One robot's pairs with a margin of _EPS_IDX on both sides of every vertex direction (W: its
        shifted fractional indices, lo = floor(W)): (segments as run-relative vertex index, rays)."""
        M = self.rays
        hi = np.floor(W + 2.0 * _EPS_IDX)
        L = np.minimum(lo[:-1], lo[1:])
        H = np.maximum(hi[:-1], hi[1:])
        cnt = H - L
        f = (cnt != 0.0).nonzero()[0]
        if not f.size:
            return None
        first = L[f] - 1.0                           # the rays above L - 1 (the shift's +1)
        cnt = cnt[f]
        big = (cnt >= M / 2 - 2).nonzero()[0]
        if big.size:
            sg = f[big]
            cut = np.abs(W[sg + 1] - W[sg]) > M / 2
            sg = sg[cut]
            idx = big[cut]
            top = np.maximum(lo[sg], lo[sg + 1])
            first[idx] = top - 1.0
            cnt[idx] = np.minimum(hi[sg], hi[sg + 1]) + M - top
        ci = cnt.astype(np.intp)
        seg = np.repeat(f, ci)
        ray = (np.repeat(first.astype(np.intp) + 1 - np.cumsum(ci) + ci, ci) + np.arange(len(seg))) % M
        return seg, ray

    def _exact_segments(self, alpha, p, heading, q, ray):
        """Chipmunk's cpSegmentShapeSegmentQuery (r = 0) on one robot's pairs (doubled vertex index q,
        ray), bit for bit: the end-point test cross(delta, a - p) * cross(delta, b - p) <= 0, the side
        test ad * bd < 0, t = ad / (ad - bd); into ``alpha`` (M,)."""
        px = p.real
        py = p.imag
        off = self._dirs(heading)[0]
        ddx = (px + off.real[ray]) - px              # delta = e - p, as pymunk gets it
        ddy = (py + off.imag[ray]) - py
        ax = self._vx2[q] - px
        ay = self._vy2[q] - py
        bx = self._vx2[q + 1] - px
        by = self._vy2[q + 1] - py
        nx = self._nx2[q]
        ny = self._ny2[q]
        d = ax * nx + ay * ny
        ad = -d
        bd = (ddx * nx + ddy * ny) - d
        ok = ((ddx * ay - ddy * ax) * (ddx * by - ddy * bx) <= 0.0) & (ad * bd < 0.0)
        k = ok.nonzero()[0]
        t = ad[k] / (ad[k] - bd[k])
        t[~(t < 1.0)] = math.inf
        np.minimum.at(alpha, ray[k], t)

    # ------------------------------------------------------------------ robots
    def _robots(self, ranges, labels, Cc, pcs, oth, unit, hs):
        """Closed-form ray-disc hits for every (scanning robot b, other robot j) on the rays of j's angular
        window from p_b (``_disc_hits``). A disc hit replaces the boundary hit only if strictly nearer and
        before max_range_m (pymunk queries the static shapes first and keeps a dynamic one only if
        alpha < the best so far); of several discs on one ray the nearest wins. A scanning robot inside
        another's disc sees that disc at range 0 on every ray. ``ranges`` (B*M,) [m] and ``labels`` (B*M,)
        are updated in place."""
        M = self.rays
        R = self.max_range_m
        pair_b, pair_j, _ = oth
        if not pair_j.size:
            return
        tgt, rng, ja, far, inside = self._disc_hits(Cc, pcs, oth, unit, hs)
        if tgt is not None and tgt.size:
            cur = ranges[tgt]
            if far:
                np.minimum(cur, R, out=cur)
            better = (rng < cur).nonzero()[0]
            if better.size:
                tb = tgt[better]
                rb = rng[better]
                np.minimum.at(ranges, tb, rb)                       # several discs on one ray: the nearer
                won = (rb == ranges[tb]).nonzero()[0]
                labels[tb[won]] = ja[better[won]]
        for q in inside.nonzero()[0]:        # Munk2D: a shape containing the origin is hit at alpha = 0
            b = int(pair_b[q])
            ranges[b * M:(b + 1) * M] = 0.0
            labels[b * M:(b + 1) * M] = pair_j[q]

    def _disc_hits(self, Cc, pcs, oth, unit, hs):
        """The disc hits of all (b, j) pairs at once (vectorised over pairs, then over window rays), on the
        rays strictly (by _TANGENT_RAD) inside the tangents phi_j -+ asin(r / |c_j - p_b|):
        s = (c_j - p_b).u_m > 0, disc = s^2 - (|c_j - p_b|^2 - r^2) > 0, range = s - sqrt(disc). The ray
        nearest a tangent, if that close, gets Chipmunk's arithmetic (``_tangent_rays``).

        Returns ``(flat rays, ranges [m], labels int8)`` (None, None, None without any), whether a disc
        reaches max_range_m (``far``), and the pairs whose scanning robot is inside the disc (``inside``)."""
        M = self.rays
        R = self.max_range_m
        r = self.radius_m
        inv = self._inv_inc
        tol = _TANGENT_RAD * inv                    # [ray spacings]
        pair_b, pair_j, base = oth
        f = Cc[pair_j] - np.asarray(pcs)[pair_b]                   # c_j - p_b
        fx, fy = f.real, f.imag
        dd = fx * fx + fy * fy
        dist = np.sqrt(dd)
        inside = dist - r <= 0.0                    # cpvlength(p - c) - r <= 0: pymunk answers alpha = 0
        keep = ~inside & (dist - r < R)             # (beyond the ray end: no hit)
        far = bool(np.any(keep & (dist + r >= R)))
        half = np.arcsin(np.minimum(r / np.where(keep, dist, 2.0 * r), 1.0))
        u0 = ((np.arctan2(fy, fx) - half - base) % _TAU) * inv     # a tangent, as a ray index
        u1 = u0 + 2.0 * half * inv
        # the rays more than tol inside both tangents: disc > 0 there, robustly; a ray within tol of a
        # tangent (at most one per tangent) is decided in Chipmunk's arithmetic
        m0 = np.floor(u0 + tol).astype(np.intp) + 1                # 0 < m0 <= M + 1
        m1 = np.ceil(u1 - tol).astype(np.intp) - 1
        cnt = np.where(keep, np.maximum(m1 - m0 + 1, 0), 0)
        tgt = np.repeat(m0 - np.cumsum(cnt) + cnt, cnt) + np.arange(int(cnt.sum()))
        tgt %= M
        pb = np.repeat(pair_b, cnt)
        tgt += pb * M
        fcs = np.repeat(f.conjugate(), cnt)
        gs = np.repeat(dd - r * r, cnt)
        ja = np.repeat(pair_j, cnt).astype(np.int8)
        near = keep & ((np.abs(u0 - np.round(u0)) <= tol) | (np.abs(u1 - np.round(u1)) <= tol))
        if near.any():
            extra = self._tangent_rays(near.nonzero()[0], u0, u1, tol, pair_b, pair_j, Cc, pcs, hs)
        else:
            extra = None
        if tgt.size:
            s = (fcs * unit[tgt]).real                              # (T,) projections [m]
            disc = s * s
            disc -= gs
            rng = s - np.sqrt(disc)                                 # disc > 0 in every window
            if extra is not None:
                tgt = np.concatenate([tgt, extra[0]])
                rng = np.concatenate([rng, extra[1]])
                ja = np.concatenate([ja, extra[2]])
        elif extra is not None:
            tgt, rng, ja = extra
        else:
            tgt = rng = ja = None
        return tgt, rng, ja, far, inside

    def _tangent_rays(self, pairs, u0, u1, tol, pair_b, pair_j, Cc, pcs, hs):
        """Rays within tol of a disc tangent (of the pairs ``pairs``), in Chipmunk's CircleSegmentQuery
        arithmetic (``_disc_alpha``): (flat rays, ranges [m], labels); misses (inf) are left out."""
        R = self.max_range_m
        M = self.rays
        idx, val, lab = [], [], []
        for q in pairs.tolist():
            b, j = int(pair_b[q]), int(pair_j[q])
            for u in (float(u0[q]), float(u1[q])):
                if abs(u - round(u)) > tol:
                    continue
                m = round(u) % M
                v = self._disc_alpha(pcs[b], complex(Cc[j]), complex(self._dirs(hs[b])[0][m])) * R
                if v == math.inf:
                    continue
                idx.append(b * M + m)
                val.append(v)
                lab.append(j)
        return (np.asarray(idx, dtype=np.intp), np.asarray(val, dtype=float), np.asarray(lab, dtype=np.int8))

    def _disc_alpha(self, p: complex, c: complex, off: complex) -> float:
        """Chipmunk's CircleSegmentQuery from p to e = p + off against the disc (c, r), in its arithmetic:
        da = p - c, db = e - c, qa = da.da - 2 da.db + db.db, qb = da.db - da.da,
        det = qb^2 - qa (da.da - r^2), t = (-qb - sqrt(det)) / qa: alpha = t if det >= 0 and 0 <= t <= 1,
        else inf."""
        r = self.radius_m
        px, py = p.real, p.imag
        cx, cy = c.real, c.imag
        ex, ey = px + off.real, py + off.imag
        dax, day = px - cx, py - cy
        dbx, dby = ex - cx, ey - cy
        aa = dax * dax + day * day
        ab = dax * dbx + day * dby
        qa = aa - 2.0 * ab + (dbx * dbx + dby * dby)
        qb = ab - aa
        det = qb * qb - qa * (aa - r * r)
        if det >= 0.0:
            t = (-qb - math.sqrt(det)) / qa
            if 0.0 <= t <= 1.0:
                return t
        return math.inf
