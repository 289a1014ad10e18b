"""Perception from one 360° range scan (paper Algorithm 1, steps 1 and 3–5, 10).

Pure numpy core: no I/O, no clock. Every vector here is in the robot's own *body* (sensor) frame:
origin at the robot centre (where the sensor sits), x-axis at an angle the robot does not know.
Nothing here ever sees a lab-frame position.

Scan convention (docs/design/processes.md, "Conventions"): ray ``m`` of ``M`` has bearing ``angle_min_rad + m * angle_increment_rad``;
``ranges_m[m]`` is ``inf`` for no return; ``labels[m]`` is ``-1`` (no return), ``-2`` (boundary) or
``k >= 0`` (robot ``k``). A full scan (``M * angle_increment_rad == 2π``) wraps: ray ``M-1`` is the
neighbour of ray ``0``; both routines below handle that seam.

* :func:`locate_robots` — step 1: the centre ``R_ji`` of every robot seen, by a least-squares fit of a
  circle of known radius to its hit rays (sub-ray accuracy).
* :func:`segment_scan` — for a scan without labels (a real scanner's): which returns are robot discs of
  the known radius and which the boundary, from the geometry alone (breakpoints, circle fits with a
  residual and an arc test); which disc is which peer is :mod:`agent.association`'s job.
* :func:`closest_boundary_point` — steps 3–5 and 10: discrete minimum of ``|R_I(α) − query|`` over
  the boundary rays (eq. 2), then a local polynomial fit of the boundary around it giving the exact
  closest point of the fitted curve, the outward normal and the signed curvature κ.

Their scalar loops run compiled (:mod:`agent.kernels`); the numpy references of those loops, which the
tests hold the compiled ones to, are in ``tests/reference/perception.py``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

TWO_PI = 2.0 * np.pi

from protocol.messages import LABEL_BOUNDARY, LABEL_NONE as LABEL_NO_RETURN  # noqa: E402  (one definition)

from agent import kernels  # noqa: E402  (the compiled inner loops)

# Segmentation of an unlabelled scan (see segment_scan).
SEG_JUMP_FACTOR = 4.0      # consecutive returns further apart than this × (range × increment) ...
SEG_JUMP_SIGMA = 6.0       # ... + this × σ (two noisy ranges differ by ~√2 σ) start a new segment
SEG_RES_SIGMA = 3.0        # a disc's circle fit passes with an rms residual ≤ this × σ ...
SEG_RES_FLOOR_M = 2e-3     # ... + this (float32 ranges and the polyline's chords, far below a robot)
LABEL_GATED = -3
"""Core label of a return gated out: neither boundary nor robot (a segment too short to tell, a boundary
return right at a disc's edge). The boundary fit and the centre fits skip it, the boundary run stops at it."""

# Fit-window defaults (see closest_boundary_point).
HALF_WINDOW_RAYS = 6.0   # half-width of the fit window, in ray spacings (range × increment) at the minimum
MIN_HALF_WINDOW_RAYS = 3.5  # ... but never below this many ray spacings (keeps ≥ 7 points: a cubic)
NOISE_SLOPE_STD = 0.01  # with range noise σ the window is widened until the slope std is ~ this (rad)
MAX_TURN_RAD = 0.35      # the window is shrunk so that the tangent turns at most this much over a half-window
JUMP_FACTOR = 8.0        # consecutive boundary hits further apart than this × (range × increment) are not contiguous
MIN_POINTS = 5           # fewer usable boundary points than this → no fix
OCCLUSION_GUARD_FRACTION = 0.35  # a fix is occluded when its run is cut within this fraction of the half-window
OCCLUSION_GUARD_RAYS = 3.5       # ... or within this many ray spacings
CENTRE_STEP_TOL_M = 1e-12  # the centre fits stop at a step this small (quadratic convergence: exact to round-off)
CENTRE_REJECT_TOL_M = 1e-9  # ... or when a step this small no longer lowers the cost (round-off, far below any noise)
# Model-error floors of the fit's variances (noise-free errors measured on the 10 × 5 ellipse, ×2):
FIT_FLOOR_DISTANCE_M = 5e-5
FIT_FLOOR_NORMAL_RAD = 2e-5
FIT_FLOOR_CURVATURE_1_M = 2e-3


def _bearings(n_rays: int, angle_min_rad: float, angle_increment_rad: float) -> NDArray[np.float64]:
    return angle_min_rad + angle_increment_rad * np.arange(n_rays, dtype=float)


def _is_full_circle(n_rays: int, angle_increment_rad: float) -> bool:
    return abs(abs(n_rays * angle_increment_rad) - TWO_PI) < 1e-6 * TWO_PI


def scan_points(
    ranges_m: NDArray[np.floating],
    labels: NDArray[np.integer],
    angle_min_rad: float,
    angle_increment_rad: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Hit points of a scan in the body frame (Algorithm 1, step 3: ``R_I(α)`` for every ray α).

    Returns ``(points_m, bearings_rad)``: ``points_m`` (M, 2) in metres, body frame, ``nan`` rows where
    there is no return (non-finite range or label −1); ``bearings_rad`` (M,) the ray bearings.
    """
    r = np.asarray(ranges_m, dtype=float)
    lab = np.asarray(labels)
    if r.shape != lab.shape or r.ndim != 1:
        raise ValueError(f"ranges_m {r.shape} and labels {lab.shape} must be equal 1-D shapes")
    bearings = _bearings(r.size, angle_min_rad, angle_increment_rad)
    ok = np.isfinite(r) & (lab != LABEL_NO_RETURN)
    pts = np.full((r.size, 2), np.nan)
    pts[ok, 0] = r[ok] * np.cos(bearings[ok])
    pts[ok, 1] = r[ok] * np.sin(bearings[ok])
    return pts, bearings


# --------------------------------------------------------------------------------------------
# Step 1: other robots' centres
# --------------------------------------------------------------------------------------------

def locate_robots(
    ranges_m: NDArray[np.floating],
    labels: NDArray[np.integer],
    angle_min_rad: float,
    angle_increment_rad: float,
    radius_m: float = 0.1,
) -> dict[int, NDArray[np.float64]]:
    """Centre of every robot seen in the scan (Algorithm 1, step 1: ``R_ji``), body frame, metres.

    Robots are discs of known radius ``radius_m`` (m). For each label k ≥ 0 the centre is fitted to
    all rays hitting robot k: Gauss–Newton on the point-to-circle distance, started from the mean
    hit direction at (min range + radius), then polished by least squares on the *ranges* with the
    exact ray/circle intersection model (the maximum-likelihood fit under Gaussian range noise).
    Noise-free the centre is exact to round-off. The mean direction is a vector mean, so a robot
    straddling the 0/2π seam (rays 0… and …M−1) needs no special case. A robot hit by a single ray
    is put at range + radius along that ray (exact only if the ray passes through its centre).
    """
    r = np.ascontiguousarray(ranges_m, dtype=float)
    lab = np.ascontiguousarray(labels, dtype=np.int64)
    bearings = _bearings(r.size, angle_min_rad, angle_increment_rad)
    ks, centres = kernels.locate_all(r, lab, bearings, float(radius_m), CENTRE_STEP_TOL_M, CENTRE_REJECT_TOL_M)
    out: dict[int, NDArray[np.float64]] = {int(k): centres[i] for i, k in enumerate(ks)}
    return out


# --------------------------------------------------------------------------------------------
# Segmentation of a scan without labels
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Segmentation:
    """What :func:`segment_scan` found, body frame.

    * ``cls`` (M,) int: −1 no return, −2 boundary, −3 gated out (``LABEL_GATED``), d ≥ 0 disc d;
    * ``centres_m`` (D, 2): fitted centre of each disc (m);
    * ``rays`` (D,), ``rms_m`` (D,): returns on each disc and the circle fit's rms residual (m);
    * ``complete`` (D,): neither end of the disc's returns is hidden by a nearer return.
    """

    cls: NDArray[np.int64]
    centres_m: NDArray[np.float64]
    rays: NDArray[np.int64]
    rms_m: NDArray[np.float64]
    complete: NDArray[np.bool_]


def segment_scan(
    ranges_m: NDArray[np.floating],
    angle_min_rad: float,
    angle_increment_rad: float,
    radius_m: float,
    range_noise_m: float = 0.0,
) -> Segmentation:
    """Robot discs of radius ``radius_m`` and boundary returns of a scan with ranges only.

    Breakpoints on range jumps (``SEG_JUMP_FACTOR`` ray spacings + ``SEG_JUMP_SIGMA`` σ); a segment no
    longer than a disc's diameter is a disc when its circle fit passes the residual test
    (``SEG_RES_SIGMA`` σ + ``SEG_RES_FLOOR_M``), has its centre behind the returns, and passes the arc test
    (as many returns as a whole disc there gives, or fewer when a nearer return hides an end: a disc partly
    hidden by another); up to two diameters, two discs touching in range (the best split). Longer
    segments are boundary; short ones that fail are boundary from 5 returns and gated out below. The
    compiled kernel is :func:`agent.kernels.segment_scan`.
    """
    r = np.ascontiguousarray(ranges_m, dtype=float)
    if r.ndim != 1 or r.size < 2:
        raise ValueError(f"ranges_m must be a 1-D array of at least 2 rays, got shape {r.shape}")
    bearings = _bearings(r.size, angle_min_rad, angle_increment_rad)
    wraps = _is_full_circle(r.size, abs(angle_increment_rad))
    cls, centres, info = kernels.segment_scan(r, bearings, wraps, float(radius_m), float(range_noise_m),
                                              SEG_JUMP_FACTOR, SEG_JUMP_SIGMA, SEG_RES_SIGMA, SEG_RES_FLOOR_M,
                                              CENTRE_STEP_TOL_M, CENTRE_REJECT_TOL_M)
    return Segmentation(cls, centres, info[:, 0].astype(np.int64), info[:, 1].copy(), info[:, 2] > 0.5)


# --------------------------------------------------------------------------------------------
# Steps 3–5 and 10: closest boundary point, normal, curvature
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BoundaryFix:
    """The boundary's closest point to a query point, with its local differential geometry.

    All vectors in the body frame.

    * ``point_m`` (2,): closest point ``R_o`` of the fitted boundary to the query point (m).
    * ``distance_m``: ``|query − point_m|`` (m) — ``d_min`` of eq. (2), refined.
    * ``normal`` (2,): unit normal ``y_o`` at ``point_m``, pointing from the boundary toward the query.
      The tangent ``x_o = −E·normal`` makes ``(x_o, y_o)`` right-handed.
    * ``curvature_1_m``: signed curvature κ (1/m) relative to ``normal``: in the frame (x_o, y_o) the
      boundary is y ≈ ½ κ x². A convex obstacle seen from outside has κ < 0 (−1/R for a circle of
      radius R); a concave stretch (bay) has κ > 0. With this sign the paper's "1 ± |κ| d" is
      ``1 − κ d`` (PAPER-NOTES.md).
    * ``occluded``: the boundary is hidden (by a robot, a no-return ray, or a depth jump) next to the
      fix: within ``OCCLUSION_GUARD_FRACTION`` of the fit's half-window or ``OCCLUSION_GUARD_RAYS`` ray
      spacings on either side. The true closest point may then lie in the hidden part.
    * ``n_points``: boundary points in the final fit.
    * ``ray_index``: index of the discrete minimum ray ``α_min`` of eq. (2).
    * ``var_distance_m2``, ``var_normal_rad2``, ``var_curvature_1_m2``: the fit's variances of the
      distance, the normal's angle and κ: the least-squares covariance under the range noise σ given
      to :func:`closest_boundary_point`, plus model-error floors ``FIT_FLOOR_*``.
    """

    point_m: NDArray[np.float64]
    distance_m: float
    normal: NDArray[np.float64]
    curvature_1_m: float
    occluded: bool
    n_points: int
    ray_index: int
    var_distance_m2: float = FIT_FLOOR_DISTANCE_M**2
    var_normal_rad2: float = FIT_FLOOR_NORMAL_RAD**2
    var_curvature_1_m2: float = FIT_FLOOR_CURVATURE_1_M**2


def closest_boundary_point(
    points_m: NDArray[np.floating],
    labels: NDArray[np.integer],
    query_m: NDArray[np.floating],
    window_m: float | None = None,
    *,
    angle_increment_rad: float | None = None,
    full_circle: bool | None = None,
    min_points: int = MIN_POINTS,
    range_noise_m: float = 0.0,
) -> BoundaryFix | None:
    """Closest boundary point to ``query_m`` with normal and curvature (Algorithm 1, steps 3–5, 10).

    ``points_m`` (M, 2): the scan's hit points in ray order, body frame (from :func:`scan_points`);
    ``labels`` (M,): the scan labels; ``query_m`` (2,): body-frame query point — the COM estimate
    ``R_ic`` for d_c, or the origin for the robot's own closest point d_i (:func:`own_closest_point`).

    1. Steps 4–5 / eq. (2): among boundary-labelled hits (robot hits never count) the discrete minimum
       ``α_min`` of ``|R_I(α) − query|`` (:func:`_nearest_boundary_ray`).
    2. The boundary run through α_min: boundary hits contiguous in ray order with it (across the 0/2π
       seam for a full scan), cut at non-boundary rays and at depth jumps (consecutive hits more than
       ``JUMP_FACTOR`` × range × increment apart: another part of a non-convex curve).
    3. Step 10: a local polynomial fit of the run in a window of half-width h about the closest point
       (:func:`_half_window`, :func:`_fit_run`) gives the point, the normal and κ; the fix is occluded
       when the run is cut near it (:func:`_occluded`).

    ``range_noise_m`` (σ of the range noise, m; 0 = noise-free): when > 0 the default window is widened
    and the fit is quadratic. ``angle_increment_rad`` defaults to 2π/M and ``full_circle`` (does ray M−1
    neighbour ray 0?) to True when M × increment = 2π. Returns None when fewer than ``min_points``
    boundary points are usable.
    """
    pts = np.asarray(points_m, dtype=float)
    lab = np.asarray(labels)
    q = np.asarray(query_m, dtype=float).reshape(2)
    m_total = pts.shape[0]
    inc = TWO_PI / m_total if angle_increment_rad is None else abs(float(angle_increment_rad))
    wraps = _is_full_circle(m_total, inc) if full_circle is None else bool(full_circle)

    nearest = _nearest_boundary_ray(pts, lab, q, min_points)
    if nearest is None:
        return None
    is_b, m0 = nearest
    ranges = np.hypot(pts[:, 0], pts[:, 1])
    spacing = np.where(is_b, ranges * inc, np.inf)       # ray spacing at each hit's range (m)
    half = _half_window(window_m, spacing[m0], range_noise_m)
    run, arc, blocked_lo, blocked_hi = kernels.contiguous_run(is_b, pts, m0, 2.0 * half + 4.0 * spacing[m0],
                                                              JUMP_FACTOR * spacing, wraps)
    if run.size < min_points:
        return None
    run_pts = pts[run]
    point, normal, kappa, used, gains, half = _fit_run(run_pts, arc, pts[m0], ranges[m0], q, half, spacing[m0],
                                                       min_points, range_noise_m,
                                                       window_m is not None or range_noise_m > 0.0)
    occluded = _occluded(run_pts, point, normal, blocked_lo, blocked_hi, half, spacing[m0])
    return _boundary_fix(q, point, normal, kappa, occluded, used, m0, gains, range_noise_m)


def _nearest_boundary_ray(pts: NDArray[np.float64], lab: NDArray[np.integer], q: NDArray[np.float64],
                          min_points: int) -> tuple[NDArray[np.bool_], int] | None:
    """Steps 4–5 / eq. (2): the boundary-labelled hits (robot hits never count) and the ray α_min of the
    discrete minimum of ``|R_I(α) − q|`` among them; None with fewer than ``min_points`` such hits."""
    is_b = (lab == LABEL_BOUNDARY) & np.all(np.isfinite(pts), axis=1)
    if np.count_nonzero(is_b) < min_points:
        return None
    dist = np.full(pts.shape[0], np.inf)
    dist[is_b] = np.hypot(pts[is_b, 0] - q[0], pts[is_b, 1] - q[1])
    return is_b, int(np.argmin(dist))


def _boundary_fix(q: NDArray[np.float64], point: NDArray[np.float64], normal: NDArray[np.float64], kappa: float,
                  occluded: bool, used: int, m0: int, gains: tuple[float, float, float],
                  range_noise_m: float) -> BoundaryFix:
    """The fix, with the fit's variances: σ² × the least-squares gains of :func:`_fit_local` plus the
    model-error floors ``FIT_FLOOR_*`` (σ = ``range_noise_m``)."""
    var_r = range_noise_m**2
    return BoundaryFix(
        point_m=point,
        distance_m=float(np.hypot(*(q - point))),
        normal=normal,
        curvature_1_m=kappa,
        occluded=occluded,
        n_points=used,
        ray_index=m0,
        var_distance_m2=var_r * gains[0] + FIT_FLOOR_DISTANCE_M**2,
        var_normal_rad2=var_r * gains[1] + FIT_FLOOR_NORMAL_RAD**2,
        var_curvature_1_m2=var_r * gains[2] + FIT_FLOOR_CURVATURE_1_M**2,
    )


def _half_window(window_m: float | None, spacing_m: float, range_noise_m: float) -> float:
    """Half-width h (m) of the fit window: ``window_m / 2`` if given, else ``HALF_WINDOW_RAYS`` ray spacings
    Δ = range(α_min) × increment (``spacing_m``), widened with range noise σ > 0 until the slope std of a
    quadratic fit, ≈ σ √(1.5 Δ / h³), is ≤ ``NOISE_SLOPE_STD``."""
    if window_m is not None:
        return 0.5 * float(window_m)
    half = HALF_WINDOW_RAYS * spacing_m
    if range_noise_m > 0.0:
        half = max(half, (1.5 * spacing_m * range_noise_m**2 / NOISE_SLOPE_STD**2) ** (1.0 / 3.0))
    return half


def _fit_run(
    run_pts: NDArray[np.float64],
    arc: NDArray[np.float64],
    origin: NDArray[np.float64],
    range_m: float,
    q: NDArray[np.float64],
    half: float,
    spacing_m: float,
    min_points: int,
    range_noise_m: float,
    fixed_window: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, int, tuple[float, float, float], float]:
    """Step 10 on the boundary run ``run_pts`` (body frame; ``arc`` its arc length, m) through the discrete
    minimum ``origin`` (at range ``range_m``, ray spacing ``spacing_m``).

    In a local frame (x along the provisional tangent, y along the provisional normal toward the query
    ``q``) least squares y = a + b x + c x² (+ d x³ with ≥ 7 points, noise-free only: with range noise
    the cubic term mostly adds variance) over the run points with |x| ≤ h (≈ arc length for a window
    this short; an arc-length guard stops a run that curls back from re-entering), the local fit.
    Unless ``fixed_window`` (a given window, or range noise), h is shrunk (not below
    ``MIN_HALF_WINDOW_RAYS`` Δ) so the tangent turns ≤ ``MAX_TURN_RAD`` over a half-window. The closest
    point of the fitted curve to the query (Newton on x) gives the point, the normal (−y′, 1)/√(1+y′²) and
    κ = y″/(1+y′²)^{3/2}; the fit is then repeated once in the frame of that point, so that the window is
    centred on the true closest point, not on the nearest ray. Returns (point, normal, κ, points used,
    gains, h)."""
    r = kernels.fit_run(run_pts, arc, float(origin[0]), float(origin[1]), float(range_m), float(q[0]), float(q[1]),
                        float(half), float(spacing_m), int(min_points), float(range_noise_m), bool(fixed_window),
                        MAX_TURN_RAD, MIN_HALF_WINDOW_RAYS)
    return r[0:2], r[2:4], float(r[4]), int(r[8]), (float(r[5]), float(r[6]), float(r[7])), float(r[9])


def _occluded(run_pts: NDArray[np.float64], point: NDArray[np.float64], normal: NDArray[np.float64],
              blocked_lo: bool, blocked_hi: bool, half: float, spacing_m: float) -> bool:
    """The run was cut (robot, no return, depth jump) within a half-window of the fix: within
    ``OCCLUSION_GUARD_FRACTION`` × h or ``OCCLUSION_GUARD_RAYS`` ray spacings, whichever is wider. A cut
    far out in a noise-widened window only thins one side of the fit; near the fix it may hide the true
    closest point."""
    ex = np.array([normal[1], -normal[0]])
    x_run = (run_pts - point) @ ex
    x_lo_end, x_hi_end = x_run[0], x_run[-1]
    guard = max(OCCLUSION_GUARD_FRACTION * half, OCCLUSION_GUARD_RAYS * spacing_m)
    return bool((blocked_lo and abs(x_lo_end) < guard) or (blocked_hi and abs(x_hi_end) < guard))


def own_closest_point(
    points_m: NDArray[np.floating],
    labels: NDArray[np.integer],
    window_m: float | None = None,
    **kwargs: Any,
) -> BoundaryFix | None:
    """The robot's own closest boundary point (query = body origin): d_i, y_o, κ at r_o of robot i."""
    return closest_boundary_point(points_m, labels, np.zeros(2), window_m, **kwargs)
