"""The analytic ray cast (world/raycast.py) against pymunk's per-ray ``segment_query_first`` on the same
scene: labels equal and ranges equal to 1e-9 m (inf where inf), on the paper's scene and on edge cases
(robots at the boundary, a non-convex curve, polygons with rays through vertices and along edges,
rays grazing discs, occlusion, origins inside a disc, random scenes). Plus printed timings."""

import math
import time

import numpy as np
import pymunk
import pytest

from world.geometry import Obstacle
from world.raycast import RayCaster
from world.sim import WorldSim

TOL_M = 1e-9
A, B = 10.0, 5.0
_worst = {"range_m": 0.0, "scans": 0}


def _paper_ellipse():
    return Obstacle.ellipse([0.0, 0.0], [A, B], 0.0, 2000)


def _trefoil():
    """r = 6 + 1.5 cos(3 theta): three lobes, three notches (non-convex)."""
    th = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
    r = 6.0 + 1.5 * np.cos(3.0 * th)
    return Obstacle.curve(np.stack([r * np.cos(th), r * np.sin(th)], axis=1), 2000)


def _square():
    return Obstacle.polygon([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])


def _l_shape():
    return Obstacle.polygon([[0.0, 0.0], [8.0, 0.0], [8.0, 3.0], [3.0, 3.0], [3.0, 8.0], [0.0, 8.0]])


def _sim(ob, pos, heading=0.0, rays=360, **kw):
    pos = np.asarray(pos, dtype=float).reshape(-1, 2)
    args = dict(radius_m=0.1, sensor_heading_rad=heading, rays=rays, max_range_m=30.0, min_range_m=0.0,
                range_noise_m=0.0, speed_noise_m_s=0.0, step_s=0.002, seed=3)
    args.update(kw)
    return WorldSim(ob, pos, np.zeros_like(pos), **args)


def _assert_same(r_ref, l_ref, r, lab, what=""):
    assert lab.dtype == np.int8 and r.shape == r_ref.shape
    bad = np.flatnonzero((l_ref != lab) | (np.isinf(r_ref) != np.isinf(r)))
    assert not bad.size, (what, bad[:8], l_ref[bad[:8]], lab[bad[:8]], r_ref[bad[:8]], r[bad[:8]])
    hit = np.isfinite(r_ref)
    d = float(np.max(np.abs(r[hit] - r_ref[hit]))) if hit.any() else 0.0
    assert d <= TOL_M, (what, d)
    _worst["range_m"] = max(_worst["range_m"], d)
    _worst["scans"] += 1
    return d


def _compare(sim):
    """Every robot: pymunk's cast vs the analytic one, batched (all robots at once) and single; the two
    analytic casts are bit-identical."""
    n = sim.n_robots
    C = sim.positions()
    hs = sim.headings()
    batch_r, batch_l = sim._caster.cast(C, range(n), hs)
    worst = 0.0
    for k in range(n):
        r_ref, l_ref = sim._cast_pymunk(k)
        single_r, single_l = sim._caster.cast(C, [k], [hs[k]])
        assert np.array_equal(single_r[0], batch_r[k]) and np.array_equal(single_l[0], batch_l[k])
        worst = max(worst, _assert_same(r_ref, l_ref, batch_r[k], batch_l[k], f"robot {k}"))
    return worst


def _outside(ob, p, clearance):
    p = np.asarray(p, dtype=float)
    return not ob.contains(p) and ob.distances(p.reshape(1, 2))[0] >= clearance


def _random_robots(ob, n, rng, radius=0.1, box=17.0, near_boundary=0.5):
    """n robot centres outside the obstacle, no overlaps; about half within 0.6 m of the boundary."""
    pts = []
    while len(pts) < n:
        if rng.random() < near_boundary:
            v = ob.vertices_m[rng.integers(len(ob.vertices_m))]
            q, _, nrm, _ = ob.closest_point(v)
            p = q + nrm * rng.uniform(radius + 1e-4, radius + 0.6)
        else:
            p = rng.uniform(-box, box, 2)
        if _outside(ob, p, radius + 1e-4) and all(math.dist(p, q) >= 2 * radius + 1e-4 for q in pts):
            pts.append(p)
    return np.array(pts)


# ---------------------------------------------------------------------------------------------------


def test_segment_normals_are_chipmunks_bit_for_bit():
    ob = _trefoil()
    rc = RayCaster(ob.vertices_m, 2 * math.pi / 360 * np.arange(360), 0.0, 2 * math.pi / 360, 30.0, 0.1)
    V = ob.vertices_m
    W = np.roll(V, -1, axis=0)
    n = np.array([tuple(pymunk.Segment(None, tuple(a), tuple(b), 0.0).normal) for a, b in zip(V, W)])
    assert np.array_equal(rc._nx, n[:, 0]) and np.array_equal(rc._ny, n[:, 1])


@pytest.mark.parametrize("heading", [0.0, None, 12345.678])
def test_paper_scene_matches_pymunk(heading):
    """The paper's ellipse (10 x 5, 2000 segments) and start; heading 0 puts a vertex exactly on a ray
    (robot 3 at (-13, 0) looks at the vertex (-10, 0) along ray 0), None draws random headings."""
    sim = _sim(_paper_ellipse(), [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]], heading=heading)
    _compare(sim)
    # and while the formation moves (the physics moves the discs; the cast follows)
    sim = _sim(_paper_ellipse(), [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]], heading=heading,
               sensor_spin_rad_s=[0.0, 0.3, -1.1])
    for tick in range(6):
        for k in range(3):
            sim.set_force_body(k, 3.0, 0.5 * k)
        sim.step(0.1)
        _compare(sim)


def test_robots_at_and_near_the_boundary():
    ob = _paper_ellipse()
    rng = np.random.default_rng(11)
    for trial in range(8):
        pts = []
        for gap in (1e-6, 1e-3, 0.05, 0.3):   # centre-to-polyline distance minus the radius
            v = ob.vertices_m[rng.integers(len(ob.vertices_m))]
            q, _, nrm, _ = ob.closest_point(v)
            pts.append(q + nrm * (0.1 + ob.max_sagitta_m + gap))
        _compare(_sim(ob, pts, heading=rng.uniform(-math.pi, math.pi, 4)))
    # a robot pushed into the wall: in contact (pymunk's slop lets it touch the polyline)
    sim = _sim(ob, [[-10.5, 0.0], [-10.5, 0.6], [-11.0, -0.4]], heading=[0.0, 0.7, -2.0])
    for _ in range(20):
        for k in range(3):
            sim.set_force_body(k, 20.0, 0.0)
        sim.step(0.02)
    assert any(c.kind == "robot_boundary" for c in sim.collisions)
    _compare(sim)


def test_non_convex_curve():
    ob = _trefoil()
    rng = np.random.default_rng(5)
    # in the notches (r ~ 4.5 at theta = 60, 180, 300 deg), outside the lobes, far out
    pts = [[4.7 * math.cos(a), 4.7 * math.sin(a)] for a in np.radians([60.0, 180.0, 300.0])]
    pts += [[8.0, 0.0], [-4.0, 7.5], [12.0, -9.0]]
    for heading in (0.0, rng.uniform(-math.pi, math.pi, 6)):
        _compare(_sim(ob, pts, heading=heading))
    for trial in range(6):
        _compare(_sim(ob, _random_robots(ob, 5, rng, box=12.0), heading=rng.uniform(-3, 3, 5)))


@pytest.mark.parametrize("rays", [360, 720, 36, 7])
def test_polygons_rays_through_vertices_and_along_edges(rays):
    """Heading 0 and robots on edge lines and diagonals: rays pass exactly through corners and run along
    edges (collinear segments are never hit; the corner is)."""
    sq = _square()
    _compare(_sim(sq, [[-8.0, -5.0], [-8.0, -8.0], [8.0, 8.0], [5.0, -9.0]], rays=rays))
    _compare(_sim(sq, [[-5.1, 0.0], [-5.1, 0.2], [0.0, 5.1], [-5.0 - 0.1 / math.sqrt(2), -5.0 - 0.1 / math.sqrt(2)]],
                  rays=rays))
    _compare(_sim(sq, [[-8.0, 0.0], [0.0, -9.0], [9.0, 0.0]], heading=math.pi / 2, rays=rays))
    L = _l_shape()
    _compare(_sim(L, [[5.0, 5.0], [5.5, 5.5], [3.1, 9.0], [-2.0, 3.0], [9.0, 3.0]], rays=rays))
    hexagon = Obstacle.polygon([[6 * math.cos(a), 6 * math.sin(a)] for a in np.radians(np.arange(0, 360, 60))])
    _compare(_sim(hexagon, [[9.0, 0.0], [0.0, 9.0], [-7.0, -7.0]], rays=rays))


@pytest.mark.parametrize("offset_rad", [0.0, 1e-12, -1e-12, 1e-9, -1e-9, 1e-7, -1e-7, 1e-5, -1e-5])
def test_rays_grazing_a_disc(offset_rad):
    """Robot 1 is placed so that ray m of robot 0 touches its disc (offset 0: tangent; > 0: just inside
    the disc's angular window; < 0: just outside) -- at 0.3 m, 2 m and 20 m; with the paper's ellipse and
    with an obstacle out of range (nothing but the disc to see)."""
    ell = _paper_ellipse()
    far = Obstacle.ellipse([500.0, 500.0], [1.0, 1.0], 0.0, 16)
    rng = np.random.default_rng(int(abs(offset_rad) * 1e12) + (offset_rad < 0))
    for dist in (0.3, 2.0, 20.0):
        for side in (-1.0, 1.0):
            for _ in range(4):
                while True:
                    p = rng.uniform(-18.0, 18.0, 2)
                    h = rng.uniform(-math.pi, math.pi)
                    m = int(rng.integers(360))
                    th = h + m * 2 * math.pi / 360
                    phi = th + side * (math.asin(0.1 / dist) - offset_rad)
                    c = p + dist * np.array([math.cos(phi), math.sin(phi)])
                    if _outside(ell, p, 0.12) and _outside(ell, c, 0.12):
                        break
                _compare(_sim(ell, [p, c], heading=[h, 0.0]))
                sim = _sim(far, [p, c], heading=[h, 0.0])
                _compare(sim)
                _, l_ref = sim._cast_pymunk(0)
                if abs(offset_rad) > 1e-9:      # the setup does graze: pymunk sees the disc, or just not
                    assert l_ref[m] == (1 if offset_rad > 0 else -1)


def test_occlusion_and_touching_robots():
    ob = _paper_ellipse()
    # a line of robots along +x (each hides the next), a touching pair, a tight cluster
    _compare(_sim(ob, [[-16.0, 0.0], [-14.0, 0.0], [-12.0, 0.0], [-11.5, 0.0]]))
    _compare(_sim(ob, [[-14.0, 0.0], [-13.8, 0.0], [-14.0, 0.2], [-13.8, 0.2]], heading=[0.1, 2.0, -1.0, 3.0]))
    rng = np.random.default_rng(2)
    cluster = []
    while len(cluster) < 8:
        p = np.array([-14.0, 0.0]) + rng.uniform(-0.8, 0.8, 2)
        if all(math.dist(p, q) >= 0.2 for q in cluster):
            cluster.append(p)
    _compare(_sim(ob, cluster, heading=rng.uniform(-3, 3, 8)))


def test_origin_inside_another_disc_is_hit_at_range_zero():
    """Overlapping discs (not reachable by the dynamics, but a valid WorldSim input): Munk2D answers alpha
    = 0 for a shape that contains the ray origin."""
    sim = _sim(_paper_ellipse(), [[-14.0, 0.0], [-13.95, 0.0], [-14.0, 0.5]])
    _compare(sim)
    r, lab = sim._cast(0)
    assert np.all(r == 0.0) and np.all(lab == 1)


def test_convex_front_chain_follows_the_robot_and_falls_back():
    """The convex shortcut (only the front-facing chain binned) against pymunk while a robot jumps round
    the ellipse (the chain's ends walk or are searched afresh), and from inside (no front chain)."""
    ob = _paper_ellipse()
    sim = _sim(ob, [[-14.0, 1.0], [-14.0, -1.0]], heading=[0.3, -0.2])
    assert sim._caster.convex and not RayCaster(_trefoil().vertices_m, sim._bearings_rad, 0.0,
                                                sim.angle_increment_rad, 30.0, 0.1).convex
    C = sim.positions()
    for a in np.radians(np.arange(0.0, 720.0, 7.0)):
        C[0] = [12.0 * math.cos(a), 7.0 * math.sin(a)]
        for k in (0, 1):
            r_ref, l_ref = _pymunk_cast_at(sim, C, k)
            r, lab = sim._caster.cast(C, [k], [sim.heading(k)])
            _assert_same(r_ref, l_ref, r[0], lab[0], f"angle {a:.2f} robot {k}")
    _compare(_sim(ob, [[0.0, 0.0], [3.0, 1.0], [-14.0, 0.0]], heading=[0.4, 1.0, 2.0]))   # two inside


def _pymunk_cast_at(sim, C, k):
    """pymunk's cast with the robots moved to C (bodies and their shapes' cached positions updated)."""
    for body, (x, y) in zip(sim._bodies, C):
        body.position = (float(x), float(y))
        sim.space.reindex_shapes_for_body(body)
    return sim._cast_pymunk(k)


def test_far_obstacle_and_the_range_limit():
    far = Obstacle.ellipse([500.0, 500.0], [1.0, 1.0], 0.0, 16)
    sim = _sim(far, [[0.0, 0.0], [29.85, 0.0], [0.0, 30.5], [-20.0, -20.0]])
    _compare(sim)
    r, lab = sim._cast(0)
    assert lab[0] == 1 and abs(r[0] - 29.75) < 1e-9 and lab[90] == -1 and np.isinf(r[90])


@pytest.mark.parametrize("seed", range(4))
def test_random_scenes(seed):
    rng = np.random.default_rng(100 + seed)
    obstacles = [_paper_ellipse(), Obstacle.ellipse([0.5, -0.5], [A, B], 0.3, 2000), _trefoil(), _square(),
                 _l_shape()]
    for ob in obstacles:
        for trial in range(3):
            n = int(rng.integers(1, 7))
            pts = _random_robots(ob, n, rng)
            rays = int(rng.choice([360, 360, 720, 90]))
            _compare(_sim(ob, pts, heading=rng.uniform(-math.pi, math.pi, n), rays=rays))


def test_scan_equals_scan_pymunk_with_noise_and_blind_zone():
    """The sensor model on top of either cast: same noise draw, same blind zone, same clipping."""
    ob = _paper_ellipse()
    pos = [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0], [-10.3, 0.2]]
    kw = dict(min_range_m=0.25, range_noise_m=0.01, heading=None, sensor_spin_rad_s=0.4)
    s1, s2 = _sim(ob, pos, **kw), _sim(ob, pos, **kw)
    for tick in range(5):
        for k in (0, 1, 2, 3, 0, 2):     # repeated scans of one robot at one state included
            r1, l1, a1, i1 = s1.scan(k)
            r2, l2, a2, i2 = s2.scan_pymunk(k)
            assert (a1, i1) == (a2, i2)
            _assert_same(r2, l2, r1, l1, f"tick {tick} robot {k}")
            assert np.all(r1[np.isfinite(r1)] >= 0.25)
        s1.step(0.02)
        s2.step(0.02)


def test_timing_of_both_casts_printed():
    """Printed, not asserted: us per 360-ray scan (sensor model included) on the paper scene, pymunk's
    per-ray loop vs the analytic cast -- one robot scanned again and again (a single-robot cast each
    time), and every robot once per state as the world node scans them (one batched cast per state).
    240 scans each, in interleaved rounds of 12; the best round counts (this machine is shared)."""
    sims = [_sim(_paper_ellipse(), [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]], heading=None, min_range_m=0.1)
            for _ in range(3)]
    calls = {"pymunk": lambda i: sims[0].scan_pymunk(i % 3), "single": lambda i: sims[1].scan(0),
             "all": lambda i: sims[2].scan(i % 3)}
    best = dict.fromkeys(calls, math.inf)
    for _ in range(20):
        for name, call in calls.items():
            t0 = time.perf_counter()
            for i in range(12):
                call(i)
            best[name] = min(best[name], (time.perf_counter() - t0) / 12)
    p, s, a = (best[k] * 1e6 for k in ("pymunk", "single", "all"))
    print(f"\n[bench] 360-ray scan, 3 robots, 2000-segment ellipse: pymunk {p:.0f} us; analytic {s:.1f} us "
          f"single robot ({p / s:.1f}x), {a:.1f} us per robot when all scan at once ({p / a:.1f}x)")


def test_worst_range_difference_printed():
    print(f"\n[raycast] {_worst['scans']} scans compared with pymunk, worst |range difference| "
          f"{_worst['range_m']:.2e} m")
