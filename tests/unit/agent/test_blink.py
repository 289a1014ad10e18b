"""Identity by motion (agent.blink): the schedule's moves end at rest where they began, and robots at rest
decode each other's codes from unlabelled scans, whatever the formation's symmetry; a body that never
moves is no one; a cycle disturbed by another motion is not decoded."""
import math

import numpy as np
import pytest

from agent.blink import PEAK_M, Blinker, n_bits
from agent.perception import segment_scan
from synthetic_scan import cast_scan, ellipse

POLY = ellipse(10.0, 5.0).polyline(40_000)


def ring(n: int, radius: float, centre=(-17.25, 0.0)) -> np.ndarray:
    a = np.pi / 2 + 2 * np.pi * np.arange(n) / n
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def run_cycle(P: np.ndarray, hz: float = 20.0, sigma: float = 0.01, members=None, decode=None, push=None,
              seed: int = 1):
    """Every robot in ``members`` (default all) runs its Blinker over one cycle on exact scans with range
    noise; unit-mass ZOH kinematics. ``decode(k, tick)``: whether robot k still decodes this cycle;
    ``push(tick)``: an extra force (N, 2) acting that tick. Returns {robot: [(true id, decoded id)]}."""
    n = len(P)
    members = list(range(n)) if members is None else members
    bl = {k: Blinker(k, n, hz, 1, sigma) for k in members}
    P, V = P.copy(), np.zeros_like(P)
    rng = np.random.default_rng(seed)
    first = bl[members[0]]
    out = {}
    for tick in range(first.epoch, first.epoch + first.cycle_ticks):
        discs = {}
        for k in members:
            s = cast_scan(P[k], POLY, {j: P[j] for j in range(n) if j != k}, noise_m=sigma, rng=rng)
            seg = segment_scan(s.ranges_m, s.angle_min_rad, s.angle_increment_rad, 0.1, sigma)
            discs[k] = seg.centres_m
            bl[k].watch(tick, seg.centres_m, True, True if decode is None else decode(k, tick))
            if bl[k].decoded:
                got = []
                for pos, j in bl[k].decoded:
                    true = min((i for i in range(n) if i != k), key=lambda i: np.hypot(*(P[i] - P[k] - pos)))
                    got.append((true, j))
                out[k] = got
                bl[k].decoded = []
        F = np.zeros_like(P)
        for k in members:
            f = bl[k].own_force(tick, discs[k])
            if f is not None:
                F[k] = f
        if push is not None:
            F = F + push(tick)
        dt = 1.0 / hz
        P, V = P + V * dt + 0.5 * F * dt * dt, V + F * dt
    return out, P


@pytest.mark.parametrize("hz", [20.0, 50.0])
def test_every_move_ends_at_rest_where_it_began_and_reaches_the_peak(hz):
    b = Blinker(0, 20, hz, 1)                    # robot 0: code 1, moves in slot 0
    b.watch(b.epoch, np.array([[1.0, 0.0]]), True)
    x = v = 0.0
    peak = 0.0
    for p in range(b.slot):
        # where the robot's own forces have taken it at the scan of each tick, as it accounts for it
        assert np.hypot(*b.own_offset(b.epoch + p)) == pytest.approx(abs(x), abs=1e-12)
        f = b.own_force(b.epoch + p, np.array([[1.0, 0.0]]))
        a = 0.0 if f is None else -f[0]           # (away from the disc at +x)
        x, v = x + v / hz + 0.5 * a / hz ** 2, v + a / hz
        peak = max(peak, abs(x))
    assert abs(v) < 1e-9 and abs(x) < 1e-9 and peak == pytest.approx(PEAK_M, rel=1e-9)
    assert b.force_n <= 50.0        # within the actuators' saturation
    assert n_bits(20) == 5 and n_bits(3) == 2 and n_bits(6) == 3 and n_bits(10) == 4


def test_codes_are_distinct_and_never_zero():
    for n in (3, 4, 6, 10, 20, 31):
        codes = {Blinker(k, n, 20.0, 1).code for k in range(n)}
        assert len(codes) == n and 0 not in codes and max(codes) < 2 ** n_bits(n)


@pytest.mark.parametrize("n,radius", [(3, 0.6), (4, 0.7), (6, 0.9), (10, 1.2), (20, 1.6)])
def test_a_symmetric_ring_at_rest_is_named_by_every_robot_without_error(n, radius):
    out, P_end = run_cycle(ring(n, radius))
    assert set(out) == set(range(n))                       # every robot decoded a cycle
    named_by = {j: 0 for j in range(n)}
    for k, got in out.items():
        assert all(t == j for t, j in got), (k, [g for g in got if g[0] != g[1]])
        for _, j in got:
            named_by[j] += 1
    # a disc hidden behind a neighbour's move at one scan is left for that cycle (the others name it)
    assert min(named_by.values()) >= 0.75 * (n - 1), named_by
    assert np.allclose(P_end, ring(n, radius), atol=1e-6)   # the moves left everyone where it was


def test_a_body_that_never_moves_is_no_one():
    P = ring(6, 0.9)
    out, _ = run_cycle(P, members=[0, 1, 2, 3, 4])           # robot 5: a killed robot's body at rest
    for k, got in out.items():
        assert all(t == j for t, j in got) and 5 not in {j for _, j in got}


def test_a_cycle_with_another_motion_is_not_decoded():
    """Robot 2 (code 3: slots 0 and 1) comes under control after slot 0: its half code would read as robot
    0's. Its messages say so (a non-zero force), so every robot stops watching: nothing is decoded."""
    P = ring(6, 0.9)
    first = Blinker(0, 6, 20.0, 1)
    mid = first.epoch + first.slot + 1
    out, P_end = run_cycle(P, decode=lambda k, tick: tick < mid)
    assert out == {}
    assert np.allclose(P_end, P, atol=1e-6)   # (every robot still made all its moves, back at rest)
    out, _ = run_cycle(P)                  # (undisturbed, the same cycle names everyone)
    assert set(out) == set(range(6)) and all(t == j for got in out.values() for t, j in got)


def test_the_schedule_is_shared_and_quiet_at_the_end_of_a_cycle():
    b = Blinker(3, 10, 20.0, 1)
    assert b.where(b.epoch - 1) is None and b.where(b.epoch) == (0, 0, 0)
    quiet = range(b.epoch + b.bits * b.slot, b.epoch + b.cycle_ticks)
    assert len(quiet) > 0 and all(b.where(t) is None for t in quiet)
    assert b.where(b.epoch + b.cycle_ticks) == (1, 0, 0)
    assert math.isclose(b.epoch / 20.0, 1.0)
