"""The firmware's per-tick logic without I/O: perceive → share → fuse → control.

``AgentCore`` is what one robot computes each tick, as a pure object (no Zenoh, no clock reads: ticks
and microseconds come in). The firmware process (``agent.node``) feeds it from the HAL and the link
layer; the in-process loop of the tests feeds it from a pymunk world directly. Both therefore run the
same code.

A tick, for robot i:

1. ``perceive``: Algorithm 1 steps 1–5 on i's scan (robot centres, COM, the closest boundary point
   with its fit variances), then i's *frame measurement*: every robot it sees in its own estimate of
   the tangent frame. It goes into i's filter, with i's speed reading, and out to the peers
   (``outgoing``: a ``PeerObservation``), with the force i applied last tick.
2. ``receive`` (any number of times, any order): a peer's message; filed at the peer's tick.
3. ``estimate``: the shared filter (``agent.fusion``) advanced to this tick, and i's body axes in the
   filter's tangent frame by aligning what i sees (its body-frame view of the other robots) with the
   fused positions (2-D Kabsch): i needs no boundary fix of its own to act.
4. ``control``: law (19) on the fused state (predicted to the actuation instant), one force per robot;
   i applies its row, files all rows in its filter (its own as actual, the others as guesses until the
   peers' messages say what they applied).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.control import LAUNCH_ENTER_M_S, LAUNCH_EXIT_M_S, Gains, Target, control_law
from agent.formation import predict_state, tangent_axes
from agent.fusion import FilterConfig, FormationFilter, FrameMeasurement, FusedEstimate
from agent.perception import BoundaryFix, closest_boundary_point, locate_robots, scan_points
from protocol.messages import PeerObservation
from protocol.scenario import segment_index

CENTRE_FLOOR_M = 2e-5   # model-error floor of a fitted robot centre (noise-free error ≈ 1e-13 m)
# Keeping clear of robots outside the formation (a lost robot's body): a reflex on top of law (19), in
# the body frame, from the seen centre alone: a repulsion K (1/g − 1/g0) and a damping of the closing
# speed, both within a surface gap g < g0.
AVOID_GAP_M = 0.6
AVOID_GAIN_N_M = 2.0
AVOID_DAMPING_N_S_M = 6.0
# The filter's positions-only start (velocities become known from positions) in seconds, not ticks:
# 4 ticks at 50 Hz, 2 at 20 Hz (4 ticks at 20 Hz are 0.2 s of a forceless formation, taken head-on at
# the boundary by ring20).
FILTER_INIT_S = 0.08


@dataclass(frozen=True)
class CoreConfig:
    robot_id: int
    n_robots: int
    radius_m: float
    direction: int
    tick_s: float
    actuation_phase: float            # a tick's force acts from t_k + phase·Δt
    gains: Gains
    plan: tuple[tuple[float, tuple[float, ...], float], ...]
    max_force_n: float = 50.0
    range_noise_m: float = 0.0
    speed_noise_m_s: float = 0.0
    accel_sigma_m_s2: float = 0.15
    control_s: float = 0.0            # the command's hold period (s); 0: one tick

    _starts: tuple = field(init=False, repr=False, compare=False)
    _targets: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # one Target per plan segment, built once (the firmware asks twice a tick; nothing writes to its s⁰:
        # a read-only array would be another type to the compiled kernels, compiled at its first call)
        targets = [Target(np.array(s0, dtype=float), float(d0), 2.0 * self.radius_m) for _, s0, d0 in self.plan]
        object.__setattr__(self, "_starts", tuple(float(ts) for ts, _, _ in self.plan))
        object.__setattr__(self, "_targets", tuple(targets))

    def target_at(self, t_s: float) -> tuple[int, Target]:
        """The plan segment in force at ``t_s`` and its target."""
        idx = segment_index(self._starts, t_s)
        return idx, self._targets[idx]


@dataclass(frozen=True)
class Observation:
    """One scan's own view (Algorithm 1 steps 1–5), body frame."""

    t_us: int
    status: str                                  # "ok" | "robots_missing"
    centres_body: dict[int, np.ndarray]
    com_body: np.ndarray | None
    own_fix: BoundaryFix | None
    points_m: np.ndarray
    labels: np.ndarray


def observe(t_us: int, ranges_m: np.ndarray, labels: np.ndarray, angle_min_rad: float, angle_increment_rad: float,
            robot_id: int, n_robots: int, radius_m: float, range_noise_m: float = 0.0) -> Observation:
    """Algorithm 1, steps 1–5: robot ``robot_id``'s own view — the robot centres it sees (its own at the
    origin), their COM (1) and the boundary point closest to it (``perception.closest_boundary_point``);
    status "robots_missing" (no COM, no fix) unless all ``n_robots`` are seen."""
    seen = locate_robots(ranges_m, labels, angle_min_rad, angle_increment_rad, radius_m)
    centres = {j: np.asarray(p, dtype=float) for j, p in seen.items() if j != robot_id}
    centres[robot_id] = np.zeros(2)
    points, _ = scan_points(ranges_m, labels, angle_min_rad, angle_increment_rad)
    if any(j not in centres for j in range(n_robots)):
        return Observation(t_us, "robots_missing", centres, None, None, points, labels)
    com = np.vstack([centres[j] for j in range(n_robots)]).mean(axis=0)
    fix = closest_boundary_point(points, labels, com, range_noise_m=range_noise_m)
    return Observation(t_us, "ok", centres, com, fix, points, labels)


def frame_measurement(obs: Observation, tick: int, cfg: CoreConfig) -> FrameMeasurement | None:
    """Robot i's view in its own estimate of the tangent frame; None without an unoccluded fix of the
    boundary point closest to the COM of all N robots."""
    fix = obs.own_fix
    if obs.status != "ok" or fix is None or fix.occluded:
        return None
    n = cfg.n_robots
    axes, kappa = tangent_axes(fix.normal, fix.curvature_1_m, cfg.direction)
    q = np.full((n, 2), np.nan)
    var_c = np.full(n, CENTRE_FLOOR_M ** 2)
    var_r = cfg.range_noise_m ** 2
    for j, p in obs.centres_body.items():
        if 0 <= j < n:
            q[j] = (p - fix.point_m) @ axes
            if j != cfg.robot_id:
                hits = max(int(np.count_nonzero(obs.labels == j)), 1)
                var_c[j] += 2.0 * var_r / hits
    return FrameMeasurement(cfg.robot_id, tick, q, kappa, var_c, fix.var_normal_rad2, fix.var_distance_m2,
                            fix.var_curvature_1_m2)


def body_axes(centres_body: dict[int, np.ndarray], q_o: np.ndarray, me: int) -> np.ndarray | None:
    """Columns x_o, y_o of the fused tangent frame in robot ``me``'s body frame: the rotation that best
    maps the fused relative positions q_j − q_me onto the seen body-frame centres (2-D Kabsch)."""
    c = s = 0.0
    for j, p in centres_body.items():
        if j == me or not 0 <= j < q_o.shape[0]:
            continue
        a = q_o[j] - q_o[me]
        c += float(a @ p)
        s += float(a[0] * p[1] - a[1] * p[0])
    if c == 0.0 and s == 0.0:
        return None
    th = math.atan2(s, c)
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def avoidance_force(centres_body, v_body: np.ndarray, radius_m: float) -> np.ndarray | None:
    """Body-frame reflex force away from the robots at ``centres_body`` (not in the formation), given
    this robot's velocity ``v_body``: for a surface gap g < AVOID_GAP_M, K (1/g − 1/g0) away from it plus
    a damping of the closing speed; None when none is that close."""
    f = np.zeros(2)
    near = False
    for p in centres_body:
        p = np.asarray(p, dtype=float)
        d = float(np.hypot(p[0], p[1]))
        g = max(d - 2.0 * radius_m, 0.02)
        if d <= 0.0 or g >= AVOID_GAP_M:
            continue
        near = True
        u = p / d                                   # towards it
        f -= AVOID_GAIN_N_M * (1.0 / g - 1.0 / AVOID_GAP_M) * u
        closing = float(v_body @ u)
        if closing > 0.0:
            f -= AVOID_DAMPING_N_S_M * closing * u
    return f if near else None


@dataclass(frozen=True)
class ControlResult:
    force_body_n: tuple[float, float]
    forces_o: np.ndarray | None        # every robot's force, tangent axes of the estimate (N)
    target_index: int


class AgentCore:
    def __init__(self, cfg: CoreConfig):
        self.cfg = cfg
        self.me = cfg.robot_id
        self.filter = FormationFilter(FilterConfig(
            n_robots=cfg.n_robots, tick_s=cfg.tick_s, actuation_phase=cfg.actuation_phase,
            speed_sigma_m_s=cfg.speed_noise_m_s, accel_sigma_m_s2=cfg.accel_sigma_m_s2,
            init_ticks=max(2, int(round(FILTER_INIT_S / cfg.tick_s)))))
        self.launching = False     # the start from rest (``agent.control.control_law``'s ``launch``)
        self.obs: Observation | None = None
        self.fused: FusedEstimate | None = None
        self.axes_body: np.ndarray | None = None
        self._applied: tuple[int, np.ndarray] | None = None   # (tick, force_o) of the last own force
        self._commanded: dict[int, np.ndarray] = {}            # tick -> own force commanded (its axes)
        self.counters = {"own_frames": 0, "own_frames_missing": 0, "launches": 0}

    # -- 1. perceive ------------------------------------------------------------------------------
    def perceive(self, tick: int, t_us: int, ranges_m, labels, angle_min_rad: float, angle_increment_rad: float,
                 speed_m_s: float | None, measure: bool = True) -> PeerObservation:
        """This tick's scan (``ranges_m`` None: no new scan this tick) and speed reading. ``measure`` False:
        no frame measurement from it (the robots are making their identification moves, ``agent.blink``,
        which the shared filter does not model)."""
        fm, occluded = None, False
        if ranges_m is not None:
            cfg = self.cfg
            obs = observe(t_us, np.asarray(ranges_m, dtype=float), np.asarray(labels, dtype=int), angle_min_rad,
                          angle_increment_rad, cfg.robot_id, cfg.n_robots, cfg.radius_m, cfg.range_noise_m)
            self.obs = obs
            fm = frame_measurement(obs, tick, self.cfg) if measure else None
            if fm is not None:
                self.filter.add_frame(fm)
                self.counters["own_frames"] += 1
            else:
                self.counters["own_frames_missing"] += 1
            occluded = bool(obs.own_fix is not None and obs.own_fix.occluded)
        sp = float("nan") if speed_m_s is None else float(speed_m_s)
        self.filter.add_speed(tick, self.me, sp)
        return self.outgoing(tick, t_us, fm, sp, occluded)

    def outgoing(self, tick: int, t_us: int, fm: FrameMeasurement | None = None, speed_m_s: float = float("nan"),
                 occluded: bool = False) -> PeerObservation:
        """This robot's message of ``tick`` (tick −1: a readiness hello, with no measurement)."""
        n = self.cfg.n_robots
        ft, f = (self._applied if self._applied is not None else (-1, np.zeros(2)))
        if fm is None:
            pos, var_c, vn, vd, k, vk = (float("nan"),) * (2 * n), (1.0,) * n, 1.0, 1.0, 0.0, 1.0
        else:
            pos = tuple(float(v) for v in fm.q_m.reshape(-1))
            var_c = tuple(float(v) for v in fm.var_centre_m2)
            vn, vd, k, vk = fm.var_angle_rad2, fm.var_dist_m2, fm.kappa_1_m, fm.var_kappa
        return PeerObservation(self.me, tick, t_us, fm is not None, occluded, pos, var_c, vn, vd, k, vk, speed_m_s,
                               ft, (float(f[0]), float(f[1])), self._applied is not None)

    # -- 2. receive -------------------------------------------------------------------------------
    def receive(self, src: int, tick: int, m) -> None:
        """A peer's message (``PeerObservation``) of tick ``tick``."""
        n = self.cfg.n_robots
        if src == self.me or not 0 <= src < n:
            return
        if m.valid and len(m.positions_tangent_m) == 2 * n:
            if (all(v > 0 for v in m.var_centre_m2) and m.var_normal_rad2 > 0 and m.var_distance_m2 > 0
                    and m.var_curvature_1_m2 > 0):
                q = np.array(m.positions_tangent_m, dtype=float).reshape(n, 2)
                self.filter.add_frame(FrameMeasurement(src, tick, q, m.curvature_tangent_1_m,
                                                       np.array(m.var_centre_m2, dtype=float), m.var_normal_rad2,
                                                       m.var_distance_m2, m.var_curvature_1_m2))
        self.filter.add_speed(tick, src, m.speed_m_s)
        if m.force_valid and m.force_tick >= 0:
            self.filter.set_force(m.force_tick, src, np.asarray(m.force_tangent_n, dtype=float), actual=True)

    # -- 3. estimate ------------------------------------------------------------------------------
    def estimate(self, tick: int) -> FusedEstimate:
        fe = self.filter.advance(tick)
        self.fused = fe
        self.axes_body = None
        if fe.x is not None and self.obs is not None:
            n = self.cfg.n_robots
            self.axes_body = body_axes(self.obs.centres_body, fe.x[:2 * n].reshape(n, 2), self.me)
        return fe

    # -- 4. control -------------------------------------------------------------------------------
    def control(self, tick: int, now_us: int, t_world_us: int, active: bool, avoid_body=()) -> ControlResult:
        """Law (19) at the fused state; this robot's force in its body frame (zero unless ``active``
        and the estimate is ok). ``avoid_body``: body-frame centres of robots outside the formation, kept
        clear of by a reflex added to this robot's row (:func:`avoidance_force`)."""
        fe, n = self.fused, self.cfg.n_robots
        seg, target = self.cfg.target_at(now_us * 1e-6)
        if not active or fe is None or not fe.ok or fe.state is None or self.axes_body is None:
            self._record(tick, np.zeros((n, 2)), all_rows=False)
            return ControlResult((0.0, 0.0), None, seg)
        held = self.filter.slots[tick].post.held_f
        state, axes_new = predict_state(fe.state, held, (t_world_us - now_us) * 1e-6)
        gamma = state.gamma_c_m_s
        if self.launching and gamma >= LAUNCH_EXIT_M_S:
            self.launching = False
        elif not self.launching and gamma < LAUNCH_ENTER_M_S:
            self.launching = True
            self.counters["launches"] += 1
        out = control_law(state, target, self.cfg.gains, self.cfg.control_s or self.cfg.tick_s, self.launching)
        forces = out.forces_n @ axes_new.T       # back to the axes of the estimate
        norms = np.hypot(forces[:, 0], forces[:, 1])
        if not np.all(np.isfinite(norms)):
            forces, norms = np.zeros_like(forces), np.zeros(n)
        # saturation: all rows scaled by one factor, so the formation-level force Jᵀf keeps its direction
        # (clipping rows one by one makes a force nobody designed: from a violent start at 50 Hz that
        # drove robots into each other, while the common scale kept every pair ≥ 0.74 m)
        forces = forces * min(1.0, self.cfg.max_force_n / max(float(norms.max()), 1e-12))
        if len(avoid_body):
            w_me = fe.x[2 * n + 2 * self.me:2 * n + 2 * self.me + 2]
            f_av = avoidance_force(avoid_body, self.axes_body @ w_me, self.cfg.radius_m)
            if f_av is not None:
                own = forces[self.me] + self.axes_body.T @ f_av
                forces = forces.copy()
                forces[self.me] = own * min(1.0, self.cfg.max_force_n / max(float(np.hypot(*own)), 1e-12))
        self._record(tick, forces, all_rows=True)
        f_body = self.axes_body @ forces[self.me]
        return ControlResult((float(f_body[0]), float(f_body[1])), forces, seg)

    def acknowledge(self, tick: int, applied_cmd_tick: int) -> None:
        """The motor driver's report with the reading of ``tick``: since the last actuation instant it
        has held this robot's command of ``applied_cmd_tick`` (-1: none, zero force; -2: no report). In
        real time a command that missed its instant acts one instant late: the filter, and through this
        robot's next message its peers, then predict with the force that really acted, not the one
        intended (lockstep always confirms: the command of tick − 1)."""
        if applied_cmd_tick < -1 or tick < 1:
            return
        if applied_cmd_tick < 0:
            f = np.zeros(2)
        elif applied_cmd_tick in self._commanded:
            f = self._commanded[applied_cmd_tick]
            if applied_cmd_tick != tick - 1:   # a lab-held force, expressed in tick − 1's axes
                th = self.filter.turn_between(applied_cmd_tick, tick - 1)
                c, s = np.cos(th), np.sin(th)
                f = np.array([c * f[0] + s * f[1], -s * f[0] + c * f[1]])
        else:
            return
        self.filter.set_force(tick - 1, self.me, f, actual=True)
        self._applied = (tick - 1, np.asarray(f, dtype=float).copy())
        for k in [k for k in self._commanded if k < tick - 8]:
            del self._commanded[k]

    def _record(self, tick: int, forces: np.ndarray, all_rows: bool) -> None:
        self._commanded[tick] = forces[self.me].copy()
        self.filter.set_force(tick, self.me, forces[self.me], actual=True)
        if all_rows:
            for j in range(self.cfg.n_robots):
                if j != self.me:
                    self.filter.set_force(tick, j, forces[j], actual=False)
        self._applied = (tick, forces[self.me].copy())
