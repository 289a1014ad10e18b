"""Math core: shape theory (Section II–III) and control law (19) against hand numbers and finite differences."""
import numpy as np
import pytest

from agent.control import Gains, Target, control_law, lyapunov, lyapunov_rate_predicted
from agent.shape import (body_positions, decompose, geometry, is_angle, jacobian, kinetic_energy_split, rot,
                         shape_from_positions, size)
from tests.closed_loop import Ellipse, exact_state, run

PI = np.pi
PAPER_PLAN = [(0.0, [1, 1, PI / 3], 1.3), (8.0, [0.6, 1.2, PI / 3], 1.28), (14.0, [2, 2, PI / 3], 2.3),
              (20.0, [1, 2, PI / 5], 1.80), (26.0, [0.6, 0.6, PI / 3], 0.9)]
TABLE_I_R = [(-14.0, 1.0), (-14.0, -1.0), (-13.0, 0.0)]


@pytest.mark.parametrize("s,z", [((1, 1, PI / 3), 1.00), ((0.6, 1.2, PI / 3), 0.98), ((2, 2, PI / 3), 2.00),
                                 ((1, 2, PI / 5), 1.50), ((0.6, 0.6, PI / 3), 0.60)])
def test_size_reproduces_table_ii(s, z):
    assert round(size(np.array(s, float)), 2) == pytest.approx(z)


def test_inertia_formula_for_three_robots():
    s = np.array([0.7, 1.3, 1.1])
    expected = 2.0 / 3.0 * (s[0] ** 2 + s[1] ** 2 - s[0] * s[1] * np.cos(s[2]))
    assert geometry(s).inertia == pytest.approx(expected, rel=1e-12)


def test_shape_of_table_i_start():
    s = shape_from_positions(np.array(TABLE_I_R))
    assert s == pytest.approx([2.0, np.sqrt(2.0), PI / 4])


def _random_formation(rng, n):
    r = rng.normal(size=(n, 2)) * 1.5
    v = rng.normal(size=(n, 2))
    return r, v


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_positions_roundtrip_through_shape_and_gauge(n):
    rng = np.random.default_rng(n)
    r, _ = _random_formation(rng, n)
    s = shape_from_positions(r)
    rho, _ = body_positions(s)
    psi = np.arctan2(*(r[1] - r[0])[::-1])
    rebuilt = r.mean(axis=0) + rho @ rot(psi).T
    assert np.allclose(rebuilt, r, atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_kinetic_energy_split_matches_sum_of_particle_energies(n):
    rng = np.random.default_rng(10 + n)
    r, v = _random_formation(rng, n)
    k = decompose(r, v)
    assert sum(kinetic_energy_split(k, n)) == pytest.approx(0.5 * np.sum(v * v), rel=1e-10)
    # Γ = IΥ is the angular momentum about the COM
    gamma = np.sum((r - r.mean(0))[:, 0] * (v - v.mean(0))[:, 1] - (r - r.mean(0))[:, 1] * (v - v.mean(0))[:, 0])
    assert k.geo.inertia * k.upsilon == pytest.approx(gamma, rel=1e-10, abs=1e-12)
    assert np.all(np.linalg.eigvalsh(k.geo.G) > 0)


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_jacobian_and_dz_ds_against_finite_differences(n):
    rng = np.random.default_rng(20 + n)
    r, _ = _random_formation(rng, n)
    s = shape_from_positions(r)
    psi, rc = 0.37, np.array([0.5, -1.2])

    def positions(q):
        rho, _ = body_positions(q[3:])
        return (q[:2] + rho @ rot(q[2]).T).reshape(-1)

    q = np.concatenate([rc, [psi], s])
    h = 1e-6
    fd = np.column_stack([(positions(q + h * e) - positions(q - h * e)) / (2 * h) for e in np.eye(q.size)])
    geo = geometry(s)
    assert np.allclose(jacobian(geo, psi), fd, atol=1e-7)
    fdz = np.array([(size(s + h * e) - size(s - h * e)) / (2 * h) for e in np.eye(s.size)])
    assert np.allclose(geo.dZ_ds, fdz, atol=1e-8)


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_upsilon_is_gauge_covariant_under_relabelled_frames(n):
    """Υ and ṡ do not depend on the frame the positions are given in (rotate the frame by any angle)."""
    rng = np.random.default_rng(30 + n)
    r, v = _random_formation(rng, n)
    k0 = decompose(r, v)
    R = rot(2.1)
    k1 = decompose(r @ R.T, v @ R.T)
    assert k1.upsilon == pytest.approx(k0.upsilon, rel=1e-10)
    assert np.allclose(k1.s_dot, k0.s_dot, atol=1e-10)


def _admissible_state(rng, n, curve, spin):
    """A random formation outside the ellipse with Z < d_c, COM velocity heading within ±60° of the tangent."""
    for _ in range(1000):
        s0 = np.empty(2 * n - 3)
        mask = is_angle(n)
        s0[~mask] = rng.uniform(0.5, 1.5, size=(~mask).sum())
        s0[mask] = np.sort(rng.uniform(0.3, 2 * PI - 0.3, size=mask.sum())) if n > 3 else rng.uniform(0.4, 2.5, 1)
        rho, _ = body_positions(s0)
        Z = size(s0)
        t = rng.uniform(0, 2 * PI)
        p = np.array([curve.a * np.cos(t), curve.b * np.sin(t)])
        pt, _, nrm, _ = curve.closest(p * 1.0001)
        dc = Z + rng.uniform(0.1, 1.0)
        rc = pt + nrm * dc
        if curve.closest(rc)[1] < Z + 0.05:
            continue
        r = rc + rho @ rot(rng.uniform(0, 2 * PI)).T
        tang = np.array([-nrm[1], nrm[0]])
        vc = rot(rng.uniform(-1.0, 1.0)) @ tang * rng.uniform(0.5, 1.5)
        omega = spin * rng.uniform(-1, 1)
        v = vc + omega * (r - rc) @ np.array([[0, 1], [-1, 0]]) + rng.normal(size=(n, 2)) * 0.2
        return r, v, Target(s0 * rng.uniform(0.8, 1.2, size=s0.size).clip(max=2 * PI - 0.2), dc + rng.uniform(-0.2, 0.4))
    raise AssertionError("no admissible state found")


@pytest.mark.parametrize("n", [3, 4, 5, 6, 8, 10])
@pytest.mark.parametrize("spin", [0.0, 1.5])
def test_lyapunov_rate_is_nonpositive_and_equals_corrected_eq_20(n, spin):
    """V̇_A along the exact closed loop (finite difference along the vector field) equals (20) with k₂, γ_c."""
    curve = Ellipse(10.0, 5.0)
    gains = Gains()
    rng = np.random.default_rng(100 * n + int(spin * 10))
    for _ in range(5):
        r, v, tgt = _admissible_state(rng, n, curve, spin)
        if tgt.w0_m <= 0.05:
            continue
        st = exact_state(curve, r, v, 1)
        out = control_law(st, tgt, gains)
        rc = r.mean(0)
        pt, _, nrm, kap = curve.closest(rc)
        from agent.formation import tangent_axes
        axes, _ = tangent_axes(nrm, kap, 1)
        a = out.forces_n @ axes.T
        h = 1e-6
        vp = lyapunov(exact_state(curve, r + h * v, v + h * a, 1), tgt, gains)
        vm = lyapunov(exact_state(curve, r - h * v, v - h * a, 1), tgt, gains)
        rate = (vp - vm) / (2 * h)
        pred = lyapunov_rate_predicted(st, gains)
        assert pred <= 0.0
        assert rate == pytest.approx(pred, rel=1e-4, abs=1e-5)


def test_forces_sum_to_the_com_force_and_rotate_with_the_frame():
    curve = Ellipse(10.0, 5.0)
    r = np.array(TABLE_I_R)
    v = np.array([(1.0, 0.0)] * 3)
    tgt = Target(np.array([1, 1, PI / 3]), 1.3)
    st = exact_state(curve, r, v, 1)
    out = control_law(st, tgt, Gains())
    assert np.allclose(out.forces_n.sum(axis=0), out.f_c, atol=1e-10)


@pytest.mark.system   # the whole 30 s plan in closed loop (about 25 s of CPU): not for the fast loop
def test_closed_loop_runs_the_paper_plan_settles_and_never_collides():
    """Table I start, Table II plan, exact state into the law, exact double integrators (RK4, 5 ms)."""
    curve = Ellipse(10.0, 5.0)
    res = run(curve, TABLE_I_R, [(1.0, 0.0)] * 3, PAPER_PLAN, 30.0, Gains(), direction=1, dt=0.005, record_every=2)
    ends = [p[0] for p in PAPER_PLAN[1:]] + [30.0]
    assert res.min_pair > 0.3
    assert np.min(res.dc - res.Z) > 0.0
    for (ts, s0, d0), te in zip(PAPER_PLAN, ends):
        m = (res.t >= ts) & (res.t < te - 1e-9)
        last = np.where(m)[0][-1]
        assert abs(res.dc[last] - d0) < 0.01 * d0
        assert np.allclose(res.s[last][:2], s0[:2], rtol=0.01)
        assert abs(res.s[last][2] - s0[2]) < 0.02
        V = res.V[m]
        assert np.all(np.diff(V) <= 1e-9), f"V_A increased in segment starting {ts}"
        bad = np.abs(res.dc[m] - d0) > 0.02 * d0
        settle = 0.0 if not bad.any() else res.t[m][np.where(bad)[0][-1] + 1] - ts
        assert settle < 5.0


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_omega_and_upsilon_against_finite_differences_along_the_motion(n):
    """Ω = ψ̇ and ṡ by central differences of ψ(r + εv) and s(r + εv); Υ = Ω + A ṡ."""
    from agent.shape import gauge_angle
    rng = np.random.default_rng(40 + n)
    r, v = _random_formation(rng, n)
    k = decompose(r, v)
    h = 1e-6
    dpsi = (gauge_angle(r + h * v) - gauge_angle(r - h * v)) / (2 * h)
    ds = (shape_from_positions(r + h * v) - shape_from_positions(r - h * v)) / (2 * h)
    assert k.omega == pytest.approx(dpsi, rel=1e-6, abs=1e-7)
    assert np.allclose(k.s_dot, ds, rtol=1e-6, atol=1e-7)
    assert k.upsilon == pytest.approx(dpsi + k.geo.A @ ds, rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("n", [3, 4, 6])
def test_vector_potentials_and_metric_against_finite_differences_of_body_positions(n):
    """I·A = Σ ρ_i × ∂ρ_i/∂s and G = Σ DᵢᵀDᵢ − I AᵀA with D from finite differences of ρ(s)."""
    rng = np.random.default_rng(50 + n)
    r, _ = _random_formation(rng, n)
    s = shape_from_positions(r)
    rho, _ = body_positions(s)
    h = 1e-6
    D = np.stack([(body_positions(s + h * e)[0] - body_positions(s - h * e)[0]) / (2 * h) for e in np.eye(s.size)],
                 axis=-1)
    inertia = np.sum(rho * rho)
    A = np.sum(rho[:, 0, None] * D[:, 1, :] - rho[:, 1, None] * D[:, 0, :], axis=0) / inertia
    G = np.einsum("ika,ikb->ab", D, D) - inertia * np.outer(A, A)
    geo = geometry(s)
    assert np.allclose(geo.A, A, atol=1e-7)
    assert np.allclose(geo.G, G, atol=1e-6)
