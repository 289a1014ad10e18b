"""Which disc is which peer: identity from an unlabelled scan (Algorithm 1, step 1, without the world's help).

Pure core (no I/O, no clock: time comes in as ``t_us``). Robot ``me`` gets a scan of ranges only;
:func:`agent.perception.segment_scan` splits it into robot discs and boundary returns, and this module
gives each disc a robot id of the run — or none. Every vector is in ``me``'s body frame unless it says
``_tangent`` (the formation's shared tangent frame, the one the peers' messages use). Nothing here sees a
lab-frame quantity or a world label.

Per scan, in this order:

1. **Tracks** (scan to scan): each robot seen recently has a track in the body frame, an α-β filter of its
   centre and relative velocity; its prediction gates the discs (motion between scans is centimetres,
   robots are ≥ 2 radii apart). The pairing is greedy by distance, and a pairing that a second disc or a
   second track could take almost as well is left *ambiguous* for this scan (the tracks coast). A track
   that finds no disc looks for its robot's returns inside a boundary segment (a robot close to the
   boundary along the line of sight leaves no range jump to break at) and carves them out when a circle
   fit on them passes.
2. **The shared formation estimate** (re-acquisition): a formation member without a track is predicted
   from the fused tangent-frame positions through the fused body axes (``agent.core.body_axes``) and
   gated the same way.
3. **Distance pattern** (start-up, and a lost formation estimate): the peers' frame-free messages say
   where each sender is relative to the formation's COM on the shared tangent axes (row ``sender`` of its
   positions, less their mean; or that row alone, sent before the sender has any identity, from the
   unlabelled COM of what it sees and the axes of its boundary fix: :attr:`Perceiver.hint_tangent_m`).
   Less this robot's own position the same way, they are the vectors from ``me`` to every peer, which are
   turned about ``me`` onto the discs (the turn is unknown: the body frame's heading is not known),
   pairing free. Anchored at ``me`` and without reflection, a symmetric formation (triangle, square,
   ring) has one best match, so identities do not swap; a second match nearly as good leaves the
   pattern ambiguous and nothing is assigned. This robot's own place is anchored two ways (its own fix;
   minus the sum of the peers' places once all have reported) and a match is accepted only on a small
   median residual, and only if the anchors that pass agree (an occluded own fix turns the first). With a shared estimate but no body axes yet, the fused
   positions are matched the same way (they share one frame with this robot's own).
4. Whatever disc is left belongs to no member. A disc still tracked under the id of a robot that left the
   formation (a killed robot's body at rest) keeps that id — the caller maps it to an outsider to keep
   clear of, never a peer. Other unassigned discs are gated out: neither peer nor boundary.

Then every boundary return within a radius (+ noise) of an assigned disc's surface is gated out too: a
wrong split never feeds the boundary fit with robot returns silently.

Every 0.2 s the tracked ids are cross-checked against the shared estimate (rotation-free); two failed
checks running drop every member's track, and the ids are re-acquired from the estimate's pattern.

Counters (:attr:`Perceiver.counters`): ``discs`` found, ``associated``, ``rejected`` (no member), ``ambiguous``,
``carved`` (a tracked robot's returns taken out of a boundary segment), ``reacquired`` (from the estimate or
the pattern), ``track_switches`` (a re-acquired id lands far from where
its track had it), ``gated_returns``, ``patterns`` (successful pattern matches), ``inconsistent`` (the
cross-check dropped the tracks).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent import kernels
from agent.blink import MATCH_M, Blinker
from agent.formation import tangent_axes
from agent.perception import (CENTRE_REJECT_TOL_M, CENTRE_STEP_TOL_M, LABEL_GATED, SEG_RES_FLOOR_M, SEG_RES_SIGMA,
                              Segmentation, closest_boundary_point, scan_points, segment_scan)
from protocol.messages import LABEL_BOUNDARY, LABEL_NONE

LABEL_UNASSIGNED = -4
"""Run-id label of a disc that no robot id was given (the caller treats it as gated out)."""

TRACK_GATE_M = 0.08        # a track's gate: this + 3σ + growth while it coasts (below)
TRACK_GATE_GROWTH_M_S2 = 25.0   # ... + this × (time since last seen)² (½ a_max, a_max = 50 N / 1 kg)
TRACK_GATE_MAX_M = 0.35
TRACK_LOST_US = 500_000    # a track not associated for this long is dropped (re-acquired later)
TRACK_ALPHA = 0.6          # α-β filter of a track's centre and relative velocity (with the known input)
TRACK_BETA = 0.3
ESTIMATE_GATE_M = 0.25     # a member predicted from the shared estimate: gate (+ 3σ)
PATTERN_GATE_M = 0.3       # the distance pattern: a vector matches a disc within this (+ 3σ) ...
PATTERN_ACCEPT_M = 0.05    # ... and is accepted only with a median residual within this (+ 3σ) ...
PAIR_ACCEPT_M = 0.12       # ... and each of its pairs only within this (+ 3σ)
AMBIGUITY_M = 0.04         # a second candidate within this (+ 2σ) of the best: ambiguous
SELF_REPORT_MAX_US = 500_000   # peers' positions older than this are not matched
PLACE_MIN_PEERS = 3        # this robot's place from the peers' reports needs this many of them on named discs
REGISTER_MIN_VOTES = 3     # the registration anchor (no place of its own): at least this many reporters agree ...
REGISTER_MARGIN = 2        # ... and this many more than on any other place (a ring's one-place-round shift)
XCHECK_US = 200_000        # the tracked ids are checked against the shared estimate this often ...
XCHECK_M = 0.15            # ... and found inconsistent above this rms (+ 3σ) ...
XCHECK_STRIKES = 2         # ... this many checks running: then every member's track is dropped, re-acquired
EDGE_GATE_M = 0.01         # boundary returns within this (+ 3σ) of an assigned disc's surface are gated out


_ZERO = np.zeros(2)
assert (LABEL_GATED, LABEL_BOUNDARY, LABEL_NONE) == (-3, -2, -1)   # segment_scan's classes below 0 are these labels


@dataclass
class Track:
    centre_m: np.ndarray      # body frame, m
    vel_m_s: np.ndarray       # body-frame rate of the centre, m/s
    t_us: int                 # last associated scan


@dataclass
class _TrackStep:
    """What :meth:`Perceiver.label`'s scan-to-scan step (1) leaves for the rest of the scan. Rows of ``dt``,
    ``cva`` and ``pred`` are the tracks of ``ids``, in that order (None without tracks)."""
    ids: list[int]                   # the ids tracked at the scan
    owner: np.ndarray                # run id per disc, −1 none (the discs carved out of the boundary included)
    ambiguous: set = field(default_factory=set)    # discs that another track could take almost as well
    amb_ids: set = field(default_factory=set)      # tracked ids that another disc fits almost as well
    trs: list[Track] | None = None
    dt: np.ndarray | None = None     # (T,) s since each track was last associated
    cva: np.ndarray | None = None    # (T, 3, 2) each track's centre (m), velocity (m/s), relative acceleration (m/s²)
    pred: np.ndarray | None = None   # (T, 2) each track's predicted centre at this scan, body frame (m)


def _rot(th: float) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


def greedy_pairs(dist: np.ndarray, gate: np.ndarray, margin: float) -> tuple[list[tuple[int, int]], set, set]:
    """Pair rows (predictions) with columns (discs) by increasing distance within each row's ``gate``.

    A pairing is *ambiguous* when another free column is within ``margin`` of it for that row, or another
    free row is within ``margin`` of it for that column: neither is paired. Returns (pairs, ambiguous rows,
    ambiguous columns). Compiled: :func:`agent.kernels.greedy_pairs`."""
    if dist.size == 0:
        return [], set(), set()
    return _as_sets(*kernels.greedy_pairs(np.ascontiguousarray(dist, dtype=float),
                                          np.ascontiguousarray(gate, dtype=float), float(margin)))


def _as_sets(pairs: np.ndarray, amb_r: np.ndarray, amb_c: np.ndarray) -> tuple[list[tuple[int, int]], set, set]:
    """A compiled pairing's (pairs (P, 2), ambiguous rows, ambiguous columns) as (list of pairs, set, set)."""
    return ([tuple(ab) for ab in pairs.tolist()], set(np.flatnonzero(amb_r).tolist()),
            set(np.flatnonzero(amb_c).tolist()))


def match_pattern(discs_m: np.ndarray, ref_m: np.ndarray, gate_m: float, margin_m: float
                  ) -> tuple[dict[int, int], float] | None:
    """Pair the reference vectors ``ref_m`` (J, 2: from the origin to each peer, any frame) with the discs
    ``discs_m`` (K, 2: body frame, the same origin: this robot, or the COM of what it sees) by a rotation
    about the origin (no translation, no reflection).

    Every pairing of one disc with one vector whose lengths agree within ``gate_m`` proposes a rotation;
    each is refined once on the pairs it matches (2-D Kabsch) and scored by (matched count, rms). Returns
    ({reference row: disc}, rms) of the best, or None when nothing matches or a different pairing scores
    as well within ``margin_m`` (the pattern cannot tell them apart)."""
    K, J = discs_m.shape[0], ref_m.shape[0]
    if K == 0 or J == 0:
        return None
    ln_d = np.hypot(discs_m[:, 0], discs_m[:, 1])
    ln_r = np.hypot(ref_m[:, 0], ref_m[:, 1])
    ang_d = np.arctan2(discs_m[:, 1], discs_m[:, 0])
    ang_r = np.arctan2(ref_m[:, 1], ref_m[:, 0])
    results: list[tuple[int, float, tuple]] = []
    seen: set = set()
    for c in range(K):
        for j in range(J):
            if abs(ln_d[c] - ln_r[j]) > gate_m:
                continue
            th = ang_d[c] - ang_r[j]
            for _ in range(2):
                rr = ref_m @ _rot(th).T
                dist = np.hypot(rr[:, None, 0] - discs_m[None, :, 0], rr[:, None, 1] - discs_m[None, :, 1])
                pairs, _, _ = greedy_pairs(dist, np.full(J, gate_m), 0.0)
                if not pairs:
                    break
                a = np.array([ref_m[p] for p, _ in pairs])
                b = np.array([discs_m[q] for _, q in pairs])
                th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
            if not pairs:
                continue
            key = tuple(sorted(pairs))
            if key in seen:
                continue
            seen.add(key)
            rr = ref_m @ _rot(th).T
            res = [float(np.hypot(*(rr[p] - discs_m[q]))) for p, q in pairs]
            results.append((len(pairs), math.sqrt(sum(x * x for x in res) / len(res)), key))
    if not results:
        return None
    results.sort(key=lambda t: (-t[0], t[1]))
    n0, rms0, key0 = results[0]
    for n1, rms1, key1 in results[1:]:
        if n1 == n0 and rms1 < rms0 + margin_m and key1 != key0:
            return None
    return dict(key0), rms0


class Perceiver:
    """Segmentation and identity for robot ``me`` of a run of ``n_robots`` (ids are the run's).

    Feed it the peers' messages (:meth:`peer_position`) and, when there is one, the shared estimate;
    :meth:`label` turns one scan into per-ray labels in the run's ids: −1 no return, −2 boundary,
    −3 gated out (``LABEL_GATED``), −4 a disc with no id (``LABEL_UNASSIGNED``), k ≥ 0 robot k."""

    def __init__(self, me: int, n_robots: int, radius_m: float, direction: int, range_noise_m: float = 0.0):
        self.me, self.n, self.radius_m = int(me), int(n_robots), float(radius_m)
        self.direction, self.sigma = int(direction), float(range_noise_m)
        self.tracks: dict[int, Track] = {}
        self.reports: dict[int, tuple[int, np.ndarray, bool]] = {}   # peer -> (t_us, its place, from an occluded fix)
        self._hint_in = None                                     # what hint_tangent_m is computed from, if asked
        self._hint: np.ndarray | None = None
        self._hint_occluded = False                              # that hint's axes come from an occluded fix
        self._place_in: tuple | None = None                      # what _place is fitted from (the last scan), when asked
        self._place_memo: tuple | None = None                    # (the fit,) once asked, until the next scan
        self._axes: tuple | None = None                          # (COM, axes, occluded) of the last scan's own fix
        self._trig_key: tuple | None = None
        self._trig_val: tuple = ()
        self.counters = {"discs": 0, "associated": 0, "rejected": 0, "ambiguous": 0, "reacquired": 0,
                         "track_switches": 0, "gated_returns": 0, "patterns": 0, "carved": 0, "inconsistent": 0,
                         "blinked": 0, "blink_corrected": 0, "eliminated": 0}
        self.blinker: Blinker | None = None                      # identity by motion at start-up (set by the firmware)
        self.last_discs_m = np.zeros((0, 2))                     # the last scan's discs (body frame)
        self.last_named: set = set()                             # the ids the last scan's discs were given
        self._xcheck_us = -XCHECK_US
        self._xcheck_bad = 0
        self.last_labels = np.zeros(0, dtype=np.int64)           # the last scan's labels (run ids)
        self.last_tick = -1

    # -- inputs ---------------------------------------------------------------------------------------
    def peer_position(self, src: int, t_us: int, positions_tangent_m, valid: bool, occluded: bool = False) -> None:
        """A peer's message (the run's ids, 2N positions, NaN for robots it does not place). With a frame
        measurement (``valid``) its rows are the formation in the sender's tangent frame; without, row
        ``src`` alone may be there: the sender's position relative to the COM of what it sees, on the
        axes of its own estimate of the frame (:attr:`hint_tangent_m`). Either way what is kept is the
        sender's position relative to the formation's COM: that does not depend on where the sender put
        the frame's origin (the closest point, which a robot whose view of it is occluded gets wrong by
        decimetres), only on the axes (a few degrees at worst)."""
        if not 0 <= src < self.n or src == self.me or len(positions_tangent_m) != 2 * self.n:
            return
        # (plain floats: numpy's calls cost more than the arithmetic on 2N numbers; the mean over the rows
        # seen is summed in row order, as numpy's axis-0 mean does, so the floats are the same)
        p = positions_tangent_m
        qx, qy = float(p[2 * src]), float(p[2 * src + 1])
        if not (math.isfinite(qx) and math.isfinite(qy)):
            return
        if valid:
            sx = sy = 0.0
            k = 0
            for j in range(self.n):
                x, y = float(p[2 * j]), float(p[2 * j + 1])
                if math.isfinite(x) and math.isfinite(y):
                    sx += x
                    sy += y
                    k += 1
            qx, qy = qx - sx / k, qy - sy / k
        self.reports[src] = (int(t_us), np.array([qx, qy]), bool(occluded) and not valid)

    def note_labels(self, tick: int, run_labels) -> None:
        """A labelled scan's labels (run ids, the world's): kept for the telemetry as :meth:`label`'s are, so
        that the oracle judges a labelled run the same way (it must find no error)."""
        self.last_tick = int(tick)
        self.last_labels = np.asarray(run_labels, dtype=np.int64)

    @property
    def last_runs(self) -> list[float]:
        """The last scan's labels, run-length encoded (:func:`run_length`, for the telemetry)."""
        return run_length(self.last_labels)

    # -- one scan ---------------------------------------------------------------------------------------
    def label(self, tick: int, t_us: int, ranges_m, angle_min_rad: float, angle_increment_rad: float,
              members: tuple[int, ...], fused_tangent_m: dict[int, np.ndarray] | None = None,
              axes_body: np.ndarray | None = None, accel_body: dict[int, np.ndarray] | None = None,
              identifying: bool = False, decode: bool = True) -> np.ndarray:
        """Per-ray labels (run ids) of one scan. ``members``: the formation (run ids, ``me`` among them);
        ``fused_tangent_m``: the shared estimate's positions (run id → tangent frame, m), or None;
        ``axes_body``: the tangent axes in this robot's body frame (columns x_o, y_o), or None;
        ``accel_body``: each member's acceleration relative to this robot's since the last scan (run id →
        body frame, m/s²: law (19)'s forces, which every robot computes for all), or None (taken as 0).
        A plan switch's force step moves robots by centimetres a tick more than their last velocity says.
        ``identifying``: this robot is at rest in the start-up's identification by motion
        (:attr:`blinker`, ``agent.blink``): the scan's discs are watched, and the ids decoded at a cycle's
        end name the discs they belong to; ``decode`` False: a robot came under control, this cycle is
        not decoded."""
        acc = accel_body or {}
        r = np.asarray(ranges_m, dtype=float)
        seg = segment_scan(r, angle_min_rad, angle_increment_rad, self.radius_m, self.sigma)
        self.counters["discs"] += seg.centres_m.shape[0]
        st = self._follow_tracks(t_us, seg, r, angle_min_rad, angle_increment_rad, acc)     # 1. tracks
        owner, D = st.owner, seg.centres_m             # (D with the discs carved out of the boundary)
        if self._cross_check_fails(t_us, owner, D, members, fused_tangent_m):
            axes_body = None
        restart: set = set()                           # ids re-acquired this scan: their tracks start afresh
        self._update_hint(members, D, seg, r, angle_min_rad, angle_increment_rad)
        if self.blinker is not None:
            self.blinker.watch(tick, D, identifying, decode)
            if self.blinker.decoded:
                self._name_decoded(owner, members, D, restart)
            self.blinker.decoded = []
        # 2. the shared estimate, 3. the distance pattern: members without an id this scan
        # (a coasting track is re-acquired too: after a lost scan or a force step it may be off its disc)
        owned = set(owner.tolist())
        want = [j for j in members if j != self.me and j not in owned and j not in st.amb_ids]
        free = [d for d in range(D.shape[0]) if owner[d] < 0 and d not in st.ambiguous]
        if want and free:
            got = self._reacquire(want, free, D, fused_tangent_m, axes_body, members, t_us)
            self._name_reacquired(got, owner, D, restart)
        self._eliminate(owner, members, st.ambiguous)
        self._update_place(owner, D, t_us)
        self._update_tracks(st, owner, owned, restart, D, acc, t_us)
        lab = self._ray_labels(seg, owner, members, st.ambiguous, r, angle_min_rad, angle_increment_rad)
        self.last_tick = int(tick)
        self.last_labels = lab
        self.last_discs_m = D
        self.last_named = set(owner.tolist()) - {-1}
        return lab

    # -- the steps of one scan ----------------------------------------------------------------------------
    def _follow_tracks(self, t_us: int, seg: Segmentation, r, amin, inc, acc) -> _TrackStep:
        """Step 1, scan to scan: tracks not associated for ``TRACK_LOST_US`` dropped, the discs gated by the
        others' predictions (the gate grows while a track coasts) and paired greedily, a pairing that another
        disc or track could take almost as well left ambiguous. A tracked robot with no disc of its own where
        it should be may have had its returns merged into a boundary segment (a disc close to the boundary
        along the line of sight): they are carved out (:meth:`_carve`; ``seg`` gains the disc)."""
        for j in [j for j, tr in self.tracks.items() if t_us - tr.t_us > TRACK_LOST_US]:
            del self.tracks[j]
        ids = list(self.tracks)
        owner = np.full(seg.centres_m.shape[0], -1, dtype=np.int64)
        if not ids:
            return _TrackStep(ids, owner)
        trs = [self.tracks[j] for j in ids]
        dt = (t_us - np.array([tr.t_us for tr in trs], dtype=float)) * 1e-6
        cva = np.array([(tr.centre_m, tr.vel_m_s, acc.get(j, _ZERO)) for j, tr in zip(ids, trs)], dtype=float)
        pred, gate, *matched = kernels.track_match(cva, dt, np.ascontiguousarray(seg.centres_m, dtype=float),
                                                   TRACK_GATE_M + 3.0 * self.sigma, TRACK_GATE_GROWTH_M_S2,
                                                   TRACK_GATE_MAX_M, float(AMBIGUITY_M + 2.0 * self.sigma))
        pairs, amb_r, amb_c = _as_sets(*matched)
        for i, d in pairs:
            owner[d] = ids[i]
        self.counters["ambiguous"] += len(amb_r)
        done = {i for i, _ in pairs} | amb_r
        for i in range(len(ids)):
            if i not in done and self._carve(seg, r, amin, inc, pred[i], gate[i]) is not None:
                owner = np.append(owner, ids[i])
                self.counters["discs"] += 1
                self.counters["carved"] += 1
        return _TrackStep(ids, owner, amb_c, {ids[i] for i in amb_r}, trs, dt, cva, pred)

    def _cross_check_fails(self, t_us: int, owner: np.ndarray, D: np.ndarray, members, fused) -> bool:
        """Every ``XCHECK_US``: do the tracked ids fit the shared estimate's shape (:meth:`_inconsistent`)? A
        wrong start-up match is tracked as faithfully as a right one; the body axes are then fitted to the
        wrong ids too, so the check is rotation-free. After ``XCHECK_STRIKES`` failed checks running, every
        member's track and name (``owner``, in place) is dropped and True returned: this scan's body axes are
        not to be used, and the re-acquisition that follows matches the estimate's pattern."""
        if fused is None or t_us - self._xcheck_us < XCHECK_US:
            return False
        self._xcheck_us = int(t_us)
        if self._inconsistent(owner, D, members, fused):
            self._xcheck_bad += 1
        else:
            self._xcheck_bad = 0
        if self._xcheck_bad < XCHECK_STRIKES:
            return False
        self._xcheck_bad = 0
        self.counters["inconsistent"] += 1
        for j in members:
            self.tracks.pop(j, None)
        owner[np.isin(owner, np.asarray(members, dtype=np.int64))] = -1
        return True

    def _name_decoded(self, owner: np.ndarray, members, D: np.ndarray, restart: set) -> None:
        """The ids the identification by motion decoded on their discs (``owner``, in place): a robot's moves
        name it beyond doubt, over any name its disc had from the ranges; the tracks of both start afresh."""
        c = self.counters
        for j, d in self._take_decoded(members, D).items():
            prev = int(owner[d])
            if prev == j:
                continue
            if prev >= 0:
                self.tracks.pop(prev, None)
                c["blink_corrected"] += 1
            owner[owner == j] = -1
            self.tracks.pop(j, None)
            owner[d] = j
            restart.add(j)
            c["blinked"] += 1

    def _name_reacquired(self, got: dict[int, int], owner: np.ndarray, D: np.ndarray, restart: set) -> None:
        """The re-acquired ids (run id → disc) on their discs (``owner``, in place); a track that had its
        robot more than two maximal gates from the new disc is a switch: dropped, restarted there."""
        c = self.counters
        for j, d in got.items():
            restart.add(j)
            tr = self.tracks.get(j)
            if tr is not None and np.hypot(*(tr.centre_m - D[d])) > 2.0 * TRACK_GATE_MAX_M:
                c["track_switches"] += 1
                del self.tracks[j]            # restarted at the new disc below
            owner[d] = j
            c["reacquired"] += 1

    def _update_tracks(self, st: _TrackStep, owner: np.ndarray, owned: set, restart: set, D: np.ndarray,
                       acc, t_us: int) -> None:
        """Tracks follow what was assigned: the α-β update (``TRACK_ALPHA``, ``TRACK_BETA``, with the known
        relative acceleration) of the tracks that kept their id from step 1 on, the others (re)started at
        their disc, with the old track's velocity carried on by the acceleration when there was one."""
        owner_l = owner.tolist()
        disc_of = {j: d for d, j in reversed(list(enumerate(owner_l))) if j >= 0}     # (the first disc of each id)
        upd = [(i, disc_of[j]) for i, j in enumerate(st.ids) if j in owned and j not in restart]
        if upd:
            cen, vel = kernels.track_update(st.pred, np.ascontiguousarray(D, dtype=float), st.dt, st.cva,
                                            np.array([i for i, _ in upd], dtype=np.int64),
                                            np.array([d for _, d in upd], dtype=np.int64), TRACK_ALPHA, TRACK_BETA)
            for k, (i, _) in enumerate(upd):
                tr = st.trs[i]
                tr.centre_m = cen[k]
                tr.vel_m_s = vel[k]
                tr.t_us = int(t_us)
        done_ids = {st.ids[i] for i, _ in upd}
        for d, j in enumerate(owner_l):
            if j < 0 or j in done_ids:
                continue
            tr = self.tracks.get(j)
            v = np.zeros(2) if tr is None else tr.vel_m_s + acc.get(j, _ZERO) * (t_us - tr.t_us) * 1e-6
            self.tracks[j] = Track(D[d].copy(), v, int(t_us))

    def _ray_labels(self, seg: Segmentation, owner: np.ndarray, members, ambiguous: set, r, amin, inc
                    ) -> np.ndarray:
        """The per-ray labels (run ids) from the discs' names, and the scan's association counters. Boundary
        returns within ``EDGE_GATE_M`` (+ 3σ) of an assigned disc's surface are gated out: a wrong split never
        feeds the boundary fit with robot returns silently."""
        c = self.counters
        D = seg.centres_m
        K = D.shape[0]
        lab = np.minimum(seg.cls, -1)                  # segment_scan's −3, −2, −1 are the labels themselves
        on = seg.cls >= 0
        lab[on] = np.where(owner >= 0, owner, LABEL_UNASSIGNED)[seg.cls[on]]
        member_set = set(members)
        n_assoc = sum(1 for j in owner.tolist() if j in member_set)
        n_amb = sum(1 for d in ambiguous if d < K and owner[d] < 0)
        c["associated"] += n_assoc
        c["ambiguous"] += n_amb
        c["rejected"] += K - n_assoc - n_amb
        assigned = D[owner >= 0]
        if assigned.size:
            cs, sn = self._trig(r.size, amin, inc)
            c["gated_returns"] += int(kernels.gate_near_discs(lab, r, cs, sn, np.ascontiguousarray(assigned),
                                                              self.radius_m + EDGE_GATE_M + 3.0 * self.sigma,
                                                              LABEL_BOUNDARY, LABEL_GATED))
        return lab

    # -- helpers ------------------------------------------------------------------------------------------
    def _eliminate(self, owner: np.ndarray, members, ambiguous: set) -> None:
        """A complete view (one disc per other member) with every member named but one, and one disc
        without a name: that disc is that member."""
        if owner.size != len(members) - 1 or not np.any(owner < 0):
            return
        named = set(owner.tolist())
        left = [j for j in members if j != self.me and j not in named]
        free = [d for d in range(owner.size) if owner[d] < 0 and d not in ambiguous]
        if len(left) == 1 and len(free) == 1:
            owner[free[0]] = left[0]
            self.counters["eliminated"] += 1

    def _take_decoded(self, members, D: np.ndarray) -> dict[int, int]:
        """The ids the identification by motion decoded (``agent.blink``), on the discs found again where
        the cycle saw them at rest (each id and disc once)."""
        gate = MATCH_M + 3.0 * self.sigma
        out: dict[int, int] = {}
        taken: set = set()
        for pos, j in self.blinker.decoded:
            if j not in members or j == self.me or j in out or D.shape[0] == 0:
                continue
            gap = np.hypot(D[:, 0] - pos[0], D[:, 1] - pos[1])
            i = int(np.argmin(gap))
            if gap[i] <= gate and i not in taken:
                out[j] = i
                taken.add(i)
        return out

    def _inconsistent(self, owner: np.ndarray, D: np.ndarray, members, fused) -> bool:
        """The discs under member ids do not fit the shared estimate: rms over them of the best rotation of
        the fused q_j − q_me onto the discs above XCHECK_M (+ 3σ). Needs three such discs."""
        if self.me not in fused:
            return False
        q_me = fused[self.me]
        pairs = [(int(j), d) for d, j in enumerate(owner.tolist()) if j != self.me and j in fused and j in members]
        if len(pairs) < 3:
            return False
        a = np.array([fused[j] - q_me for j, _ in pairs])
        b = D[[d for _, d in pairs]]
        th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
        res = a @ _rot(th).T - b
        return math.sqrt(float(np.mean(np.sum(res * res, axis=1)))) > XCHECK_M + 3.0 * self.sigma

    def _trig(self, n: int, amin: float, inc: float) -> tuple[np.ndarray, np.ndarray]:
        """cos and sin of the scan's bearings (cached: a robot's scanner does not change)."""
        key = (n, amin, inc)
        if self._trig_key != key:
            b = amin + inc * np.arange(n, dtype=float)
            self._trig_key, self._trig_val = key, (np.cos(b), np.sin(b))
        return self._trig_val

    def _carve(self, seg: Segmentation, r, amin, inc, pred, gate) -> int | None:
        """The returns of a boundary segment on a tracked robot's predicted disc (within its gate), made a
        disc of their own when a circle fit on them passes the segmentation's residual test and lands in
        the gate; ``seg`` is extended in place (its new disc's index is returned), None otherwise."""
        pts, _ = scan_points(r, np.zeros(r.size, dtype=np.int64), amin, inc)
        gap = np.hypot(pts[:, 0] - pred[0], pts[:, 1] - pred[1])
        on = np.flatnonzero((gap < self.radius_m + gate) & ((seg.cls == -2) | (seg.cls == LABEL_GATED)))
        tol = SEG_RES_SIGMA * self.sigma + SEG_RES_FLOOR_M
        while True:                 # fit; while it fails, drop the return furthest off the circle (boundary)
            if on.size < 2:
                return None
            rr = r[on]
            b = amin + inc * on
            cx, cy = kernels.fit_disc(np.ascontiguousarray(rr), np.cos(b), np.sin(b), self.radius_m,
                                      CENTRE_STEP_TOL_M, CENTRE_REJECT_TOL_M)
            res = np.abs(np.hypot(rr * np.cos(b) - cx, rr * np.sin(b) - cy) - self.radius_m)
            if math.sqrt(float(np.mean(res * res))) <= tol:
                break
            on = np.delete(on, int(np.argmax(res)))
        if (not _contiguous(on, r.size)
                or math.hypot(cx - pred[0], cy - pred[1]) > gate):
            return None
        d = seg.centres_m.shape[0]
        object.__setattr__(seg, "centres_m", np.vstack([seg.centres_m, [[cx, cy]]]))
        seg.cls[on] = d
        return d

    def _reacquire(self, want, free, D, fused, axes_body, members, t_us) -> dict[int, int]:
        """Ids for the members ``want`` among the discs ``free`` (indices into ``D``, body frame), {run id:
        disc}: from the shared estimate when it places them all (step 2: through the body axes; without them
        by its pattern), else from this robot's place fitted to the peers it has named, else from the peers'
        reports matched about this robot's own place (step 3)."""
        Df = D[free]
        if fused is not None and self.me in fused and all(j in fused for j in want):
            q_me = fused[self.me]
            if axes_body is not None:
                pred = np.array([axes_body @ (fused[j] - q_me) for j in want])
                return self._pair_predicted(pred, want, free, Df, ESTIMATE_GATE_M + 3.0 * self.sigma)
            return self._match_fused(np.array([fused[j] - q_me for j in want]), want, free, Df)
        if self._place_fit is not None:
            # this robot's place and turn from the peers it has named (:meth:`_update_place`): each wanted
            # peer's report predicts its disc; a single report is never matched on its own (a wrong one
            # lands on a neighbour's disc in a ring)
            a, R = self._place_fit
            rep = [j for j in want if self._fresh(j, t_us)]
            if not rep:
                return {}
            pred = np.array([(self.reports[j][1] - a) @ R for j in rep])
            return self._pair_predicted(pred, rep, free, Df, PAIR_ACCEPT_M + 3.0 * self.sigma)
        return self._match_reports(want, free, Df, members, t_us)

    def _pair_predicted(self, pred: np.ndarray, ids: list[int], free: list[int], Df: np.ndarray, gate: float
                        ) -> dict[int, int]:
        """The predicted discs ``pred`` (one per id, body frame) paired with the free discs ``Df`` within
        ``gate`` (greedy; an ambiguous pairing is left out and counted)."""
        dist = np.hypot(pred[:, None, 0] - Df[None, :, 0], pred[:, None, 1] - Df[None, :, 1])
        pairs, amb_r, _ = greedy_pairs(dist, np.full(len(ids), gate), AMBIGUITY_M + 2.0 * self.sigma)
        self.counters["ambiguous"] += len(amb_r)
        return {ids[i]: free[d] for i, d in pairs}

    def _match_fused(self, ref: np.ndarray, want: list[int], free: list[int], Df: np.ndarray) -> dict[int, int]:
        """With a shared estimate but no body axes yet: the fused q_j − q_me (``ref``, one row per id of
        ``want``) matched onto the free discs by a turn about this robot (:func:`match_pattern`)."""
        m = match_pattern(Df, ref, PATTERN_GATE_M + 3.0 * self.sigma, AMBIGUITY_M + 2.0 * self.sigma)
        if m is None:
            self.counters["ambiguous"] += 1
            return {}
        self.counters["patterns"] += 1
        return {want[i]: free[d] for i, d in m[0].items()}

    def _match_reports(self, want: list[int], free: list[int], Df: np.ndarray, members, t_us: int
                       ) -> dict[int, int]:
        """Step 3, the distance pattern: the fresh reports of ``want`` about each anchor of this robot's own
        place (:meth:`_anchored_matches`), accepted only when every anchor that passes gives one pairing.

        (a place from an occluded fix may be turned by tens of degrees; ring10's are off by less than the
        ring's spacing and the median test takes them, but ring20's top robot's lands two places round:
        such a wrong name stands until the robots' moves correct it, agent.blink)"""
        fresh = [j for j in want if self._fresh(j, t_us)]
        if not fresh:
            return {}
        got = self._anchored_matches(Df, fresh, members, t_us)
        if not got or any(g[0] != got[0][0] for g in got[1:]):
            self.counters["ambiguous"] += 1
            return {}
        self.counters["patterns"] += 1
        pairs, a = min(got, key=lambda g: g[1])[0], got[0][2]
        # each pair on its own residual too: a peer whose own fix was occluded reports a place turned by
        # tens of degrees, which lands on a neighbour's disc in a ring; its id waits (it is named later
        # from the shared estimate, or by its moves: agent.blink)
        ref = np.array([self.reports[j][1] - a for j in fresh])
        res = _residuals(ref, Df, pairs)
        return {fresh[i]: free[d] for (i, d), e in zip(pairs.items(), res) if e <= PAIR_ACCEPT_M + 3.0 * self.sigma}

    def _anchored_matches(self, Df: np.ndarray, fresh: list[int], members, t_us: int) -> list[tuple]:
        """(pairing {row of ``fresh``: free disc}, median residual, anchor) of each anchor whose match passes.

        From this robot to each peer, relative positions to the COM on the tangent axes (each robot's own
        estimate of them), turned about this robot onto the discs; anchored at each estimate of this robot's
        own place (:meth:`own_places_tangent_m`, else :meth:`_register`), kept only when the match fits
        tightly. A wrong anchor shifts every vector alike (no rotation absorbs it), a peer's bad report (its
        own fix occluded) one vector: the test is on the median residual."""
        sig3 = 3.0 * self.sigma
        got = []
        anchors = self.own_places_tangent_m(members, t_us)
        if not anchors:
            reg = self._register(Df, fresh, t_us)
            if reg is not None:
                anchors.append(reg)
        for a in anchors:
            ref = np.array([self.reports[j][1] - a for j in fresh])
            m = match_pattern(Df, ref, PATTERN_GATE_M + sig3, AMBIGUITY_M + 2.0 * self.sigma)
            if m is not None:
                med = _median_residual(ref, Df, m[0])
                if med <= PATTERN_ACCEPT_M + sig3:
                    got.append((m[0], med, a))
        return got

    def own_places_tangent_m(self, members, t_us: int) -> list[np.ndarray]:
        """Estimates of this robot's position relative to the formation's COM on the shared tangent axes,
        the anchors of the pattern match:

        - its place from the reports of the peers it has named (:meth:`_update_place`, the last scan);
        - its own :attr:`hint_tangent_m` from a complete view, unless the fix it took the axes from was
          occluded (an occluded view turns the axes by tens of degrees, and a ring matched about a turned
          anchor is one place round);
        - when every other member has reported, minus the sum of their positions (positions relative to
          the COM sum to zero; one peer's bad report shifts it)."""
        out = []
        if self._place is not None:
            out.append(self._place)
        hint = self._view_hint()
        if hint is not None and not self._hint_occluded:
            out.append(hint)
        others = [j for j in members if j != self.me]
        if others and all(j in self.reports and t_us - self.reports[j][0] <= SELF_REPORT_MAX_US for j in others):
            out.append(-np.sum([self.reports[j][1] for j in others], axis=0))
        return out

    def _fresh(self, j: int, t_us: int) -> bool:
        return j in self.reports and t_us - self.reports[j][0] <= SELF_REPORT_MAX_US

    def _update_place(self, owner: np.ndarray, D: np.ndarray, t_us: int) -> None:
        """Keep what this robot's place is fitted from: the last scan's names and discs and the reports on hand
        then (the fit, :meth:`_fit_place`, runs only when asked: at start-up, for a hint, on re-acquisition;
        a robot with a frame measurement never asks)."""
        self._place_in = (owner.tolist(), D, int(t_us), dict(self.reports))
        self._place_memo = None

    @property
    def _place_fit(self) -> tuple | None:
        """(place, turn body → tangent axes) from the last scan (:meth:`_fit_place`), or None."""
        if self._place_memo is None:
            self._place_memo = (self._fit_place(),)
        return self._place_memo[0]

    @property
    def _place(self) -> np.ndarray | None:
        """This robot's place from its named peers' reports (the last scan), or None."""
        fit = self._place_fit
        return None if fit is None else fit[0]

    def _fit_place(self) -> tuple | None:
        """This robot's place relative to the COM on the shared axes, from the peers it named in the last scan
        that reported theirs: q_j = a + R d_j over those pairs (2-D Kabsch; R, the body frame's turn, is kept
        for the re-acquisition's prediction). It depends on no view of its own of the boundary, so an occluded
        robot has it too, and no complete view: a robot that sees an extra disc, or not every peer, reports it
        (:attr:`hint_tangent_m`). Kept only when the median residual passes the pattern's acceptance."""
        if self._place_in is None:
            return None
        owner_l, D, t_us, reports = self._place_in
        pairs = [(j, d) for d, j in enumerate(owner_l)
                 if j >= 0 and j != self.me and j in reports and t_us - reports[j][0] <= SELF_REPORT_MAX_US
                 and not reports[j][2]]
        if len(pairs) < PLACE_MIN_PEERS:
            return None
        q = np.array([reports[j][1] for j, _ in pairs])
        e = D[[d for _, d in pairs]]
        qm, em = q.mean(axis=0), e.mean(axis=0)
        qc, ec = q - qm, e - em
        th = math.atan2(float(np.sum(ec[:, 0] * qc[:, 1] - ec[:, 1] * qc[:, 0])), float(np.sum(ec * qc)))
        R = _rot(th)
        a = qm - em @ R.T
        if float(np.median(np.hypot(*(q - a - e @ R.T).T))) <= PATTERN_ACCEPT_M + 3.0 * self.sigma:
            return a, R
        return None

    def _register(self, Df: np.ndarray, fresh: list[int], t_us: int) -> np.ndarray | None:
        """An anchor for a robot with no place of its own yet (it sees an extra disc, or not every peer, and
        has named none): the peers' reported places turned into its body frame by the axes of its own
        boundary fix (unoccluded only), slid over its discs. Each (reporter, disc) pairing proposes a place;
        the place that the most reporters agree with (a disc within the pattern's gate) is kept when at
        least ``REGISTER_MIN_VOTES`` do and ``REGISTER_MARGIN`` more than at any place further than two
        gates off. The rotation is fixed by the axes, so a symmetric formation's shifted copies (a ring one
        place round) score low; the anchored match and its median test follow as for any anchor."""
        axes = self._view_axes()
        if axes is None or len(fresh) < REGISTER_MIN_VOTES:
            return None
        q = np.array([self.reports[j][1] for j in fresh])            # tangent axes, relative to the COM
        e = Df @ axes                                                 # tangent axes, relative to this robot
        cand = (q[:, None, :] - e[None, :, :]).reshape(-1, 2)        # this robot's place, per pairing
        want = q[None, :, :] - cand[:, None, :]                      # where each reporter's disc should be
        gap = np.hypot(want[:, :, None, 0] - e[None, None, :, 0], want[:, :, None, 1] - e[None, None, :, 1])
        gate = PATTERN_GATE_M + 3.0 * self.sigma
        votes = np.count_nonzero(gap.min(axis=2) < gate, axis=1)
        best = int(np.argmax(votes))
        far = np.hypot(*(cand - cand[best]).T) > 2.0 * gate
        second = int(votes[far].max()) if np.any(far) else 0
        if votes[best] < REGISTER_MIN_VOTES or votes[best] - second < REGISTER_MARGIN:
            return None
        k = gap[best].argmin(axis=1)
        ok = gap[best, np.arange(len(fresh)), k] < gate
        return np.mean(q[ok] - e[k[ok]], axis=0)

    def _update_hint(self, members, D, seg: Segmentation, r, amin, inc) -> None:
        complete = D.shape[0] == len(members) - 1
        self._hint_in = (D, seg.cls, r, amin, inc, complete) if D.shape[0] else None
        self._hint = None
        self._axes = None

    def _view_fix(self):
        """The COM of this robot and the discs of the last scan, and the boundary fix closest to it (None
        without one); computed when asked."""
        if self._hint_in is None:
            return None
        if self._axes is None:
            D, cls, r, amin, inc, _ = self._hint_in
            com = np.vstack([np.zeros((1, 2)), D]).mean(axis=0)
            lab = np.where(cls == -2, LABEL_BOUNDARY, LABEL_GATED)
            pts, _ = scan_points(r, lab, amin, inc)
            fix = closest_boundary_point(pts, lab, com, angle_increment_rad=inc, range_noise_m=self.sigma)
            if fix is None:     # (an occluded fix still gives the axes to within a few degrees: the origin,
                                # which it gets wrong, does not enter a position relative to the COM)
                self._hint_in = None
                return None
            axes, _ = tangent_axes(fix.normal, fix.curvature_1_m, self.direction)
            self._axes = (com, axes, bool(fix.occluded))
        return self._axes

    def _view_axes(self) -> np.ndarray | None:
        """The tangent axes of this robot's own boundary fix (body frame), None if occluded or none."""
        v = self._view_fix()
        return None if v is None or v[2] else v[1]

    def _view_hint(self) -> np.ndarray | None:
        """This robot's place relative to the COM from a complete view (one disc per other member and
        nothing else): minus the COM of itself and the discs, on its own fix's axes."""
        v = self._view_fix()
        if v is None or not self._hint_in[5]:
            return None
        if self._hint is None:
            com, axes, occluded = v
            self._hint = (np.zeros(2) - com) @ axes
            self._hint_occluded = occluded
        return self._hint

    @property
    def hint_occluded(self) -> bool:
        """The :attr:`hint_tangent_m` on offer comes from this robot's own fix and that fix was occluded
        (its message says so: the peers then name no disc after it)."""
        return self._place is None and self._hint is not None and self._hint_occluded

    @property
    def hint_tangent_m(self) -> np.ndarray | None:
        """This robot's position relative to the formation's COM on the shared tangent axes, for its message
        when it has no frame measurement to send (the firmware then sends this in its own row): its place
        from the reports of the peers it named (:meth:`_update_place`), else from a complete view of the
        last unlabelled scan (:meth:`_view_hint`: on its own fix's axes); None when it cannot tell."""
        if self._place is not None:
            return self._place
        return self._view_hint()


def _residuals(ref: np.ndarray, discs: np.ndarray, pairs: dict[int, int]) -> np.ndarray:
    """Distance from each paired disc to its reference vector under the best rotation (2-D Kabsch), in the
    order of ``pairs``."""
    a = ref[list(pairs)]
    b = discs[list(pairs.values())]
    th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    return np.hypot(*(a @ _rot(th).T - b).T)


def _median_residual(ref: np.ndarray, discs: np.ndarray, pairs: dict[int, int]) -> float:
    """Median of :func:`_residuals`."""
    return float(np.median(_residuals(ref, discs, pairs)))


def _contiguous(rays: np.ndarray, n_rays: int) -> bool:
    """Sorted ray indices form one run of neighbours (across the 0/2π seam too)."""
    breaks = int(np.count_nonzero(np.diff(rays) != 1)) + int((rays[0] + n_rays - rays[-1]) != 1)
    return breaks <= 1


def run_length(lab: np.ndarray) -> list[float]:
    """A scan's labels as flat (first ray, count, label) triples, no-return rays left out (telemetry)."""
    lab = np.asarray(lab)
    out: list[float] = []
    if lab.size == 0:
        return out
    edges = np.flatnonzero(np.diff(lab)) + 1
    starts = np.concatenate(([0], edges))
    ends = np.concatenate((edges, [lab.size]))
    for a, b in zip(starts, ends):
        v = int(lab[a])
        if v != LABEL_NONE:
            out.extend((float(a), float(b - a), float(v)))
    return out


def expand_runs(runs, n_rays: int) -> np.ndarray:
    """Inverse of :func:`run_length`: per-ray labels (−1 where no run covers a ray)."""
    lab = np.full(n_rays, LABEL_NONE, dtype=np.int64)
    v = np.asarray(runs, dtype=float).reshape(-1, 3)
    for a, n, k in v:
        lab[int(a):int(a) + int(n)] = int(k)
    return lab
