"""agent.perception against an exact ray caster (tests/synthetic_scan.py) and analytic curves.

Run with ``-s`` to see the measured errors. Error scale: the ray spacing at the closest point,
Δ = range × 2π/360 (1.7 cm at 1 m, 6.5 cm at 3.7 m); the default fit window is ±6 Δ.
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(__file__))))

from synthetic_scan import Scan, cast_scan, ellipse, exact_closest, polar, to_body  # noqa: E402
from reference import perception as reference  # noqa: E402  (the numpy twins of the compiled loops)

from agent import kernels, perception as P  # noqa: E402

from agent.perception import (  # noqa: E402
    BoundaryFix,
    closest_boundary_point,
    locate_robots,
    own_closest_point,
    scan_points,
)

RADIUS_M = 0.1
ELLIPSE = ellipse(10.0, 5.0)
ELLIPSE_POLY = ELLIPSE.polyline(20_000)
TREFOIL = polar(6.0, 1.5, 3)               # r(θ) = 6 + 1.5 cos 3θ: concave bays at θ = π/3 + k 2π/3
TREFOIL_POLY = TREFOIL.polyline(30_000)

# Equilateral formation of side 1 m (s = (1, 1, π/3)) about its COM.
TRIANGLE = np.array([[-0.5, -np.sqrt(3) / 6], [0.5, -np.sqrt(3) / 6], [0.0, np.sqrt(3) / 3]])


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _points(scan: Scan) -> np.ndarray:
    return scan_points(scan.ranges_m, scan.labels, scan.angle_min_rad, scan.angle_increment_rad)[0]


def _errors(fix: BoundaryFix, truth, sensor_lab, heading) -> tuple[float, float, float, float]:
    """(point error m, distance error m, normal angle error rad, curvature error 1/m)."""
    p_true = to_body(truth.point_m - sensor_lab, heading)
    n_true = to_body(truth.normal, heading)
    e_p = float(np.hypot(*(fix.point_m - p_true)))
    e_d = abs(fix.distance_m - truth.distance_m)
    e_n = float(np.arccos(np.clip(fix.normal @ n_true, -1.0, 1.0)))
    e_k = abs(fix.curvature_1_m - truth.curvature_1_m)
    return e_p, e_d, e_n, e_k


def _formation_fixes(curve, poly, com_lab, rot, rng, noise_m=0.0):
    """For each robot of a triangle about com_lab: its fix of the COM's and of its own closest point.

    Yields (fix, truth, sensor_lab, heading, spacing_m, which) with the COM estimated from
    locate_robots (Algorithm 1, steps 1–2), all in the robot's body frame.
    """
    pos = com_lab + TRIANGLE @ _rot(rot).T
    for i in range(3):
        heading = rng.uniform(-np.pi, np.pi)
        others = {j: pos[j] for j in range(3) if j != i}
        scan = cast_scan(pos[i], poly, others, heading_rad=heading, noise_m=noise_m, rng=rng)
        pts = _points(scan)
        centres = locate_robots(scan.ranges_m, scan.labels, scan.angle_min_rad,
                                scan.angle_increment_rad, RADIUS_M)
        assert sorted(centres) == sorted(others)
        com_body = sum(centres.values()) / 3.0          # own position is the origin
        for which, q_lab, q_body in (("com", com_lab, com_body), ("own", pos[i], np.zeros(2))):
            fix = closest_boundary_point(pts, scan.labels, q_body, range_noise_m=noise_m)
            assert fix is not None
            truth = exact_closest(curve, q_lab)
            spacing = float(np.hypot(*fix.point_m)) * scan.angle_increment_rad
            yield fix, truth, pos[i], heading, spacing, which


# ------------------------------------------------------------------------- ellipse, noise-free

# COM positions: near the end of the major axis (κ = −0.4) and near the minor axis (κ = −0.05),
# d_c from 1.3 to 3.7 m.
ELLIPSE_COMS = [(-11.3, 0.0), (-12.5, 0.4), (-13.67, 0.0), (-11.5, 1.5),
                (0.5, 6.3), (-1.0, 7.5), (0.0, 8.7), (7.0, 5.5)]


def test_ellipse_formation_closest_point_normal_curvature_noise_free():
    # Tolerances. Noise-free, the only errors are the polyline's chord sag (~1e-7 m) and the
    # polynomial model error over the ±6 Δ window: a cubic leaves the x⁴ term, which biases
    # y'' by ~ (6/7) h² y'''' — for R = 2.5 m and h = 6 Δ ≈ 0.4 m that is ~1e-3 1/m on κ.
    # Measured worst (non-occluded): point 3.4e-4 Δ, distance 6.3e-6 m, normal 6.7e-6 rad,
    # κ 6.7e-4 1/m. Tolerances: point and distance 1e-3 Δ (≤ 65 µm at 3.7 m), normal
    # 2e-4 rad, κ 5e-3 1/m (~1 % of the tightest |κ| = 0.4).
    # Fixes flagged occluded (a formation mate hides the closest point) are excluded here; see
    # the occlusion tests.
    rng = np.random.default_rng(2)
    worst = np.zeros(4)
    n_occ = n_ok = 0
    for k, com in enumerate(ELLIPSE_COMS):
        for fix, truth, s_lab, h, spacing, which in _formation_fixes(
                ELLIPSE, ELLIPSE_POLY, np.array(com), rng.uniform(0, 2 * np.pi), rng):
            if fix.occluded:
                n_occ += 1
                continue
            n_ok += 1
            e_p, e_d, e_n, e_k = _errors(fix, truth, s_lab, h)
            assert fix.curvature_1_m < 0.0            # convex obstacle seen from outside
            assert e_p < 1e-3 * spacing, (com, which, e_p, spacing)
            assert e_d < 1e-3 * spacing, (com, which, e_d)
            assert e_n < 2e-4, (com, which, e_n)
            assert e_k < 5e-3, (com, which, e_k, truth.curvature_1_m)
            worst = np.maximum(worst, [e_p / spacing, e_d, e_n, e_k])
    print(f"\n[ellipse noise-free] {n_ok} fixes ({n_occ} occluded skipped): worst point "
          f"{worst[0]:.2e} Δ, distance {worst[1]:.2e} m, normal {worst[2]:.2e} rad, "
          f"curvature {worst[3]:.2e} 1/m")
    assert n_ok >= 40


def test_ellipse_formation_with_range_noise_degrades_gracefully():
    # σ = 1 cm, comparable to Δ. With range_noise_m given, the window is widened until the slope
    # std is ~0.01 rad and the fit is quadratic. Measured (non-occluded): RMS distance 3.9 mm,
    # normal 7.8e-3 rad, κ 0.11 1/m; worst distance 1.0 cm, normal 0.023 rad, κ 0.27 1/m.
    # Tolerances on every fix: distance 1.5 σ, normal 0.05 rad, curvature 0.5 1/m; RMS normal
    # < 0.02 rad. The tangential position of the point is weak (∝ slope error × d: RMS 2 cm).
    sigma = 0.01
    rng = np.random.default_rng(5)
    errs = []
    for com in ELLIPSE_COMS:
        for fix, truth, s_lab, h, spacing, which in _formation_fixes(
                ELLIPSE, ELLIPSE_POLY, np.array(com), rng.uniform(0, 2 * np.pi), rng, sigma):
            if fix.occluded:
                continue
            e = _errors(fix, truth, s_lab, h)
            assert e[1] < 1.5 * sigma, (com, which, e)
            assert e[2] < 0.05, (com, which, e)
            assert e[3] < 0.5, (com, which, e)
            errs.append(e)
    errs = np.array(errs)
    rms = np.sqrt(np.mean(errs**2, axis=0))
    print(f"\n[ellipse σ={sigma} m] {len(errs)} fixes: RMS point {rms[0]:.2e} m, distance "
          f"{rms[1]:.2e} m, normal {rms[2]:.2e} rad, curvature {rms[3]:.2e} 1/m; worst distance "
          f"{errs[:, 1].max():.2e} m, normal {errs[:, 2].max():.2e} rad, curvature {errs[:, 3].max():.2e}")
    assert rms[2] < 0.02


# ------------------------------------------------------------------------- non-convex

@pytest.mark.parametrize("d_m, offset_rad", [(1.0, 0.0), (1.5, 0.05), (0.8, -0.08)])
def test_closest_point_in_concave_bay_has_positive_curvature(d_m, offset_rad):
    # Bay of the trefoil at θ = π/3: r = 4.5 m, κ = +0.444 1/m (radius of curvature 2.25 m > d);
    # off the bay's axis κ drops to ~0.25 but stays positive.
    # Same model-error argument as the ellipse: tolerances point 1e-3 Δ, normal 2e-4 rad, κ 5e-3.
    theta = np.pi / 3 + offset_rad
    bay = TREFOIL.p(np.array([theta]))[0]
    sensor = bay + d_m * bay / np.hypot(*bay)
    heading = 0.3 + 7 * d_m
    scan = cast_scan(sensor, TREFOIL_POLY, heading_rad=heading)
    fix = own_closest_point(_points(scan), scan.labels)
    truth = exact_closest(TREFOIL, sensor)
    assert truth.curvature_1_m > 0.1
    assert fix is not None and not fix.occluded
    spacing = truth.distance_m * scan.angle_increment_rad
    e_p, e_d, e_n, e_k = _errors(fix, truth, sensor, heading)
    print(f"\n[trefoil bay d={d_m}] κ true {truth.curvature_1_m:+.5f} got {fix.curvature_1_m:+.5f}; "
          f"point {e_p:.2e} m ({e_p / spacing:.1e} Δ), normal {e_n:.2e} rad, κ {e_k:.2e} 1/m")
    assert fix.curvature_1_m > 0.0
    assert e_p < 1e-3 * spacing and e_d < 1e-3 * spacing
    assert e_n < 2e-4
    assert e_k < 5e-3


def test_closest_point_on_trefoil_lobe_is_convex():
    sensor = np.array([7.5 + 1.2, 0.3])
    scan = cast_scan(sensor, TREFOIL_POLY, heading_rad=-1.0)
    fix = own_closest_point(_points(scan), scan.labels)
    truth = exact_closest(TREFOIL, sensor)
    assert fix.curvature_1_m < 0.0 and truth.curvature_1_m < 0.0
    assert abs(fix.curvature_1_m - truth.curvature_1_m) < 5e-3


# ------------------------------------------------------------------------- occlusion

def test_closest_point_when_robot_hides_it_is_flagged_occluded():
    sensor = np.array([-12.0, 0.0])
    robots = {4: np.array([-11.0, 0.0])}        # sits on the sensor → closest point line
    scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=2.0)
    fix = own_closest_point(_points(scan), scan.labels)
    assert fix is not None
    assert fix.occluded
    assert scan.labels[fix.ray_index] == -2
    # Robot hits are never boundary: the robot is 0.9 m away, the boundary ~2 m.
    assert fix.distance_m > 1.9


def test_closest_point_when_robot_shadows_window_side_is_flagged_or_accurate():
    # A robot hides part of the fit window but not the closest point itself: either flagged, or
    # the fix is still within the noise-free tolerances.
    sensor = np.array([-12.0, 0.0])
    truth = exact_closest(ELLIPSE, sensor)
    for y in (0.06, 0.12, 0.2, 0.3, 0.5):
        scan = cast_scan(sensor, ELLIPSE_POLY, {1: np.array([-11.2, y])}, heading_rad=0.4)
        fix = own_closest_point(_points(scan), scan.labels)
        spacing = truth.distance_m * scan.angle_increment_rad
        e_p, e_d, e_n, e_k = _errors(fix, truth, sensor, 0.4)
        print(f"\n[robot at y={y}] occluded={fix.occluded} n={fix.n_points} point {e_p:.2e} m "
              f"normal {e_n:.2e} rad κ {e_k:.2e}")
        assert scan.labels[fix.ray_index] == -2
        assert fix.occluded or (e_p < 1e-3 * spacing and e_n < 2e-4 and e_k < 5e-3)
    # Far-away robot: not flagged.
    scan = cast_scan(sensor, ELLIPSE_POLY, {1: np.array([-11.2, 1.5])}, heading_rad=0.4)
    assert not own_closest_point(_points(scan), scan.labels).occluded


def test_explicit_window_is_honoured_and_wider_window_averages_noise():
    sensor = np.array([-12.0, 0.0])
    truth = exact_closest(ELLIPSE, sensor)
    rng = np.random.default_rng(9)
    e_small, e_wide = [], []
    for _ in range(20):
        scan = cast_scan(sensor, ELLIPSE_POLY, heading_rad=rng.uniform(-3, 3), noise_m=0.01, rng=rng)
        pts = _points(scan)
        small = own_closest_point(pts, scan.labels, window_m=0.3)
        wide = own_closest_point(pts, scan.labels, window_m=1.2)
        assert small.n_points < wide.n_points
        e_small.append(abs(small.distance_m - truth.distance_m))
        e_wide.append(abs(wide.distance_m - truth.distance_m))
    print(f"\n[window 0.3 vs 1.2 m, σ=1 cm] RMS distance error {np.sqrt(np.mean(np.square(e_small))):.2e}"
          f" vs {np.sqrt(np.mean(np.square(e_wide))):.2e} m")
    assert np.mean(np.square(e_wide)) < np.mean(np.square(e_small))


def test_too_few_boundary_points_returns_none():
    scan = cast_scan([-12.0, 0.0], ELLIPSE_POLY, max_range_m=30.0)
    labels = np.full_like(scan.labels, -1)
    labels[:4] = -2
    pts = _points(scan)
    assert closest_boundary_point(pts, labels, np.zeros(2)) is None
    assert own_closest_point(pts, np.zeros_like(scan.labels) + 3) is None


# ------------------------------------------------------------------------- frames and seam

def test_rotating_body_frame_rotates_fix_exactly():
    # Same scan, angle_min shifted by α: the body frame is rotated by α, so the fix must rotate
    # with it and distance/curvature stay put (to round-off).
    sensor = np.array([-12.2, 0.7])
    scan = cast_scan(sensor, ELLIPSE_POLY, {0: np.array([-11.5, 1.4])}, heading_rad=0.0)
    base = own_closest_point(_points(scan), scan.labels)
    worst = 0.0
    for alpha in (0.37, 2.0, -1.234, np.pi):
        pts = scan_points(scan.ranges_m, scan.labels, scan.angle_min_rad + alpha,
                          scan.angle_increment_rad)[0]
        fix = own_closest_point(pts, scan.labels)
        r = _rot(alpha)
        worst = max(worst, np.hypot(*(fix.point_m - r @ base.point_m)),
                    np.hypot(*(fix.normal - r @ base.normal)),
                    abs(fix.distance_m - base.distance_m), abs(fix.curvature_1_m - base.curvature_1_m))
    print(f"\n[body-frame rotation] worst change {worst:.1e}")
    assert worst < 1e-9


def test_closest_point_straddling_scan_seam_matches_unrolled_scan():
    # Roll the scan so the minimum ray lands on ray 0, 1, M−1, M−2: the window wraps the seam.
    sensor = np.array([-12.2, 0.7])
    scan = cast_scan(sensor, ELLIPSE_POLY, heading_rad=0.0)
    base = own_closest_point(_points(scan), scan.labels)
    m = scan.ranges_m.size
    for target in (0, 1, m - 1, m - 2):
        k = target - base.ray_index
        ranges, labels = np.roll(scan.ranges_m, k), np.roll(scan.labels, k)
        pts = scan_points(ranges, labels, scan.angle_min_rad - k * scan.angle_increment_rad,
                          scan.angle_increment_rad)[0]
        fix = own_closest_point(pts, labels)
        assert fix.ray_index == target
        assert fix.n_points == base.n_points
        assert np.allclose(fix.point_m, base.point_m, atol=1e-9)
        assert abs(fix.curvature_1_m - base.curvature_1_m) < 1e-9


def test_recast_with_arbitrary_sensor_heading_is_invariant_to_tolerance():
    # A different heading makes the rays hit different boundary points, so invariance holds only
    # to the noise-free tolerances (distance 1e-4 Δ here — a single fix at 2 m range —, normal
    # 2e-4 rad, κ 5e-3 1/m). Measured spread: distance 2e-8 m, κ 6.5e-6, normal 1.7e-6 rad.
    sensor = np.array([-11.8, -0.9])
    truth = exact_closest(ELLIPSE, sensor)
    spacing = truth.distance_m * 2 * np.pi / 360
    fixes = []
    for heading in (0.0, 0.1234, 1.0, 2.5, -2.9, 4e-3):
        scan = cast_scan(sensor, ELLIPSE_POLY, heading_rad=heading)
        fix = own_closest_point(_points(scan), scan.labels)
        p_lab = sensor + _rot(heading) @ fix.point_m
        fixes.append((fix.distance_m, fix.curvature_1_m, *(_rot(heading) @ fix.normal), *p_lab))
    fixes = np.array(fixes)
    spread = fixes.max(axis=0) - fixes.min(axis=0)
    print(f"\n[heading sweep] spread distance {spread[0]:.1e} m, κ {spread[1]:.1e}, "
          f"normal {np.hypot(*spread[2:4]):.1e}, point {np.hypot(*spread[4:6]):.1e} m")
    assert spread[0] < 1e-4 * spacing
    assert spread[1] < 5e-3
    assert np.hypot(*spread[2:4]) < 2e-4
    assert np.hypot(*spread[4:6]) < 1e-3 * spacing


# ------------------------------------------------------------------------- locate_robots

def test_locate_robots_exact_noise_free():
    # Robots may hide one another; a robot seen by a single ray is not exact (see the single-ray
    # test) and is skipped here. Two or more rays on a disc of known radius pin the centre.
    rng = np.random.default_rng(11)
    worst = 0.0
    n_fitted = 0
    for _ in range(20):
        heading = rng.uniform(-np.pi, np.pi)
        robots = {k: rng.uniform(-3, 3, 2) for k in range(4)}
        robots = {k: c for k, c in robots.items() if np.hypot(*c) > 0.4}
        scan = cast_scan([0.0, 0.0], np.array([[50, 50], [-50, 50], [-50, -50], [50, -50.0]]),
                         robots, heading_rad=heading)
        est = locate_robots(scan.ranges_m, scan.labels, scan.angle_min_rad,
                            scan.angle_increment_rad, RADIUS_M)
        for k, c in robots.items():
            if np.count_nonzero(scan.labels == k) >= 2:
                n_fitted += 1
                worst = max(worst, np.hypot(*(est[k] - to_body(c, heading))))
    print(f"\n[locate_robots noise-free] {n_fitted} robots, worst centre error {worst:.1e} m")
    assert n_fitted >= 50
    assert worst < 1e-9


def test_locate_robots_across_scan_seam():
    c_body = np.array([1.5, 0.02])            # bearing ~0.8°: rays M−1, 0, 1, 2 … hit it
    scan = cast_scan([0.0, 0.0], np.zeros((3, 2)) + 1e3, {7: c_body}, heading_rad=0.0)
    assert scan.labels[0] == 7 and scan.labels[-1] == 7
    est = locate_robots(scan.ranges_m, scan.labels, scan.angle_min_rad, scan.angle_increment_rad)
    assert np.hypot(*(est[7] - c_body)) < 1e-9
    # Same with the body frame rotated half a ray the other way.
    scan = cast_scan([0.0, 0.0], np.zeros((3, 2)) + 1e3, {7: c_body}, heading_rad=0.01,
                     angle_min_rad=-np.pi)
    est = locate_robots(scan.ranges_m, scan.labels, scan.angle_min_rad, scan.angle_increment_rad)
    assert np.hypot(*(est[7] - to_body(c_body, 0.01))) < 1e-9


def test_locate_robots_single_ray_hit():
    inc = 2 * np.pi / 360
    # Centre exactly on ray 10 at 20 m: one ray, estimate = range + radius along it (exact).
    c = 20.0 * np.array([np.cos(10 * inc), np.sin(10 * inc)])
    scan = cast_scan([0.0, 0.0], np.zeros((3, 2)) + 1e3, {2: c})
    assert np.count_nonzero(scan.labels == 2) == 1
    est = locate_robots(scan.ranges_m, scan.labels, 0.0, inc)
    assert np.hypot(*(est[2] - c)) < 1e-9
    # Off the ray by 0.06 m: still one ray; the error is bounded by the radius.
    c_off = c + 0.06 * np.array([-np.sin(10 * inc), np.cos(10 * inc)])
    scan = cast_scan([0.0, 0.0], np.zeros((3, 2)) + 1e3, {2: c_off})
    assert np.count_nonzero(scan.labels == 2) == 1
    est = locate_robots(scan.ranges_m, scan.labels, 0.0, inc)
    err = np.hypot(*(est[2] - c_off))
    print(f"\n[single ray, 6 cm off the ray] centre error {err:.3f} m")
    assert err < RADIUS_M


def test_locate_robots_with_range_noise_is_least_squares_accurate():
    # σ = 1 cm on each range; a robot 1–3 m away is hit by 3–12 rays. Ranges pin the centre
    # along the line of sight to ~σ/√n, but across it only through the few grazing rays, so the
    # error is of order σ: measured RMS ≈ 0.6 σ (0.85 σ with 3–4 rays, 0.5 σ with ≥ 8).
    # Tolerance: RMS < σ, worst < 4 σ.
    sigma = 0.01
    rng = np.random.default_rng(3)
    errs = []
    naive = []
    for _ in range(200):
        rng_m = rng.uniform(1.0, 3.0)
        b = rng.uniform(-np.pi, np.pi)
        c = rng_m * np.array([np.cos(b), np.sin(b)])
        scan = cast_scan([0.0, 0.0], np.zeros((3, 2)) + 1e3, {0: c}, noise_m=sigma, rng=rng)
        est = locate_robots(scan.ranges_m, scan.labels, scan.angle_min_rad,
                            scan.angle_increment_rad)
        errs.append(np.hypot(*(est[0] - c)))
        sel = scan.labels == 0
        u = np.array([np.cos(b), np.sin(b)])
        naive.append(np.hypot(*((scan.ranges_m[sel].min() + RADIUS_M) * u - c)))
    errs = np.array(errs)
    rms = float(np.sqrt(np.mean(errs**2)))
    print(f"\n[locate_robots σ={sigma} m] RMS centre error {rms * 1e3:.2f} mm, worst "
          f"{errs.max() * 1e3:.2f} mm (min-range+radius along the true bearing: RMS "
          f"{np.sqrt(np.mean(np.square(naive))) * 1e3:.2f} mm)")
    assert rms < sigma
    assert errs.max() < 4 * sigma


# -- the compiled kernels (agent/kernels.py) against the numpy reference they replaced ----------------

def test_compiled_disc_fit_matches_the_numpy_reference():
    rng = np.random.default_rng(3)
    for trial in range(40):
        rho = 0.1
        c = rng.uniform(0.3, 6.0) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        half = np.arcsin(rho / np.hypot(*c))
        b = np.arctan2(c[1], c[0]) + np.linspace(-0.9 * half, 0.9 * half, int(rng.integers(1, 12)))
        u = np.column_stack((np.cos(b), np.sin(b)))
        along, perp = u @ c, u[:, 0] * c[1] - u[:, 1] * c[0]
        r = along - np.sqrt(rho**2 - perp**2) + rng.normal(0.0, 0.002 * (trial % 2), b.size)
        ref = reference.fit_one_robot(r, u, rho)
        got = kernels.fit_disc(r, u[:, 0].copy(), u[:, 1].copy(), rho, P.CENTRE_STEP_TOL_M, P.CENTRE_REJECT_TOL_M)
        # the same steps; with noise the stop test compares costs equal to round-off, so the two may stop
        # a step apart at the optimum: within CENTRE_REJECT_TOL_M
        assert np.allclose(got, ref, atol=P.CENTRE_REJECT_TOL_M, rtol=0), (trial, got, ref)


def test_compiled_boundary_run_and_poly_solve_match_the_numpy_reference():
    rng = np.random.default_rng(4)
    m = 90
    for trial in range(40):
        b = np.arange(m) * 2 * np.pi / m
        r = 3.0 + 0.3 * np.sin(3 * b + trial)
        pts = np.column_stack((r * np.cos(b), r * np.sin(b)))
        is_b = rng.random(m) > 0.15
        jump = np.where(is_b, P.JUMP_FACTOR * r * 2 * np.pi / m * rng.uniform(0.05, 1.0, m), np.inf)
        m0 = int(rng.integers(m))
        is_b[m0] = True
        for wraps in (True, False):
            max_arc = float(rng.uniform(0.2, 5.0))
            ref = reference.contiguous_run(is_b, pts, m0, max_arc, jump, wraps)
            got = kernels.contiguous_run(is_b, pts, m0, max_arc, jump, wraps)
            assert np.array_equal(got[0], ref[0]) and np.allclose(got[1], ref[1], atol=1e-12, rtol=0)
            assert (bool(got[2]), bool(got[3])) == (ref[2], ref[3])
        coef = rng.normal(0.0, 1.0, int(rng.integers(3, 5)))
        q = rng.normal(0.0, 1.0, 2)
        scale = float(rng.uniform(0.1, 2.0))
        ref = reference.closest_on_poly(coef, scale, q, -1.5, 1.5)
        got = kernels.closest_on_poly(coef, scale, float(q[0]), float(q[1]), -1.5, 1.5)
        assert abs(got - ref) < 1e-12, (trial, got, ref)


@pytest.mark.parametrize("noise_m", [0.0, 0.01])
def test_compiled_fit_of_a_boundary_run_matches_the_numpy_reference(noise_m):
    """``kernels.fit_run`` (normal equations) against ``reference.fit_run`` (LAPACK's least squares): runs
    of convex and concave arcs and of an ellipse, seen from near and far, with and without range noise;
    windows fixed and shrinking. The point and the normal agree to 1e-9 m, κ to 1e-7 1/m, the gains
    to 1e-9 relative, the points used exactly and the half-window (shrunk by κ) to 1e-7 relative."""
    rng = np.random.default_rng(5)
    for trial in range(60):
        radius = float(rng.choice([-1, 1]) * rng.uniform(0.8, 6.0))      # < 0: seen from inside (concave)
        dist = float(rng.uniform(0.3, 2.5))
        n = int(rng.integers(9, 60))
        spacing = 2 * np.pi / 360 * dist
        s = (np.arange(n) - rng.uniform(0.3, 0.7) * n) * spacing            # arc length along the run
        if trial % 3 == 2:                                                  # a piece of an ellipse
            t = s / 2.0 + rng.uniform(0, 2 * np.pi)
            pts = np.column_stack((3.0 * np.cos(t), 1.5 * np.sin(t) + dist + 1.5))
        else:
            phi = s / radius
            pts = np.column_stack((radius * np.sin(phi), dist + radius * (1 - np.cos(phi))))
        pts = pts + rng.normal(0.0, noise_m, pts.shape) if noise_m else pts
        arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
        m0 = int(np.argmin(np.hypot(*pts.T)))
        arc = arc - arc[m0]
        q = rng.normal(0.0, 0.3, 2)
        half = float(rng.uniform(3.5, 12.0) * spacing)
        fixed = bool(trial % 2) or noise_m > 0.0
        rng_m = float(np.hypot(*pts[m0]))
        args = (pts, arc, pts[m0], rng_m, q, half, spacing, P.MIN_POINTS, noise_m, fixed)
        ref = reference.fit_run(*args)
        got = P._fit_run(*args)
        assert np.allclose(got[0], ref[0], atol=1e-9, rtol=0), (trial, got[0], ref[0])
        assert np.allclose(got[1], ref[1], atol=1e-9, rtol=0), (trial, got[1], ref[1])
        assert abs(got[2] - ref[2]) < 1e-7, (trial, got[2], ref[2])
        assert got[3] == ref[3] and abs(got[5] - ref[5]) <= 1e-7 * ref[5], (trial, got[3], ref[3], got[5], ref[5])
        assert np.allclose(got[4], ref[4], rtol=1e-9, atol=0), (trial, got[4], ref[4])


# --------------------------------------------------------------------------------------------
# Scans without labels (issue 16): segmentation from geometry, identity without the world's help
# --------------------------------------------------------------------------------------------

from agent.association import (  # noqa: E402
    LABEL_UNASSIGNED,
    Perceiver,
    XCHECK_US,
    Track,
    expand_runs,
    match_pattern,
    run_length,
)
from agent.formation import tangent_axes  # noqa: E402
from agent.perception import LABEL_GATED, segment_scan  # noqa: E402


def _segment(scan: Scan, noise_m: float = 0.0):
    return segment_scan(scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, RADIUS_M, noise_m)


def _mixed(labels: np.ndarray, cls: np.ndarray) -> int:
    """Robot returns taken for boundary plus boundary returns taken for a robot."""
    return int(np.count_nonzero((labels >= 0) & (cls == -2)) + np.count_nonzero((labels == -2) & (cls >= 0)))


def _check_discs(scan: Scan, seg, robots_lab: dict, sensor_lab, heading: float, tol_m: float) -> None:
    """Every robot seen on ≥ 3 returns gives exactly one disc, centred within ``tol_m`` of the truth, on its
    own returns (one hidden down to 1–2 returns may be gated out instead: too few to tell a disc)."""
    for k, c_lab in robots_lab.items():
        rays = scan.labels == k
        if not rays.any():
            continue
        ds = np.unique(seg.cls[rays])
        if np.count_nonzero(rays) <= 2 and ds.tolist() == [LABEL_GATED]:
            continue
        assert ds.size == 1 and ds[0] >= 0, f"robot {k}'s returns went to {ds}"
        d = int(ds[0])
        assert np.array_equal(seg.cls == d, rays), f"disc {d} does not hold exactly robot {k}'s returns"
        truth = to_body(np.asarray(c_lab) - np.asarray(sensor_lab), heading)
        assert np.hypot(*(seg.centres_m[d] - truth)) < tol_m


def test_segmentation_disc_in_front_of_the_closest_boundary_point():
    sensor = np.array([-11.0, 0.0])                    # 1 m from the ellipse's vertex at (-10, 0)
    robots = {1: np.array([-10.5, 0.0]), 2: np.array([-11.6, 0.9])}
    for heading in (0.0, 0.7, 2.9):
        scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=heading, radius_m=RADIUS_M)
        seg = _segment(scan)
        assert _mixed(scan.labels, seg.cls) == 0
        _check_discs(scan, seg, robots, sensor, heading, 1e-6)
        lab = np.where(seg.cls >= 0, 1, np.where(seg.cls == -2, -2, LABEL_GATED))
        fix = own_closest_point(_points(scan), lab)
        ref = own_closest_point(_points(scan), scan.labels)
        assert fix.occluded and ref.occluded            # the disc hides the closest point, either way
        assert np.hypot(*(fix.point_m - ref.point_m)) < 1e-9


def test_segmentation_two_discs_that_merge_in_range():
    """Discs touching (centres 2.05 radii apart), nearly in line with the sensor: one hides part of the
    other and the range jump between them is well under a breakpoint's."""
    sensor = np.array([-13.0, 0.0])
    for ang in (0.4, 0.6, 0.9):
        a = sensor + np.array([1.0, 0.0])
        b = a + 0.205 * np.array([np.cos(ang), np.sin(ang)])
        robots = {1: a, 2: b}
        scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=0.3, radius_m=RADIUS_M)
        assert 3 <= np.count_nonzero(scan.labels == 2) < 11       # partly hidden
        seg = _segment(scan)
        assert _mixed(scan.labels, seg.cls) == 0
        _check_discs(scan, seg, robots, sensor, 0.3, 1e-6)


def test_segmentation_touching_discs_side_by_side():
    sensor = np.array([-13.0, 0.0])
    robots = {1: np.array([-12.0, -0.101]), 2: np.array([-12.0, 0.101])}
    scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=-1.1, radius_m=RADIUS_M)
    seg = _segment(scan)
    assert _mixed(scan.labels, seg.cls) == 0
    _check_discs(scan, seg, robots, sensor, -1.1, 1e-6)


def test_segmentation_grazing_ray_is_never_boundary():
    """A ray passes 10 µm inside a disc's edge: its return is the disc's (a grazing hit), never boundary."""
    sensor = np.array([-13.0, 0.0])
    inc = 2 * np.pi / 360
    dist = 1.2
    th_ray = 20 * inc
    th_c = th_ray - np.arcsin((RADIUS_M - 1e-5) / dist)
    robots = {1: sensor + dist * np.array([np.cos(th_c), np.sin(th_c)])}
    scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=0.0, radius_m=RADIUS_M)
    assert scan.labels[20] == 1                          # the grazing ray does hit the disc
    seg = _segment(scan)
    assert seg.cls[20] != -2 and _mixed(scan.labels, seg.cls) == 0
    _check_discs(scan, seg, robots, sensor, 0.0, 1e-6)


def test_segmentation_disc_close_to_the_boundary_along_the_line_of_sight():
    """A robot 5 cm off the boundary, seen obliquely: the boundary behind it is only just farther."""
    sensor = np.array([-10.0, 2.4])                      # near the ellipse, looking along it
    p = ELLIPSE.p(np.array([np.pi * 0.93]))[0]
    n = p / np.hypot(*p)
    robots = {1: p - 0.15 * np.array([n[0] * 0.25, n[1] * 4.0]) / np.hypot(n[0] * 0.25, n[1] * 4.0)}
    gap = np.min(np.hypot(*(ELLIPSE_POLY - robots[1]).T)) - RADIUS_M
    assert 0.0 < gap < 0.08
    scan = cast_scan(sensor, ELLIPSE_POLY, robots, heading_rad=0.4, radius_m=RADIUS_M)
    seg = _segment(scan)
    assert _mixed(scan.labels, seg.cls) == 0
    _check_discs(scan, seg, robots, sensor, 0.4, 1e-6)


@pytest.mark.parametrize("noise_m", [0.01, 0.03])
def test_segmentation_with_range_noise_never_mixes_returns(noise_m):
    """Random triangles and squares of 0.6–2 m near the ellipse, σ = 1 and 3 cm: robot and boundary
    returns are never mixed (at 3 cm some discs are gated out instead: counted, not fed to a fit)."""
    rng = np.random.default_rng(5)
    found = total = 0
    for _ in range(40):
        side = rng.uniform(0.6, 2.0)
        n = int(rng.choice([3, 4]))
        ang = rng.uniform(0, 2 * np.pi) + np.arange(n) * 2 * np.pi / n
        com = np.array([-11.0 - side - rng.uniform(0.2, 1.0), rng.uniform(-1.0, 1.0)])
        pos = com + side / np.sqrt(3) * np.column_stack((np.cos(ang), np.sin(ang)))
        for me in range(n):
            others = {k: pos[k] for k in range(n) if k != me}
            scan = cast_scan(pos[me], ELLIPSE_POLY, others, heading_rad=rng.uniform(-3, 3), radius_m=RADIUS_M,
                             noise_m=noise_m, rng=rng)
            seg = _segment(scan, noise_m)
            assert _mixed(scan.labels, seg.cls) == 0
            for k in others:
                total += 1
                found += int(np.any(seg.cls[scan.labels == k] >= 0))
    print(f"σ = {noise_m} m: {found} of {total} discs found")
    assert found >= (0.97 if noise_m <= 0.01 else 0.8) * total


# -- identity ------------------------------------------------------------------------------------

def _regular(n: int, radius: float, rot: float = 0.0) -> np.ndarray:
    a = rot + np.arange(n) * 2 * np.pi / n
    return radius * np.column_stack((np.cos(a), np.sin(a)))


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_pattern_match_of_symmetric_formations_never_swaps(n):
    """Triangle, square4, hexagon6, ring10: every robot matches the vectors to its peers (given in a frame
    turned by an unknown angle) to its discs; anchored at itself, the symmetric shape has one answer."""
    rng = np.random.default_rng(n)
    pos = _regular(n, 1.0 if n < 10 else 1.6)
    for me in range(n):
        for _ in range(5):
            frame = rng.uniform(-np.pi, np.pi)            # the tangent frame's angle to the body frame
            peers = [k for k in range(n) if k != me]
            order = rng.permutation(len(peers))           # discs come in scan order, not id order
            discs = np.array([pos[peers[i]] - pos[me] for i in order]) + rng.normal(0, 0.01, (n - 1, 2))
            ref = np.array([pos[k] - pos[me] for k in peers]) @ _rot(frame).T
            m = match_pattern(discs, ref, 0.3, 0.04)
            assert m is not None
            for j, d in m[0].items():
                assert peers[order[d]] == peers[j], "identity swapped"


def test_pattern_match_symmetric_about_me_is_ambiguous():
    """Me in the middle of a line of three: turning by π maps the pattern onto itself; nothing is assigned."""
    discs = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert match_pattern(discs, np.array([[0.0, 1.0], [0.0, -1.0]]), 0.3, 0.04) is None


class _Formation:
    """Robots on a circle about a COM that moves and turns; scans of robot ``me`` (test helper)."""

    def __init__(self, n, radius, com=(-12.5, 0.0), heading=0.4):
        self.n, self.radius, self.com, self.heading = n, radius, np.array(com, float), heading
        self.turn = 0.0

    def positions(self):
        return self.com + _regular(self.n, self.radius, self.turn)

    def scan(self, me, noise_m=0.0, rng=None, extra=None):
        pos = self.positions()
        others = {k: pos[k] for k in range(self.n) if k != me}
        others.update(extra or {})
        return cast_scan(pos[me], ELLIPSE_POLY, others, heading_rad=self.heading, radius_m=RADIUS_M,
                         noise_m=noise_m, rng=rng)

    def tangent(self, k):
        """Robot k's position relative to the COM on the tangent axes (the truth; what its message carries
        before it has identities)."""
        pos = self.positions()
        t = exact_closest(ELLIPSE, pos.mean(axis=0))
        axes, _ = tangent_axes(t.normal, t.curvature_1_m, 1)
        return (pos[k] - pos.mean(axis=0)) @ axes


def _perceiver_run(form, me, ticks, noise_m=0.0, step=None, members=None, extra=None, rng=None):
    """Feed ``ticks`` scans of robot ``me`` to a Perceiver, with every peer's self-report each tick; returns
    the Perceiver and the number of returns labelled with a wrong robot id."""
    members = tuple(range(form.n)) if members is None else members
    p = Perceiver(me, form.n + len(extra or {}), RADIUS_M, 1, noise_m)
    wrong = 0
    for tick in range(ticks):
        t_us = tick * 20_000
        for k in members:
            if k != me:
                pos = np.full(2 * p.n, np.nan)
                pos[2 * k:2 * k + 2] = form.tangent(k)
                p.peer_position(k, t_us - 20_000, pos, False)
        scan = form.scan(me, noise_m, rng, extra)
        lab = p.label(tick, t_us, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, members)
        wrong += int(np.count_nonzero((lab >= 0) & (scan.labels >= 0) & (lab != scan.labels)))
        assert _mixed(scan.labels, np.where(lab >= 0, 0, lab)) == 0
        if step is not None:
            step(form, tick)
    return p, wrong


@pytest.mark.parametrize("n,radius", [(3, 0.577), (4, 0.707), (6, 1.0), (10, 1.6)])
def test_tracks_of_a_turning_symmetric_formation_never_swap(n, radius):
    """A regular formation turning by 0.01 rad and moving 1 cm per scan: identities found from the peers'
    positions at the start, then tracked; after 150 scans no return carries a wrong id, every member is
    associated every scan, nothing is ambiguous."""
    def step(form, tick):
        form.turn += 0.01
        form.com = form.com + np.array([0.0, 0.01])

    form = _Formation(n, radius)
    p, wrong = _perceiver_run(form, 0, 150, step=step)
    assert wrong == 0
    assert p.counters["patterns"] >= 1 and p.counters["ambiguous"] == 0
    assert p.counters["associated"] >= (150 - 1) * (n - 1) - 2 * (n - 1)   # (ring10: a disc may hide another)


def test_tracks_with_range_noise_never_swap():
    rng = np.random.default_rng(3)

    def step(form, tick):
        form.turn += 0.008

    form = _Formation(4, 0.707)
    p, wrong = _perceiver_run(form, 1, 120, noise_m=0.01, step=step, rng=rng)
    assert wrong == 0 and p.counters["associated"] >= 0.95 * 119 * 3


def test_killed_robots_disc_at_rest_is_not_a_member():
    """Robot 3 of a square stops (killed) and leaves the formation; its disc keeps its own id from the
    track — never a member's — and counts as rejected; the others stay associated."""
    form = _Formation(4, 0.707)
    p, wrong = _perceiver_run(form, 0, 5)
    dead = form.positions()[3]
    members = (0, 1, 2)
    for tick in range(5, 60):
        form.turn += 0.01
        pos = form.positions()
        pos[3] = dead
        others = {k: pos[k] for k in (1, 2, 3)}
        scan = cast_scan(pos[0], ELLIPSE_POLY, others, heading_rad=form.heading, radius_m=RADIUS_M)
        lab = p.label(tick, tick * 20_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, members)
        assert np.all(lab[scan.labels == 3] == 3)
        assert np.all(lab[(scan.labels >= 0) & (scan.labels != 3)] == scan.labels[(scan.labels >= 0) & (scan.labels != 3)])
    assert p.counters["rejected"] >= 55


def test_stranger_disc_is_gated_out_not_a_peer():
    """A disc that no member's track, estimate or message accounts for gets no id."""
    form = _Formation(3, 0.577)
    p, wrong = _perceiver_run(form, 0, 20, extra={7: np.array([-13.8, 1.1])})
    scan = form.scan(0, extra={7: np.array([-13.8, 1.1])})
    lab = p.label(20, 400_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, (0, 1, 2))
    assert wrong == 0 and np.all(lab[scan.labels == 7] == LABEL_UNASSIGNED)


def test_lost_track_is_reacquired_from_the_shared_estimate():
    """Robot 2's track is dropped (hidden longer than the track's life); it comes back, and the fused
    positions with the body axes name it again."""
    form = _Formation(3, 0.577)
    p, _ = _perceiver_run(form, 0, 5)
    del p.tracks[2]
    p.reports.clear()
    pos = form.positions()
    ex_body = to_body(np.array([1.0, 0.0]), form.heading)
    axes = np.column_stack((ex_body, [-ex_body[1], ex_body[0]]))     # tangent frame = lab axes here
    fused = {k: pos[k] for k in range(3)}
    scan = form.scan(0)
    lab = p.label(5, 100_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, (0, 1, 2), fused, axes)
    assert np.all(lab[scan.labels >= 0] == scan.labels[scan.labels >= 0])
    assert p.counters["reacquired"] >= 3 and p.counters["track_switches"] == 0


def test_run_length_round_trip():
    lab = np.array([-1, -2, -2, 3, 3, -3, -1, -1, 0])
    assert np.array_equal(expand_runs(run_length(lab), lab.size), lab)


def test_scan_without_labels_round_trips_and_version_2_still_decodes():
    from protocol.codec import Decoder, encode
    from protocol.messages import Scan as ScanMsg
    m = ScanMsg(1, 5, 100_000, 0.0, 0.1, 30.0, np.array([1.0, np.inf, 2.5]), None, 0.5, 4)
    got = Decoder(expect=ScanMsg).decode(encode(m, "world", 0)).msg
    assert got == m and got.labels is None and "labels" not in m.to_body()
    body = ScanMsg(1, 5, 100_000, 0.0, 0.1, 30.0, np.ones(3), np.array([-2, 0, -1]), 0.5, 4).to_body()
    old = ScanMsg.from_body(body, 2)
    assert old.labels.tolist() == [-2, 0, -1]
    del body["labels"]
    with pytest.raises(ValueError, match="labels"):
        ScanMsg.from_body(body, 2)                       # a version-2 scan always had labels


def test_sensor_labels_default_off_and_checked():
    from pathlib import Path

    from deploy.params import load_scenario_file
    from protocol.scenario import ScenarioError
    paper = Path(__file__).resolve().parents[3] / "deploy" / "scenarios" / "paper.toml"
    assert load_scenario_file(paper).sensor.labels is False
    assert load_scenario_file(paper, ["sensor.labels=true"]).sensor.labels is True
    with pytest.raises(ScenarioError, match="sensor.labels: must be true or false"):
        load_scenario_file(paper, ["sensor.labels=1"])


def test_tracked_disc_merged_into_the_boundary_is_carved_out():
    """A robot 0.1–0.3 m off the boundary seen obliquely from 3.8 m: its three returns and the boundary's
    behind it are one segment (no range jump to break at), so segmentation alone calls them boundary. With
    the robot's track, its returns are carved out, and no robot return feeds the boundary."""
    sensor = np.array([-9.399309189762697, 6.5114236132940055])
    robot = np.array([-6.67869765082259, 3.8850686753498875])
    scan = cast_scan(sensor, ELLIPSE_POLY, {1: robot}, heading_rad=0.0, radius_m=RADIUS_M)
    rays = scan.labels == 1
    assert np.count_nonzero(rays) == 3 and np.all(_segment(scan).cls[rays] == -2)
    p = Perceiver(0, 3, RADIUS_M, 1)
    p.tracks[1] = Track(robot - sensor + np.array([0.01, -0.005]), np.zeros(2), 0)
    lab = p.label(1, 20_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, (0, 1, 2))
    assert np.all(lab[rays] == 1) and p.counters["carved"] == 1
    assert _mixed(scan.labels, np.where(lab >= 0, 0, lab)) == 0


def test_oracle_judges_telemetered_labels_against_the_worlds_rays():
    """deploy.analysis.oracle.judge_association: the world's own labels score no error; a swapped pair of ids is two
    association errors; a robot's returns reported as boundary are segmentation errors; gated-out ones
    are not."""
    from pathlib import Path

    from deploy.analysis.oracle import judge_association, obstacle_from_scenario, true_ray_labels
    from deploy.params import load_scenario_file
    sc = load_scenario_file(Path(__file__).resolve().parents[3] / "deploy" / "scenarios" / "paper.toml")
    ob = obstacle_from_scenario(sc)
    P = np.asarray(sc.robots.positions_m, dtype=float)
    t, PP = np.array([0.0, 0.02]), np.stack([P, P])
    truth = true_ray_labels(sc, ob, P, 0.0)
    assert sorted(set(truth[0][truth[0] >= 0].tolist())) == [1, 2]

    def tel(robot, lab):
        return {"robot": robot, "estimates": {"assoc_tick": 0.0, "assoc_runs": run_length(lab)}}

    ok = judge_association(sc, ob, t, PP, [tel(k, truth[k]) for k in range(3)])
    assert ok["association_errors"] == {"0": 0, "1": 0, "2": 0} and ok["association_judged"]["0"] == 1
    assert ok["segmentation_errors"] == {"0": 0, "1": 0, "2": 0}
    swapped = truth[0].copy()
    swapped[truth[0] == 1], swapped[truth[0] == 2] = 2, 1
    as_boundary = truth[1].copy()
    as_boundary[truth[1] == 0] = -2
    gated = truth[2].copy()
    gated[truth[2] == 0] = LABEL_GATED
    bad = judge_association(sc, ob, t, PP, [tel(0, swapped), tel(1, as_boundary), tel(2, gated)])
    assert bad["association_errors"] == {"0": 2, "1": 0, "2": 0}
    assert bad["segmentation_errors"] == {"0": 0, "1": int(np.count_nonzero(truth[1] == 0)), "2": 0}


class _TurnedFixPerceiver(Perceiver):
    """A Perceiver whose own boundary fix is occluded and not flagged so (the occlusion test missed it): its
    own estimate of its place relative to the COM from its view comes out turned by ``turn_rad`` (ring10's
    robot 5 at start-up: 23°). (A flagged one is never an anchor.)"""

    def __init__(self, *a, form=None, turn_rad=0.0, **kw):
        super().__init__(*a, **kw)
        self._form, self._turn = form, turn_rad

    def _view_hint(self):
        self._hint_occluded = False
        return _rot(self._turn) @ self._form.tangent(self.me)


@pytest.mark.parametrize("all_reported", [True, False], ids=["every-peer-reported", "one-peer-silent"])
def test_startup_with_a_turned_own_fix_takes_no_wrong_id(all_reported):
    """Ring10, robot 5, its own fix turned by 25°: anchored at that, the vectors to its peers match the ring
    one place round about as well as the truth. With every peer's report, minus their sum anchors the match
    and every disc is named right; with one peer silent the turned anchor alone fits too loosely to be
    accepted and nothing is assigned. Never a wrong id."""
    form, me = _Formation(10, 1.3), 5
    p = _TurnedFixPerceiver(me, 10, RADIUS_M, 1, 0.0, form=form, turn_rad=math.radians(25.0))
    peers = [k for k in range(10) if k != me and (all_reported or k != 2)]
    for k in peers:
        pos = np.full(20, np.nan)
        pos[2 * k:2 * k + 2] = form.tangent(k)
        p.peer_position(k, 0, pos, False)
    scan = form.scan(me)
    lab = p.label(1, 20_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, tuple(range(10)))
    on = (lab >= 0) & (scan.labels >= 0)
    assert np.all(lab[on] == scan.labels[on])
    if all_reported:
        assert p.counters["patterns"] == 1 and np.count_nonzero(on) >= 0.9 * np.count_nonzero(scan.labels >= 0)
    else:
        assert p.counters["patterns"] == 0 and not np.any(on)


@pytest.mark.parametrize("shift", [0, 1, 3])
def test_wrong_tracked_ids_are_reacquired_from_the_shared_estimate(shift):
    """Ring10 seen from robot 0, its tracks started under ids shifted ``shift`` places round the ring (a
    wrong start-up match, followed faithfully since). The shared estimate (the peers' fused positions)
    does not fit them: after two failed checks the tracks are dropped and the ids re-acquired from the
    estimate's pattern — right from then on. Right tracks (shift 0) are never dropped."""
    form, me, n = _Formation(10, 1.3), 0, 10
    p = Perceiver(me, n, RADIUS_M, 1, 0.0)
    pos = form.positions()
    peers = [k for k in range(n) if k != me]
    for i, k in enumerate(peers):
        wrong = peers[(i + shift) % len(peers)]
        p.tracks[wrong] = Track(to_body(pos[k] - pos[me], form.heading), np.zeros(2), 0)
    ticks, last_wrong = 40, -1
    for tick in range(1, ticks):
        form.turn += 0.005
        fused = {k: form.tangent(k) for k in range(n)}
        scan = form.scan(me)
        lab = p.label(tick, tick * 20_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad,
                      tuple(range(n)), fused)
        if np.any((lab >= 0) & (scan.labels >= 0) & (lab != scan.labels)):
            last_wrong = tick
    if shift == 0:
        assert last_wrong == -1 and p.counters["inconsistent"] == 0
    else:
        assert p.counters["inconsistent"] == 1, p.counters
        assert 0 < last_wrong <= 2 * XCHECK_US // 20_000 + 1, last_wrong


def test_a_flagged_hint_names_no_disc_and_the_last_member_of_a_complete_view_is_named_by_elimination():
    """A hint from an occluded fix (the message says so) is kept for the minus-the-sum anchor but names no
    disc from the consensus place; the last member left in a complete view is named by elimination."""
    form, me, n = _Formation(6, 1.0), 0, 6
    p = Perceiver(me, n, RADIUS_M, 1, 0.0)
    for k in range(1, n):
        hint = np.full(2 * n, np.nan)
        hint[2 * k:2 * k + 2] = form.tangent(k)
        p.peer_position(k, 0, hint, False, occluded=(k == 2))
    assert p.reports[2][2] and not p.reports[1][2]
    scan = form.scan(me)
    lab = p.label(1, 20_000, scan.ranges_m, scan.angle_min_rad, scan.angle_increment_rad, tuple(range(n)))
    on = (lab >= 0) & (scan.labels >= 0)
    assert np.all(lab[on] == scan.labels[on])      # never a wrong id
    assert set(lab[on].tolist()) == {1, 2, 3, 4, 5}


def test_boundary_returns_at_an_assigned_disc_are_gated_as_the_numpy_formula_says():
    """``kernels.gate_near_discs`` (the gate of boundary returns at a named disc's surface) against the
    formula it compiles: min over discs of hypot(return − centre) below the limit, boundary rays only."""
    rng = np.random.default_rng(7)
    n = 360
    b = np.linspace(-math.pi, math.pi, n, endpoint=False)
    cs, sn = np.cos(b), np.sin(b)
    gated = 0
    for _ in range(20):
        r = rng.uniform(0.5, 6.0, n)
        lab = rng.choice(np.array([-1, -2, -2, -2, 0, 1]), n).astype(np.int64)
        at = rng.choice(n, rng.integers(1, 6))          # discs near some of the returns, within the limit or not
        centres = np.column_stack([r[at] * cs[at], r[at] * sn[at]]) + rng.uniform(-0.3, 0.3, (at.size, 2))
        limit = 0.1 + 0.01 + 0.03
        want = lab.copy()
        idx = np.flatnonzero(lab == -2)
        gap = np.hypot(r[idx, None] * cs[idx, None] - centres[None, :, 0],
                       r[idx, None] * sn[idx, None] - centres[None, :, 1]).min(axis=1)
        want[idx[gap < limit]] = LABEL_GATED
        got = lab.copy()
        count = kernels.gate_near_discs(got, r, cs, sn, centres, limit, -2, LABEL_GATED)
        assert np.array_equal(got, want) and count == int(np.count_nonzero(gap < limit))
        gated += count
    assert gated >= 5          # (the cases gate returns, not only leave them)


def test_the_compiled_track_step_is_the_numpy_formula():
    """``kernels.track_match`` and ``kernels.track_update`` (the tracks' prediction, gate and α-β update)
    against the formulas they compile, bit for bit; the pairing is ``greedy_pairs`` on those distances."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        T, K = int(rng.integers(1, 8)), int(rng.integers(0, 9))
        cva = rng.normal(0.0, 1.0, (T, 3, 2))
        dt = rng.choice(np.array([0.0, 0.02, 0.04, 0.1]), T)
        D = rng.normal(0.0, 2.0, (K, 2))
        pred, gate, pairs, amb_r, amb_c = kernels.track_match(cva, dt, D, 0.13, 2.0, 0.5, 0.03)
        want = cva[:, 0] + cva[:, 1] * dt[:, None] + 0.5 * cva[:, 2] * (dt * dt)[:, None]
        assert np.array_equal(pred, want)
        assert np.array_equal(gate, np.minimum(0.13 + 2.0 * dt * dt, 0.5))
        dist = np.hypot(pred[:, None, 0] - D[None, :, 0], pred[:, None, 1] - D[None, :, 1])
        p2, r2, c2 = kernels.greedy_pairs(dist, gate, 0.03)
        assert np.array_equal(pairs, p2) and np.array_equal(amb_r, r2) and np.array_equal(amb_c, c2)
        if K == 0:
            continue
        rows = rng.choice(T, min(T, K), replace=False).astype(np.int64)
        cols = rng.choice(K, rows.size, replace=False).astype(np.int64)
        cen, vel = kernels.track_update(pred, D, dt, cva, rows, cols, 0.7, 0.3)
        res = D[cols] - pred[rows]
        h = dt[rows]
        hs = np.where(h > 0, h, 1.0)[:, None]
        assert np.array_equal(cen, pred[rows] + 0.7 * res)
        assert np.array_equal(vel, np.where((h > 0)[:, None], cva[rows, 1] + cva[rows, 2] * hs + (0.3 / hs) * res,
                                            cva[rows, 1]))
