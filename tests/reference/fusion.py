"""Numpy twins of the shared filter's compiled parts, for the tests that hold the compiled filter to the
textbook one (tests/unit/agent/test_fusion.py): the frame covariance (``agent.filter_kernels._frame_covariance``,
without κ's variance), the batch propagation (``filter_kernels.propagate``) and the prediction
(``agent.fusion.FormationFilter._predict``; it takes the filter whose configuration it uses). The frames'
update has both forms in the firmware (``FormationFilter._fuse_frames_blas`` beside the compiled one)."""
from __future__ import annotations

import math

import numpy as np


E = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotation by +90°


def frame_covariance(q: np.ndarray, seen: np.ndarray, var_centre: np.ndarray, var_angle: float,
                     var_dist: float, floor_m2: float = 1e-10) -> np.ndarray:
    """Covariance (2m × 2m over the seen robots, in robot order, x/y interleaved) of a frame measurement.

    Centres: independent errors e_j, var_centre[j] each (the observer's own, at its origin, only a
    floor). The frame's origin is the foot of the COM = mean of the centres, so along x_o every robot
    moves with the mean error: Δq_j = (e_j,x − ē_x, e_j,y), with ē over the seen robots (a frame
    measurement sees them all). Boundary fit: a rotation δθ of the view about the COM,
    Δq_j = δθ·E(q_j − q_c), and a shift δd along y_o common to all robots."""
    idx = np.flatnonzero(seen)
    m = idx.size
    qc = np.array([0.0, float(np.mean(q[seen, 1]))])
    g = (q[idx] - qc) @ E.T                    # E (q_j − q_c), rows
    g = g.reshape(-1)
    h = np.tile([0.0, 1.0], m)
    R = var_angle * np.outer(g, g) + var_dist * np.outer(h, h)
    vc = np.asarray(var_centre, dtype=float)[idx]
    A = np.eye(m) - 1.0 / m                    # x components: e_x − ē_x
    Rx = (A * vc) @ A.T
    R[0::2, 0::2] += Rx
    R[1::2, 1::2] += np.diag(vc)
    R[np.diag_indices_from(R)] += floor_m2
    return R


def propagate(X: np.ndarray, F: np.ndarray, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Batch propagation over dt under forces F (B or 1, N, 2) held in the lab frame.

    Robots move as double integrators in the current axes; the new origin is the closest point to the
    new COM on the osculating circle y = κx²/2 (κ w.r.t. y_o), reached after turning θ = atan2(κa, 1 −
    κb) for a COM at (a, b). Returns the new states and θ (the axes turn by θ; a lab-held vector's
    components rotate by −θ)."""
    B = X.shape[0]
    q = X[:, :2 * n].reshape(B, n, 2)
    w = X[:, 2 * n:4 * n].reshape(B, n, 2)
    k = X[:, 4 * n]
    r = q + w * dt + 0.5 * F * dt * dt
    v = w + F * dt
    a = r[:, :, 0].mean(axis=1)
    b = r[:, :, 1].mean(axis=1)
    th = np.arctan2(k * a, 1.0 - k * b)
    # arc length σ = θ/κ, continuous through κ = 0 (σ → a): σ = a·atan2(κa, 1−κb)/(κa)
    ka = k * a
    small = np.abs(ka) < 1e-8
    ratio = np.where(small, 1.0 / np.where(small, 1.0 - k * b, 1.0), th / np.where(small, 1.0, ka))
    sig = a * ratio
    t2 = th * th
    sinc = np.where(np.abs(th) < 1e-4, 1.0 - t2 / 6.0, np.sin(th) / np.where(th == 0.0, 1.0, th))
    cosc = np.where(np.abs(th) < 1e-4, th / 2.0 - th * t2 / 24.0, (1.0 - np.cos(th)) / np.where(th == 0.0, 1.0, th))
    ox, oy = sig * sinc, sig * cosc
    c, s = np.cos(th), np.sin(th)
    dx = r[:, :, 0] - ox[:, None]
    dy = r[:, :, 1] - oy[:, None]
    out = np.empty_like(X)
    qn = out[:, :2 * n].reshape(B, n, 2)
    qn[:, :, 0] = c[:, None] * dx + s[:, None] * dy
    qn[:, :, 1] = -s[:, None] * dx + c[:, None] * dy
    wn = out[:, 2 * n:4 * n].reshape(B, n, 2)
    wn[:, :, 0] = c[:, None] * v[:, :, 0] + s[:, None] * v[:, :, 1]
    wn[:, :, 1] = -s[:, None] * v[:, :, 0] + c[:, None] * v[:, :, 1]
    out[:, 4 * n] = k
    return out, th


def predict(self, x: np.ndarray, P0: np.ndarray, held_f: np.ndarray, F_new: np.ndarray,
             guess_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The numpy twin of ``filter_kernels.predict`` for the filter ``self``: (x, P, the held force in the
    new axes, the turn θ)."""
    cfg, n = self.cfg, self.n
    dt = cfg.tick_s
    X = np.vstack([x[None, :], x[None, :] + np.diag(self._fd)])
    phase = cfg.actuation_phase
    if phase > 0.0:
        X1, th1 = propagate(X, held_f[None], phase * dt, n)
        c, s = np.cos(th1), np.sin(th1)
        Fn = np.empty((X.shape[0], n, 2))
        Fn[:, :, 0] = c[:, None] * F_new[None, :, 0] + s[:, None] * F_new[None, :, 1]
        Fn[:, :, 1] = -s[:, None] * F_new[None, :, 0] + c[:, None] * F_new[None, :, 1]
        X2, th2 = propagate(X1, Fn, (1.0 - phase) * dt, n)
        th = th1 + th2
    else:
        X2, th = propagate(X, F_new[None], dt, n)
    xn = X2[0]
    J = ((X2[1:] - xn[None, :]) / self._fd[:, None]).T
    P = J @ P0 @ J.T
    # white acceleration noise per robot axis
    sa2 = cfg.accel_sigma_m_s2 ** 2
    qpp, qpv, qvv = sa2 * dt ** 3 / 3.0, sa2 * dt ** 2 / 2.0, sa2 * dt
    i = np.arange(2 * n)
    P[i, i] += qpp
    P[2 * n + i, 2 * n + i] += qvv
    P[i, 2 * n + i] += qpv
    P[2 * n + i, i] += qpv
    if np.any(guess_var > 0.0):
        g = np.repeat(guess_var, 2)
        P[i, i] += g * dt ** 4 / 4.0
        P[2 * n + i, 2 * n + i] += g * dt ** 2
        P[i, 2 * n + i] += g * dt ** 3 / 2.0
        P[2 * n + i, i] += g * dt ** 3 / 2.0
    travelled = abs(float(np.mean(xn[2 * n:4 * n:2]))) * dt
    P[4 * n, 4 * n] += cfg.kappa_walk_1_m ** 2 * travelled + 1e-10
    c0, s0 = math.cos(float(th[0])), math.sin(float(th[0]))
    held = np.column_stack([c0 * F_new[:, 0] + s0 * F_new[:, 1], -s0 * F_new[:, 0] + c0 * F_new[:, 1]])
    return xn, 0.5 * (P + P.T), held, float(th[0])
