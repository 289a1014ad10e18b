"""reference.estimator (Algorithm 1 with its peer step, Algorithm 2, eq. (7)) against exact oracles.

Scans come from the exact ray caster (tests/synthetic_scan.py) round an ellipse 10 × 5 centred at the
origin (360 rays, robots of radius 0.1 m); the oracle state is tests/closed_loop.exact_state with the
exact ellipse closest point. Motions are exact polynomials in the lab: r(t) = r₀ + v₀ t + ½ a t².
Run with ``-s`` to see the measured errors.

Tolerances. Noise-free perception (tests/unit/agent/test_perception.py): closest point ≤ 1e-3 Δ (Δ = range ×
2π/360 ≈ 0.065 m at 3.7 m), normal ≤ 2e-4 rad, curvature ≤ 5e-3 1/m; robot centres exact (1e-9 m), so
s is exact. Rates: the order-2, W = 5, 20 ms differentiator has endpoint-slope gain Σ|w| = 114 1/s,
so a point jitter of 3.4e-4 Δ (the measured worst, 2.4e-5 m) bounds the q̇ error by 2.7e-3 m/s; the
tangent-frame coordinates of a constant-acceleration lab motion are not exactly quadratic (frame
rotation × acceleration gives a cubic term of ~0.1 m/s³), adding ~1e-4. Measured worst ≤ 4e-4; the
rate tolerance is 1e-3 (m/s, rad/s, rad for φ_c with γ_c ≈ 1 m/s).
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(__file__))))

from closed_loop import Ellipse, exact_state  # noqa: E402
from synthetic_scan import cast_scan, ellipse  # noqa: E402

from reference.estimator import (  # noqa: E402
    AlongTrackFilter,
    Estimate,
    EstimatorConfig,
    FormationEstimator,
    PeerCandidate,
    SlidingDifferentiator,
    solve_sigma_dot,
)
from agent.formation import tangent_axes  # noqa: E402
from agent.shape import E, decompose  # noqa: E402

RADIUS_M = 0.1
ELL = Ellipse(10.0, 5.0)
POLY = ellipse(10.0, 5.0).polyline(20_000)
DT_US = 20_000                    # 50 Hz scans
DIRECTION = 1                     # counter-clockwise: at the ellipse's left end x_o ≈ (0, −1)

TOL_RATE = 1e-3                   # ṡ (m/s), Υ (rad/s), γ_c (m/s), φ_c (rad), σ̇ (m/s); see the docstring
TOL_D = 1e-4                      # d_c, n_c (m): 1e-3 Δ at 3.7 m is 6.5e-5 m
TOL_KAPPA = 5e-3                  # 1/m
TOL_ANGLE = 2e-4                  # rad (tangent axes)

# A Table-I-like triangle left of the ellipse, COM (−13.73, 0.07), d_c = 3.73 m: no robot hides the
# COM's closest point from any other (asserted where it matters).
R0 = np.array([(-14.0, 1.0), (-14.2, -0.9), (-13.0, 0.1)])
_RHO = R0 - R0.mean(axis=0)
# forward along the track (−y here) at ~1 m/s, spinning at 0.6 rad/s, and changing shape
V0 = np.array([0.15, -1.0]) + 0.6 * _RHO @ E.T + np.array([(0.05, -0.1), (-0.15, 0.05), (0.1, 0.05)])
A_LAB = np.array([(0.5, 0.3), (-0.4, 0.2), (0.2, -0.8)])

# Robot 0 is occluded: robot 2 sits on its line of sight to the COM's closest point.
R_OCC = np.array([(-13.4, -0.1), (-12.6, 1.2), (-11.6, 0.0)])


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _angle_between(u: np.ndarray, v: np.ndarray) -> float:
    return float(abs(np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v)))


def _scan(r_lab, me, heading, angle_min_rad=0.0, robots=None):
    others = {j: r_lab[j] for j in range(len(r_lab)) if j != me} if robots is None else robots
    return cast_scan(r_lab[me], POLY, others, heading_rad=heading, radius_m=RADIUS_M,
                     angle_min_rad=angle_min_rad)


def _update(est, t_us, scan, speed, peers=None, angle_min_rad=None):
    a0 = scan.angle_min_rad if angle_min_rad is None else angle_min_rad
    return est.update(t_us, scan.ranges_m, scan.labels, a0, scan.angle_increment_rad, speed, peers)


def _exact_frame(r_lab):
    """Exact closest point, tangent axes (lab) and κ (signed w.r.t. y_o) for the formation's COM."""
    pt, _, nrm, kap = ELL.closest(r_lab.mean(axis=0))
    axes, kappa = tangent_axes(nrm, kap, DIRECTION)
    return pt, axes, kappa


def _motion(t_s, r0=R0, v0=V0, a=None):
    a = np.zeros_like(r0) if a is None else a
    return r0 + v0 * t_s + 0.5 * a * t_s * t_s, v0 + a * t_s


def _sigma_dot(st) -> float:
    """Arc-length speed of r_o: V_c·x_o = σ̇ (1 − κ n_c) (the COM has q_c = (0, n_c))."""
    return float(st.kin.v_c[0] / (1.0 - st.kappa_1_m * st.n_c_m))


def _rate_errors(st, ex) -> np.ndarray:
    """|error| of (ṡ max, Υ, φ_c, γ_c)."""
    return np.array([np.abs(st.kin.s_dot - ex.kin.s_dot).max(), abs(st.kin.upsilon - ex.kin.upsilon),
                     abs(st.phi_c_rad - ex.phi_c_rad), abs(st.gamma_c_m_s - ex.gamma_c_m_s)])


def _run_history(me, heading0, spin_rad_s, accel, n_samples, cfg=None, record=True, r0=R0, v0=V0):
    """Feed robot ``me``'s estimator n_samples scans of the exact motion (heading spinning at
    spin_rad_s), the true speed, and — after each — the true accelerations in the exact tangent axes
    through record_input. Returns [(t_us, estimate, exact state, scan heading)]."""
    est = FormationEstimator(cfg or EstimatorConfig(me, len(r0), radius_m=RADIUS_M, direction=DIRECTION))
    a = np.zeros_like(r0) if accel is None else accel
    out = []
    for k in range(n_samples):
        t_us = k * DT_US
        r, v = _motion(t_us * 1e-6, r0, v0, a)
        h = heading0 + spin_rad_s * t_us * 1e-6
        e = _update(est, t_us, _scan(r, me, h), float(np.hypot(*v[me])))
        _, axes_lab, _ = _exact_frame(r)
        if record:
            est.record_input(t_us, a @ axes_lab)
        out.append((t_us, e, exact_state(ELL, r, v, DIRECTION), h))
    return out, est


# ====================================================================== gauge invariance

HEADING_SETS = [(0.0, 0.0, 0.0), (0.37, -2.1, 1.234), (2.9, 0.5, -0.77), (-1.3, 3.0, 0.011)]


def _static_estimate(me, scan, angle_min_rad=None):
    est = FormationEstimator(EstimatorConfig(me, 3, radius_m=RADIUS_M, direction=DIRECTION))
    for k in range(est.cfg.diff_window):              # a formation at rest: speedometer reads 0
        e = _update(est, k * DT_US, scan, 0.0, angle_min_rad=angle_min_rad)
    assert e.status == "ok"
    return e


def test_shape_distance_curvature_invariant_under_arbitrary_sensor_headings():
    # Recast with other headings: the rays hit other boundary points, so invariance holds to the
    # perception tolerances; s comes from robot centres and is exact.
    exact = exact_state(ELL, R0, np.zeros_like(R0), DIRECTION)
    _, axes_lab, _ = _exact_frame(R0)
    worst = np.zeros(4)
    rows = []
    for headings in HEADING_SETS:
        for me in range(3):
            e = _static_estimate(me, _scan(R0, me, headings[me]))
            assert not e.own_fix.occluded and e.source == me
            st = e.state
            err = np.array([np.abs(st.kin.s - exact.kin.s).max(), abs(st.d_c_m - exact.d_c_m),
                            abs(st.kappa_1_m - exact.kappa_1_m),
                            _angle_between(e.axes_body[:, 0], _rot(-headings[me]) @ axes_lab[:, 0])])
            assert err[0] < 1e-9 and err[1] < TOL_D and err[2] < TOL_KAPPA and err[3] < TOL_ANGLE, err
            assert st.n_c_m == pytest.approx(-st.d_c_m)     # outside, ccw: y_o points into the obstacle
            # axes_body rotates with the sensor: it is the lab tangent frame seen from the heading
            assert np.allclose(e.axes_body, _rot(-headings[me]) @ axes_lab, atol=TOL_ANGLE)
            worst = np.maximum(worst, err)
            rows.append((st.d_c_m, st.kappa_1_m))
    spread = np.ptp(np.array(rows), axis=0)
    print(f"\n[heading sets × robots, static] worst vs exact: s {worst[0]:.1e}, d_c {worst[1]:.1e} m, "
          f"κ {worst[2]:.1e} 1/m, x_o {worst[3]:.1e} rad; spread d_c {spread[0]:.1e} m, κ {spread[1]:.1e}")


def test_rotating_body_frame_rotates_axes_and_leaves_state_to_round_off():
    # Same rays, angle_min shifted by α: the body frame is rotated by −α, all body vectors by R(α).
    worst = 0.0
    for me, h in enumerate((0.2, -1.0, 2.2)):
        scan = _scan(R0, me, h)
        base = _static_estimate(me, scan)
        for alpha in (0.37, -1.234, 2.0, np.pi):
            e = _static_estimate(me, scan, angle_min_rad=scan.angle_min_rad + alpha)
            d = max(float(np.abs(e.axes_body - _rot(alpha) @ base.axes_body).max()),
                    float(np.abs(e.state.kin.s - base.state.kin.s).max()),
                    abs(e.state.d_c_m - base.state.d_c_m), abs(e.state.kappa_1_m - base.state.kappa_1_m),
                    float(np.abs(e.state.positions_m - base.state.positions_m).max()))
            worst = max(worst, d)
    print(f"\n[body-frame rotation] worst change {worst:.1e}")
    assert worst < 1e-9


@pytest.mark.parametrize("spin_rad_s", [0.0, 0.5])
@pytest.mark.parametrize("accelerating", [False, True], ids=["const_velocity", "const_accel"])
def test_rates_match_exact_oracle_also_when_sensor_frame_spins(spin_rad_s, accelerating):
    # ṡ, Υ, φ_c, γ_c after a history of 8 samples (≥ diff_window = 5), every robot with its own
    # heading; with spin the headings change by 0.01 rad between samples. Eq. (7) in the tangent
    # frame makes the spin irrelevant; differentiating body-frame positions instead would be off by
    # the spin rate in Υ (printed as the contrast).
    accel = A_LAB if accelerating else None
    worst = np.zeros(4)
    naive_err = 0.0
    for me, h0 in enumerate((0.3, -2.0, 2.5)):
        hist, _ = _run_history(me, h0, spin_rad_s, accel, 8)
        naive = SlidingDifferentiator(5, 2)
        for k, (t_us, e, ex, _) in enumerate(hist):
            assert not e.own_fix.occluded
            naive.push(t_us, np.vstack([e.centres_body[j] for j in range(3)]))
            if k < 4:
                assert e.status == "warming"
                continue
            assert e.status == "ok", e.status
            err = _rate_errors(e.state, ex)
            assert np.all(err < TOL_RATE), (me, k, err)
            assert abs(e.sigma_dot_m_s - _sigma_dot(ex)) < TOL_RATE
            assert np.abs(e.state.kin.s - ex.kin.s).max() < 1e-9
            assert abs(e.state.d_c_m - ex.d_c_m) < TOL_D and abs(e.state.kappa_1_m - ex.kappa_1_m) < TOL_KAPPA
            worst = np.maximum(worst, err)
            p_body = np.vstack([e.centres_body[j] for j in range(3)])
            kin_body = decompose(p_body, naive.slope().reshape(3, 2))
            naive_err = max(naive_err, abs(kin_body.upsilon - ex.kin.upsilon))
    print(f"\n[spin {spin_rad_s} rad/s, {'const accel' if accelerating else 'const velocity'}] worst ṡ "
          f"{worst[0]:.1e} m/s, Υ {worst[1]:.1e} rad/s, φ_c {worst[2]:.1e} rad, γ_c {worst[3]:.1e} m/s; "
          f"body-frame Υ would be off by {naive_err:.2e} rad/s")
    if spin_rad_s:
        assert naive_err > 0.4                     # the contrast: the spin shows up undiluted


# ====================================================================== Algorithm 2 sign

def test_solve_sigma_dot_two_roots_forward_root_first_hand_numbers():
    # κ = 0 so b = (1, 0): |(q̇x + σ̇, q̇y)| = γ → σ̇ = −q̇x ± √(γ² − q̇y²).
    # True σ̇ = 1, q̇ = (−0.2, 0.3): w = (0.8, 0.3), γ² = 0.73 → roots 0.2 ± 0.8 = 1.0, −0.6.
    roots = solve_sigma_dot(np.array([-0.2, 0.3]), np.array([0.0, -2.0]), 0.0, np.sqrt(0.73))
    assert len(roots) == 2
    (sd1, sens1), (sd2, sens2) = roots
    assert sd1 == pytest.approx(1.0, abs=1e-12) and sd2 == pytest.approx(-0.6, abs=1e-12)
    assert sens1 == pytest.approx(0.8 / np.sqrt(0.73)) and sens2 == pytest.approx(0.8 / np.sqrt(0.73))
    # moving backward along the track: q̇ = (−1.8, 0.3), w = (−0.8, 0.3): roots 2.6, 1.0 — the true
    # σ̇ = 1 is now the SECOND root
    roots = solve_sigma_dot(np.array([-1.8, 0.3]), np.array([0.0, -2.0]), 0.0, np.sqrt(0.73))
    assert [r[0] for r in roots] == pytest.approx([2.6, 1.0], abs=1e-12)


def test_solve_sigma_dot_with_curvature_both_roots_satisfy_speedometer():
    kappa, q, sd_true = 0.4, np.array([0.3, -2.0]), 0.55
    b = np.array([1.0 - kappa * q[1], kappa * q[0]])           # (1.8, 0.12)
    w = np.array([0.9, -0.25])
    roots = solve_sigma_dot(w - sd_true * b, q, kappa, float(np.hypot(*w)))
    assert roots[0][0] > roots[1][0]
    assert min(abs(r[0] - sd_true) for r in roots) < 1e-12
    for sd, _ in roots:
        assert np.hypot(*(w - sd_true * b + sd * b)) == pytest.approx(np.hypot(*w), abs=1e-12)


def test_solve_sigma_dot_without_real_root_returns_closest_approach_with_zero_sensitivity():
    # κ = 0, q̇ = (0, 0.5), reading 0.3 < |q̇y|: no σ̇ reaches it; closest approach σ̇ = −q̇x = 0
    roots = solve_sigma_dot(np.array([0.0, 0.5]), np.zeros(2), 0.0, 0.3)
    assert roots == [(0.0, 0.0)]


def test_along_track_filter_seeds_with_first_root_then_takes_root_nearest_prediction():
    f = AlongTrackFilter(speed_sigma=0.1, accel_sigma=1.0)           # r0 = 0.01, q = 1
    assert f.step(0, 0.0, [(1.0, 1.0), (-0.6, 1.0)]) == 1.0           # seed: the forward root, p = 0.01
    # 0.1 s later, no drift: prediction 1.0, p = 0.01 + 0.1 = 0.11; 1.2 is nearest (not 2.6);
    # gain 0.11 / 0.12 → u = 1 + (11/12)·0.2
    u = f.step(100_000, 0.0, [(2.6, 1.0), (1.2, 1.0)])
    assert u == pytest.approx(1.0 + 11.0 / 12.0 * 0.2, abs=1e-12)
    assert f.p == pytest.approx(0.11 / 12.0, abs=1e-12)
    # drift 2 m/s² over 0.1 s: prediction u + 0.2; a root with infinite variance (robot moving across
    # the track) is no measurement: the filter coasts on the prediction
    u2 = f.step(200_000, 2.0, [(u + 0.2 + 0.05, np.inf)])
    assert u2 == pytest.approx(u + 0.2, abs=1e-12)


def test_robot_moving_backward_after_initialisation_still_estimated_right():
    # Robot 2 (the estimating robot) starts moving forward along the track (−y) at 0.5 m/s, brakes at
    # 4 m/s² and moves backward from t = 0.125 s while the COM keeps a constant velocity (the others
    # accelerate forward at 2 m/s²). At initialisation (t = 80 ms) the first root is right and seeds
    # the filter; later the true σ̇ is the second root, and the filter must follow it.
    # Tolerance 6e-3 (m/s, rad/s, rad): at 4 m/s² the compensation's neglected frame rotation is
    # |f|·W·Δt·κσ̇·Δt ≈ 4·0.1·0.3·0.02 ≈ 2e-3 m/s on q̇, and around the reversal (t ≈ 0.125 s) robot 2
    # moves across the track, its speed says nothing about σ̇ and the filter coasts; measured worst
    # γ_c 3.8e-3 m/s (= b_x ≈ 2.5 × the σ̇ error), σ̇ 1.3e-3. Taking the first root instead is off by
    # > 0.5 m/s, a hundred times the tolerance.
    TOL_BACKWARD = 6e-3
    v0 = np.array([(0.1, -1.2), (-0.1, -1.3), (0.3, -0.5)])
    accel = np.array([(0.0, -2.0), (0.0, -2.0), (0.0, 4.0)])
    me = 2
    hist, _ = _run_history(me, 1.0, 0.5, accel, 16, v0=v0)
    n_backward = 0
    worst = np.zeros(4)
    worst_sd = 0.0
    first_root_err = 0.0
    for k, (t_us, e, ex, _) in enumerate(hist):
        if k < 4:
            continue
        assert e.status == "ok"
        sd_true = _sigma_dot(ex)
        q, w = ex.positions_m[me], ex.velocities_m_s[me]
        b = np.array([1.0 - ex.kappa_1_m * q[1], ex.kappa_1_m * q[0]])
        roots = solve_sigma_dot(w - sd_true * b, q, ex.kappa_1_m, float(np.hypot(*w)))
        backward = w @ b < 0.0
        if k == 4:
            assert not backward and abs(roots[0][0] - sd_true) < 1e-9
        if backward:
            n_backward += 1
            assert abs(roots[1][0] - sd_true) < 1e-9
            first_root_err = max(first_root_err, abs(roots[0][0] - sd_true))
        err = _rate_errors(e.state, ex)
        worst = np.maximum(worst, err)
        worst_sd = max(worst_sd, abs(e.sigma_dot_m_s - sd_true))
        assert abs(e.sigma_dot_m_s - sd_true) < TOL_BACKWARD, (k, e.sigma_dot_m_s, sd_true)
        assert np.all(err < TOL_BACKWARD), (k, err)
    print(f"\n[robot moving backward] {n_backward} backward samples; worst σ̇ {worst_sd:.1e} m/s, ṡ "
          f"{worst[0]:.1e}, Υ {worst[1]:.1e}, φ_c {worst[2]:.1e}, γ_c {worst[3]:.1e}; the first root "
          f"would be off by up to {first_root_err:.2f} m/s")
    assert n_backward >= 6
    assert first_root_err > 0.5


# ====================================================================== Algorithm 1 peer step

def _message(fields: dict, sender: int, recipient: int, t_us: int) -> PeerCandidate:
    """What agent.node builds from a peer's published fields for this recipient."""
    return PeerCandidate(robot_id=sender, t_us=t_us, valid=fields["valid"], occluded=fields["occluded"],
                         d_min_m=fields["d_min_m"], range_m=fields["range_m"],
                         beta_rad=fields["beta_rad"][recipient], normal_rad=fields["normal_rad"][recipient],
                         curvature_1_m=fields["curvature_1_m"])


def _one_shot(r_lab, me, heading, t_us=0, peers=None):
    est = FormationEstimator(EstimatorConfig(me, 3, radius_m=RADIUS_M, direction=DIRECTION))
    return est, _update(est, t_us, _scan(r_lab, me, heading), 1.0, peers)


HEADINGS = (0.4, -2.2, 1.9)


def test_peer_candidate_reconstructs_own_fix_in_receiver_frame_with_other_headings():
    # Receiver 0 and senders 1, 2, all with different headings. Both fixes are within 1e-3 Δ / 2e-4 rad
    # / 5e-3 1/m of the truth, so they agree within twice that; the reconstruction itself (sender's
    # centre as seen by the receiver, exact) adds only round-off.
    est0, e0 = _one_shot(R0, 0, HEADINGS[0])
    truth_pt, _, truth_n, truth_k = ELL.closest(R0.mean(axis=0))
    pt_body = _rot(-HEADINGS[0]) @ (truth_pt - R0[0])
    n_body = _rot(-HEADINGS[0]) @ truth_n
    spacing = float(np.hypot(*e0.own_fix.point_m)) * 2 * np.pi / 360
    for k in (1, 2):
        est_k, e_k = _one_shot(R0, k, HEADINGS[k])
        assert not e_k.own_fix.occluded
        fields = est_k.peer_fields(e_k)
        assert fields["valid"] and set(fields["beta_rad"]) == {0, 1, 2} - {k}
        (cand,) = est0._peer_candidates(0, e0.centres_body, e0.com_body, {k: _message(fields, k, 0, 0)})
        assert cand.source == k and not cand.occluded
        assert cand.d_min_m == pytest.approx(e_k.own_fix.distance_m, abs=1e-4)  # re-measured from 0's COM
        e_pt = float(np.hypot(*(cand.point_m - e0.own_fix.point_m)))
        e_n = _angle_between(cand.normal, e0.own_fix.normal)
        e_k_ = abs(cand.curvature_1_m - e0.own_fix.curvature_1_m)
        t_pt = float(np.hypot(*(cand.point_m - pt_body)))
        t_n = _angle_between(cand.normal, n_body)
        print(f"\n[peer {k} → 0] vs own fix: point {e_pt:.1e} m ({e_pt / spacing:.1e} Δ), normal {e_n:.1e} "
              f"rad, κ {e_k_:.1e}; vs truth: point {t_pt:.1e} m, normal {t_n:.1e} rad")
        assert e_pt < 2e-3 * spacing and e_n < 2 * TOL_ANGLE and e_k_ < 2 * TOL_KAPPA
        assert t_pt < 1e-3 * spacing and t_n < TOL_ANGLE and abs(cand.curvature_1_m - truth_k) < TOL_KAPPA


def _occluded_setup():
    """Receiver 0 of R_OCC (own fix occluded) and the fresh messages of peers 1 and 2 at t = 0."""
    msgs = {}
    for k in (1, 2):
        est_k, e_k = _one_shot(R_OCC, k, HEADINGS[k])
        assert not e_k.own_fix.occluded
        msgs[k] = _message(est_k.peer_fields(e_k), k, 0, 0)
    return msgs


def test_occluded_own_fix_replaced_by_fresh_unoccluded_peer():
    msgs = _occluded_setup()
    _, alone = _one_shot(R_OCC, 0, HEADINGS[0])
    assert alone.own_fix.occluded and alone.source == 0
    _, e = _one_shot(R_OCC, 0, HEADINGS[0], t_us=DT_US, peers=msgs)
    best = min(msgs, key=lambda k: msgs[k].d_min_m)
    assert e.source == best
    _, axes_lab, _ = _exact_frame(R_OCC)
    truth = _rot(-HEADINGS[0]) @ axes_lab[:, 0]
    err_peer = _angle_between(e.axes_body[:, 0], truth)
    err_own = _angle_between(alone.axes_body[:, 0], truth)
    print(f"\n[occluded own fix] x_o error own (occluded) {err_own:.1e} rad, via peer {best} {err_peer:.1e} rad")
    assert err_peer < TOL_ANGLE


def test_occluded_own_fix_kept_when_all_peers_occluded_or_invalid():
    msgs = _occluded_setup()
    peers = {1: dataclasses.replace(msgs[1], occluded=True), 2: dataclasses.replace(msgs[2], valid=False)}
    _, e = _one_shot(R_OCC, 0, HEADINGS[0], t_us=DT_US, peers=peers)
    assert e.source == 0


@pytest.mark.parametrize("age_us, used", [(200_000, True), (200_001, False)])
def test_stale_peer_older_than_timeout_is_ignored(age_us, used):
    msgs = _occluded_setup()
    now = 1_000_000
    peers = {k: dataclasses.replace(m, t_us=now - age_us) for k, m in msgs.items()}
    est, e = _one_shot(R_OCC, 0, HEADINGS[0], t_us=now, peers=peers)
    assert e.own_fix.occluded
    assert (e.source != 0) == used
    assert len(est._peer_candidates(now, e.centres_body, e.com_body, peers)) == (2 if used else 0)


def test_fresh_unoccluded_own_fix_never_replaced_even_by_smaller_peer_d_min():
    est_1, e_1 = _one_shot(R0, 1, HEADINGS[1])
    msg = _message(est_1.peer_fields(e_1), 1, 0, DT_US)
    better = dataclasses.replace(msg, d_min_m=msg.d_min_m - 0.5)        # fresh, unoccluded, closer
    _, e = _one_shot(R0, 0, HEADINGS[0], t_us=DT_US, peers={1: better})
    assert not e.own_fix.occluded
    assert e.source == 0


def test_peer_fields_invalid_without_fix():
    est = FormationEstimator(EstimatorConfig(0, 3))
    f = est.peer_fields(Estimate(0, "none"))
    assert f["valid"] is False and f["beta_rad"] == {} and f["occluded"] is True


# ====================================================================== SlidingDifferentiator

T5 = [0, 20_000, 40_000, 60_000, 80_000]


def test_window_shorter_than_order_plus_two_rejected():
    with pytest.raises(ValueError, match="diff_window"):
        SlidingDifferentiator(3, 2)
    SlidingDifferentiator(4, 2)


def test_quadratic_signal_exact_slope_with_order_two_and_centre_lag_with_order_one():
    # y = 1 + 2t + 3t² (and −y): slope at t = 80 ms is 2 + 6·0.08 = 2.48. A least-squares line over
    # symmetric samples has the slope at the window centre, 2 + 6·0.04 = 2.24: a lag of 0.24.
    d2, d1 = SlidingDifferentiator(5, 2), SlidingDifferentiator(5, 1)
    for t_us in T5:
        t = t_us * 1e-6
        y = 1 + 2 * t + 3 * t * t
        for d in (d2, d1):
            assert not d.ready
            d.push(t_us, np.array([y, -y]))
    assert d2.ready and d1.ready
    assert d2.slope() == pytest.approx([2.48, -2.48], abs=1e-10)
    assert d1.slope() == pytest.approx([2.24, -2.24], abs=1e-10)


def _kinked(t_s, v0, a, t_step_s):
    """Position under acceleration 0 before t_step_s and a from then on; and its true velocity."""
    tau = np.maximum(t_s - t_step_s, 0.0)
    return v0 * t_s + 0.5 * a * tau * tau, v0 + a * tau


def test_acceleration_step_inside_window_exact_with_recorded_input_lags_without():
    # Step from 0 to a = (10, −4) m/s² at 50 ms, between samples 2 and 3 of the window. True velocity
    # at 80 ms: v0 + a·0.03 = (1.3, 0.38).
    v0, a = np.array([1.0, 0.5]), np.array([10.0, -4.0])
    plain, comp = SlidingDifferentiator(5, 2), SlidingDifferentiator(5, 2)
    comp.record_input(0, np.zeros(2))
    comp.record_input(50_000, a)
    for t_us in T5:
        y, _ = _kinked(t_us * 1e-6, v0, a, 0.05)
        plain.push(t_us, y)
        comp.push(t_us, y)
    _, v_true = _kinked(0.08, v0, a, 0.05)
    assert v_true == pytest.approx([1.3, 0.38])
    e_plain = float(np.abs(plain.slope() - v_true).max())
    e_comp = float(np.abs(comp.slope() - v_true).max())
    print(f"\n[acceleration step inside window] slope error uncompensated {e_plain:.3e} m/s, "
          f"with record_input {e_comp:.1e} m/s")
    assert e_comp < 1e-10
    assert e_plain > 0.05


def test_constant_input_removes_order_one_lag():
    # Order 1 under a = 10 m/s² lags by a·(W−1)/2·Δt = 0.4 m/s; the recorded input removes it.
    a = np.array([10.0])
    plain, comp = SlidingDifferentiator(5, 1), SlidingDifferentiator(5, 1)
    comp.record_input(-1_000_000, a)                 # held since before the window
    for t_us in T5:
        t = t_us * 1e-6
        y = np.array([0.3 + 1.0 * t + 0.5 * a[0] * t * t])
        plain.push(t_us, y)
        comp.push(t_us, y)
    assert plain.slope()[0] == pytest.approx(1.8 - 0.4, abs=1e-10)
    assert comp.slope()[0] == pytest.approx(1.8, abs=1e-10)


# ====================================================================== statuses

def test_robots_missing_when_a_robot_is_not_in_the_scan():
    est = FormationEstimator(EstimatorConfig(0, 3, radius_m=RADIUS_M))
    scan = _scan(R0, 0, 0.3, robots={1: R0[1]})                   # robot 2 not in the scan
    e = _update(est, 0, scan, 1.0)
    assert e.status == "robots_missing" and e.state is None
    assert sorted(e.centres_body) == [0, 1]


@pytest.mark.parametrize("window", [3, 5])
def test_warming_for_first_window_minus_one_samples(window):
    cfg = EstimatorConfig(1, 3, radius_m=RADIUS_M, direction=DIRECTION, diff_window=window,
                          diff_order=1 if window == 3 else 2)
    hist, _ = _run_history(1, 0.5, 0.0, None, window + 1, cfg=cfg)
    statuses = [e.status for _, e, _, _ in hist]
    assert statuses == ["warming"] * (window - 1) + ["ok", "ok"]
    for _, e, _, _ in hist[: window - 1]:
        assert e.state is None and e.axes_body is not None and e.source == 1


def test_no_speed_when_warm_but_speedometer_silent():
    est = FormationEstimator(EstimatorConfig(0, 3, radius_m=RADIUS_M))
    scan = _scan(R0, 0, 0.3)
    for k in range(4):
        _update(est, k * DT_US, scan, 0.0)
    e = _update(est, 4 * DT_US, scan, None)
    assert e.status == "no_speed" and e.state is None


def test_gap_longer_than_max_gap_restarts_warmup():
    est = FormationEstimator(EstimatorConfig(0, 3, radius_m=RADIUS_M))
    scan = _scan(R0, 0, 0.3)
    for k in range(5):
        e = _update(est, k * DT_US, scan, 0.0)
    assert e.status == "ok"
    t = 4 * DT_US + est.cfg.max_gap_us + 1
    assert _update(est, t, scan, 0.0).status == "warming"


def test_robots_missing_when_a_robot_is_missing_but_a_stray_label_is_seen():
    est = FormationEstimator(EstimatorConfig(0, 3, radius_m=RADIUS_M))
    scan = _scan(R0, 0, 0.3, robots={1: R0[1], 5: R0[2]})      # robot 2's disc carries label 5
    e = _update(est, 0, scan, 1.0)
    assert e.status == "robots_missing" and e.state is None


def test_own_distance_on_demand_matches_exact_distance_of_robot_to_boundary():
    # Algorithm 2's d_i, telemetry only: the robot's own closest point (query = body origin).
    hist, _ = _run_history(2, 0.7, 0.0, None, 1)
    _, e, _, _ = hist[0]
    _, d_true, _, _ = ELL.closest(R0[2])
    assert abs(e.own_distance_m() - d_true) < TOL_D
    assert np.isnan(Estimate(0, "none").own_distance_m())
