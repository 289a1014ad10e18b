"""Control law (19) and Lyapunov function (13) for boundary following in formation.

Pure functions of a :class:`agent.formation.FormationState` (tangent frame) and a plan target.
Barriers (PAPER-NOTES): h̃(w) = k_w (w − w₀)²/w on w = d_c − Z(s), w₀ = d⁰ − Z(s⁰); on a distance
shape variable h(s) = k_s (s − s⁰)²/s; on an angle variable (range (0, 2π)) the two-sided
h(s) = 2π k_s (s − s⁰)² / (s (2π − s)); on every pair not covered by s (``shape.unprotected_pairs``,
N ≥ 4) h_p(d) = k_pair (d − d⁰)²/d on the pair distance d(s). Each has a unique stationary point at its
target and blows up at collision, so (A1)–(A6) hold; V_L uses Σh (not ½Σh, PAPER-NOTES) so that
F = ∇U is what (17) differentiates.

Generalised forces are conjugate to (r_c, ψ, s) with ψ held fixed: Jᵀ f = (f_c, u_g, u_s) gives one
force per robot (PAPER-NOTES "Which force is u_s?").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.formation import FormationState
from protocol.scenario import GainsConfig as Gains  # noqa: F401  (declared once: the scenario's [gains])
from agent.shape import TWO_PI, ShapeGeometry, body_positions, is_angle, jacobian, size, unprotected_pairs

MIN_DENOM = 0.05  # floor on 1 − κ n (only reached far inside a concave bend)


@dataclass(frozen=True)
class Target:
    """A plan segment's desired shape s⁰ and COM–boundary distance d⁰ (m)."""

    s0: np.ndarray
    dc0_m: float

    @property
    def w0_m(self) -> float:
        return float(self.dc0_m - size(self.s0))


def barrier_w(w: float, w0: float, k_w: float) -> tuple[float, float]:
    """(h̃(w), f̃(w)) for the boundary barrier; h̃ = +inf for w ≤ 0."""
    if w <= 0.0:
        return np.inf, -np.inf
    return k_w * (w - w0) ** 2 / w, k_w * (w * w - w0 * w0) / (w * w)


def shape_potential(s: np.ndarray, geo: ShapeGeometry, target: Target, gains: Gains) -> tuple[float, np.ndarray]:
    """(U(s), F(s) = ∂U/∂s): per-variable barriers plus pair barriers for uncovered pairs."""
    s0 = np.asarray(target.s0, dtype=float)
    n = geo.rho.shape[0]
    ang = is_angle(n)
    if np.any(s <= 0.0) or np.any(s[ang] >= TWO_PI):
        return np.inf, np.zeros_like(s)
    ks = gains.k_s
    U = 0.0
    F = np.empty_like(s)
    d, d0 = s[~ang], s0[~ang]
    U += float(np.sum(ks * (d - d0) ** 2 / d))
    F[~ang] = ks * (d - d0) * (d + d0) / (d * d)
    a, a0 = s[ang], s0[ang]
    g = a * (TWO_PI - a)
    U += float(np.sum(ks * TWO_PI * (a - a0) ** 2 / g))
    q = 2.0 * g - (a - a0) * (TWO_PI - 2.0 * a)
    F[ang] = ks * TWO_PI * (a - a0) * q / (g * g)
    pairs = unprotected_pairs(n)
    if pairs and gains.k_pair > 0.0:
        rho0, _ = body_positions(s0)
        kp = gains.k_pair
        for j, k in pairs:
            dv = geo.rho[j] - geo.rho[k]
            dist = float(np.hypot(*dv))
            dist0 = float(np.hypot(*(rho0[j] - rho0[k])))
            if dist <= 0.0:
                return np.inf, F
            U += kp * (dist - dist0) ** 2 / dist
            dd_ds = dv @ (geo.D[j] - geo.D[k]) / dist
            F += kp * (dist - dist0) * (dist + dist0) / (dist * dist) * dd_ds
    return U, F


def lyapunov(st: FormationState, target: Target, gains: Gains) -> float:
    """V_A of (13) with V_L = U + ½IΥ² + ½ṡᵀGṡ; +inf outside the admissible set."""
    geo = st.kin.geo
    w = st.d_c_m - geo.Z
    h_w, _ = barrier_w(w, target.w0_m, gains.k_w)
    c = np.cos(0.5 * st.phi_c_rad)
    if c <= 0.0 or not np.isfinite(h_w):
        return np.inf
    U, _ = shape_potential(st.kin.s, geo, target, gains)
    sd = st.kin.s_dot
    return float(h_w - 2.0 * np.log(c) + U + 0.5 * geo.inertia * st.kin.upsilon ** 2 + 0.5 * sd @ geo.G @ sd)


def lyapunov_rate_predicted(st: FormationState, gains: Gains) -> float:
    """(20) corrected for k₂ and γ_c: −k₂ γ_c sin²(φ_c/2)/cos(φ_c/2) − k₃ Υ² − k₃ |ṡ|²."""
    half = 0.5 * st.phi_c_rad
    sd = st.kin.s_dot
    return float(-gains.k2 * st.gamma_c_m_s * np.sin(half) ** 2 / np.cos(half)
                 - gains.k3 * st.kin.upsilon ** 2 - gains.k3 * sd @ sd)


@dataclass(frozen=True)
class ControlOutput:
    """Forces (N, 2) on every robot in the tangent frame (N), and the law's intermediate terms."""

    forces_n: np.ndarray
    v_c: float
    u_c: float
    u_g: float
    u_s: np.ndarray
    f_c: np.ndarray
    w_m: float


def control_law(st: FormationState, target: Target, gains: Gains) -> ControlOutput:
    """Control law (19) with v_c = −k₁(γ_c − 1); returns one force per robot (tangent frame)."""
    kin, geo = st.kin, st.kin.geo
    n = st.n_robots
    w = st.d_c_m - geo.Z
    _, f_w = barrier_w(max(w, 1e-6), target.w0_m, gains.k_w)
    _, F = shape_potential(kin.s, geo, target, gains)
    phi = st.phi_c_rad
    denom = max(1.0 - st.kappa_1_m * st.n_c_m, MIN_DENOM)
    u_c = (st.kappa_1_m * np.cos(phi) / denom - 2.0 * st.s_n * np.cos(0.5 * phi) ** 2 * f_w
           + gains.k2 * np.sin(0.5 * phi))
    v_c = -gains.k1 * (st.gamma_c_m_s - 1.0)
    u_g = -gains.k3 * kin.upsilon
    u_s = -F - gains.k3 * kin.s_dot - gains.k3 * geo.A * kin.upsilon + f_w * geo.dZ_ds
    x_c = np.array([np.cos(phi), -np.sin(phi)])
    y_c = np.array([np.sin(phi), np.cos(phi)])
    f_c = n * (v_c * x_c + st.gamma_c_m_s ** 2 * u_c * y_c)
    Q = np.concatenate([f_c, [u_g], u_s])
    J = jacobian(geo, kin.psi)
    forces = np.linalg.solve(J.T, Q).reshape(n, 2)
    return ControlOutput(forces_n=forces, v_c=float(v_c), u_c=float(u_c), u_g=float(u_g), u_s=u_s, f_c=f_c,
                         w_m=float(w))
