"""Sampled-data honesty of law (19) at scale: the zero-order-hold closed loop's spectral radius, the
chart the law chooses, and random admissible formations in any robot order (deploy/analysis/spectral.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from agent.control import Gains, Target, control_law
from agent.formation import state_from_frame, tangent_axes
from agent.shape import body_positions, shape_from_positions
from deploy.analysis.spectral import ring_shape, spectral_radius


def _ring_dc(s0) -> float:
    rho, _ = body_positions(s0)
    return float(np.sqrt(np.sum(rho * rho))) + 0.44


@pytest.mark.parametrize("n", [3, 6, 10, 20])
@pytest.mark.parametrize("rate_hz", [20.0, 50.0])
def test_zoh_spectral_radius_of_the_default_law_about_a_ring_is_below_one(n, rate_hz):
    s0 = ring_shape(n)
    assert spectral_radius(s0, _ring_dc(s0), Gains(), rate_hz) < 0.99


@pytest.mark.parametrize("n,rate_hz", [(6, 20.0), (10, 50.0), (20, 20.0), (20, 50.0)])
def test_the_papers_euclidean_damping_in_the_papers_fan_is_unstable_sampled_at_scale(n, rate_hz):
    """The mechanism of the scale failure: −k₃ ṡ damps a mode of G at k₃/λ(G) (λ_min(G) = 0.006 at
    N = 20); sampled at 20 or 50 Hz that pole leaves the unit circle (the paper's gains, k₃ = 3)."""
    s0 = ring_shape(n)
    g = dataclasses.replace(Gains(), shape_damping="euclidean", shape_chart="paper", k3=3.0)
    assert spectral_radius(s0, _ring_dc(s0), g, rate_hz) > 1.0


def test_the_chart_of_a_ring_takes_a_diameter_as_its_baseline():
    for n in (4, 10, 20):
        chart = Target(ring_shape(n), 9.0, 0.2).chart(Gains())
        root, base = chart.order[:2]
        assert (base - root) % n == n // 2, chart.order[:3]


def _random_formation(rng, n):
    """N robots, every pair at least 0.3 m apart (surface gap ≥ 0.1 m for 0.1 m discs), in a disc
    whose radius grows with N, numbered at random."""
    pts = []
    radius = 0.45 * np.sqrt(n)
    while len(pts) < n:
        p = rng.uniform(-radius, radius, 2)
        if all(np.hypot(*(p - q)) >= 0.3 for q in pts):
            pts.append(p)
    return np.array(pts)


def _forces_at(r, v, target, gains, dt):
    axes = tangent_axes(np.array([0.0, 1.0]), 0.0, 1)[0]
    rc = r.mean(axis=0)
    st = state_from_frame(r, v, np.array([rc[0], 0.0]), axes, 0.0)
    return control_law(st, target, gains, dt).forces_n @ axes.T


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(n=st.integers(3, 20), seed=st.integers(0, 2 ** 31 - 1), rate=st.sampled_from([20.0, 50.0]))
def test_any_admissible_formation_in_any_robot_order_is_stable_sampled(n, seed, rate):
    """Random formations (pairs ≥ 0.3 m), random numbering: the ZOH loop about the formation is stable,
    and relabelling the robots relabels the forces (the law's chart follows the formation, not the
    numbering, up to the ties of a symmetric shape)."""
    rng = np.random.default_rng(seed)
    r = _random_formation(rng, n)
    s0 = shape_from_positions(r)
    rho, _ = body_positions(s0)
    dc = float(np.sqrt(np.sum(rho * rho))) + rng.uniform(0.2, 1.0)
    assert spectral_radius(s0, dc, Gains(), rate) < 1.0
    perm = rng.permutation(n)
    s0p = shape_from_positions(r[perm])
    r_now = r + np.array([0.0, dc]) + rng.normal(scale=0.05, size=r.shape)
    v_now = np.tile([-1.0, 0.0], (n, 1)) + rng.normal(scale=0.1, size=r.shape)
    f = _forces_at(r_now, v_now, Target(s0, dc, 0.2), Gains(), 1.0 / rate)
    fp = _forces_at(r_now[perm], v_now[perm], Target(s0p, dc, 0.2), Gains(), 1.0 / rate)
    assert np.allclose(fp, f[perm], atol=1e-8)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(n=st.integers(3, 20), seed=st.integers(0, 2 ** 31 - 1), rate=st.sampled_from([20.0, 50.0]),
       at_rest=st.booleans())
def test_any_admissible_start_reaches_its_formation_sampled(n, seed, rate, at_rest):
    """Any formation (pairs ≥ 0.3 m, numbered at random) started near its shape at any orientation,
    anywhere round the ellipse with d_c > Z, at rest or with random velocities (each robot its own
    direction, up to 1 m/s): the firmware's sampled law on the exact state keeps every pair apart and
    d_c − Z > 0, and ends within 2 %. (A start far from the target shape — robots that must change
    places — is not covered: at 20 Hz such a reorganisation can step over a barrier between two
    samples; see the docs, "What breaks first".)"""
    from closed_loop import Ellipse, run_sampled
    rng = np.random.default_rng(seed)
    curve = Ellipse(10.0, 5.0)
    shape = _random_formation(rng, n)
    s0 = shape_from_positions(shape)
    rho, _ = body_positions(s0)
    z = float(np.sqrt(np.sum(rho * rho)))
    dc0 = z + rng.uniform(0.3, 1.0)
    th = rng.uniform(0.0, 2.0 * np.pi)
    foot = np.array([10.0 * np.cos(th), 5.0 * np.sin(th)])
    normal = np.array([5.0 * np.cos(th), 10.0 * np.sin(th)])
    start = shape - shape.mean(axis=0) + rng.uniform(-0.05, 0.05, shape.shape)   # near the shape, any turn
    com = foot + normal / np.hypot(*normal) * (z + rng.uniform(0.3, 1.5))
    if curve.closest(com)[1] <= np.sqrt(np.sum(start ** 2)) + 0.2:
        return
    r0 = com + start @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    v0 = np.zeros((n, 2)) if at_rest else rng.uniform(0.0, 1.0, n)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    res, min_w = run_sampled(curve, r0, v0, [(0.0, s0, dc0)], 10.0, rate_hz=rate)
    assert res.min_pair > 0.2 and min_w > 0.0, (res.min_pair, min_w)
    final = res.r[-1]
    iu = np.triu_indices(n, 1)
    d = np.hypot(*(final[:, None] - final[None]).transpose(2, 0, 1))[iu]
    d0 = np.hypot(*(rho[:, None] - rho[None]).transpose(2, 0, 1))[iu]
    assert np.max(np.abs(d - d0) / d0) < 0.02
    assert abs(res.dc[-1] - dc0) < 0.02 * dc0
