"""Fixed-step pymunk emulator of N unit-mass point robots round a static obstacle (lab frame).

What a robot would measure is given in ITS OWN sensor ("body") frame (:meth:`WorldSim.scan`,
:meth:`WorldSim.speed`); ground truth in the lab frame (:meth:`positions`, :meth:`velocities`,
:meth:`headings`) is for logs and oracles only.

Model (paper: unit-mass point robots, r_ddot = f):
- each robot is a pymunk dynamic body, mass 1 kg, moment infinite (contacts never spin it), a
  circle shape of ``radius_m``; no gravity, no damping, elasticity 0, friction 0;
- the obstacle is static pymunk Segments (radius 0) along ``obstacle.vertices_m``;
- the sensor frame orientation is KINEMATIC: heading_k(t) = heading0_k + spin_k * t, not the
  body's angle;
- integration: pymunk (Chipmunk) with fixed substeps h = ``step_s``; each body's position function
  moves x += (v + ½ f h) h and then Chipmunk sets v += f h, so a held force integrates EXACTLY
  (v = v0 + f T, x = x0 + v0 T + ½ f T²) — the unit-mass double integrator of the paper;
  time ``t_s = substeps * step_s`` from an integer substep counter (no float drift).

Sensing: :meth:`WorldSim.scan` casts the rays analytically (world/raycast.py: closed-form ray-segment and
ray-circle, vectorised; the same ranges and labels as pymunk's per-ray ``segment_query_first`` to ~1e-11 m);
:meth:`WorldSim.scan_pymunk` is the per-ray pymunk query itself, kept as the reference. pymunk keeps the
dynamics and the contacts.

Randomness: one numpy Generator per robot and per noise source, all spawned from ``seed``
(SeedSequence), so the range noise of robot k does not depend on how often speeds are read.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pymunk

from world.geometry import Obstacle
from world.raycast import RayCaster

from protocol.messages import LABEL_BOUNDARY, LABEL_NONE  # noqa: E402  (the scan convention, defined once)

_CT_ROBOT = 1
_CT_BOUNDARY = 2
_CAT_ROBOT = 0b01
_CAT_BOUNDARY = 0b10

KIND_ROBOT_ROBOT = "robot_robot"
KIND_ROBOT_BOUNDARY = "robot_boundary"


class CollisionEvent(NamedTuple):
    """A contact that starts. ``j`` is the other robot (i < j) or -2 for the boundary.
    ``t_s`` is the end of the substep in which pymunk first saw the shapes touch."""
    t_s: float
    kind: str
    i: int
    j: int


_BOUND_MARGIN_M = 0.25
"""How far beyond the current minimum a boundary query of ``WorldSim._track_min_distances`` reaches: the
farther, the longer the bound it leaves lasts (a robot moves about 1.5 mm a substep at 0.75 m/s)."""
_BOUND_SLACK_M = 1e-9
"""Round-off allowance of that bound (Chipmunk's distances are exact to about 1e-15 m here)."""


def _exact_position(body: pymunk.Body, dt: float) -> None:
    """Position update x += (v + ½ f/m dt) dt: exact for the force held over the substep.

    Chipmunk integrates positions with the velocity *before* the force is applied (x += v dt), which
    makes x lag the exact double integrator by ½ f dt per unit time (1.5 cm/s of apparent velocity bias
    under a 15 N command at 2 ms steps): the robots would not be the unit-mass r̈ = f of the paper.
    """
    pymunk.Body.update_position(body, dt)  # x += (v + contact bias velocity) dt
    f = body.force
    h = 0.5 * dt * dt / body.mass
    body.position = (body.position.x + h * f.x, body.position.y + h * f.y)


class WorldSim:
    """pymunk world of N robots and one obstacle.

    Distances tracked (paper robots are points, so CENTRE distances):
    ``min_robot_robot_m`` = min over substeps and pairs of |p_i - p_j| (contact at 2*radius_m);
    ``min_robot_boundary_m`` = min over substeps and robots of the distance from the robot centre
    to the physics polyline (contact at radius_m; it differs from the exact curve by at most
    ``obstacle.max_sagitta_m``). Both include the initial state.
    """

    def __init__(self, obstacle: Obstacle, positions_m, velocities_m_s, radius_m: float = 0.1,
                 sensor_heading_rad=None, sensor_spin_rad_s=0.0, rays: int = 360,
                 max_range_m: float = 30.0, min_range_m: float = 0.0, range_noise_m: float = 0.0,
                 speed_noise_m_s: float = 0.0, step_s: float = 0.002, seed: int = 0,
                 contact_release_m: float | None = None):
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        vel = np.asarray(velocities_m_s, dtype=float).reshape(-1, 2)
        if vel.shape != pos.shape:
            raise ValueError("velocities_m_s must have the shape of positions_m (N,2)")
        self._set_parameters(obstacle, len(pos), radius_m, rays, max_range_m, min_range_m, range_noise_m,
                             speed_noise_m_s, step_s, seed)
        self._seed_generators(sensor_heading_rad, sensor_spin_rad_s)
        self._build_caster()
        self._build_space()
        self._add_boundary()
        self._add_robots(pos, vel)
        self._watch_contacts(contact_release_m)
        n = self.n_robots
        self._force_lab = np.zeros((n, 2))
        self._braking: dict[int, float] = {}   # robot -> deceleration of the driver's brake [m/s²]
        self._substeps = 0
        self.min_robot_robot_m = math.inf
        self._pair_rows = np.triu_indices(n, 1)
        self.min_robot_boundary_m = math.inf
        self._boundary_bounds: list[tuple[float, float, float] | None] = [None] * n   # (x, y, L): _track_min_distances
        self._pair_bound = None
        self._track_min_distances(initial=True)

    def _set_parameters(self, obstacle: Obstacle, n: int, radius_m, rays, max_range_m, min_range_m,
                        range_noise_m, speed_noise_m_s, step_s, seed) -> None:
        """Check the scalar parameters and keep them (``step_us``: the substep in whole microseconds)."""
        if radius_m <= 0.0 or rays < 1 or max_range_m <= 0.0 or step_s <= 0.0:
            raise ValueError("radius_m, rays, max_range_m and step_s must be positive")
        step_us = step_s * 1e6
        if abs(step_us - round(step_us)) > 1e-6:
            raise ValueError("step_s must be a whole number of microseconds")
        self.obstacle = obstacle
        self.n_robots = n
        self.radius_m = float(radius_m)
        self.rays = int(rays)
        self.max_range_m = float(max_range_m)
        self.min_range_m = float(min_range_m)
        self.range_noise_m = float(range_noise_m)
        self.speed_noise_m_s = float(speed_noise_m_s)
        self.step_s = float(step_s)
        self.step_us = int(round(step_us))
        self.seed = int(seed)

    def _seed_generators(self, sensor_heading_rad, sensor_spin_rad_s) -> None:
        """The per-robot noise generators and the sensor headings, all from ``seed``: the SeedSequence
        spawns (headings, range noise, speed noise) in that order, then one child per robot."""
        n = self.n_robots
        ss = np.random.SeedSequence(self.seed)
        heading_ss, range_ss, speed_ss = ss.spawn(3)
        self._rng_range = [np.random.default_rng(s) for s in range_ss.spawn(n)]
        self._rng_speed = [np.random.default_rng(s) for s in speed_ss.spawn(n)]
        if sensor_heading_rad is None:  # docs/scenario-reference.md: default random per robot from the seed
            self.heading0_rad = np.random.default_rng(heading_ss).uniform(-math.pi, math.pi, n)
        else:
            self.heading0_rad = np.broadcast_to(np.asarray(sensor_heading_rad, dtype=float), (n,)).copy()
        self.spin_rad_s = np.broadcast_to(np.asarray(sensor_spin_rad_s, dtype=float), (n,)).copy()

    def _build_caster(self) -> None:
        """The ray bearings and the analytic caster, with its once-per-substep batch cache."""
        self.angle_min_rad = 0.0
        self.angle_increment_rad = 2.0 * math.pi / self.rays
        self._bearings_rad = self.angle_min_rad + self.angle_increment_rad * np.arange(self.rays)
        self._caster = RayCaster(self.obstacle.vertices_m, self._bearings_rad, self.angle_min_rad,
                                 self.angle_increment_rad, self.max_range_m, self.radius_m)
        # the analytic cast of every robot at one physics state (substep), each robot's row handed out
        # once: the world scans all robots at the same instant, one vectorised call serves them all
        self._cast_substep = -1
        self._cast_rows: tuple[np.ndarray, np.ndarray] | None = None
        self._cast_centres: np.ndarray | None = None
        self._cast_unused: set[int] = set()

    def _build_space(self) -> None:
        """The empty pymunk space: no gravity, no damping, a contact slop in metres."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0
        space.collision_slop = 1e-3 * self.radius_m  # pymunk's default (0.1) is in pixels
        self.space = space
        self._label_of: dict[pymunk.Shape, int] = {}

    def _add_boundary(self) -> None:
        """One static Segment (radius 0) from vertex i to vertex i+1 (mod K) of the obstacle polyline, its
        end points the vertices' floats as [x, y] lists (cffi makes the cpVect).

        Two setters are left out because Chipmunk's defaults are what they would set (Munk2D src/cpShape.c):
        - ``elasticity = friction = 0``: cpShapeInit already sets ``e = u = 0`` (the setters' cpBodyActivate
          does nothing on the static body);
        - ``set_neighbors(segs[i - 1].b, segs[i + 1].a)``: those are the segment's OWN end points, and
          cpSegmentShapeSetNeighbors stores ``a_tangent = prev - a``, ``b_tangent = next - b``: (0, 0), the
          cpvzero of cpSegmentShapeInit. With zero tangents cpCollision.c's endcap test
          ``dot(n, tangent) >= 0`` always passes: no contact at a joint is rejected, as before.
        """
        seg_filter = pymunk.ShapeFilter(categories=_CAT_BOUNDARY)
        V = self.obstacle.vertices_m
        body = self.space.static_body
        segs = [pymunk.Segment(body, a, b, 0.0) for a, b in zip(V.tolist(), np.roll(V, -1, axis=0).tolist())]
        for s in segs:
            s.collision_type = _CT_BOUNDARY
            s.filter = seg_filter
        self._label_of.update(dict.fromkeys(segs, LABEL_BOUNDARY))
        self.space.add(*segs)

    def _add_robots(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Robot k: a dynamic body (1 kg, infinite moment, exact position update) with a circle of
        ``radius_m``, in its own filter group so that its rays (``_ray_filters[k]``) never see its disc."""
        space = self.space
        self._bodies: list[pymunk.Body] = []
        self._ray_filters: list[pymunk.ShapeFilter] = []
        for k in range(self.n_robots):
            body = pymunk.Body(1.0, math.inf)
            body.position_func = _exact_position
            body.position = (float(pos[k, 0]), float(pos[k, 1]))
            body.velocity = (float(vel[k, 0]), float(vel[k, 1]))
            shape = pymunk.Circle(body, self.radius_m)
            shape.collision_type = _CT_ROBOT
            # own group: a ray of robot k with this filter never sees robot k's own disc
            shape.filter = pymunk.ShapeFilter(group=k + 1, categories=_CAT_ROBOT)
            shape.elasticity = 0.0
            shape.friction = 0.0
            space.add(body, shape)
            self._bodies.append(body)
            self._label_of[shape] = k
            self._ray_filters.append(pymunk.ShapeFilter(group=k + 1))
        self._boundary_query = pymunk.ShapeFilter(mask=_CAT_BOUNDARY)

    def _watch_contacts(self, contact_release_m: float | None) -> None:
        """Contact episodes: an event when pymunk starts a contact and no episode is open for that
        robot/pair; the episode closes when the centre gap exceeds contact + contact_release_m
        (hysteresis: a robot sliding along the polyline lifts off at each convex vertex by ~1e-4 m and
        pymunk would report a new contact for every segment)."""
        self.contact_release_m = 0.05 * self.radius_m if contact_release_m is None else float(contact_release_m)
        self.collisions: list[CollisionEvent] = []
        self._in_boundary_contact = [False] * self.n_robots
        self._in_pair_contact: set[tuple[int, int]] = set()
        self.space.on_collision(_CT_ROBOT, _CT_ROBOT, begin=self._rr_begin)
        self.space.on_collision(_CT_ROBOT, _CT_BOUNDARY, begin=self._rb_begin)

    # ------------------------------------------------------------------ time
    @property
    def substeps(self) -> int:
        return self._substeps

    @property
    def t_s(self) -> float:
        return self._substeps * self.step_s

    @property
    def t_us(self) -> int:
        return self._substeps * self.step_us

    def heading(self, k: int) -> float:
        """Lab angle of robot k's sensor x-axis now [rad] (truth)."""
        return float(self.heading0_rad[k] + self.spin_rad_s[k] * self.t_s)

    def headings(self) -> np.ndarray:
        return self.heading0_rad + self.spin_rad_s * self.t_s

    # ------------------------------------------------------------------ actuation
    def set_force_body(self, k: int, fx: float, fy: float) -> None:
        """Force [N] in robot k's body frame AT THE CURRENT TIME, rotated to the lab once and then
        held (zero-order hold, lab frame) until replaced or cleared."""
        self._braking.pop(k, None)
        th = self.heading(k)
        c, s = math.cos(th), math.sin(th)
        self._force_lab[k, 0] = c * fx - s * fy
        self._force_lab[k, 1] = s * fx + c * fy

    def clear_force(self, k: int) -> None:
        self._force_lab[k] = 0.0
        self._braking.pop(k, None)

    def brake(self, k: int, decel_m_s2: float) -> None:
        """The motor driver's brake on robot k: from now on, every substep, a force against its velocity
        that stops it at ``decel_m_s2`` (unit mass), never past rest; until a force is set or cleared."""
        self._force_lab[k] = 0.0
        self._braking[k] = float(decel_m_s2)

    def braking(self, k: int) -> bool:
        return k in self._braking

    def force_lab(self, k: int) -> np.ndarray:
        """The held lab-frame force of robot k [N] (truth, for logs)."""
        return self._force_lab[k].copy()

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s``, which must be a whole number of substeps ``step_s``."""
        n = int(round(dt_s / self.step_s))
        if n < 0 or abs(n * self.step_s - dt_s) > 1e-9 * max(1.0, abs(dt_s)):
            raise ValueError(f"dt_s={dt_s!r} is not a whole number of step_s={self.step_s!r}")
        self.step_substeps(n)

    def step_substeps(self, n: int) -> None:
        """Advance by ``n`` fixed substeps; the held lab forces are applied in every substep."""
        F = self._force_lab
        bodies = self._bodies
        brakes = self._braking
        for _ in range(int(n)):
            for k, body in enumerate(bodies):
                body.force = (F[k, 0], F[k, 1])  # pymunk zeroes body forces after each step
            for k, decel in brakes.items():
                vx, vy = self._bodies[k].velocity
                v = math.hypot(vx, vy)
                if v > 0.0:
                    a = min(decel, v / self.step_s) / v      # stop within this substep at the most
                    self._bodies[k].force = (-a * vx, -a * vy)
            self.space.step(self.step_s)
            self._substeps += 1
            self._track_min_distances()

    # ------------------------------------------------------------------ sensing (body frame)
    def scan(self, k: int):
        """360-degree range scan of robot k, body frame, now.

        Returns ``(ranges_m (M,), labels (M,) int8, angle_min_rad, angle_increment_rad)``. Ray m has body
        bearing angle_min + m*inc and lab bearing that + heading_k(t). Range is from the robot centre to
        the first hit (robot k's own disc excluded); label -2 boundary, j robot j; no hit within
        max_range_m, or a hit closer than min_range_m (sensor blind zone), gives ``inf`` and -1. Gaussian
        noise (sigma range_noise_m, independent per ray) is added to valid returns and the result
        clipped to [min_range_m, max_range_m].

        The rays are cast analytically (world/raycast.py), for every robot at once the first time one
        scans at a given physics state; each robot's noise-free cast is handed out once per state (a
        repeated scan of the same robot casts again), and the cast does not depend on how it was batched.
        """
        ranges, labels = self._cast(k)
        return self._sensor_model(k, ranges, labels)

    def scan_all(self) -> list:
        """:meth:`scan` of every robot at the current state, cast afresh in one batch (what the world does
        each scan tick): a list of N ``(ranges_m, labels, angle_min_rad, angle_increment_rad)``."""
        self._cast_substep = -1
        return [self.scan(k) for k in range(self.n_robots)]

    def scan_pymunk(self, k: int):
        """:meth:`scan` with pymunk's per-ray ``segment_query_first`` as the ray cast (the reference the
        analytic cast reproduces; ~2 us per ray). Same sensor model, same noise draw."""
        ranges, labels = self._cast_pymunk(k)
        return self._sensor_model(k, ranges, labels)

    def _cast(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free analytic cast of robot k now: (ranges_m (M,) with inf = no hit, labels (M,) int8).
        Rows of the batch are handed out once (the caller's sensor model writes into them)."""
        if self._cast_substep == self._substeps:
            if k in self._cast_unused:
                self._cast_unused.discard(k)
                return self._cast_rows[0][k], self._cast_rows[1][k]
            if self._cast_unused:                      # k scans again while others are pending
                r, lab = self._caster.cast(self._cast_centres, (k,), (self.heading(k),))
                return r[0], lab[0]
        n = self.n_robots
        self._cast_centres = self.positions()
        self._cast_rows = self._caster.cast(self._cast_centres, range(n), self.headings())
        self._cast_substep = self._substeps
        self._cast_unused = set(range(n))
        self._cast_unused.discard(k)
        return self._cast_rows[0][k], self._cast_rows[1][k]

    def _cast_pymunk(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free cast of robot k with pymunk, one ``segment_query_first`` per ray (the range is
        alpha * max_range_m, alpha = the fraction of the query segment before the hit)."""
        body = self._bodies[k]
        px, py = body.position
        off = self._caster.ray_offsets(self.heading(k))      # max_range_m * (cos, sin) of the lab bearings
        ex = (px + off.real).tolist()
        ey = (py + off.imag).tolist()
        start = (px, py)
        filt = self._ray_filters[k]
        query = self.space.segment_query_first
        label_of = self._label_of
        M = self.rays
        alpha = np.full(M, math.inf)
        labels = np.full(M, LABEL_NONE, dtype=np.int8)
        for m in range(M):
            info = query(start, (ex[m], ey[m]), 0.0, filt)
            if info is not None:
                alpha[m] = info.alpha
                labels[m] = label_of[info.shape]
        return alpha * self.max_range_m, labels

    def _sensor_model(self, k: int, ranges: np.ndarray, labels: np.ndarray):
        """Blind zone, range noise and clipping on a noise-free cast (modified in place); the noise of
        robot k is drawn every scan, used or not, so the stream does not depend on the scene."""
        M = self.rays
        noise = self._rng_range[k].standard_normal(M)  # drawn every scan: reproducible stream
        if self.min_range_m > 0.0:
            blind = ranges < self.min_range_m
            if blind.any():
                ranges[blind] = math.inf
                labels[blind] = LABEL_NONE
        if self.range_noise_m > 0.0:             # (elementwise: the same floats as on the hits alone)
            miss = ranges == math.inf
            noise *= self.range_noise_m
            ranges += noise                          # inf stays inf
            np.clip(ranges, self.min_range_m, self.max_range_m, out=ranges)
            ranges[miss] = math.inf
        return ranges, labels, self.angle_min_rad, self.angle_increment_rad

    def speed(self, k: int) -> float:
        """|v_k| [m/s] plus Gaussian noise (sigma speed_noise_m_s); not clipped at 0 (unbiased)."""
        vx, vy = self._bodies[k].velocity
        noise = float(self._rng_speed[k].standard_normal())
        return math.hypot(vx, vy) + self.speed_noise_m_s * noise

    # ------------------------------------------------------------------ truth (lab frame)
    def positions(self) -> np.ndarray:
        return np.array([tuple(b.position) for b in self._bodies], dtype=float).reshape(-1, 2)

    def velocities(self) -> np.ndarray:
        return np.array([tuple(b.velocity) for b in self._bodies], dtype=float).reshape(-1, 2)

    # ------------------------------------------------------------------ contacts
    def _t_event_s(self) -> float:
        return (self._substeps + 1) * self.step_s  # callbacks run inside space.step

    def _rr_begin(self, arbiter, space, data) -> None:
        a, b = arbiter.shapes
        i, j = sorted((self._label_of[a], self._label_of[b]))
        if (i, j) not in self._in_pair_contact:
            self._in_pair_contact.add((i, j))
            self.collisions.append(CollisionEvent(self._t_event_s(), KIND_ROBOT_ROBOT, i, j))

    def _robot_of(self, arbiter) -> int:
        a, b = arbiter.shapes
        return self._label_of[a] if self._label_of[a] >= 0 else self._label_of[b]

    def _rb_begin(self, arbiter, space, data) -> None:
        k = self._robot_of(arbiter)
        if not self._in_boundary_contact[k]:  # sliding from one segment to the next is one contact
            self._in_boundary_contact[k] = True
            self.collisions.append(CollisionEvent(self._t_event_s(), KIND_ROBOT_BOUNDARY, k, LABEL_BOUNDARY))

    def _track_min_distances(self, initial: bool = False) -> None:
        """Lower the two tracked minima by this substep's distances. A robot's boundary query (a pymunk
        call, most of this method's cost) is skipped when it cannot lower the minimum: the last query
        left a lower bound L on the robot's distance (the distance found, or the reach when nothing was
        within it), and the distance now is at least L less the robot's displacement since (the triangle
        inequality; ``_BOUND_SLACK_M`` covers round-off). Likewise the pairs: every pair's distance now is at
        least the closest pair's when they were last computed less twice the largest displacement since. The
        minima are the same as with every query and every pair."""
        bodies = self._bodies
        pos = [b.position for b in bodies]
        n = len(pos)
        if n > 1:
            last = self._pair_bound           # (positions then, the closest pair's distance then)
            if initial or last is None or last[1] - 2.0 * max(
                    math.hypot(q.x - p0[0], q.y - p0[1]) for q, p0 in zip(pos, last[0])) <= self.min_robot_robot_m + _BOUND_SLACK_M:
                p = np.array(pos)
                iu, ju = self._pair_rows
                d = float(np.min(np.hypot(p[iu, 0] - p[ju, 0], p[iu, 1] - p[ju, 1])))
                if d < self.min_robot_robot_m:
                    self.min_robot_robot_m = d
                self._pair_bound = (pos, d)
        bounds = self._boundary_bounds
        for i in range(n):
            pi = pos[i]
            m = self.min_robot_boundary_m
            last = bounds[i]
            if initial or last is None or last[2] - math.hypot(pi.x - last[0], pi.y - last[1]) <= m + _BOUND_SLACK_M:
                # only shapes within the minimum (+ a margin, for a bound that lasts) can lower it
                reach = 1e9 if initial else min(m, 1e9) + _BOUND_MARGIN_M
                info = self.space.point_query_nearest(pi, reach, self._boundary_query)
                if info is not None and info.distance < m:
                    self.min_robot_boundary_m = info.distance
                bounds[i] = (pi.x, pi.y, reach if info is None else info.distance)
            if self._in_boundary_contact[i]:
                release = self.radius_m + self.contact_release_m
                if self.space.point_query_nearest(pi, release, self._boundary_query) is None:
                    self._in_boundary_contact[i] = False
        if self._in_pair_contact:
            release = 2.0 * self.radius_m + self.contact_release_m
            for i, j in list(self._in_pair_contact):
                if (bodies[i].position - bodies[j].position).length > release:
                    self._in_pair_contact.discard((i, j))
