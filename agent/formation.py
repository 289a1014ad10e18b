"""The formation's state relative to the boundary, in the closest point's tangent frame.

The *tangent frame* ("_o") has its origin at r_o, the boundary point closest to the COM, x-axis along
the unit tangent x_o pointing in the direction of travel and y-axis y_o = E x_o (paper Fig. 2). It is
built from what a robot senses (a point, the outward normal and the curvature), so it is the same for
every robot whatever its sensor frame's orientation or spin: this is what makes the estimates gauge
invariant. Velocities stored here are *inertial* velocities expressed in the tangent frame's axes.

Sign conventions (checked numerically in tests): with φ the angle of (5),
x_c = cos φ x_o − sin φ y_o; n = ⟨r − r_o, y_o⟩ is the signed distance, S_n = sign(n); κ is signed
relative to y_o (dx_o/dσ = κ y_o), so the denominator "1 ± |κ| d" of (6), (11) is 1 − κ n.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.shape import E, Kinematics, decompose


def tangent_axes(normal_out: np.ndarray, kappa_out: float, direction: int) -> tuple[np.ndarray, float]:
    """Axes (2×2, columns x_o, y_o) and κ signed w.r.t. y_o, from the outward normal at r_o.

    normal_out: unit normal from the boundary towards the COM, in any frame.
    kappa_out: curvature signed w.r.t. normal_out (negative for a convex obstacle seen from outside).
    direction: +1 counter-clockwise round the obstacle (seen from outside), −1 clockwise.
    """
    n = np.asarray(normal_out, dtype=float)
    n = n / np.hypot(n[0], n[1])
    y_o = -direction * n
    x_o = -(E @ y_o)
    return np.column_stack([x_o, y_o]), float(-direction * kappa_out)


@dataclass(frozen=True)
class FormationState:
    """Estimated (or true) state, tangent frame. positions_m relative to r_o; velocities inertial."""

    positions_m: np.ndarray
    velocities_m_s: np.ndarray
    kappa_1_m: float
    kin: Kinematics
    n_c_m: float
    d_c_m: float
    gamma_c_m_s: float
    phi_c_rad: float

    @property
    def n_robots(self) -> int:
        return self.positions_m.shape[0]

    @property
    def s_n(self) -> float:
        return 1.0 if self.n_c_m >= 0.0 else -1.0


def formation_state(positions_o: np.ndarray, velocities_o: np.ndarray, kappa_1_m: float) -> FormationState:
    """Derive d_c, φ_c, γ_c, s, ṡ, Ω, Υ from tangent-frame positions and inertial velocities."""
    kin = decompose(positions_o, velocities_o)
    rc, vc = kin.r_c, kin.v_c
    gamma = float(np.hypot(vc[0], vc[1]))
    phi = float(np.arctan2(-vc[1], vc[0])) if gamma > 1e-9 else 0.0
    return FormationState(
        positions_m=np.asarray(positions_o, dtype=float), velocities_m_s=np.asarray(velocities_o, dtype=float),
        kappa_1_m=float(kappa_1_m), kin=kin, n_c_m=float(rc[1]), d_c_m=float(np.hypot(rc[0], rc[1])),
        gamma_c_m_s=gamma, phi_c_rad=phi,
    )


def state_from_frame(positions: np.ndarray, velocities: np.ndarray, origin: np.ndarray, axes: np.ndarray,
                     kappa_1_m: float) -> FormationState:
    """Express positions/inertial velocities given in some frame (lab in oracles) in the tangent frame."""
    q = (np.asarray(positions, dtype=float) - origin) @ axes
    w = np.asarray(velocities, dtype=float) @ axes
    return formation_state(q, w, kappa_1_m)


def predict_state(st: FormationState, accel: np.ndarray, dt_s: float) -> tuple[FormationState, np.ndarray]:
    """The state dt_s ahead under the accelerations ``accel`` (N, 2, tangent axes, held), and the new
    tangent axes expressed in the current ones (2×2, columns x_o', y_o').

    Used for actuation-delay compensation: a command computed at t acts from t + dt, and with the fast
    turning of the plan switches (φ̇_c ≈ 15 rad/s) an uncompensated delay turns steering into thrust.
    Robots move as double integrators in the current (fixed) axes; the boundary near r_o is replaced by
    its osculating circle (a straight line when κ = 0) to find the new closest point and tangent frame.
    """
    if dt_s <= 0.0:
        return st, np.eye(2)
    r = st.positions_m + st.velocities_m_s * dt_s + 0.5 * accel * dt_s * dt_s
    v = st.velocities_m_s + accel * dt_s
    rc = r.mean(axis=0)
    k = st.kappa_1_m
    if abs(k) < 1e-9:
        origin = np.array([rc[0], 0.0])
        axes = np.eye(2)
    else:
        centre = np.array([0.0, 1.0 / k])
        u = rc - centre
        u = u / np.hypot(u[0], u[1])
        origin = centre + u / abs(k)
        y_o = -np.sign(k) * u
        axes = np.column_stack([-(E @ y_o), y_o])
    return state_from_frame(r, v, origin, axes, k), axes
