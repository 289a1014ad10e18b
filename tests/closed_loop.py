"""In-process closed loop of control law (19) on exact double integrators (a test oracle, not the product).

Estimates come from the exact state: the exact closest point of an ellipse to the COM, its normal and
curvature. Integrated with classical RK4 at a fixed step; the law is evaluated at every RK stage.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.control import Gains, Target, control_law, lyapunov
from agent.formation import FormationState, state_from_frame, tangent_axes
from protocol.scenario import segment_index


class Ellipse:
    """Exact ellipse (a along x, b along y, centred at c) for the oracle."""

    def __init__(self, a: float, b: float, center=(0.0, 0.0)):
        self.a, self.b, self.c = a, b, np.asarray(center, float)

    def closest(self, p):
        """(point, distance, outward normal, curvature w.r.t. outward normal) for p outside."""
        a, b = self.a, self.b
        x, y = p - self.c
        t = np.arctan2(a * y, b * x)
        for _ in range(50):
            ct, st = np.cos(t), np.sin(t)
            ex, ey = a * ct, b * st
            dx, dy = -a * st, b * ct
            ddx, ddy = -ex, -ey
            g = (ex - x) * dx + (ey - y) * dy
            h = dx * dx + dy * dy + (ex - x) * ddx + (ey - y) * ddy
            step = g / h
            t -= step
            if abs(step) < 1e-15:
                break
        ct, st = np.cos(t), np.sin(t)
        pt = self.c + np.array([a * ct, b * st])
        nrm = np.array([b * ct, a * st])
        nrm /= np.hypot(*nrm)
        kappa = a * b / (a * a * st * st + b * b * ct * ct) ** 1.5
        d = float(np.hypot(*(p - pt)))
        return pt, d, nrm, -kappa


def exact_frame(curve, r, direction):
    """(closest point of the COM, tangent axes, κ w.r.t. y_o) from the exact curve."""
    pt, _, nrm, kap = curve.closest(r.mean(axis=0))
    axes, kappa = tangent_axes(nrm, kap, direction)
    return pt, axes, kappa


def exact_state(curve, r, v, direction) -> FormationState:
    pt, axes, kappa = exact_frame(curve, r, direction)
    return state_from_frame(r, v, pt, axes, kappa)


@dataclass
class LoopResult:
    t: np.ndarray
    r: np.ndarray
    v: np.ndarray
    V: np.ndarray
    s: np.ndarray
    dc: np.ndarray
    Z: np.ndarray
    min_pair: float


def run(curve, r0, v0, plan, duration, gains=Gains(), direction=1, dt=0.002, record_every=5, contact_m=0.2):
    """plan: list of (t_start, s0, dc0). Returns LoopResult sampled every record_every steps.
    ``contact_m``: the pair barriers' contact distance (2 × the scenarios' 0.1 m radius)."""
    r, v = np.array(r0, float), np.array(v0, float)
    n = r.shape[0]
    starts = [p[0] for p in plan]

    def target_at(t):
        k = segment_index(starts, t)
        return Target(np.asarray(plan[k][1], float), float(plan[k][2]), contact_m)

    def accel(r, v, tgt):
        """Lab-frame accelerations (unit masses) commanded by law (19) at the exact state."""
        pt, axes, kappa = exact_frame(curve, r, direction)
        return control_law(state_from_frame(r, v, pt, axes, kappa), tgt, gains).forces_n @ axes.T

    steps = int(round(duration / dt))
    T, R, Vv, VA, S, DC, Zs = [], [], [], [], [], [], []
    min_pair = np.inf
    for i in range(steps + 1):
        t = i * dt
        tgt = target_at(t)
        if i % record_every == 0 or i == steps:
            st = exact_state(curve, r, v, direction)
            T.append(t); R.append(r.copy()); Vv.append(v.copy())
            VA.append(lyapunov(st, tgt, gains)); S.append(st.kin.s.copy()); DC.append(st.d_c_m)
            Zs.append(st.kin.geo.Z)
        d = r[:, None, :] - r[None, :, :]
        dist = np.hypot(d[..., 0], d[..., 1])[np.triu_indices(n, 1)]
        min_pair = min(min_pair, float(dist.min()))
        if i == steps:
            break
        # RK4 on (r, v), target held over the step
        a1 = accel(r, v, tgt)
        r2, v2 = r + 0.5 * dt * v, v + 0.5 * dt * a1
        a2 = accel(r2, v2, tgt)
        r3, v3 = r + 0.5 * dt * v2, v + 0.5 * dt * a2
        a3 = accel(r3, v3, tgt)
        r4, v4 = r + dt * v3, v + dt * a3
        a4 = accel(r4, v4, tgt)
        r = r + dt / 6 * (v + 2 * v2 + 2 * v3 + v4)
        v = v + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    return LoopResult(np.array(T), np.array(R), np.array(Vv), np.array(VA), np.array(S), np.array(DC),
                      np.array(Zs), min_pair)


def run_sampled(curve, r0, v0, plan, duration, gains=Gains(), direction=1, rate_hz=50.0, contact_m=0.2,
                max_force_n=50.0, with_lyapunov=False):
    """The sampled-data loop of the firmware on the exact state: at each control instant the law
    (its sampled form, with the start from rest) on the exact state, forces scaled by one factor to
    ``max_force_n``, held in the lab frame over the period, exact double integrators. Returns
    (LoopResult sampled each period, min over time of d_c − Z)."""
    from agent.control import LAUNCH_ENTER_M_S, LAUNCH_EXIT_M_S
    r, v = np.array(r0, float), np.array(v0, float)
    n = r.shape[0]
    dt = 1.0 / rate_hz
    starts = [p[0] for p in plan]
    launching = False
    T, R, Vv, VA, S, DC, Zs = [], [], [], [], [], [], []
    min_pair, min_w = np.inf, np.inf
    for i in range(int(round(duration / dt)) + 1):
        t = i * dt
        k = segment_index(starts, t)
        tgt = Target(np.asarray(plan[k][1], float), float(plan[k][2]), contact_m)
        pt, axes, kappa = exact_frame(curve, r, direction)
        st = state_from_frame(r, v, pt, axes, kappa)
        T.append(t); R.append(r.copy()); Vv.append(v.copy()); S.append(st.kin.s.copy()); DC.append(st.d_c_m)
        Zs.append(st.kin.geo.Z); VA.append(lyapunov(st, tgt, gains) if with_lyapunov else np.nan)
        min_w = min(min_w, st.d_c_m - st.kin.geo.Z)
        d = r[:, None, :] - r[None, :, :]
        min_pair = min(min_pair, float(np.hypot(d[..., 0], d[..., 1])[np.triu_indices(n, 1)].min()))
        if i * dt >= duration - 1e-12:
            break
        if launching and st.gamma_c_m_s >= LAUNCH_EXIT_M_S:
            launching = False
        elif not launching and st.gamma_c_m_s < LAUNCH_ENTER_M_S:
            launching = True
        f = control_law(st, tgt, gains, dt, launching).forces_n
        norms = np.hypot(f[:, 0], f[:, 1])
        f = f * min(1.0, max_force_n / max(float(norms.max()), 1e-12))
        a = f @ axes.T
        r = r + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
    return LoopResult(np.array(T), np.array(R), np.array(Vv), np.array(VA), np.array(S), np.array(DC),
                      np.array(Zs), min_pair), min_w
