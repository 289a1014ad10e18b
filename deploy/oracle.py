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

from agent.control import Gains, Target, lyapunov
from agent.formation import FormationState, state_from_frame, tangent_axes
from agent.shape import n_shape, shape_from_positions, size
from protocol.scenario import segment_indices as plan_segment_indices
from world.geometry import Obstacle
from world.node import obstacle_from_scenario  # noqa: F401  (the world's: one definition of the scene)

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
