"""Sampled-data stability of law (19): the spectral radius of the closed loop under a zero-order hold.

The law is linearised about a formation that follows a straight boundary at its plan's distance and
speed (κ = 0: the steady state is an equilibrium in the frame moving with the formation), sampled at
the control rate with the force held over each period, exactly as the world applies it in lockstep:
over one period Δt every robot moves as a unit-mass double integrator, r' = r + vΔt + ½fΔt²,
v' = v + fΔt, with f the law's force at the start of the period (the real function
``agent.control.control_law``, central differences, ε = 1e-6).

Two directions are neutral by symmetry and are quotiented out: a translation along the boundary (the
law holds the speed, not the position) and a rotation of the formation about its COM (the law damps
Υ, it does not hold the orientation). What remains must have a spectral radius below 1 for the
sampled loop to converge; ``|λ|·Δt`` of the continuous loop's fastest pole (below about 2 for a ZOH)
tells the same from the other side.
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from agent.control import Gains, Target, control_law
from agent.formation import state_from_frame, tangent_axes
from agent.shape import body_positions, rot, shape_from_positions

_EPS = 1e-6


def ring_shape(n: int, spacing_m: float = 0.5) -> np.ndarray:
    """The paper-fan shape s (robot 0 root, robot 1 baseline) of N robots evenly on a circle,
    neighbours ``spacing_m`` apart, numbered round the circle (``deploy/scenarios/ring*.toml``)."""
    radius = spacing_m / (2.0 * np.sin(np.pi / n))
    a = 2.0 * np.pi * np.arange(n) / n
    return shape_from_positions(radius * np.column_stack([np.cos(a), np.sin(a)]))


def _axes():
    return tangent_axes(np.array([0.0, 1.0]), 0.0, 1)[0]   # flat boundary y = 0, formation above it


def _forces_lab(r: np.ndarray, v: np.ndarray, target: Target, gains: Gains) -> np.ndarray:
    axes = _axes()
    rc = r.mean(axis=0)
    st = state_from_frame(r, v, np.array([rc[0], 0.0]), axes, 0.0)
    return control_law(st, target, gains).forces_n @ axes.T


def closed_loop_map(s0: np.ndarray, dc0_m: float, gains: Gains, rate_hz: float, contact_m: float = 0.2):
    """(M, z*): the Jacobian of one sampled period of the closed loop at its equilibrium z* =
    (positions, velocities) flattened (lab axes; the boundary is y = 0), along-track position removed."""
    target = Target(np.asarray(s0, dtype=float), float(dc0_m), contact_m)
    rho, _ = body_positions(target.s0)
    n = rho.shape[0]
    x_o = _axes()[:, 0]
    r0 = rho + np.array([0.0, dc0_m])
    v0 = np.tile(x_o, (n, 1))
    dt = 1.0 / rate_hz

    def step(z):
        r, v = z[:2 * n].reshape(n, 2), z[2 * n:].reshape(n, 2)
        f = _forces_lab(r, v, target, gains)
        r2 = r + v * dt + 0.5 * f * dt * dt
        v2 = v + f * dt
        r2[:, 0] -= r2[:, 0].mean() - r[:, 0].mean()    # quotient: translation along the boundary
        return np.concatenate([r2.reshape(-1), v2.reshape(-1)])

    z0 = np.concatenate([r0.reshape(-1), v0.reshape(-1)])
    base = step(z0)
    drift = base - z0
    M = np.empty((z0.size, z0.size))
    for k in range(z0.size):
        e = np.zeros(z0.size)
        e[k] = _EPS
        M[:, k] = (step(z0 + e) - step(z0 - e)) / (2.0 * _EPS)
    return M, z0, float(np.max(np.abs(drift)))


def spectral_radius(s0, dc0_m: float, gains: Gains, rate_hz: float, contact_m: float = 0.2) -> float:
    """Largest |eigenvalue| of the sampled closed loop with the two symmetry directions quotiented out
    (a translation along x of every robot and a rotation of the positions about the COM)."""
    M, z0, _ = closed_loop_map(s0, dc0_m, gains, rate_hz, contact_m)
    n = z0.size // 4
    r0 = z0[:2 * n].reshape(n, 2)
    tx = np.concatenate([np.tile([1.0, 0.0], n), np.zeros(2 * n)])
    rc = r0.mean(axis=0)
    trot = np.concatenate([((r0 - rc) @ np.array([[0.0, 1.0], [-1.0, 0.0]])).reshape(-1), np.zeros(2 * n)])
    W, _ = np.linalg.qr(np.column_stack([tx, trot]))
    Q = np.linalg.svd(np.eye(z0.size) - W @ W.T)[0][:, :z0.size - 2]
    return float(np.max(np.abs(np.linalg.eigvals(Q.T @ M @ Q))))


def ring_table(ns=(3, 6, 10, 20), rates=(20.0, 50.0), gains: Gains | None = None, **law) -> dict:
    """Spectral radius of each ring N at each rate (``law``: Gains fields to override)."""
    g = dataclasses.replace(gains or Gains(), **law)
    out = {}
    for n in ns:
        s0 = ring_shape(n)
        rho, _ = body_positions(s0)
        dc = float(np.sqrt(np.sum(rho * rho))) + 0.44
        for hz in rates:
            out[(n, hz)] = spectral_radius(s0, dc, g, hz)
    return out


LAWS = {
    "paper": dict(shape_damping="euclidean", shape_chart="paper", k3=3.0, k_w=3.0),   # (19) as printed, its gains
    "default": {},                                                                  # this firmware's law
}


def main(argv=None) -> int:
    """``python -m deploy.analysis.spectral [--n 3 6 10 20] [--rate 20 50] [--json]``: the ZOH spectral radius of
    the paper's law and of the default law about 0.5 m-spaced rings, side by side."""

    ap = argparse.ArgumentParser(prog="python -m deploy.analysis.spectral", description=main.__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[3, 6, 10, 20], help="formation sizes (rings)")
    ap.add_argument("--rate", type=float, nargs="+", default=[20.0, 50.0], help="control rates, Hz")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    a = ap.parse_args(argv)
    if min(a.n) < 3 or min(a.rate) <= 0.0:
        ap.error("--n must be >= 3 and --rate > 0")
    tables = {name: ring_table(tuple(a.n), tuple(a.rate), **law) for name, law in LAWS.items()}
    if a.json:
        print(json.dumps({name: {f"{n}@{hz:g}Hz": round(v, 4) for (n, hz), v in t.items()} for name, t in tables.items()},
                         indent=2))
        return 0
    print("N    rate Hz   paper's law (19)   default law   (ZOH spectral radius; < 1 is stable)")
    for n in a.n:
        for hz in a.rate:
            print(f"{n:<4d} {hz:<9g} {tables['paper'][(n, hz)]:<18.4f} {tables['default'][(n, hz)]:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
