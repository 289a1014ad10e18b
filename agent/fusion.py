"""One formation estimate shared by every robot: a model-based filter over frame-free measurements.

Pure core (no I/O, no clock reads; ticks and seconds come in as arguments).

Why. Law (19) gives one force per robot from one state. When each robot differentiates its own noisy
view, the rows the robots apply come from N different states and the total force is one nobody
designed; with 1 mm of range noise the paper formation flew apart. Here every robot runs *the same
deterministic filter on the same measurements*: each tick every robot publishes what it measured, in
the tangent frame it measured (frame-free: defined by the boundary, not by its sensor), and its
speedometer reading and the force it actually applied; every robot fuses all of them in robot order.
With all messages of a tick in hand (lockstep, no link delay) the estimates are bit-identical, and
so are the forces. With late or lost messages they differ by what is missing, and converge again.

State (n = 4N + 1), in the tangent frame of the boundary point r_o closest to the COM (x_o along the
direction of travel, y_o = E x_o; ``agent.formation``):

    x = [q_0 … q_{N−1} (positions − r_o, m), w_0 … w_{N−1} (inertial velocities, m/s), κ (1/m)]

mean_j q_j,x = 0 by definition of r_o. Prediction: r̈_j = f_j (unit masses) with the applied forces,
held in the lab frame (zero-order hold), over the boundary's osculating circle: robots move as double
integrators in the axes of tick k, then the closest point to the new COM on the circle of curvature κ
gives the new origin and axes (exact for a circular boundary; ``_propagate``). κ is a random walk per
metre travelled. Unmodelled acceleration is white noise (``accel_sigma_m_s2``).

Measurements, each with the covariance its sensor figures give (``range_noise_m``, speed noise):

* robot i's *frame measurement*: the positions of the robots it sees in its own estimate of the
  tangent frame, and κ there. Its error is the centres' fit error plus the error of i's boundary fit:
  a rotation of the whole view about the COM (σ_θ) and a shift along y_o (σ_d); ``filter_kernels``.
  Linear in x.
* robot j's speedometer, |w_j| = γ_j: nonlinear (EKF linearisation w_j/|w_j|). Moving head-on to the
  boundary, it says nothing about the along-track velocity, and the covariance shows it.

The along-track velocity of a rigidly translating formation is invisible in the positions (the frame
moves with it): only the speedometers see it, through their sign-ambiguous |·| (Algorithm 2's arcsin
±). The filter starts with positions only for ``init_ticks`` ticks (relative and normal velocities
become known), then takes the forward root of the speed equations for that one unobservable mode
(the formation moves forward round the boundary, as in the paper's start), with a variance from how
much the speeds say about it; from then on the known forces carry it through the head-on singularity.

Gating and divergence: every update is NIS-gated (χ² at ``gate_prob``); a tick whose frame
measurements (or speed readings) are all rejected counts towards ``diverge_ticks``, after which (or when the position
covariance exceeds ``max_position_sigma_m``) the filter restarts from the measurements and reports
``diverged`` until it is warm again: the supervisor then zeroes the force instead of steering on a
wrong state.

Late and lost messages. A short history keeps, per tick, the measurements, the forces and the
posterior. A message for an older tick is filed at its tick and the filter re-runs from there
(out-of-sequence measurements fused at the time they were taken); a force not yet heard is replaced by
the one this robot computed for that peer, and corrected when the peer's message arrives. A lost
message is simply missing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent import filter_kernels
from agent.formation import FormationState, formation_state


WARMING, OK, DIVERGED, NO_DATA = "warming", "ok", "diverged", "no_data"


def chi2_quantile(dof: int, p: float) -> float:
    """Wilson–Hilferty approximation of the χ² quantile (within ~1 % for dof ≥ 1 at p ≤ 0.9999)."""
    # standard normal quantile by Acklam's rational approximation is overkill: bisection on erf
    lo, hi = -10.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1.0 + math.erf(mid / math.sqrt(2.0))) < p:
            lo = mid
        else:
            hi = mid
    z = 0.5 * (lo + hi)
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


@dataclass(frozen=True)
class FilterConfig:
    n_robots: int
    tick_s: float
    actuation_phase: float = 0.0       # a tick's force acts from t_k + phase·Δt (real time: 0.9)
    accel_sigma_m_s2: float = 0.15     # unmodelled acceleration, white, per axis
    kappa_walk_1_m: float = 0.15       # κ random walk: σ growth per √(m travelled by r_o)
    speed_sigma_m_s: float = 0.0       # speedometer noise (datasheet σ)
    speed_floor_m_s: float = 2e-3      # ... never below this (quantisation, timing)
    init_velocity_sigma_m_s: float = 3.0
    init_ticks: int = 4                # positions-only ticks before the along-track root is chosen
    choose_wait_ticks: int = 5         # ... then up to this many more for every heard robot's speed
    guess_sigma_frac: float = 0.5      # a guessed (not yet heard) force: acceleration σ = frac·|f| ...
    guess_sigma_n: float = 1.0         # ... + this (N, unit mass), until the robot's own report replaces it
    gate_prob: float = 0.9999
    diverge_ticks: int = 10            # consecutive ticks with every frame measurement (or speed) rejected
    max_position_sigma_m: float = 0.5
    history_ticks: int = 25            # how late a message may be and still be fused (ticks)
    root_switch_llr: float = 15.0      # take the other along-track root when its speeds' LLR exceeds this
    root_test_ticks: int = 100         # ... within this many ticks of the start


@dataclass(frozen=True)
class FrameMeasurement:
    """Robot ``robot_id``'s view at ``tick`` in its own estimate of the tangent frame.

    q_m (N, 2): positions of the robots seen (NaN rows for robots not seen), m. Variances: var_centre_m2
    (N,) of each fitted centre (m²), var_angle of the boundary normal (rad²), var_dist of the COM's
    boundary distance (m²), var_kappa of κ (1/m²)."""

    robot_id: int
    tick: int
    q_m: np.ndarray
    kappa_1_m: float
    var_centre_m2: np.ndarray
    var_angle_rad2: float
    var_dist_m2: float
    var_kappa: float


@dataclass
class _Slot:
    frames: dict[int, FrameMeasurement] = field(default_factory=dict)
    speeds: dict[int, tuple[float, float]] = field(default_factory=dict)   # robot -> (γ, var)
    forces: dict[int, tuple[np.ndarray, bool]] = field(default_factory=dict)  # robot -> (f_o, actual)
    post: "_Post | None" = None


@dataclass(frozen=True)
class _Post:
    """Filter posterior after a tick (immutable: replays start from it)."""

    x: np.ndarray | None
    P: np.ndarray | None
    held_f: np.ndarray            # forces acting at the end of the tick, in this tick's axes
    status: str
    age: int                      # ticks since (re)initialisation
    rejected_run: int             # consecutive ticks with every frame measurement (or speed) rejected
    alt: tuple[np.ndarray, np.ndarray] | None = None   # the other along-track root's (x, P)
    llr: float = 0.0              # log-likelihood ratio of the speeds, alt against the main hypothesis
    turn_rad: float = 0.0         # how far the tangent axes turned since the previous tick
    heard: frozenset = frozenset()  # robots whose frames arrived since (re)initialisation (warm-up)


@dataclass(frozen=True)
class FusedEstimate:
    tick: int
    status: str
    state: FormationState | None
    x: np.ndarray | None
    P: np.ndarray | None

    @property
    def ok(self) -> bool:
        return self.status == OK

    def _sigma_of_mean(self, first: int, last: int) -> float:
        """1σ of the mean of state components first, first + 2, … < last (NaN without a state)."""
        if self.P is None:
            return float("nan")
        g = np.zeros(self.P.shape[0])
        g[first:last:2] = 1.0 / len(range(first, last, 2))
        return float(np.sqrt(max(g @ self.P @ g, 0.0)))

    @property
    def sigma_n_c_m(self) -> float:
        """1σ of the COM's signed distance n_c = mean q_y (m)."""
        n = (self.P.shape[0] - 1) // 4 if self.P is not None else 0
        return self._sigma_of_mean(1, 2 * n)

    @property
    def sigma_along_m_s(self) -> float:
        """1σ of the COM's along-track velocity mean w_x (m/s): large when the speeds cannot see it."""
        n = (self.P.shape[0] - 1) // 4 if self.P is not None else 0
        return self._sigma_of_mean(2 * n, 4 * n)


def _propagate(X: np.ndarray, F: np.ndarray, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Batch propagation over dt under forces F (B or 1, N, 2) held in the lab frame.

    Robots move as double integrators in the current axes; the new origin is the closest point to the
    new COM on the osculating circle y = κx²/2 (κ w.r.t. y_o), reached after turning θ = atan2(κa, 1 −
    κb) for a COM at (a, b). Returns the new states and θ (the axes turn by θ; a lab-held vector's
    components rotate by −θ)."""
    return filter_kernels.propagate(X, np.ascontiguousarray(F, dtype=np.float64), float(dt), n)


LOOPS_MAX_DIM = 41
"""The largest state (4N + 1, so N ≤ 10) whose dense products (J P Jᵀ, the frames' update) the filter runs as
compiled loops; above, numpy's BLAS runs them (at 81 × 81, N = 20, loops cost four times BLAS's). Each N
always takes the same path: robots fed the same messages still agree bit for bit."""


class FormationFilter:
    """The shared filter. Feed it with ``add_frame``, ``add_speed`` and ``set_force`` (any tick in the
    history window, any order), then ``advance(tick)``; the result is a pure function of what was
    fed, so robots fed the same messages agree bit for bit."""

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.n = cfg.n_robots
        self.dim = 4 * self.n + 1
        self.slots: dict[int, _Slot] = {}
        self.head: int | None = None          # newest tick with a posterior
        self._dirty: int | None = None        # oldest tick whose inputs changed since processed
        self._speeds_all_rejected = False     # the last filter tick gated out every speed it was offered
        self.counters = {"frames": 0, "frames_rejected": 0, "speeds": 0, "speeds_rejected": 0,
                         "too_late": 0, "resets": 0, "replayed_ticks": 0, "root_switches": 0}
        self._gate = {d: chi2_quantile(d, cfg.gate_prob) for d in range(1, 2 * self.n + 2)}
        self._turn = 0.0
        # finite-difference steps for the prediction Jacobian
        self._fd = np.concatenate([np.full(2 * self.n, 1e-6), np.full(2 * self.n, 1e-6), [1e-7]])

    # -- inputs ---------------------------------------------------------------------------------
    def _slot(self, tick: int) -> _Slot | None:
        if self.head is not None and tick <= self.head - self.cfg.history_ticks:
            self.counters["too_late"] += 1
            return None
        s = self.slots.get(tick)
        if s is None:
            s = self.slots[tick] = _Slot()
        return s

    def _touch(self, tick: int) -> None:
        if self.head is not None and tick <= self.head:
            self._dirty = tick if self._dirty is None else min(self._dirty, tick)

    def add_frame(self, m: FrameMeasurement) -> None:
        s = self._slot(m.tick)
        if s is not None:
            s.frames[m.robot_id] = m
            self._touch(m.tick)

    def add_speed(self, tick: int, robot: int, speed_m_s: float) -> None:
        s = self._slot(tick)
        if s is not None and math.isfinite(speed_m_s):
            var = max(self.cfg.speed_sigma_m_s, self.cfg.speed_floor_m_s) ** 2
            s.speeds[robot] = (float(speed_m_s), var)
            self._touch(tick)

    def set_force(self, tick: int, robot: int, force_o: np.ndarray, actual: bool) -> None:
        """The force robot ``robot`` applied from tick ``tick`` on (tangent axes of that tick's
        estimate). A guess (actual=False) never overwrites a force heard from the robot itself."""
        s = self._slot(tick)
        if s is None:
            return
        old = s.forces.get(robot)
        if old is not None and old[1] and not actual:
            return
        f = np.asarray(force_o, dtype=float).reshape(2)
        if old is not None and old[1] == actual and old[0][0] == f[0] and old[0][1] == f[1]:
            return
        s.forces[robot] = (f, actual)
        # the force of tick k acts on the prediction into tick k+1
        self._touch(tick + 1)

    # -- the filter -----------------------------------------------------------------------------
    def advance(self, tick: int) -> FusedEstimate:
        """Process every tick up to ``tick`` whose inputs are new or changed; return the estimate."""
        start = tick if self.head is None else self.head + 1
        if self._dirty is not None:
            start = min(start, self._dirty)
        oldest = min(self.slots) if self.slots else tick
        start = max(start, oldest)
        prev = self.slots[start - 1].post if (start - 1) in self.slots else None
        for k in range(start, tick + 1):
            slot = self.slots.setdefault(k, _Slot())
            if self.head is not None and k <= self.head:
                self.counters["replayed_ticks"] += 1
            slot.post = self._process(k, prev)
            prev = slot.post
        self.head = tick if self.head is None else max(self.head, tick)
        self._dirty = None
        for k in [k for k in self.slots if k <= self.head - self.cfg.history_ticks]:
            del self.slots[k]
        return self.estimate(tick)

    def turn_between(self, tick_from: int, tick_to: int) -> float:
        """How far the tangent axes turned from ``tick_from`` to ``tick_to`` (rad; 0 where unknown)."""
        return sum(self.slots[k].post.turn_rad for k in range(tick_from + 1, tick_to + 1)
                   if k in self.slots and self.slots[k].post is not None)

    def estimate(self, tick: int) -> FusedEstimate:
        s = self.slots.get(tick)
        post = s.post if s is not None else None
        if post is None or post.x is None:
            return FusedEstimate(tick, NO_DATA if post is None else post.status, None, None, None)
        n = self.n
        x = post.x
        st = None
        if post.status == OK:
            st = formation_state(x[:2 * n].reshape(n, 2), x[2 * n:4 * n].reshape(n, 2), float(x[4 * n]))
        return FusedEstimate(tick, post.status, st, x, post.P)

    def _forces(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """Forces (N, 2) applied from ``tick``: heard, else guessed, else zero; and each robot's
        acceleration variance for a guess (0 where heard)."""
        F = np.zeros((self.n, 2))
        var = np.zeros(self.n)
        s = self.slots.get(tick)
        if s is not None:
            for j, (f, actual) in s.forces.items():
                if 0 <= j < self.n:
                    F[j] = f
                    if not actual:
                        var[j] = (self.cfg.guess_sigma_frac * float(np.hypot(*f)) + self.cfg.guess_sigma_n) ** 2
        return F, var

    def _predict(self, x: np.ndarray, P0: np.ndarray, held_f: np.ndarray, F_new: np.ndarray,
                 guess_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, P at the next tick and the held force in the new axes (the turn is ``self._turn``).
        ``guess_var`` (N,): the acceleration variance of each robot's guessed force, taken as held
        over the tick (``filter_kernels.predict_jacobian``, the product J P Jᵀ, ``process_noise``;
        ``tests/reference/fusion.py: predict`` is the numpy twin)."""
        cfg = self.cfg
        xn, J, held, th = filter_kernels.predict_jacobian(x, held_f, F_new, self._fd, cfg.actuation_phase,
                                                          cfg.tick_s, self.n)
        P = filter_kernels.jpjt(J, P0) if self.dim <= LOOPS_MAX_DIM else J @ P0 @ J.T
        filter_kernels.process_noise(P, xn, guess_var, cfg.tick_s, cfg.accel_sigma_m_s2, cfg.kappa_walk_1_m, self.n)
        self._turn = th
        return xn, P, held

    def _fuse_frames(self, x, P, frames: list[FrameMeasurement]) -> tuple[np.ndarray, np.ndarray, int, float]:
        """A tick's frame measurements fused in one information-form update (``filter_kernels.fuse_frames``;
        ``tests/reference/fusion.py: fuse_frames`` its twin): each gated against the prediction, the
        accepted ones' information summed over y = (positions, κ), then one update of the state. Returns
        x, P, the number accepted and the log-likelihood (the accepted frames' joint one, plus each
        rejected frame's own against the prediction)."""
        if not frames:
            return x, P, 0, 0.0
        Q, vc, scal, gates = self._frame_arrays(frames)
        if self.dim <= LOOPS_MAX_DIM:
            return filter_kernels.fuse_frames(x, P, Q, vc, scal[0], scal[1], scal[2], scal[3], gates, 1e-10, self.n)
        return self._fuse_frames_blas(x, P, Q, vc, scal, gates)

    def _fuse_frames_blas(self, x, P, Q, vc, scal, gates) -> tuple[np.ndarray, np.ndarray, int, float]:
        """``filter_kernels.fuse_frames`` with numpy's BLAS and LAPACK for the dense products (above
        ``LOOPS_MAX_DIM``, where they cost more as loops than numpy's calls do), on the stacked frames
        (:meth:`_frame_arrays`); a test holds the two to each other."""
        hy = np.concatenate([np.arange(2 * self.n), [4 * self.n]])      # what every frame measures: positions, κ
        Pyy = P[np.ix_(hy, hy)]
        Lam, b, quad, logdet_r, status, ll = filter_kernels.frames_information(
            x[hy], Pyy, Q, vc, scal[0], scal[1], scal[2], scal[3], gates, 1e-10)
        accepted = int(np.count_nonzero(status == 1))
        if not np.any(Lam):
            return x, P, accepted, ll
        # x⁺ = x + P_xy T b, P⁺ = P − P_xy T Λ P_yx with T = (I + Λ P_yy)⁻¹ (push-through identity)
        A = np.eye(hy.size) + Lam @ Pyy
        C = np.linalg.solve(A, np.column_stack([b, Lam @ P[hy, :]]))
        Pxy = P[:, hy]
        x = x + Pxy @ C[:, 0]
        P = P - Pxy @ C[:, 1:]
        # the accepted frames' joint log-likelihood: Σ_stack = R_blk + H P_yy Hᵀ (Woodbury, det lemma)
        _, logdet_a = np.linalg.slogdet(A)
        ll += -0.5 * (quad - float(b @ (Pyy @ C[:, 0]))) - 0.5 * (logdet_r + logdet_a)
        return x, 0.5 * (P + P.T), accepted, ll

    def _frame_arrays(self, frames: list[FrameMeasurement]):
        """The frames stacked for ``filter_kernels.fuse_frames``: positions (F, N, 2), centre variances
        (F, N), (var_angle, var_dist, κ, var_κ) (4, F) and each frame's χ² gate (F,)."""
        n, F = self.n, len(frames)
        Q = np.empty((F, n, 2))
        vc = np.empty((F, n))
        scal = np.empty((4, F))
        gates = np.empty(F)
        top = max(self._gate)
        for f, m in enumerate(frames):
            Q[f] = m.q_m
            vc[f] = m.var_centre_m2
            scal[:, f] = (m.var_angle_rad2, m.var_dist_m2, m.kappa_1_m, m.var_kappa)
            seen = int(np.count_nonzero(np.all(np.isfinite(m.q_m), axis=1)))
            gates[f] = self._gate[min(2 * seen + 1, top)]
        return Q, vc, scal, gates

    def _initialise(self, slot: _Slot) -> _Post | None:
        """First state from the tick's frame measurements: precision-weighted positions and κ,
        velocities unknown."""
        n = self.n
        frames = [slot.frames[j] for j in sorted(slot.frames)]
        if not frames:
            return None
        num = np.zeros((n, 2))
        den = np.zeros(n)
        kn = kd = 0.0
        for m in frames:
            seen = np.all(np.isfinite(m.q_m), axis=1)
            var = np.asarray(m.var_centre_m2)[seen] + m.var_dist_m2 + m.var_angle_rad2 + 1e-10
            num[seen] += m.q_m[seen] / var[:, None]
            den[seen] += 1.0 / var
            kn += m.kappa_1_m / m.var_kappa
            kd += 1.0 / m.var_kappa
        if np.any(den == 0.0):
            return None
        x = np.zeros(self.dim)
        x[:2 * n] = (num / den[:, None]).reshape(-1)
        x[4 * n] = kn / kd
        P = np.zeros((self.dim, self.dim))
        pv = np.repeat(1.0 / den, 2)
        P[np.arange(2 * n), np.arange(2 * n)] = pv
        iv = 2 * n + np.arange(2 * n)
        P[iv, iv] = self.cfg.init_velocity_sigma_m_s ** 2
        P[4 * n, 4 * n] = 1.0 / kd
        return _Post(x, P, np.zeros((n, 2)), WARMING, 0, 0, heard=frozenset(slot.frames))

    def _choose_along_track(self, x: np.ndarray, P: np.ndarray, speeds: dict) -> tuple[np.ndarray, np.ndarray]:
        """Set the one mode positions cannot see, a common along-track motion w_j += δ b_j with
        b_j = (1 − κ q_j,y, κ q_j,x), from the speed equations |w_j + δ b_j| = γ_j.

        Per robot: the larger (forward) root, and the interval of δ over which |w_j + δ b_j| stays
        within 2σ of γ_j (σ² = the reading's variance + that of |w_j| from P). Head-on (w_j ⟂ b_j) the
        interval is wide: the speed says little, and the variance says so. The robots' roots are
        combined by their precisions."""
        n = self.n
        q = x[:2 * n].reshape(n, 2)
        w = x[2 * n:4 * n].reshape(n, 2)
        k = x[4 * n]
        b = np.column_stack([1.0 - k * q[:, 1], k * q[:, 0]])

        def top_root(wj, bj, g):
            bb, ab, c = float(bj @ bj), float(wj @ bj), float(wj @ wj) - g * g
            disc = ab * ab - bb * c
            return (-ab + math.sqrt(max(disc, 0.0))) / bb

        num = num_b = den = 0.0
        for j in sorted(speeds):
            if not 0 <= j < n:
                continue
            gamma, var = speeds[j]
            iw = 2 * n + 2 * j
            sp = float(np.hypot(*w[j]))
            h = w[j] / sp if sp > 1e-9 else np.zeros(2)
            sig = math.sqrt(var + float(h @ P[iw:iw + 2, iw:iw + 2] @ h))
            delta = top_root(w[j], b[j], gamma)
            # the backward root: mirror of the forward one about the vertex −(w·b)/|b|²
            vertex = -float(w[j] @ b[j]) / float(b[j] @ b[j])
            hi = top_root(w[j], b[j], gamma + 2.0 * sig)
            lo = top_root(w[j], b[j], max(gamma - 2.0 * sig, 0.0))
            var_j = max((0.5 * (hi - lo)) ** 2, 1e-8)
            num += delta / var_j
            num_b += (2.0 * vertex - delta) / var_j
            den += 1.0 / var_j
        if den <= 0.0:
            delta, delta_b, var_d = 0.0, 0.0, 1.0
        else:
            delta, delta_b, var_d = num / den, num_b / den, 1.0 / den
        v = np.zeros(self.dim)
        v[2 * n:4 * n] = b.reshape(-1)
        # the covariance along v becomes var_d·|v|² (x moved by δ·v), decorrelated from the rest
        u = v / np.linalg.norm(v)
        Pi = np.eye(self.dim) - np.outer(u, u)
        P = Pi @ P @ Pi + var_d * float(v @ v) * np.outer(u, u)
        P = 0.5 * (P + P.T)
        alt = None
        if abs(delta - delta_b) > 4.0 * math.sqrt(var_d):
            alt = (x + delta_b * v, P)
        return x + delta * v, P, alt

    def _filter_tick(self, x, P, held, forces: tuple[np.ndarray, np.ndarray], slot: _Slot, speeds: bool):
        """Predict with the forces (``_forces``: F and the guesses' variances), fuse the tick's frames
        (and speeds): x, P, held, frames offered, frames accepted, the measurements' log-likelihood."""
        F, guess_var = forces
        x, P, held = self._predict(x, P, held, F, guess_var)
        frames = [slot.frames[j] for j in sorted(slot.frames)]
        x, P, accepted, ll = self._fuse_frames(x, P, frames)
        offered = len(frames)
        self.counters["frames"] += offered
        self.counters["frames_rejected"] += offered - accepted
        if speeds and slot.speeds:
            n = self.n
            gamma, var = np.zeros(n), np.ones(n)
            has = np.zeros(n, dtype=bool)
            for j, (g, v) in slot.speeds.items():
                if 0 <= j < n:
                    gamma[j], var[j], has[j] = g, v, True
            x, P, ok, bad, lls = filter_kernels.speed_updates(x, P, n, gamma, var, has, self._gate[1])
            ll += lls
            self.counters["speeds"] += ok + bad
            self.counters["speeds_rejected"] += bad
            self._speeds_all_rejected = bad >= 2 and ok == 0     # (one reading alone may be wild)
        return x, P, held, offered, accepted, ll

    def _process(self, k: int, prev: _Post | None) -> _Post | None:
        cfg, n = self.cfg, self.n
        slot = self.slots[k]
        if prev is None or prev.x is None:
            init = self._initialise(slot)
            if init is not None:
                return init
            return _Post(None, None, np.zeros((n, 2)), prev.status if prev is not None else NO_DATA, 0, 0)
        F = self._forces(k - 1)
        self._speeds_all_rejected = False
        x, P, held, offered, accepted, ll = self._filter_tick(prev.x, prev.P, prev.held_f, F, slot, prev.status == OK)
        speeds_rejected = self._speeds_all_rejected
        age = prev.age + 1
        alt, llr = prev.alt, prev.llr
        if alt is not None:
            # the other along-track root, run on the same inputs until the measurements tell the two
            # apart: the speeds' response to the applied forces, and the turning of the tangent frame
            # (κσ̇, opposite for the two) seen in the positions
            xa, Pa, _, _, _, lla = self._filter_tick(alt[0], alt[1], prev.held_f, F, slot, True)
            alt, llr = (xa, Pa), llr + lla - ll
            if llr > cfg.root_switch_llr:
                (x, P), alt, llr = alt, (x, P), -llr
                self.counters["root_switches"] += 1
            elif llr < -cfg.root_switch_llr or age > cfg.root_test_ticks:
                alt, llr = None, 0.0
        status = prev.status
        heard = prev.heard | frozenset(slot.frames) if status == WARMING else prev.heard
        # the along-track root from the speeds of every robot heard in the warm-up (real time: a peer's
        # message lands a tick or two late; a root from this robot's speed alone can be far off and the
        # first forces would act on it), or, after choose_wait_ticks more, from those there are
        if (status == WARMING and age >= cfg.init_ticks and slot.speeds
                and (heard <= slot.speeds.keys() or age >= cfg.init_ticks + cfg.choose_wait_ticks)):
            x, P, alt = self._choose_along_track(x, P, slot.speeds)
            llr = 0.0
            status = OK
        # (every speed rejected too: a state whose along-track velocity went wrong, and whose covariance
        # shrank round it, gates out the very readings that would correct it; a robot frozen for a second
        # came back so, and steered the formation to an offset equilibrium)
        run = prev.rejected_run + 1 if ((offered and not accepted) or speeds_rejected) else 0
        pos_sigma = math.sqrt(max(float(np.max(np.diag(P)[:2 * n])), 0.0))
        if run >= cfg.diverge_ticks or pos_sigma > cfg.max_position_sigma_m or not np.all(np.isfinite(x)):
            self.counters["resets"] += 1
            return _Post(None, None, np.zeros((n, 2)), DIVERGED, 0, 0)
        return _Post(x, P, held, status, age, run, alt, llr, self._turn, heard)
