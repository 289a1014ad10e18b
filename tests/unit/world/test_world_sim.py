"""Edge cases of world/sim.py: ray cast, labels, occlusion, sensor heading, body-frame force, ZOH,
determinism, contacts, noise. Plus a printed micro-benchmark."""

import math
import time

import numpy as np
import pytest

from world.geometry import Obstacle
from world.sim import KIND_ROBOT_BOUNDARY, KIND_ROBOT_ROBOT, WorldSim

A, B = 10.0, 5.0


def _far_obstacle():
    """An obstacle beyond max_range_m, so only robots can be hit."""
    return Obstacle.ellipse([500.0, 500.0], [1.0, 1.0], 0.0, 16)


def _sim(obstacle, pos, vel=None, heading=0.0, spin=0.0, **kw):
    pos = np.asarray(pos, float)
    vel = np.zeros_like(pos) if vel is None else vel
    args = dict(radius_m=0.1, sensor_heading_rad=np.full(len(pos), heading) if np.isscalar(heading) else heading,
                sensor_spin_rad_s=spin, rays=360, max_range_m=30.0, min_range_m=0.0, range_noise_m=0.0,
                speed_noise_m_s=0.0, step_s=0.002, seed=7)
    args.update(kw)
    return WorldSim(obstacle, pos, vel, **args)


def _ray_circle(p, d, c, r):
    """Smallest positive s with |p + s d - c| = r, or inf."""
    f = p - c
    bq = f @ d
    disc = bq * bq - (f @ f - r * r)
    if disc < 0:
        return math.inf
    s = -bq - math.sqrt(disc)
    return s if s > 0 else math.inf


def _ray_ellipse(p, d, c, a, b, rot):
    """Smallest positive s where p + s d meets the exact ellipse, or inf; also cos(incidence)."""
    R = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    q, u = (p - c) @ R, d @ R
    qa = (u[0] / a) ** 2 + (u[1] / b) ** 2
    qb = 2 * (q[0] * u[0] / a ** 2 + q[1] * u[1] / b ** 2)
    qc = (q[0] / a) ** 2 + (q[1] / b) ** 2 - 1
    disc = qb * qb - 4 * qa * qc
    if disc < 0:
        return math.inf, 0.0
    s = (-qb - math.sqrt(disc)) / (2 * qa)
    if s <= 0:
        return math.inf, 0.0
    h = q + s * u
    n = np.array([h[0] / a ** 2, h[1] / b ** 2])
    return s, abs(n @ u) / np.linalg.norm(n)


def test_ray_cast_against_a_single_disc_gives_exact_ranges_and_labels():
    pos = [[0.0, 0.0], [2.0, 1.0]]
    sim = _sim(_far_obstacle(), pos)
    ranges, labels, amin, inc = sim.scan(0)
    assert amin == 0.0 and inc == pytest.approx(2 * math.pi / 360) and labels.dtype == np.int8
    hits = 0
    for m in range(360):
        d = np.array([math.cos(m * inc), math.sin(m * inc)])
        s = _ray_circle(np.zeros(2), d, np.array(pos[1]), 0.1)
        if math.isinf(s):
            assert math.isinf(ranges[m]) and labels[m] == -1
        else:
            hits += 1
            assert ranges[m] == pytest.approx(s, abs=1e-9) and labels[m] == 1
    assert hits >= 4  # the disc subtends ~5 degrees


def test_ray_cast_against_the_ellipse_matches_the_analytic_intersection():
    """Polyline vertices are on the ellipse, chords lie inside by at most the sagitta h, so the
    polyline range exceeds the exact one by at most h / cos(incidence) (plus float noise).
    Rays within ~11 degrees of grazing (cos < 0.2) are skipped."""
    rot, c = 0.3, np.array([0.5, -0.5])
    ob = Obstacle.ellipse(c, [A, B], rot, 2000)
    h = ob.max_sagitta_m
    assert h < 2e-5
    for p in ([-14.0, 1.0], [3.0, 9.0], [12.0, -4.0]):
        sim = _sim(ob, [p], heading=0.4)
        ranges, labels, amin, inc = sim.scan(0)
        checked = 0
        for m in range(360):
            th = 0.4 + amin + m * inc
            d = np.array([math.cos(th), math.sin(th)])
            s, cos_inc = _ray_ellipse(np.array(p), d, c, A, B, rot)
            if math.isinf(s):
                assert math.isinf(ranges[m]) and labels[m] == -1
                continue
            if cos_inc < 0.2:
                continue
            checked += 1
            assert labels[m] == -2
            err = ranges[m] - s
            assert -1e-9 <= err <= h / cos_inc + 1e-9, (m, err, h / cos_inc)
        assert checked > 20


def test_nearer_robot_occludes_another_robot_and_the_boundary():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.0, 2000)
    # robot 0 looks along +x: robot 1 at 2 m, robot 2 at 4 m behind it, boundary at x = -10
    sim = _sim(ob, [[-16.0, 0.0], [-14.0, 0.0], [-12.0, 0.0]])
    ranges, labels, _, _ = sim.scan(0)
    assert labels[0] == 1 and ranges[0] == pytest.approx(1.9, abs=1e-9)
    assert 2 not in labels  # robot 2 subtends 1.4 deg < robot 1's 2.9 deg: fully hidden
    # robot 1 sees robot 2 in front (not the boundary) and robot 0 behind
    r1, l1, _, _ = sim.scan(1)
    assert l1[0] == 2 and r1[0] == pytest.approx(1.9, abs=1e-9) and l1[180] == 0
    # robot 2 sees the boundary at x = -10, its own disc is never a return
    r2, l2, _, _ = sim.scan(2)
    assert l2[0] == -2 and r2[0] == pytest.approx(2.0, abs=1e-9) and l2[180] == 1
    assert not np.any(r2 < 0.1)


def test_sensor_heading_of_plus_90_degrees_shifts_the_returns_by_a_quarter_scan():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.2, 2000)
    pos = [[-13.0, 0.5], [-12.0, 2.0], [-14.0, -1.5]]
    r0, l0, _, _ = _sim(ob, pos, heading=0.0).scan(0)
    r90, l90, _, _ = _sim(ob, pos, heading=math.pi / 2).scan(0)
    # body bearing b with heading 90 deg is lab bearing b + 90 deg = body bearing b + 90 deg at 0
    np.testing.assert_allclose(r90, np.roll(r0, -90), atol=1e-9)
    assert np.array_equal(l90, np.roll(l0, -90))
    assert not np.array_equal(l90, l0)


def test_spinning_sensor_heading_rotates_the_scan_over_time():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.2, 2000)
    pos = [[-13.0, 0.5], [-12.0, 2.0], [-14.0, -1.5]]
    spin = math.pi / 2  # rad/s: a quarter turn in one second
    sim = _sim(ob, pos, heading=0.0, spin=spin)
    r_start, _, _, _ = sim.scan(0)
    sim.step(1.0)  # robots are at rest: only the sensor frame moves
    assert sim.heading(0) == pytest.approx(math.pi / 2)
    r_end, l_end, _, _ = sim.scan(0)
    np.testing.assert_allclose(r_end, np.roll(r_start, -90), atol=1e-9)
    r_ref, l_ref, _, _ = _sim(ob, pos, heading=math.pi / 2).scan(0)
    np.testing.assert_allclose(r_end, r_ref, atol=1e-9)
    assert np.array_equal(l_end, l_ref)


def test_body_frame_force_with_heading_theta_integrates_exactly_as_R_theta_f():
    theta, f_body = 0.7, np.array([1.0, -0.5])
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x0, v0 = np.array([30.0, 30.0]), np.array([0.3, 0.2])
    sim = _sim(_far_obstacle(), [x0], [v0], heading=theta)
    sim.set_force_body(0, *f_body)
    np.testing.assert_allclose(sim.force_lab(0), R @ f_body, atol=1e-15)
    T, h = 0.02, 0.002
    n = 10
    sim.step(T)
    a = R @ f_body
    assert sim.t_us == 20_000 and sim.substeps == n
    np.testing.assert_allclose(sim.velocities()[0], v0 + a * T, atol=1e-12)  # unit mass: v' = f
    # the position function makes a held force integrate exactly: x = x0 + v0 T + a T^2/2
    np.testing.assert_allclose(sim.positions()[0], x0 + v0 * T + 0.5 * a * T * T, atol=1e-12)


def test_force_is_held_until_replaced_or_cleared_zero_order_hold():
    sim = _sim(_far_obstacle(), [[0.0, 0.0]], [[0.0, 0.0]], heading=0.0, spin=1.0)
    sim.set_force_body(0, 2.0, 0.0)  # heading 0 now: lab force (2, 0), held in the LAB frame
    for _ in range(5):
        sim.step(0.02)  # the sensor frame spins meanwhile; the held lab force does not
    np.testing.assert_allclose(sim.velocities()[0], [2.0 * 0.1, 0.0], atol=1e-12)
    th = sim.heading(0)
    assert th == pytest.approx(0.1)
    sim.set_force_body(0, 0.0, 1.0)  # replaced: body +y at heading 0.1
    sim.step(0.1)
    np.testing.assert_allclose(sim.velocities()[0], [0.2 - 0.1 * math.sin(th), 0.1 * math.cos(th)], atol=1e-12)
    sim.clear_force(0)
    v = sim.velocities()[0].copy()
    sim.step(0.5)
    np.testing.assert_allclose(sim.velocities()[0], v, atol=1e-15)


def test_step_rejects_a_dt_that_is_not_a_whole_number_of_substeps_and_time_does_not_drift():
    sim = _sim(_far_obstacle(), [[0.0, 0.0]])
    with pytest.raises(ValueError):
        sim.step(0.003)
    for _ in range(1000):
        sim.step(0.02)
    assert sim.t_us == 20_000_000 and sim.substeps == 10_000 and sim.t_s == 20.0


def _scripted_run(seed, n_ticks=150):
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.1, 2000)
    sim = WorldSim(ob, [[-11.0, 0.5], [-11.0, -0.5], [-10.6, 0.0]], [[0.5, 0.0]] * 3, 0.1,
                   [0.3, 1.2, -2.0], [0.0, 0.5, -0.2], 360, 30.0, 0.1, 0.01, 0.01, 0.002, seed)
    frng = np.random.default_rng(123)
    scans, speeds = [], []
    for tick in range(n_ticks):
        for k in range(3):
            sim.set_force_body(k, *frng.normal(0.0, 2.0, 2))
        sim.step(0.02)
        if tick % 10 == 0:
            scans.append(sim.scan(tick % 3)[0])
            speeds.append(sim.speed(0))
    return sim, np.array(scans), np.array(speeds)


def test_same_arguments_and_forces_give_bit_identical_runs():
    s1, sc1, sp1 = _scripted_run(seed=7)
    s2, sc2, sp2 = _scripted_run(seed=7)
    assert np.array_equal(s1.positions(), s2.positions())
    assert np.array_equal(s1.velocities(), s2.velocities())
    assert np.array_equal(sc1, sc2) and np.array_equal(sp1, sp2)
    assert s1.collisions == s2.collisions and len(s1.collisions) > 0  # contacts happened
    s3, sc3, _ = _scripted_run(seed=8)
    assert not np.array_equal(sc1, sc3)  # the seed drives the noise


def test_two_robots_pushed_together_report_one_contact_and_min_centre_distance_2r():
    sim = _sim(_far_obstacle(), [[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]])
    sim.set_force_body(0, 1.0, 0.0)
    sim.set_force_body(1, -1.0, 0.0)
    for _ in range(100):  # 2 s: they meet after ~0.9 s and stay pressed together
        sim.step(0.02)
    rr = [e for e in sim.collisions if e.kind == KIND_ROBOT_ROBOT]
    assert len(rr) == 1
    t_s, kind, i, j = rr[0]
    assert (i, j) == (0, 1)
    # free flight until the centre distance is 2r: 2 * (1/2) t^2 = 1 - 0.2
    assert t_s == pytest.approx(math.sqrt(0.8), abs=0.01)
    # impact at ~1.8 m/s closing speed: up to one substep of overlap (3.6 mm) before the solver acts
    assert 0.2 - 4e-3 < sim.min_robot_robot_m <= 0.2
    assert np.linalg.norm(sim.positions()[0] - sim.positions()[1]) == pytest.approx(0.2, abs=1e-3)


def test_robot_sliding_along_the_boundary_is_one_contact_and_min_distance_is_r():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.0, 2000)
    sim = _sim(ob, [[0.0, -5.15]], [[1.0, 0.0]])
    sim.set_force_body(0, 0.0, 2.0)  # pressed onto the bottom of the ellipse while sliding along it
    for _ in range(100):
        sim.step(0.02)
    rb = [e for e in sim.collisions if e.kind == KIND_ROBOT_BOUNDARY]
    assert len(rb) == 1 and rb[0].i == 0 and rb[0].j == -2
    assert rb[0].t_s == pytest.approx(math.sqrt(0.05), abs=0.01)  # (1/2) 2 t^2 = 0.05
    assert 0.1 - 2e-3 < sim.min_robot_boundary_m <= 0.1  # impact at 0.45 m/s: < 1 substep overlap
    assert abs(ob.signed_distance(sim.positions()[0]) - 0.1) < 2e-3
    assert sim.positions()[0][0] > 0.5  # it slid over many segments


def test_contact_episode_reopens_after_the_robots_separate():
    sim = _sim(_far_obstacle(), [[0.0, 0.0], [1.0, 0.0]], [[0.5, 0.0], [-0.5, 0.0]])
    sim.step(1.0)  # meet at t = 0.8 s, inelastic: they stop pressed together
    assert len(sim.collisions) == 1
    sim.set_force_body(0, -1.0, 0.0)
    sim.set_force_body(1, 1.0, 0.0)
    sim.step(1.0)  # pulled apart beyond 2r + contact_release_m
    sim.set_force_body(0, 2.0, 0.0)
    sim.set_force_body(1, -2.0, 0.0)
    sim.step(2.0)  # and pushed together again: a second event
    assert [e.kind for e in sim.collisions] == [KIND_ROBOT_ROBOT] * 2
    assert sim.collisions[0].t_s == pytest.approx(0.8, abs=0.005)


def test_min_distances_include_the_initial_state():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.0, 2000)
    sim = _sim(ob, [[-13.0, 0.0], [-13.0, 1.5]])
    assert sim.min_robot_robot_m == pytest.approx(1.5)
    assert sim.min_robot_boundary_m == pytest.approx(3.0, abs=1e-9)


def test_min_range_blind_zone_and_range_noise_statistics():
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.0, 2000)
    sim = _sim(ob, [[-13.0, 0.0], [-12.75, 0.0]], min_range_m=0.2)
    r, l, _, _ = sim.scan(0)
    assert math.isinf(r[0]) and l[0] == -1  # robot 1 surface at 0.15 m < min_range
    sim = _sim(ob, [[-13.0, 0.0]], range_noise_m=0.05)
    clean = _sim(ob, [[-13.0, 0.0]]).scan(0)[0]
    ok = np.isfinite(clean)
    diffs = np.concatenate([(sim.scan(0)[0][ok] - clean[ok]) for _ in range(50)])
    assert np.std(diffs) == pytest.approx(0.05, rel=0.1) and abs(np.mean(diffs)) < 0.005


def test_speed_is_norm_of_velocity_plus_seeded_noise():
    sim = _sim(_far_obstacle(), [[0.0, 0.0]], [[3.0, 4.0]])
    assert sim.speed(0) == 5.0
    noisy = _sim(_far_obstacle(), [[0.0, 0.0]], [[3.0, 4.0]], speed_noise_m_s=0.1)
    s = np.array([noisy.speed(0) for _ in range(4000)])
    assert np.mean(s) == pytest.approx(5.0, abs=0.01) and np.std(s) == pytest.approx(0.1, rel=0.1)


def test_default_sensor_headings_are_drawn_from_the_seed():
    ob = _far_obstacle()
    mk = lambda seed: WorldSim(ob, [[0, 0], [1, 1]], [[0, 0], [0, 0]], 0.1, None, 0.0, 36, 30.0, 0.0,
                               0.0, 0.0, 0.002, seed)
    assert np.array_equal(mk(1).headings(), mk(1).headings())
    assert not np.array_equal(mk(1).headings(), mk(2).headings())



def test_tracked_minima_equal_every_substeps_exact_distances():
    """The minimum robot-boundary and robot-robot distances, with the boundary queries the bound lets
    ``_track_min_distances`` skip, equal the minima of every substep's exact distances (a query of every
    robot with unbounded reach after each substep), bit for bit: robots pushed about near, onto and along
    the boundary, and into each other."""
    import pymunk
    ob = Obstacle.ellipse([0.0, 0.0], [A, B], 0.1, 2000)
    sim = WorldSim(ob, [[-10.4, 0.5], [-10.4, -0.5], [-10.9, 0.0]], [[0.6, 0.0]] * 3, 0.1,
                   [0.3, 1.2, -2.0], [0.0, 0.5, -0.2], 360, 30.0, 0.1, 0.0, 0.0, 0.002, 7)
    everything = pymunk.ShapeFilter(mask=0b10)

    def exact():
        p = sim.positions()
        rb = min(sim.space.point_query_nearest(tuple(q), 1e9, everything).distance for q in p)
        rr = min(float(np.hypot(*(p[i] - p[j]))) for i in range(3) for j in range(i + 1, 3))
        return rb, rr

    rb, rr = exact()
    rr_start = rr
    frng = np.random.default_rng(11)
    skipped_somewhere = pairs_skipped = False
    for tick in range(300):
        for k in range(3):
            sim.set_force_body(k, *frng.normal(0.0, 3.0, 2) + (2.0 if tick % 100 < 30 else -1.0) * np.array([1.0, 0.0]))
        for _ in range(10):
            before, before_pair = list(sim._boundary_bounds), sim._pair_bound
            sim.step_substeps(1)
            skipped_somewhere |= any(a is b for a, b in zip(before, sim._boundary_bounds))
            pairs_skipped |= sim._pair_bound is before_pair
            b_now, r_now = exact()
            rb, rr = min(rb, b_now), min(rr, r_now)
            assert sim.min_robot_boundary_m == rb and sim.min_robot_robot_m == rr, tick
    assert skipped_somewhere and pairs_skipped and rb < 0.3 and rr < rr_start - 0.03, (rb, rr, rr_start)
    assert any(c.kind == KIND_ROBOT_BOUNDARY for c in sim.collisions)
