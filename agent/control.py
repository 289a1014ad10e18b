"""Control law (19) and Lyapunov function (13) for boundary following in formation, made to scale.

Pure functions of a :class:`agent.formation.FormationState` (tangent frame) and a plan target.

What is the paper's and what changed (docs: "The law at scale"). Generalised forces are conjugate to
(r_c, ψ, s) with ψ held fixed: Jᵀ f = (f_c, u_g, u_s) gives one force per robot (PAPER-NOTES "Which
force is u_s?"). The COM part f_c and the boundary barrier are (19) unchanged. Three things changed,
each measured (``deploy/bench/spectral`` and ``tests/unit/agent/test_sampled_data.py``):

* **Shape damping in the kinetic metric** (``gains.shape_damping = "kinetic"``, the default):
  u_g = −k₃ I Υ and u_s = −F − k₃ G ṡ − k₃ I A Υ + f̃ ∇Z, which in robot forces is exactly
  −k₃ (vᵢ − v_c): each robot's velocity relative to the formation's COM is damped at rate k₃, whatever N
  and the shape variables. Then V̇_A = −k₂ γ_c sin²(φ_c/2)/cos(φ_c/2) − k₃ I Υ² − k₃ ṡᵀ G ṡ ≤ 0.
  The paper's Euclidean form (u_g = −k₃ Υ, u_s = −F − k₃ ṡ − k₃ A Υ + f̃ ∇Z, V̇_A = … − k₃ Υ² − k₃ |ṡ|²)
  damps a mode of the shape metric G at rate k₃ / λ(G): on 0.5 m-spaced rings λ_min(G) falls to
  0.006 at N = 20, a −480 /s pole that no 20 Hz or 50 Hz zero-order hold survives. It stays available
  (``"euclidean"``).
* **Shape variables chosen for conditioning** (``gains.shape_chart = "auto"``): the fan's root and
  baseline robot are chosen from the desired shape, whatever the robots' numbering, so that the
  stiffest mode of the shape potential, max eig(G⁻¹ ∇²U), is as soft as it can be; the baseline is a
  long chord instead of the first two robots' 0.5 m. ``"paper"``: root robot 0, baseline robot 1. The
  plan's s is given in the paper's fan (robot 0, robot 1); the law re-expresses it in its chart.
* **Every pair protected at contact**: the fan's distance variables (root–k pairs) carry
  h(s) = k_s (s − s⁰)²/(s − c) and every other pair h_p(d) = k_pair (d − d⁰)²/(d − c), with c the
  contact distance of two discs (2 × radius; 0 for the paper's point robots). Each has a unique
  stationary point at its target and blows up at contact, so (A1)–(A6) hold and Theorem 4.1's third
  claim covers every pair of discs, not only points. The angle variables keep the two-sided
  h(a) = 2π k_s (a − a⁰)² / (a (2π − a)).

V_L uses Σh (not ½Σh, PAPER-NOTES) so that F = ∇U is what (17) differentiates.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from agent import shape_kernels
from agent.formation import FormationState, formation_state
from protocol.scenario import SHAPE_CHARTS, GainsConfig as Gains  # noqa: F401  (declared once: the scenario's [gains])
from agent.shape import TWO_PI, ShapeGeometry, body_positions, geometry, is_angle, jacobian, shape_from_positions, size

MIN_DENOM = 0.05  # floor on 1 − κ n (only reached far inside a concave bend)
BASELINE_CANDIDATES = 3   # chart search: for each root, the farthest robots tried as the baseline


@dataclass(frozen=True)
class Chart:
    """The law's shape variables: the fan from robot ``order[0]`` with baseline robot ``order[1]``;
    chart index a is robot ``order[a]``. ``pairs``: chart-index pairs with a pair barrier (every pair
    not joined by a distance variable), with their target distances ``pair_d0`` (m); ``s0``: the target
    shape in this chart."""

    order: np.ndarray
    s0: np.ndarray
    pairs: np.ndarray       # (P, 2) chart indices
    pair_d0: np.ndarray     # (P,) m
    identity: bool
    score: float            # max eig G⁻¹∇²U at s⁰ (1/s²): the stiffest potential mode

    @property
    def pair_index(self) -> tuple[np.ndarray, np.ndarray]:
        """The pairs' two chart indices, as contiguous arrays (for the compiled potential)."""
        return self._pair_index

    def __post_init__(self):
        object.__setattr__(self, "_pair_index", (np.ascontiguousarray(self.pairs[:, 0], dtype=np.int64),
                                                 np.ascontiguousarray(self.pairs[:, 1], dtype=np.int64)))


@dataclass(frozen=True)
class Target:
    """A plan segment's desired shape s⁰ (the paper's fan: root robot 0, baseline robot 1) and COM–
    boundary distance d⁰ (m); ``contact_m``: the distance at which two robots touch (2 × radius)."""

    s0: np.ndarray
    dc0_m: float
    contact_m: float = 0.0
    _key: tuple = field(init=False, repr=False, compare=False)

    _w0: float = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_key", tuple(float(x) for x in np.asarray(self.s0, dtype=float)))
        object.__setattr__(self, "_w0", float(self.dc0_m - size(self.s0)))

    @property
    def w0_m(self) -> float:
        """d⁰ − Z(s⁰): the planned margin of (12)."""
        return self._w0

    def chart(self, gains: Gains) -> Chart:
        return _chart(self._key, float(self.contact_m), gains.shape_chart, float(gains.k_s), float(gains.k_pair))


def _pairs(n: int) -> np.ndarray:
    """Chart-index pairs with a pair barrier: every pair."""
    return np.array([(j, k) for j in range(n) for k in range(j + 1, n)], dtype=int).reshape(-1, 2)


def _potential_hessian(s0c: np.ndarray, geo: ShapeGeometry, pairs: np.ndarray, d0: np.ndarray, contact: float,
                       k_s: float, k_pair: float) -> np.ndarray:
    """∇²U at its minimum s⁰ (chart variables): diagonal barriers plus Σ 2k_p/(d⁰ − c) ∇d ∇dᵀ."""
    ang = is_angle(geo.rho.shape[0])
    h = np.empty_like(s0c)
    h[ang] = 4.0 * np.pi * k_s / (s0c[ang] * (TWO_PI - s0c[ang]))
    h[~ang] = 2.0 * k_s / s0c[~ang]
    H = np.diag(h)
    if len(pairs) and k_pair > 0.0:
        j, k = pairs[:, 0], pairs[:, 1]
        dv = geo.rho[j] - geo.rho[k]
        u = dv / d0[:, None]
        grad = np.einsum("pa,pam->pm", u, geo.D[j] - geo.D[k])
        H += np.einsum("p,pm,pn->mn", 2.0 * k_pair / np.maximum(d0 - contact, 1e-9), grad, grad)
    return H


def _stiffness(order: np.ndarray, rho0: np.ndarray, contact: float, k_s: float, k_pair: float):
    """(score, s⁰ in the chart, pair distances): max eig(G⁻¹ ∇²U) at the target in chart ``order``."""
    r = rho0[order]
    s0c = shape_from_positions(r)
    geo = geometry(s0c)
    pairs = _pairs(len(order))
    d0 = np.hypot(*(r[pairs[:, 0]] - r[pairs[:, 1]]).T) if len(pairs) else np.zeros(0)
    H = _potential_hessian(s0c, geo, pairs, d0, contact, k_s, k_pair)
    try:
        w = np.linalg.eigvals(np.linalg.solve(geo.G, H))
    except np.linalg.LinAlgError:
        return np.inf, s0c, d0
    return float(np.max(w.real)), s0c, d0


@lru_cache(maxsize=256)
def _chart(s0_key: tuple, contact: float, mode: str, k_s: float, k_pair: float) -> Chart:
    """The chart of a target (deterministic: every robot computes the same one from the plan).

    ``auto``: for every root, the BASELINE_CANDIDATES farthest robots as baseline; the chart with the
    softest stiffest mode wins (ties, within 1e-9 relative, to the lowest (root, baseline) in robot
    numbering). The remaining robots keep their numbering order."""
    s0 = np.asarray(s0_key, dtype=float)
    n = (len(s0) + 3) // 2
    rho0, _ = body_positions(s0)
    candidates = [np.arange(n)]
    if mode == "auto":
        for root in range(n):
            dist = np.hypot(*(rho0 - rho0[root]).T)
            dist[root] = -1.0
            for b in np.argsort(-dist, kind="stable")[:min(BASELINE_CANDIDATES, n - 1)]:
                rest = [k for k in range(n) if k not in (root, b)]
                candidates.append(np.array([root, int(b), *rest]))
    elif mode != "paper":
        raise ValueError(f"gains.shape_chart: must be one of {SHAPE_CHARTS}, got {mode!r}")
    scored = [(_stiffness(c, rho0, contact, k_s, k_pair), c) for c in candidates]
    best = min(sc[0] for sc, _ in scored)
    (score, s0c, d0), order = next((sc, c) for sc, c in scored if sc[0] <= best * (1.0 + 1e-9))
    return Chart(order=order, s0=s0c, pairs=_pairs(n), pair_d0=d0, identity=bool(np.all(order == np.arange(n))),
                 score=score)


_CHARTED: list = [None, None, None]     # the last (state, chart, state in the chart): law and monitor share it


def in_chart(st: FormationState, chart: Chart) -> FormationState:
    """The state with its robots in chart order (s, ṡ, G, A, J of the chart; COM quantities unchanged)."""
    if chart.identity:
        return st
    if _CHARTED[0] is st and _CHARTED[1] is chart:
        return _CHARTED[2]
    out = formation_state(st.positions_m[chart.order], st.velocities_m_s[chart.order], st.kappa_1_m)
    _CHARTED[:] = [st, chart, out]
    return out


def barrier_w(w: float, w0: float, k_w: float) -> tuple[float, float]:
    """(h̃(w), f̃(w)) for the boundary barrier; h̃ = +inf for w ≤ 0."""
    if w <= 0.0:
        return np.inf, -np.inf
    return k_w * (w - w0) ** 2 / w, k_w * (w * w - w0 * w0) / (w * w)


def shape_potential(s: np.ndarray, geo: ShapeGeometry, chart: Chart, contact: float, gains: Gains
                    ) -> tuple[float, np.ndarray]:
    """(U(s), F(s) = ∂U/∂s) in chart variables: per-variable barriers plus every pair's barrier.

    Distances x: k_s (x − x⁰)²/x; angles a: k_s 2π (a − a⁰)²/(a(2π − a)); pairs at distance d:
    k_pair (d − d⁰)²/(d − c), c the contact distance; U = +inf outside (s ≤ 0, an angle ≥ 2π, a pair at
    contact). Compiled: ``agent.shape_kernels.potential``."""
    pj, pk = chart.pair_index
    U, F = shape_kernels.potential(np.ascontiguousarray(s, dtype=float), chart.s0, geo.rho, geo.D, pj, pk,
                                   chart.pair_d0, float(contact), float(gains.k_s), float(gains.k_pair))
    return float(U), F


def lyapunov(st: FormationState, target: Target, gains: Gains) -> float:
    """V_A of (13) with V_L = U + ½IΥ² + ½ṡᵀGṡ; +inf outside the admissible set."""
    chart = target.chart(gains)
    st = in_chart(st, chart)
    geo = st.kin.geo
    w = st.d_c_m - geo.Z
    h_w, _ = barrier_w(w, target.w0_m, gains.k_w)
    c = np.cos(0.5 * st.phi_c_rad)
    if c <= 0.0 or not np.isfinite(h_w):
        return np.inf
    U, _ = shape_potential(st.kin.s, geo, chart, target.contact_m, gains)
    sd = st.kin.s_dot
    return float(h_w - 2.0 * np.log(c) + U + 0.5 * geo.inertia * st.kin.upsilon ** 2 + 0.5 * sd @ geo.G @ sd)


def lyapunov_rate_predicted(st: FormationState, gains: Gains) -> float:
    """(20) corrected for k₂ and γ_c, for the law's damping: kinetic −k₂ γ_c sin²(φ_c/2)/cos(φ_c/2)
    − k₃ I Υ² − k₃ ṡᵀGṡ (the internal kinetic energy's rate, chart-free); Euclidean … − k₃ Υ² − k₃ |ṡ|²
    (the paper's, in the paper's chart)."""
    half = 0.5 * st.phi_c_rad
    sd, geo = st.kin.s_dot, st.kin.geo
    head = -gains.k2 * st.gamma_c_m_s * np.sin(half) ** 2 / np.cos(half)
    if gains.shape_damping == "kinetic":
        return float(head - gains.k3 * geo.inertia * st.kin.upsilon ** 2 - gains.k3 * sd @ geo.G @ sd)
    return float(head - gains.k3 * st.kin.upsilon ** 2 - gains.k3 * sd @ sd)


@dataclass(frozen=True)
class ControlOutput:
    """Forces (N, 2) on every robot in the tangent frame (N), robot order, and the law's intermediate
    terms (u_s in the chart's variables)."""

    forces_n: np.ndarray
    v_c: float
    u_c: float
    u_g: float
    u_s: np.ndarray
    f_c: np.ndarray
    w_m: float


LAUNCH_ENTER_M_S = 0.2   # below this COM speed the formation is launched, not steered by (19) ...
LAUNCH_EXIT_M_S = 0.5    # ... until it moves along the boundary this fast (hysteresis)


def control_law(st: FormationState, target: Target, gains: Gains, dt_s: float = 0.0,
                launch: bool = False) -> ControlOutput:
    """Control law (19) with v_c = −k₁(γ_c − 1), in the target's chart; returns one force per robot
    (tangent frame, robot order). ``dt_s`` > 0: the force is held for that period (zero-order hold) and
    the COM part is its sampled-data form; 0: the continuous law of the paper.

    ``launch``: the start from rest. (19) steers the COM's velocity direction φ_c, which a formation at
    rest does not have (and a noisy estimate of a slow one points anywhere). Launched, the COM is
    accelerated along the boundary's tangent x_o (the direction of travel) towards 1 m/s, its normal
    velocity damped, f_c = N k₁ ((1 − v_x) x_o − v_y y_o), while the shape and Υ parts and the boundary
    barrier's ∇Z term act as in (19); V_A is not defined until γ_c > 0 (``agent.core`` hands over at
    LAUNCH_EXIT_M_S)."""
    chart = target.chart(gains)
    st = in_chart(st, chart)
    kin, geo = st.kin, st.kin.geo
    n = st.n_robots
    w = st.d_c_m - geo.Z
    _, f_w = barrier_w(max(w, 1e-6), target.w0_m, gains.k_w)
    _, F = shape_potential(kin.s, geo, chart, target.contact_m, gains)
    phi = st.phi_c_rad
    denom = max(1.0 - st.kappa_1_m * st.n_c_m, MIN_DENOM)
    u_c = (st.kappa_1_m * np.cos(phi) / denom - 2.0 * st.s_n * np.cos(0.5 * phi) ** 2 * f_w
           + gains.k2 * np.sin(0.5 * phi))
    v_c = -gains.k1 * (st.gamma_c_m_s - 1.0)
    if gains.shape_damping == "kinetic":
        u_g = -gains.k3 * geo.inertia * kin.upsilon
        u_s = -F - gains.k3 * (geo.G @ kin.s_dot) - gains.k3 * geo.inertia * geo.A * kin.upsilon + f_w * geo.dZ_ds
    else:
        u_g = -gains.k3 * kin.upsilon
        u_s = -F - gains.k3 * kin.s_dot - gains.k3 * geo.A * kin.upsilon + f_w * geo.dZ_ds
    x_c = np.array([np.cos(phi), -np.sin(phi)])
    y_c = np.array([np.sin(phi), np.cos(phi)])
    gamma = st.gamma_c_m_s
    if launch:
        vc = kin.v_c
        f_c = n * gains.k1 * np.array([1.0 - vc[0], -vc[1]])
    elif dt_s > 0.0:
        # Sampled-data COM force: the velocity the continuous law would reach after one held period,
        # its speed changed by v_c Δt and its heading turned by γ u_c Δt (the path curvature is u_c),
        # reached exactly by a force held over Δt. The continuous form's γ² u_c y_c, held, turns the
        # velocity and also lengthens it by a factor √(1 + (γ u_c Δt)²): at 20 Hz after a head-on start
        # that pumped γ from 1 to 8 m/s in 2 s (γ² feeds back into the next turn). Equal to the
        # continuous law to first order in Δt.
        turn = gamma * u_c * dt_s
        v_next = (gamma + v_c * dt_s) * (np.cos(turn) * x_c + np.sin(turn) * y_c)
        f_c = n * (v_next - gamma * x_c) / dt_s
    else:
        f_c = n * (v_c * x_c + gamma ** 2 * u_c * y_c)
    Q = np.concatenate([f_c, [u_g], u_s])
    J = jacobian(geo, kin.psi)
    forces_chart = shape_kernels.solve(np.ascontiguousarray(J.T), Q).reshape(n, 2)
    forces = np.empty_like(forces_chart)
    forces[chart.order] = forces_chart
    return ControlOutput(forces_n=forces, v_c=float(v_c), u_c=float(u_c), u_g=float(u_g), u_s=u_s, f_c=f_c,
                         w_m=float(w))
