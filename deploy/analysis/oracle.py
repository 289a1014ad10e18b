"""Ground-truth oracle: the formation state and V_A of (13) from LAB-frame truth (logs and tests only).

No agent ever sees this. It rebuilds, from the recorded lab positions and inertial velocities, the
state that a perfect estimator would hand to the control law: the boundary point r_o closest to the
COM (exact curve, not the physics polyline), its outward normal and curvature, the tangent frame of
``agent.formation.tangent_axes`` and ``agent.formation.state_from_frame`` — the same construction as
``tests.closed_loop.exact_state``.

Plan timing: segment k is in force on [t_start_k, t_start_{k+1}); a sample whose time is within
``protocol.scenario.SEGMENT_TIME_TOL_S`` of a start already belongs to the new segment (recorded
times are float and may read 7.9999999999 for tick 400 at 50 Hz): ``protocol.scenario.segment_indices``,
the rule the firmware uses too.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from agent.association import expand_runs
from agent.control import Gains, Target, lyapunov
from agent.formation import FormationState, state_from_frame, tangent_axes
from agent.shape import n_shape, shape_from_positions, size
from protocol.scenario import segment_indices as plan_segment_indices
from world.geometry import Obstacle
from world.node import obstacle_from_scenario  # noqa: F401  (the world's: one definition of the scene)
from world.raycast import RayCaster

"""Tolerance (s) when assigning a sample time to a plan segment."""

_DIRECTIONS = {"ccw": 1, "cw": -1}


def direction_sign(direction) -> int:
    """+1 for "ccw" (or +1), −1 for "cw" (or −1): the ``direction`` of ``agent.formation.tangent_axes``."""
    if isinstance(direction, str):
        try:
            return _DIRECTIONS[direction]
        except KeyError:
            raise ValueError(f"direction: must be 'ccw' or 'cw', got {direction!r}") from None
    d = int(direction)
    if d not in (1, -1):
        raise ValueError(f"direction: must be +1 or -1, got {direction!r}")
    return d


def gains_from_scenario(sc) -> Gains:
    """The law's gains: the scenario's ``[gains]`` (one class, ``protocol.scenario.GainsConfig``)."""
    return sc.gains


def targets_from_scenario(sc) -> list[Target]:
    """One ``agent.control.Target`` per plan segment."""
    return [Target(np.asarray(seg.s, dtype=float), float(seg.dc_m), 2.0 * sc.robots.radius_m) for seg in sc.plan]


def segment_indices(t, sc) -> np.ndarray:
    """Index (T,) of the plan segment in force at each time of ``t`` (s); times before the first
    start belong to segment 0."""
    return plan_segment_indices([seg.t_start_s for seg in sc.plan], t)


def truth_state(obstacle: Obstacle, positions, velocities, direction) -> FormationState:
    """Formation state (tangent frame of the exact closest point of the COM) from lab positions (N, 2),
    m, and lab inertial velocities (N, 2), m/s. ``direction``: "ccw"/"cw" or +1/−1."""
    r = np.asarray(positions, dtype=float)
    v = np.asarray(velocities, dtype=float)
    pt, _, nrm, kappa_out = obstacle.closest_point(r.mean(axis=0))
    axes, kappa = tangent_axes(nrm, kappa_out, direction_sign(direction))
    return state_from_frame(r, v, pt, axes, kappa)


def _truth_states(obstacle: Obstacle, P: np.ndarray, V: np.ndarray, direction) -> list[FormationState]:
    """:func:`truth_state` for every sample, with one vectorised closest-point query."""
    sign = direction_sign(direction)
    pts, _, nrm, kap = obstacle.closest_points(P.mean(axis=1))
    out = []
    for i in range(P.shape[0]):
        axes, kappa = tangent_axes(nrm[i], float(kap[i]), sign)
        out.append(state_from_frame(P[i], V[i], pts[i], axes, kappa))
    return out


def lyapunov_series(t, P, V, sc, obstacle: Obstacle) -> np.ndarray:
    """V_A of (13) (T,) at every sample, from the truth state and the target of the plan segment in
    force at that sample; ``+inf`` where the state is outside the admissible set (w ≤ 0, |φ_c| ≥ π,
    a shape variable at its barrier). V_A jumps at plan switches (it depends on the target)."""
    P = np.asarray(P, dtype=float)
    V = np.asarray(V, dtype=float)
    gains = gains_from_scenario(sc)
    targets = targets_from_scenario(sc)
    seg = segment_indices(t, sc)
    states = _truth_states(obstacle, P, V, sc.run.direction)
    return np.array([lyapunov(st, targets[k], gains) for st, k in zip(states, seg)], dtype=float)


@dataclass(frozen=True)
class TruthSeries:
    """Position-only truth per sample: shape s (T, 2N−3), COM (T, 2) m, d_c (T,) m = distance from the
    COM to the exact boundary, Z(s) (T,) m, and the plan segment index (T,)."""

    s: np.ndarray
    com_m: np.ndarray
    d_c_m: np.ndarray
    z_m: np.ndarray
    segment: np.ndarray


def truth_series(t, P, sc, obstacle: Obstacle) -> TruthSeries:
    """Shape, d_c and Z at every sample (no velocities needed; cheap: one vectorised distance query)."""
    P = np.asarray(P, dtype=float)
    com = P.mean(axis=1)
    s = np.array([shape_from_positions(p) for p in P]).reshape(P.shape[0], n_shape(P.shape[1]))
    z = np.array([size(x) for x in s], dtype=float)
    dc = obstacle.distances(com) if P.shape[0] else np.zeros(0)
    return TruthSeries(s=s, com_m=com, d_c_m=np.asarray(dc, dtype=float), z_m=z, segment=segment_indices(t, sc))


# ------------------------------------------------------------------------ association (issue 16)
def true_ray_labels(sc, obstacle: Obstacle, positions, t_s: float, robots=None) -> np.ndarray:
    """The world's label of every ray (−1 none, −2 boundary, j robot j) of the scans of ``robots`` (all by
    default) at lab positions (N, 2) and time ``t_s``: the world's own analytic cast (``world.raycast``) with
    the scenario's sensor headings and blind zone, noise-free (range noise does not change what a ray hit).
    Returns (len(robots), M) int."""
    n, s = sc.n_robots, sc.sensor
    inc = 2.0 * np.pi / s.rays
    key = (id(obstacle), s.rays, s.max_range_m, sc.robots.radius_m)
    caster = _CASTERS.get(key)
    if caster is None:
        caster = _CASTERS[key] = RayCaster(obstacle.vertices_m, inc * np.arange(s.rays), 0.0, inc, s.max_range_m,
                                           sc.robots.radius_m)
    robots = tuple(range(n)) if robots is None else tuple(robots)
    spin = np.broadcast_to(np.asarray(sc.robots.sensor_spin_rad_s or (0.0,), dtype=float), (n,))
    heads = sc.sensor_headings() + spin * float(t_s)
    ranges, labels = caster.cast(np.asarray(positions, dtype=float), robots, heads[list(robots)])
    labels = labels.astype(np.int64)
    labels[ranges < s.min_range_m] = -1
    return labels


_CASTERS: dict = {}


def judge_association(sc, obstacle: Obstacle, t, P, telemetry) -> dict:
    """Each agent's segmentation and identities, as its telemetry reports them (``assoc_tick``,
    ``assoc_runs``: the labels it gave the returns of that tick's scan, run ids), against the world's
    true ray labels of that scan (:func:`true_ray_labels` at the truth row of that tick).

    * ``segmentation_errors[robot]``: returns of a robot taken for boundary, plus boundary returns taken
      for a robot (gated-out returns are neither: the firmware set them aside);
    * ``association_errors[robot]``: discs given a robot id other than the robot whose returns they
      mostly are (a killed robot's body under its own id is right; under a member's, wrong);
    * ``association_judged[robot]``: scans judged. Telemetry records without a truth row are skipped.
    """
    t = np.asarray(t, dtype=float)
    tick_of_row = np.rint(t * sc.physics.tick_hz).astype(np.int64)
    row_of = {int(k): i for i, k in enumerate(tick_of_row)}
    seg = {k: 0 for k in range(sc.n_robots)}
    assoc = {k: 0 for k in range(sc.n_robots)}
    judged = {k: 0 for k in range(sc.n_robots)}
    seen: set = set()
    for rec in telemetry:
        est = rec.get("estimates") or {}
        k = int(rec.get("robot", rec.get("robot_id", -1)))
        if "assoc_runs" not in est or k not in judged:
            continue
        tick = int(est["assoc_tick"])
        if (k, tick) in seen or tick not in row_of:
            continue
        seen.add((k, tick))
        i = row_of[tick]
        truth = true_ray_labels(sc, obstacle, P[i], float(t[i]), (k,))[0]
        got = expand_runs(est["assoc_runs"], truth.size)
        seg[k] += int(np.count_nonzero((truth >= 0) & (got == -2)) + np.count_nonzero((truth == -2) & (got >= 0)))
        for j in np.unique(got[got >= 0]):
            on = truth[got == j]
            on = on[on >= 0]
            if on.size and int(np.bincount(on).argmax()) != int(j):
                assoc[k] += 1
        judged[k] += 1
    as_str = lambda d: {str(k): v for k, v in d.items()}  # noqa: E731  (JSON keys)
    return {"association_errors": as_str(assoc), "segmentation_errors": as_str(seg),
            "association_judged": as_str(judged)}
