"""Shape theory of a planar formation of N unit-mass point robots (paper Sections II–III).

Pure functions, no I/O. Positions may be given in *any* planar frame (a robot's sensor frame, the
boundary tangent frame, the lab frame in oracles): every scalar returned here (s, ṡ, I, A, G, Z, Ω, Υ)
is frame-independent; vectors come back in the frame they went in.

Shape variables — a "fan" from robot 0 (robot 1 of the paper), 2N − 3 of them:

* ``s[0] = |r₁ − r₀|``                                    (paper's s₁)
* for k = 2 … N−1:
  ``s[2k−3] = |r_k − r₀|``                                  (a distance, paper's s₂ for k = 2)
  ``s[2k−2] = angle from (r₁ − r₀) to (r_k − r₀) in [0, 2π)`` (an angle, paper's s₃ for k = 2)

For N = 3 this is exactly the paper's Fig. 1 choice. The gauge frame has its x-axis along r₁ − r₀
(angle ψ in the frame the positions are given in) and its origin at the centre of mass, so
``r_i = r_c + R(ψ) ρ_i(s)`` with COM-centred body positions ρ_i (``sum ρ_i = 0``).

Collision cover (Theorem 4.1, claim 3): a pair (0, k) collides only if a distance variable → 0; the
pair (1, k) collides only if s[2k−3] = s[0] and the angle s[2k−2] → 0 or 2π, which the angle barrier
rules out; pairs (j, k) with j, k ≥ 2 (they exist for N ≥ 4) are *not* covered by the variables and get
an added pair barrier (see :func:`unprotected_pairs` and ``agent.control``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent import shape_kernels

TWO_PI = 2.0 * np.pi
E = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotation by +90°


def n_shape(n_robots: int) -> int:
    """Number of shape variables, 2N − 3."""
    if n_robots < 3:
        raise ValueError(f"a formation needs N >= 3 robots, got {n_robots}")
    return 2 * n_robots - 3


def n_robots_of(n_s: int) -> int:
    """Inverse of :func:`n_shape`."""
    return (n_s + 3) // 2


def is_angle(n_robots: int) -> np.ndarray:
    """Boolean mask over s: True where the variable is an angle (rad), False for a distance (m)."""
    mask = np.zeros(n_shape(n_robots), dtype=bool)
    mask[2::2] = True
    return mask


def unprotected_pairs(n_robots: int) -> list[tuple[int, int]]:
    """Robot pairs whose collision is not excluded by the barriers on s alone (j, k ≥ 2)."""
    return [(j, k) for j in range(2, n_robots) for k in range(j + 1, n_robots)]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Planar cross product a × b = a_x b_y − a_y b_x (broadcasts over leading axes)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def rot(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def shape_from_positions(r: np.ndarray) -> np.ndarray:
    """Shape variables s (2N−3,) from positions r (N, 2) in any frame: s[0] = |r₁ − r₀|, then per robot
    k ≥ 2 |r_k − r₀| and the angle from r₁ − r₀ to r_k − r₀ in [0, 2π) (``agent.shape_kernels.shape_of``)."""
    r = np.ascontiguousarray(r, dtype=float)
    n_shape(r.shape[0])
    return shape_kernels.shape_of(r)


def gauge_angle(r: np.ndarray) -> float:
    """ψ: angle of r₁ − r₀ (the gauge frame's x-axis) in the frame r is given in."""
    d = r[1] - r[0]
    return float(np.arctan2(d[1], d[0]))


@dataclass(frozen=True)
class ShapeGeometry:
    """Everything that depends on the shape s only (unit masses).

    rho: (N, 2) COM-centred positions in the gauge frame (m).
    D:   (N, 2, n) ∂ρ_i/∂s.
    inertia: locked inertia I = Σ|ρ_i|² (kg m²).
    A:   (n,) vector potentials, I·A = Σ ρ_i × D_i.
    G:   (n, n) shape metric Σ D_iᵀD_i − I AᵀA.
    Z:   formation size √I (PAPER-NOTES: the printed formula equals √I).
    dZ_ds: (n,) ∂Z/∂s.
    """

    s: np.ndarray
    rho: np.ndarray
    D: np.ndarray
    inertia: float
    A: np.ndarray
    G: np.ndarray
    Z: float
    dZ_ds: np.ndarray


def body_positions(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ρ (N, 2) and D = ∂ρ/∂s (N, 2, n) in the gauge frame for shape s: the fan's positions from robot 0,
    less their mean (``agent.shape_kernels.body``)."""
    return shape_kernels.body(np.ascontiguousarray(s, dtype=float))


def geometry(s: np.ndarray) -> ShapeGeometry:
    """Locked inertia I = Σ|ρ_i|², vector potentials I·A = Σ ρ_i × D_i, shape metric G = Σ D_iᵀD_i − I AᵀA
    and size Z = √I at shape s (``agent.shape_kernels.geometry_of``)."""
    s = np.ascontiguousarray(s, dtype=float)
    rho, D, inertia, A, G, Z, dZ = shape_kernels.geometry_of(s)
    return ShapeGeometry(s=s, rho=rho, D=D, inertia=float(inertia), A=A, G=G, Z=float(Z), dZ_ds=dZ)


def size(s: np.ndarray) -> float:
    """Formation size Z(s) = √I (Table II's Size column)."""
    rho, _ = body_positions(s)
    return float(np.sqrt(np.sum(rho * rho)))


def jacobian(geo: ShapeGeometry, psi: float) -> np.ndarray:
    """J = ∂(r₀ … r_{N−1}) / ∂(r_c, ψ, s), square (2N × 2N), in the frame where ψ is measured.

    Rows 2i, 2i+1 are robot i; columns are (r_cx, r_cy, ψ, s₀ … s_{n−1}): (1, 0), (0, 1), R(ψ) E ρ_i and
    R(ψ) D_i (``agent.shape_kernels.jacobian_of``).
    """
    return shape_kernels.jacobian_of(geo.rho, geo.D, float(psi))


@dataclass(frozen=True)
class Kinematics:
    """Decomposition of a formation's motion (frame of the inputs for vectors).

    r_c, v_c: COM position and velocity; psi: gauge angle; s, s_dot: shape and its rate;
    omega: Ω = ψ̇ (rad/s, frame rotation of the gauge frame, gauge dependent);
    upsilon: gauge-covariant Υ = Ω + A ṡ; geo: the shape geometry at s.
    """

    r_c: np.ndarray
    v_c: np.ndarray
    psi: float
    s: np.ndarray
    s_dot: np.ndarray
    omega: float
    upsilon: float
    geo: ShapeGeometry


def decompose(r: np.ndarray, v: np.ndarray) -> Kinematics:
    """Split positions r (N, 2) and *inertial* velocities v (N, 2) into (r_c, ψ, s) and their rates.

    v must be inertial (lab) velocities expressed in the frame of r; if the frame itself rotates,
    correct for it first (the estimator does, see eq. (7)).
    """
    r = np.ascontiguousarray(r, dtype=float)
    s, rho, D, inertia, A, G, Z, dZ, psi, qdot = shape_kernels.decompose_of(r, np.ascontiguousarray(v, dtype=float))
    geo = ShapeGeometry(s=s, rho=rho, D=D, inertia=float(inertia), A=A, G=G, Z=float(Z), dZ_ds=dZ)
    s_dot = qdot[3:]
    omega = float(qdot[2])
    return Kinematics(
        r_c=r.mean(axis=0), v_c=qdot[:2].copy(), psi=float(psi), s=s, s_dot=s_dot, omega=omega,
        upsilon=float(omega + A @ s_dot), geo=geo,
    )


def kinetic_energy_split(k: Kinematics, n_robots: int) -> tuple[float, float, float]:
    """(½N|ṙ_c|², ½IΥ², ½ṡᵀGṡ): the three terms of T (PAPER-NOTES, kinetic energy split)."""
    g = k.geo
    return (0.5 * n_robots * float(k.v_c @ k.v_c), 0.5 * g.inertia * k.upsilon ** 2,
            0.5 * float(k.s_dot @ g.G @ k.s_dot))
