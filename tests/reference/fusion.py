"""Numpy twin of the shared filter's compiled frame covariance (``agent.filter_kernels._frame_covariance``,
without κ's variance), for the tests that hold the compiled update to the textbook one
(tests/unit/agent/test_fusion.py)."""
from __future__ import annotations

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
