"""The paper's per-robot estimation: Algorithm 1 (closest point with its peer step), Algorithm 2, eq. (7).

A reference that only tests import: the firmware runs Algorithm 1 steps 1–5 (``agent.core.observe``,
this module's ``observe``) and then the shared filter of ``agent.fusion`` instead of the rest.

Pure core: a robot's scan (body frame), its speedometer reading and its peers' Algorithm-1 messages in,
a :class:`agent.formation.FormationState` (tangent frame) out. No clock reads: time comes in as t_us.

How the pieces map to the paper
- Algorithm 1, steps 1–5: ``perception.locate_robots`` gives R_ji (sub-ray circle fits), the COM is
  their mean (1), ``perception.closest_boundary_point`` the closest point to it (local polynomial fit).
- Steps 6–9 (peer step): every robot publishes (d_min, range, β_j, normal angle_j, κ) — angles measured
  from the direction to each recipient j, so no frames need to be shared. A peer's candidate is used
  when the robot's own fix is missing or occluded, choosing among fresh, valid peers by the min of (3).
  A fresh unoccluded own fix is never replaced: a peer's d_min is at least one tick old, and while d_c
  changes at ḋ_c a bare min would pick the stale candidate whenever ḋ_c·Δt exceeds the fit noise — the
  jump of the tangent frame between sources then corrupts every derivative (seen at the 14 s switch of
  the paper plan). Missing or stale (> peer_timeout) peers are skipped.
- Step 10: the fit gives the tangent and the signed curvature at the agreed closest point.
- Algorithm 2 and eq. (7), in the tangent frame (origin r_o, x_o along the direction of travel). With q_j
  the tangent-frame positions, the inertial velocity of robot j expressed in that frame is
      w_j = q̇_j + σ̇ [(1, 0) + κ E q_j]            (σ̇: arc-length speed of r_o, θ̇_o = κ σ̇),
  one unknown scalar σ̇ for the whole formation. The speedometer |w_i| = γ_i fixes it: a quadratic in σ̇
  whose two roots are the ± of Algorithm 2's arcsin (cos φ_i > 0 or < 0); the larger root is taken —
  the formation moves forward along the direction of travel. Then V_c = mean w_j, and decomposing
  (q, w) gives Ω = ψ̇_o + κσ̇, which is eq. (7) (θ_i ≡ ψ_o), and the gauge-covariant Υ = Ω + Aṡ.
  None of this uses the sensor frame's orientation, so a spinning sensor does not bias it.
- Time derivatives q̇_j come from a sliding-window least-squares polynomial (order 1 or 2) over the last
  ``diff_window`` estimates, evaluated at the newest sample. Order 1 estimates the velocity at the window
  centre, i.e. it lags by (W−1)/2 samples under acceleration; order 2 has no lag for constant
  acceleration but amplifies range noise more (its endpoint-slope variance is ≈ 12× that of order 1 for
  W = 5). The default (order 2, W = 5 at 50 Hz, an 80 ms window) suits noise-free and mildly noisy scans.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from agent.formation import FormationState, formation_state, tangent_axes
from agent.core import Observation, observe
from agent.perception import BoundaryFix, closest_boundary_point


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _angle(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class PeerCandidate:
    """A peer's Algorithm-1 message as the estimator needs it (angles relative to sender→recipient)."""

    robot_id: int
    t_us: int
    valid: bool
    occluded: bool
    d_min_m: float
    range_m: float
    beta_rad: float      # from (sender→me) to (sender→its candidate point)
    normal_rad: float    # from (sender→me) to the outward normal at the candidate
    curvature_1_m: float  # w.r.t. the outward normal


@dataclass(frozen=True)
class EstimatorConfig:
    robot_id: int
    n_robots: int
    radius_m: float = 0.1
    direction: int = 1            # +1 ccw, −1 cw round the obstacle
    diff_window: int = 5
    diff_order: int = 2
    peer_timeout_us: int = 200_000
    max_gap_us: int = 100_000     # a longer gap between scans restarts the differentiator
    range_noise_m: float = 0.0     # the LIDAR's range noise (datasheet σ): widens the boundary fit
    source_hysteresis_m: float = 0.005  # keep the last peer source unless another is this much closer
    speed_sigma_m_s: float = 0.03  # speedometer + differentiation error, 1σ (along-track filter)
    accel_sigma_m_s2: float = 1.0  # unmodelled COM acceleration, 1σ (along-track filter)


@dataclass(frozen=True)
class Candidate:
    """A closest-point candidate expressed in this robot's body frame."""

    source: int
    point_m: np.ndarray
    normal: np.ndarray
    curvature_1_m: float
    d_min_m: float
    occluded: bool


@dataclass(frozen=True)
class Estimate:
    """One estimator output. ``state`` is None until the differentiator is warm or when inputs fail."""

    t_us: int
    status: str                       # "ok", "warming", "robots_missing", "no_boundary", "no_speed"
    state: FormationState | None = None
    axes_body: np.ndarray | None = None   # columns x_o, y_o in the body frame
    source: int = -1                  # robot whose closest point was used
    centres_body: dict[int, np.ndarray] = field(default_factory=dict)
    com_body: np.ndarray | None = None
    own_fix: BoundaryFix | None = None
    sigma_dot_m_s: float = float("nan")
    points_m: np.ndarray | None = None    # the scan's points (body frame), for on-demand queries
    labels: np.ndarray | None = None

    def own_distance_m(self) -> float:
        """d_i: this robot to its own closest boundary point (Algorithm 2's d_i), computed on demand
        (telemetry rate): the control path does not need it."""
        if self.points_m is None:
            return float("nan")
        fix = closest_boundary_point(self.points_m, self.labels, np.zeros(2))
        return float(fix.distance_m) if fix is not None else float("nan")


def _reproject(point: np.ndarray, normal: np.ndarray, kappa_out: float, query: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point to ``query`` on the osculating circle (a line if κ ≈ 0) of the boundary at ``point``
    (outward ``normal``, curvature ``kappa_out`` w.r.t. it), and the outward normal there."""
    if abs(kappa_out) < 1e-9:
        t = np.array([-normal[1], normal[0]])
        return point + float((query - point) @ t) * t, normal
    centre = point + normal / kappa_out
    d = query - centre
    dn = float(np.hypot(d[0], d[1]))
    if dn < 1e-12:
        return point, normal
    u = d / dn
    p = centre + u / abs(kappa_out)
    n = u if dn > 1.0 / abs(kappa_out) else -u
    return p, n


class SlidingDifferentiator:
    """Least-squares polynomial over the last W samples; slope at the newest sample.

    Input compensation: every robot computes the whole formation's forces (law (19)), so the known
    part of each robot's acceleration can be taken out before fitting. ``record_input`` logs the
    piecewise-constant forces (tangent frame, unit masses) that the formation was commanded; over the
    window their double integral u(t) is subtracted from the positions, the smooth remainder is fitted,
    and the input's own velocity is added back. A step in the commanded force (a plan switch) then
    causes no fitting lag. The tangent frame's slow rotation over the 80 ms window is neglected
    (error ≈ |f|·W·Δt·κσ̇·Δt).
    """

    def __init__(self, window: int, order: int):
        if window < order + 2:
            raise ValueError(f"diff_window must be >= order + 2 = {order + 2}, got {window}")
        self.window, self.order = window, order
        self.t: deque[int] = deque(maxlen=window)
        self.y: deque[np.ndarray] = deque(maxlen=window)
        self.inputs: deque[tuple[int, np.ndarray]] = deque(maxlen=8 * window)

    def reset(self) -> None:
        self.t.clear()
        self.y.clear()
        self.inputs.clear()

    def push(self, t_us: int, y: np.ndarray) -> None:
        self.t.append(int(t_us))
        self.y.append(np.asarray(y, dtype=float).reshape(-1))

    def record_input(self, t_us: int, accel: np.ndarray) -> None:
        """Acceleration (same layout as the samples) held from t_us on."""
        self.inputs.append((int(t_us), np.asarray(accel, dtype=float).reshape(-1)))

    @property
    def ready(self) -> bool:
        return len(self.t) >= self.window

    def _input_integrals(self) -> tuple[np.ndarray, np.ndarray]:
        """u(t_m) and u̇(t_m) of the recorded input, zero at the oldest sample."""
        ts = list(self.t)
        dim = self.y[0].size
        U = np.zeros((len(ts), dim))
        Ud = np.zeros((len(ts), dim))
        if not self.inputs:
            return U, Ud
        inp = list(self.inputs)
        u, v = np.zeros(dim), np.zeros(dim)
        for m in range(1, len(ts)):
            a_t, b_t = ts[m - 1], ts[m]
            # integrate the piecewise-constant input over [a_t, b_t)
            cur = a_t
            while cur < b_t:
                acc = np.zeros(dim)
                nxt = b_t
                for (ti, ai) in inp:
                    if ti <= cur:
                        acc = ai
                    elif ti < nxt:
                        nxt = ti
                        break
                h = (nxt - cur) * 1e-6
                u = u + v * h + 0.5 * acc * h * h
                v = v + acc * h
                cur = nxt
            U[m], Ud[m] = u, v
        return U, Ud

    def slope(self) -> np.ndarray:
        t = (np.asarray(self.t, dtype=float) - self.t[-1]) * 1e-6
        U, Ud = self._input_integrals()
        Y = np.vstack(self.y) - U
        V = np.vander(t, self.order + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(V, Y, rcond=None)
        return coef[1] + Ud[-1]


def solve_sigma_dot(qdot_i: np.ndarray, q_i: np.ndarray, kappa: float, speed_m_s: float) -> list[tuple[float, float]]:
    """Both solutions (σ̇, sensitivity) of robot i's speedometer equation |q̇_i + σ̇ b_i| = γ_i.

    The two roots are the ± of Algorithm 2's arcsin (robot i moving forward or backward along the
    track); the larger comes first. sensitivity = |∂|w_i|/∂σ̇| says how much the speed reading tells
    about σ̇: it vanishes when robot i moves across the track. With no real root (noise) the closest
    approach is returned once, with sensitivity 0.
    """
    b = np.array([1.0 - kappa * q_i[1], kappa * q_i[0]])
    bb = float(b @ b)
    ab = float(qdot_i @ b)
    c = float(qdot_i @ qdot_i) - speed_m_s ** 2
    disc = ab * ab - bb * c
    if disc <= 0.0:
        return [(-ab / bb, 0.0)]
    out = []
    for sd in ((-ab + np.sqrt(disc)) / bb, (-ab - np.sqrt(disc)) / bb):
        w = qdot_i + sd * b
        nw = float(np.hypot(*w))
        out.append((sd, abs(float(w @ b)) / nw if nw > 0 else 0.0))
    return out


class AlongTrackFilter:
    """Scalar Kalman filter on u = V_c·x_o, the COM's inertial velocity along the track.

    Predict with the known commanded COM acceleration: du/dt = a_c,x + κ σ̇ V_c,y (tangent axes rotate
    at κσ̇). Correct with Algorithm 2's speedometer solution, whose variance grows as its sensitivity
    falls (a robot moving across the track says little about the along-track speed).
    """

    def __init__(self, speed_sigma: float, accel_sigma: float):
        self.r0 = speed_sigma ** 2
        self.q = accel_sigma ** 2
        self.u: float | None = None
        self.p = 0.0
        self.t_us: int | None = None

    def reset(self) -> None:
        self.u, self.t_us = None, None

    def step(self, t_us: int, drift_m_s2: float, candidates: list[tuple[float, float]]) -> float:
        """candidates: (u_meas, variance scale) per speedometer root. The first (forward) root seeds
        the filter; afterwards the root nearest the prediction is the measurement."""
        if self.u is None:
            u0, scale = candidates[0]
            self.u, self.p, self.t_us = u0, self.r0 * min(scale, 1e6), t_us
            return u0
        dt = (t_us - self.t_us) * 1e-6
        self.t_us = t_us
        self.u += drift_m_s2 * dt
        self.p += self.q * dt
        u_meas, scale = min(candidates, key=lambda c: abs(c[0] - self.u))
        r = self.r0 * scale
        if np.isfinite(r):
            k = self.p / (self.p + r)
            self.u += k * (u_meas - self.u)
            self.p *= 1.0 - k
        return self.u


class FormationEstimator:
    """Per-robot estimator state: the differentiator and the last results."""

    def __init__(self, cfg: EstimatorConfig):
        self.cfg = cfg
        self.diff = SlidingDifferentiator(cfg.diff_window, cfg.diff_order)
        self.track = AlongTrackFilter(cfg.speed_sigma_m_s, cfg.accel_sigma_m_s2)
        self._drift = 0.0   # a_c,x + κσ̇V_c,y from the last estimate and command
        self._source = -1   # robot whose closest-point candidate was used last
        self.last_t_us: int | None = None
        self.last: Estimate | None = None

    # -- Algorithm 1 -----------------------------------------------------------------------------
    def _peer_candidates(self, t_us: int, centres: Mapping[int, np.ndarray], com: np.ndarray,
                         peers: Mapping[int, PeerCandidate]) -> list[Candidate]:
        """Step 9 (eq. (4)): each fresh, valid peer's candidate in this robot's frame, re-projected on the
        candidate's osculating circle to the point closest to the *current* COM estimate.

        A peer's message is at least a tick old and the closest point slides along the boundary as the
        formation moves; the boundary point it names is still a point of the curve, with its normal and
        curvature, so the local circle through it gives the current closest point to second order. All
        candidates then refer to the same COM, and their distances (used for the min of (3)) are fresh.
        """
        out = []
        for k, m in peers.items():
            if not m.valid or k not in centres or t_us - m.t_us > self.cfg.peer_timeout_us:
                continue
            p_k = centres[k]
            dist = float(np.hypot(*p_k))
            if dist <= 0.0:
                continue
            u = -p_k / dist  # direction sender → me, in my frame
            point = p_k + m.range_m * (_rot(m.beta_rad) @ u)
            normal = _rot(m.normal_rad) @ u
            point, normal = _reproject(point, normal, m.curvature_1_m, com)
            out.append(Candidate(k, point, normal, m.curvature_1_m, float(np.hypot(*(com - point))), m.occluded))
        return out

    def _choose(self, own: Candidate | None, peers: list[Candidate]) -> Candidate | None:
        """Step 8: the agreed closest point. A fresh, unoccluded own fix wins; otherwise the peer
        candidate with the smallest (occluded, d_min) — the min of (3) among the candidates left — where
        the source used last time is kept while it is within ``source_hysteresis_m`` of the best:
        switching sources shifts the tangent frame by the candidates' disagreement, which the
        differentiator would read as motion."""
        if own is not None and not own.occluded:
            self._source = own.source
            return own
        cands = sorted(peers, key=lambda c: (c.occluded, c.d_min_m, c.source))
        if own is not None and (not cands or cands[0].occluded):
            self._source = own.source
            return own
        if not cands:
            return own
        best = cands[0]
        for c in cands:
            if (c.source == self._source and c.occluded == best.occluded
                    and c.d_min_m <= best.d_min_m + self.cfg.source_hysteresis_m):
                best = c
                break
        self._source = best.source
        return best

    def peer_fields(self, est: Estimate) -> dict:
        """This robot's Algorithm-1 message (steps 6–7) from its own fix, for every peer it sees."""
        fix = est.own_fix
        if fix is None or est.com_body is None:
            return {"valid": False, "occluded": True, "d_min_m": float("nan"), "range_m": float("nan"),
                    "beta_rad": {}, "normal_rad": {}, "curvature_1_m": 0.0}
        a_pt, a_n = _angle(fix.point_m), _angle(fix.normal)
        beta, nrm = {}, {}
        for j, p in est.centres_body.items():
            if j == self.cfg.robot_id:
                continue
            a_j = _angle(p)
            beta[j] = _wrap(a_pt - a_j)
            nrm[j] = _wrap(a_n - a_j)
        return {"valid": True, "occluded": bool(fix.occluded), "d_min_m": float(fix.distance_m),
                "range_m": float(np.hypot(*fix.point_m)), "beta_rad": beta, "normal_rad": nrm,
                "curvature_1_m": float(fix.curvature_1_m)}

    # -- one estimator step ----------------------------------------------------------------------
    def observe(self, t_us: int, ranges_m: np.ndarray, labels: np.ndarray, angle_min_rad: float,
                angle_increment_rad: float) -> Observation:
        """Algorithm 1, steps 1–5: the firmware's own (``agent.core.observe``). What this robot publishes
        to its peers (``peer_fields``) comes from this alone, so the peer exchange can happen between
        ``observe`` and ``estimate`` within one tick."""
        cfg = self.cfg
        return observe(t_us, ranges_m, labels, angle_min_rad, angle_increment_rad, cfg.robot_id, cfg.n_robots,
                       cfg.radius_m, cfg.range_noise_m)

    def update(self, t_us: int, ranges_m: np.ndarray, labels: np.ndarray, angle_min_rad: float,
               angle_increment_rad: float, speed_m_s: float | None,
               peers: Mapping[int, PeerCandidate] | None = None) -> Estimate:
        """observe + estimate in one call (peers' messages from an earlier exchange)."""
        return self.estimate(self.observe(t_us, ranges_m, labels, angle_min_rad, angle_increment_rad),
                             speed_m_s, peers)

    def estimate(self, obs: Observation, speed_m_s: float | None,
                 peers: Mapping[int, PeerCandidate] | None = None) -> Estimate:
        """Algorithm 1 steps 8–10, Algorithm 2 and eq. (7) from an observation and the peers' messages."""
        cfg = self.cfg
        me = cfg.robot_id
        t_us, centres = obs.t_us, obs.centres_body
        if obs.status != "ok":
            return self._fail(t_us, obs.status, centres)
        P = np.vstack([centres[j] for j in range(cfg.n_robots)])
        com, fix = obs.com_body, obs.own_fix
        own = None if fix is None else Candidate(me, fix.point_m, fix.normal, fix.curvature_1_m,
                                                 fix.distance_m, fix.occluded)
        chosen = self._choose(own, self._peer_candidates(t_us, centres, com, peers or {}))
        base = dict(centres_body=centres, com_body=com, own_fix=fix, points_m=obs.points_m, labels=obs.labels)
        if chosen is None:
            return self._fail(t_us, "no_boundary", centres, **base)
        axes, kappa = tangent_axes(chosen.normal, chosen.curvature_1_m, cfg.direction)
        q = (P - chosen.point_m) @ axes
        if self.last_t_us is not None and t_us - self.last_t_us > cfg.max_gap_us:
            self.diff.reset()
            self.track.reset()
        self.last_t_us = t_us
        self.diff.push(t_us, q)
        if not self.diff.ready:
            est = Estimate(t_us, "warming", axes_body=axes, source=chosen.source, **base)
            self.last = est
            return est
        if speed_m_s is None:
            return self._fail(t_us, "no_speed", centres, **base)
        qdot = self.diff.slope().reshape(cfg.n_robots, 2)
        b = np.column_stack([1.0 - kappa * q[:, 1], kappa * q[:, 0]])
        # along-track COM velocity u = mean_j(w_j,x) is affine in σ̇: u = mean(q̇_x) + σ̇ mean(b_x)
        bx, qx = float(b[:, 0].mean()), float(qdot[:, 0].mean())
        cands = [(qx + sd * bx, bx * bx / (sens * sens) if sens > 1e-3 else np.inf)
                 for sd, sens in solve_sigma_dot(qdot[me], q[me], kappa, speed_m_s)]
        u = self.track.step(t_us, self._drift, cands)
        sigma_dot = (u - qx) / bx
        w = qdot + sigma_dot * b
        st = formation_state(q, w, kappa)
        self._drift = kappa * sigma_dot * float(w[:, 1].mean())
        est = Estimate(t_us, "ok", state=st, axes_body=axes, source=chosen.source, sigma_dot_m_s=float(sigma_dot),
                       **base)
        self.last = est
        return est

    def record_input(self, t_us: int, forces_o: np.ndarray) -> None:
        """The forces (N, 2), tangent frame of the latest estimate, that law (19) commanded from t_us on
        (unit masses: they are the accelerations). Used by the input-compensated differentiator.

        The tangent frame's origin r_o follows the COM along the curve, so the COM's tangential
        acceleration moves the frame, not the tangent-frame coordinates (q_c ≡ (0, n_c)): what reaches
        q_j is a_j − (a_c,x, 0)."""
        a = np.array(forces_o, dtype=float)
        if self.last is not None and self.last.state is not None:
            st = self.last.state
            self._drift = float(a[:, 0].mean()) + st.kappa_1_m * self.last.sigma_dot_m_s * st.kin.v_c[1]
        a[:, 0] -= a[:, 0].mean()
        self.diff.record_input(t_us, a)

    def _fail(self, t_us: int, status: str, centres, **kw) -> Estimate:
        kw.setdefault("centres_body", centres)
        est = Estimate(t_us, status, **kw)
        self.last = est
        return est
