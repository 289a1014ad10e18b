"""Edge cases of world/geometry.py: exact closest point, normals, signed curvature, inside/outside."""

import math
import time

import numpy as np
import pytest

from world.geometry import Obstacle, _signed_area


def _ellipse_dense(a, b, rot, c, n=400_000):
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    R = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    return np.stack([a * np.cos(t), b * np.sin(t)], 1) @ R.T + c


def _dense_min(P, S):
    """The distance from each point of ``P`` to its nearest point of ``S`` (brute force; in place on two
    buffers: nine times faster than ``np.hypot(*(S - p).T)``, which allocates four arrays a point)."""
    x, y = np.ascontiguousarray(S[:, 0]), np.ascontiguousarray(S[:, 1])
    dx, dy = np.empty_like(x), np.empty_like(y)
    out = np.empty(len(P))
    for i, (px, py) in enumerate(np.asarray(P, dtype=float)):
        np.subtract(x, px, out=dx)
        np.multiply(dx, dx, out=dx)
        np.subtract(y, py, out=dy)
        np.multiply(dy, dy, out=dy)
        np.add(dx, dy, out=dx)
        out[i] = math.sqrt(dx.min())
    return out


def _star_curve(segments=2000):
    th = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    r = 6.0 + 2.0 * np.cos(5 * th)  # wide lobes and deep notches: strongly non-convex
    return Obstacle.curve(np.stack([r * np.cos(th), r * np.sin(th)], 1) + [1.0, -2.0], segments)


def test_vertices_are_counter_clockwise_even_for_clockwise_input():
    sq_cw = [[0, 0], [0, 3], [4, 3], [4, 0]]
    assert _signed_area(Obstacle.polygon(sq_cw).vertices_m) > 0
    assert _signed_area(Obstacle.curve(sq_cw).vertices_m) > 0
    assert _signed_area(Obstacle.ellipse([1, 2], [10, 5], 0.4, 100).vertices_m) > 0
    assert Obstacle.ellipse([0, 0], [10, 5], 0.0, 123).vertices_m.shape == (123, 2)


def test_ellipse_closest_point_matches_dense_sampling_inside_and_outside():
    a, b, rot, c = 10.0, 5.0, 0.3, np.array([1.0, -2.0])
    ob = Obstacle.ellipse(c, [a, b], rot, 2000)
    rng = np.random.default_rng(1)
    P = c + rng.uniform(-16, 16, size=(300, 2))
    P = np.vstack([P, c + rng.uniform(-3, 3, size=(100, 2)), c])  # deep inside, near the evolute
    pts, d, n, k = ob.closest_points(P)
    dense = _dense_min(P, _ellipse_dense(a, b, rot, c))
    assert np.all(d <= dense + 1e-12)
    assert np.max(np.abs(d - dense)) < 1e-6
    # the point is on the ellipse, and p - c is along the normal
    R = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    q = (pts - c) @ R
    assert np.allclose((q[:, 0] / a) ** 2 + (q[:, 1] / b) ** 2, 1.0, atol=1e-12)
    far = d > 1e-6
    cross = (P - pts)[:, 0] * n[:, 1] - (P - pts)[:, 1] * n[:, 0]
    assert np.max(np.abs(cross[far]) / d[far]) < 1e-8
    assert np.all(k < 0)


def test_ellipse_signed_curvature_at_vertices_and_circle():
    ob = Obstacle.ellipse([0, 0], [10, 5], 0.0, 2000)
    _, d, n, k = ob.closest_point([20.0, 0.0])
    assert d == pytest.approx(10.0) and np.allclose(n, [1, 0]) and k == pytest.approx(-10 / 25)
    _, d, n, k = ob.closest_point([0.0, -7.0])
    assert d == pytest.approx(2.0) and np.allclose(n, [0, -1]) and k == pytest.approx(-5 / 100)
    circ = Obstacle.ellipse([3, 4], [2, 2], 1.0, 500)
    p, d, n, k = circ.closest_point([3 + 3, 4 + 4])
    assert d == pytest.approx(3.0) and k == pytest.approx(-0.5) and np.allclose(n, [0.6, 0.8])
    assert circ.signed_distance([3.5, 4.0]) == pytest.approx(-1.5)


def test_ellipse_sagitta_is_the_chord_error():
    ob = Obstacle.ellipse([0, 0], [10, 5], 0.0, 2000)
    # chord length ~ b dt at the major vertex, curvature a/b^2 there: sagitta ~ kappa L^2 / 8
    dt = 2 * math.pi / 2000
    assert ob.max_sagitta_m == pytest.approx((10 / 25) * (5 * dt) ** 2 / 8, rel=1e-2)


def test_curve_closest_point_matches_dense_sampling_on_non_convex_curve():
    ob = _star_curve()
    S = ob._spline.eval(np.linspace(0, ob._spline.period, 400_000, endpoint=False))[0]
    rng = np.random.default_rng(2)
    P = np.array([1.0, -2.0]) + rng.uniform(-10, 10, size=(300, 2))
    pts, d, n, k = ob.closest_points(P)
    dense = _dense_min(P, S)
    assert np.all(d <= dense + 1e-12)
    assert np.max(np.abs(d - dense)) < 1e-6
    assert np.any(k > 0) and np.any(k < 0)  # concave notches and convex lobes
    far = d > 1e-6
    cross = (P - pts)[:, 0] * n[:, 1] - (P - pts)[:, 1] * n[:, 0]
    assert np.max(np.abs(cross[far]) / d[far]) < 1e-6


def test_curve_through_circle_points_has_radial_normal_and_curvature_minus_one_over_r():
    th = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    ob = Obstacle.curve(3.0 * np.stack([np.cos(th), np.sin(th)], 1))
    p, d, n, k = ob.closest_point([0.0, 5.0])
    assert d == pytest.approx(2.0, abs=1e-3)
    assert np.allclose(n, [0, 1], atol=1e-3)
    assert k == pytest.approx(-1 / 3, rel=1e-2)
    assert ob.contains([0.0, 2.9]) and not ob.contains([0.0, 3.1])


def test_contains_and_signed_distance_agree_with_the_polyline_away_from_the_boundary():
    from world.geometry import _points_in_polygon

    rng = np.random.default_rng(3)
    for ob in (_star_curve(), Obstacle.ellipse([0, 0], [10, 5], 0.7, 2000)):
        P = rng.uniform(-12, 12, size=(2000, 2))
        sd = ob.signed_distances(P)
        ok = np.abs(sd) > 1e-3
        assert np.array_equal((sd < 0)[ok], _points_in_polygon(P, ob.vertices_m)[ok])
        assert np.array_equal(ob.contains_many(P), sd < 0)


def test_polygon_closest_point_on_edge_and_at_convex_vertex():
    sq = Obstacle.polygon([[0, 0], [4, 0], [4, 3], [0, 3]])
    p, d, n, k = sq.closest_point([2.0, -1.0])
    assert np.allclose(p, [2, 0]) and d == 1.0 and np.allclose(n, [0, -1]) and k == 0.0
    p, d, n, k = sq.closest_point([5.0, 4.0])
    assert np.allclose(p, [4, 3]) and d == pytest.approx(math.sqrt(2)) and k == -math.inf
    assert np.allclose(n, [math.sqrt(0.5)] * 2)
    p, d, n, k = sq.closest_point([1.0, 1.5])  # inside: nearest edge x=0, normal still outward
    assert np.allclose(p, [0, 1.5]) and np.allclose(n, [-1, 0])
    assert sq.signed_distance([1.0, 1.5]) == -1.0 and sq.contains([1.0, 1.5])
    assert not sq.contains([5, 1]) and sq.signed_distance([5, 1]) == 1.0


def test_polygon_reflex_vertex_curvature_is_plus_inf_from_inside():
    L = Obstacle.polygon([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]])  # reflex at (2,2)
    p, d, n, k = L.closest_point([1.5, 1.5])  # inside, diagonal of the notch: the vertex is nearest
    assert np.allclose(p, [2, 2]) and k == math.inf and d == pytest.approx(math.sqrt(0.5))
    assert np.allclose(n, [math.sqrt(0.5)] * 2)  # outward: from the material into the notch
    p, d, n, k = L.closest_point([3.0, 3.0])  # outside in the notch: an edge is nearest, kappa 0
    assert d == pytest.approx(1.0) and k == 0.0


def test_vectorised_distances_equal_a_brute_force_search_of_the_exact_ellipse():
    """What the recorder uses for 30 s of samples at once (timed in deploy.bench.bench) against the minimum
    over 400 000 points of the exact curve."""
    rng = np.random.default_rng(4)
    P = rng.uniform(-15, 15, size=(300, 2))
    ob = Obstacle.ellipse([0, 0], [10, 5], 0.0, 2000)
    th = np.linspace(0.0, 2 * np.pi, 400_000, endpoint=False)
    curve = np.column_stack([10 * np.cos(th), 5 * np.sin(th)])
    brute = _dense_min(P, curve)
    np.testing.assert_allclose(ob.distances(P), brute, rtol=0, atol=2e-6)
