"""Compiled inner loops of the shared formation filter (numba, ``cache=True``; ``agent.fusion``).

A tick's frame measurements are fused in one information-form update rather than one Kalman update
each. Every frame measures the same quantities, y = (the robots' positions, κ), so the tick's
information is a sum, Λ = Σᵢ Hᵢᵀ Rᵢ⁻¹ Hᵢ over the (2N + 1)-dimensional y, and a single update of the
4N + 1 state then costs what one frame used to: the dense state-covariance work no longer repeats per
frame (the filter's cost per agent tick went from O(N⁴) to O(N³), docs/performance/index.md, "Cost per stage"). With every
frame accepted this is the sequential Kalman update exactly (linear updates commute; a test holds the two
to each other); each frame is gated on its own, against the predicted state.

``frames_information`` is the per-frame part, small matrices in loops: each frame's covariance (the
centres about their mean along x_o, a rotation of the view about the COM, a shift along y_o, κ), its
χ² gate against the prior, and its information. The one update on the state (dense products of the
4N + 1 covariance) is numpy's (``agent.fusion``). ``speed_updates`` runs the speedometers' scalar EKF
updates in robot order.

Pure functions of arrays and floats: no I/O, no clock.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _cholesky(S):
    """Lower-triangular L with L Lᵀ = S; ok False when S is not positive definite."""
    m = S.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return L, False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, m):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    return L, True


@njit(cache=True)
def _forward(L, b):
    """y with L y = b."""
    m = L.shape[0]
    y = b.copy()
    for i in range(m):
        for k in range(i):
            y[i] -= L[i, k] * y[k]
        y[i] /= L[i, i]
    return y


@njit(cache=True)
def _spd_inverse(L):
    """S⁻¹ from the Cholesky factor L of S: (L⁻¹)ᵀ L⁻¹."""
    m = L.shape[0]
    Li = np.zeros((m, m))
    for c in range(m):                       # column c of L⁻¹ (lower triangular)
        Li[c, c] = 1.0 / L[c, c]
        for i in range(c + 1, m):
            v = 0.0
            for k in range(c, i):
                v -= L[i, k] * Li[k, c]
            Li[i, c] = v / L[i, i]
    out = np.empty((m, m))
    for a in range(m):
        for b in range(a, m):
            v = 0.0
            for k in range(b, m):            # Li[k, a] = 0 for k < a ≤ b
                v += Li[k, a] * Li[k, b]
            out[a, b] = v
            out[b, a] = v
    return out


@njit(cache=True)
def _frame_covariance(q, idx, var_centre, var_angle, var_dist, var_kappa, floor_m2):
    """Covariance (2m + 1, robots x/y interleaved, then κ) of one frame measurement over its seen robots
    ``idx``: ``tests/reference/fusion.py``'s ``frame_covariance`` and κ's variance."""
    m = idx.size
    dim = 2 * m + 1
    qcy = 0.0
    for a in range(m):
        qcy += q[idx[a], 1]
    qcy /= m
    g = np.empty(2 * m)                      # E (q_j − q_c)
    for a in range(m):
        j = idx[a]
        g[2 * a] = -(q[j, 1] - qcy)
        g[2 * a + 1] = q[j, 0]
    R = np.zeros((dim, dim))
    for a in range(2 * m):
        for b in range(2 * m):
            R[a, b] = var_angle * g[a] * g[b] + (var_dist if (a % 2 == 1 and b % 2 == 1) else 0.0)
    # x components: (I − 1/m) diag(vc) (I − 1/m)ᵀ = diag(vc) − (vc_a + vc_b)/m + Σvc/m²
    vsum = 0.0
    for a in range(m):
        vsum += var_centre[idx[a]]
    for a in range(m):
        va = var_centre[idx[a]]
        for b in range(m):
            vb = var_centre[idx[b]]
            R[2 * a, 2 * b] += (va if a == b else 0.0) - (va + vb) / m + vsum / (m * m)
        R[2 * a + 1, 2 * a + 1] += va
    for a in range(2 * m):
        R[a, a] += floor_m2
    R[dim - 1, dim - 1] = var_kappa
    return R


@njit(cache=True)
def frames_information(y, Pyy, Q, var_centre, var_angle, var_dist, kappa, var_kappa, gates, floor_m2):
    """Gate and sum a tick's frame measurements against the prior of y = (positions, κ).

    y (2N + 1,), Pyy its covariance; per frame f: Q[f] (N, 2) positions (NaN rows: not seen),
    var_centre[f] (N,), var_angle[f], var_dist[f], kappa[f], var_kappa[f], gates[f] (χ² bound of the
    frame's dimension; frames with no robot seen are skipped and count as accepted).
    Returns (Λ, b, quad, logdet_R, status, ll_rejected): Λ = Σ Hᵀ R⁻¹ H and b = Σ Hᵀ R⁻¹ ν over the
    accepted frames (ν = z − H y), quad = Σ νᵀ R⁻¹ ν and logdet_R = Σ log det R over them; status per
    frame 1 accepted, 0 gated out, −1 not positive definite; ll_rejected the rejected frames'
    log-likelihood against the prior (−½ NIS − ½ log det S; −1e9 when S is not positive definite).
    It stays one function: one compiled kernel, whose per-frame loop would pay a call per frame if split
    (numba's inlining of the pieces is not guaranteed)."""
    F = Q.shape[0]
    N = Q.shape[1]
    d = 2 * N + 1
    Lam = np.zeros((d, d))
    b = np.zeros(d)
    quad = 0.0
    logdet_r = 0.0
    ll_rej = 0.0
    status = np.ones(F, dtype=np.int64)
    for f in range(F):
        q = Q[f]
        cnt = 0
        for j in range(N):
            if math.isfinite(q[j, 0]) and math.isfinite(q[j, 1]):
                cnt += 1
        if cnt == 0:
            continue
        idx = np.empty(cnt, dtype=np.int64)
        c = 0
        for j in range(N):
            if math.isfinite(q[j, 0]) and math.isfinite(q[j, 1]):
                idx[c] = j
                c += 1
        R = _frame_covariance(q, idx, var_centre[f], var_angle[f], var_dist[f], var_kappa[f], floor_m2)
        dim = 2 * cnt + 1
        H = np.empty(dim, dtype=np.int64)
        nu = np.empty(dim)
        for a in range(cnt):
            H[2 * a] = 2 * idx[a]
            H[2 * a + 1] = 2 * idx[a] + 1
            nu[2 * a] = q[idx[a], 0] - y[2 * idx[a]]
            nu[2 * a + 1] = q[idx[a], 1] - y[2 * idx[a] + 1]
        H[dim - 1] = d - 1
        nu[dim - 1] = kappa[f] - y[d - 1]
        S = np.empty((dim, dim))
        for a in range(dim):
            for c2 in range(dim):
                S[a, c2] = Pyy[H[a], H[c2]] + R[a, c2]
        L, ok = _cholesky(S)
        if not ok:
            status[f] = -1
            ll_rej += -1e9
            continue
        w = _forward(L, nu)
        nis = 0.0
        logdet_s = 0.0
        for a in range(dim):
            nis += w[a] * w[a]
            logdet_s += math.log(L[a, a])
        if nis > gates[f]:
            status[f] = 0
            ll_rej += -0.5 * nis - logdet_s
            continue
        LR, okr = _cholesky(R)
        if not okr:
            status[f] = -1
            ll_rej += -1e9
            continue
        Ri = _spd_inverse(LR)
        for a in range(dim):
            acc = 0.0
            for c2 in range(dim):
                Lam[H[a], H[c2]] += Ri[a, c2]
                acc += Ri[a, c2] * nu[c2]
            b[H[a]] += acc
            quad += nu[a] * acc
            logdet_r += 2.0 * math.log(LR[a, a])
    return Lam, b, quad, logdet_r, status, ll_rej


@njit(cache=True)
def speed_updates(x, P, n, speeds, var, has, gate):
    """The speedometers' EKF updates |w_j| = γ_j, in robot order (j with has[j]), NIS-gated at ``gate``.

    Returns (x, P, accepted, rejected, ll): the readings' log-likelihoods summed, each under the state
    after the readings before it (a robot whose velocity estimate is below 1 mm/s is skipped and counts
    as accepted)."""
    x = x.copy()
    P = P.copy()
    dim = x.size
    ph = np.empty(dim)
    acc_n = 0
    rej_n = 0
    ll = 0.0
    for j in range(n):
        if not has[j]:
            continue
        iw = 2 * n + 2 * j
        w0 = x[iw]
        w1 = x[iw + 1]
        sp = math.hypot(w0, w1)
        if sp < 1e-3:
            acc_n += 1
            continue
        h0 = w0 / sp
        h1 = w1 / sp
        for r in range(dim):
            ph[r] = P[r, iw] * h0 + P[r, iw + 1] * h1
        s = h0 * ph[iw] + h1 * ph[iw + 1] + var[j]
        nu = speeds[j] - sp
        ll += -0.5 * (nu * nu / s + math.log(s))
        if nu * nu / s > gate:
            rej_n += 1
            continue
        acc_n += 1
        for r in range(dim):
            x[r] += ph[r] / s * nu
        for r in range(dim):
            kr = ph[r] / s
            for c in range(dim):
                P[r, c] -= kr * ph[c]
        for r in range(dim):
            for c in range(r + 1, dim):
                v = 0.5 * (P[r, c] + P[c, r])
                P[r, c] = v
                P[c, r] = v
    return x, P, acc_n, rej_n, ll


@njit(cache=True)
def propagate(X, F, dt, n):
    """``agent.fusion._propagate`` compiled (``tests/reference/fusion.py: propagate`` is its numpy twin):
    the states X (B, 4N + 1) over dt under the lab-held forces F (B or 1, N, 2); (new states, θ (B,))."""
    B = X.shape[0]
    out = np.empty_like(X)
    th_all = np.empty(B)
    rx = np.empty(n)
    ry = np.empty(n)
    for bi in range(B):
        fb = bi if F.shape[0] > 1 else 0
        k = X[bi, 4 * n]
        a = 0.0
        b = 0.0
        for j in range(n):
            fx, fy = F[fb, j, 0], F[fb, j, 1]
            rx[j] = X[bi, 2 * j] + X[bi, 2 * n + 2 * j] * dt + 0.5 * fx * dt * dt
            ry[j] = X[bi, 2 * j + 1] + X[bi, 2 * n + 2 * j + 1] * dt + 0.5 * fy * dt * dt
            a += rx[j]
            b += ry[j]
        a /= n
        b /= n
        th = math.atan2(k * a, 1.0 - k * b)
        ka = k * a
        if abs(ka) < 1e-8:       # arc length σ = θ/κ, continuous through κ = 0 (σ → a)
            ratio = 1.0 / (1.0 - k * b)
        else:
            ratio = th / ka
        sig = a * ratio
        t2 = th * th
        if abs(th) < 1e-4:
            sinc = 1.0 - t2 / 6.0
            cosc = th / 2.0 - th * t2 / 24.0
        else:
            sinc = math.sin(th) / th
            cosc = (1.0 - math.cos(th)) / th
        ox, oy = sig * sinc, sig * cosc
        c, s = math.cos(th), math.sin(th)
        for j in range(n):
            dx = rx[j] - ox
            dy = ry[j] - oy
            out[bi, 2 * j] = c * dx + s * dy
            out[bi, 2 * j + 1] = -s * dx + c * dy
            vx = X[bi, 2 * n + 2 * j] + F[fb, j, 0] * dt
            vy = X[bi, 2 * n + 2 * j + 1] + F[fb, j, 1] * dt
            out[bi, 2 * n + 2 * j] = c * vx + s * vy
            out[bi, 2 * n + 2 * j + 1] = -s * vx + c * vy
        out[bi, 4 * n] = k
        th_all[bi] = th
    return out, th_all


@njit(cache=True)
def jpjt(J, P):
    """J P Jᵀ (square, the predicted covariance), as loops: for the 13 × 13 to 41 × 41 of N = 3 to 10 a
    compiled loop costs about what numpy's call does; at 81 × 81 (N = 20) four times BLAS's
    (``agent.fusion.LOOPS_MAX_DIM`` chooses)."""
    d = J.shape[0]
    T = np.zeros((d, d))
    for i in range(d):
        for p in range(d):
            jip = J[i, p]
            if jip != 0.0:
                for j in range(d):
                    T[i, j] += jip * P[p, j]
    out = np.zeros((d, d))
    for i in range(d):
        for j in range(d):
            acc = 0.0
            for p in range(d):
                acc += T[i, p] * J[j, p]
            out[i, j] = acc
    return out


@njit(cache=True)
def _rotate_rows(F, c, s):
    """Lab-held vectors F (N, 2) in axes turned by θ (c = cos θ, s = sin θ)."""
    out = np.empty_like(F)
    for j in range(F.shape[0]):
        out[j, 0] = c * F[j, 0] + s * F[j, 1]
        out[j, 1] = -s * F[j, 0] + c * F[j, 1]
    return out


@njit(cache=True)
def predict_jacobian(x, held_f, F_new, fd, phase, dt, n):
    """The state part of ``agent.fusion.FormationFilter._predict``: the state propagated over the tick (the
    held force until ``phase`` of it, then the new one: :func:`propagate`) and its finite-difference
    Jacobian (steps ``fd``). Returns (x, J, the new force in the new axes, the turn θ)."""
    dim = x.size
    X = np.empty((dim + 1, dim))
    for r in range(dim + 1):
        for c in range(dim):
            X[r, c] = x[c]
    for r in range(dim):
        X[r + 1, r] += fd[r]
    Fb = np.empty((1, n, 2))
    if phase > 0.0:
        Fb[0] = held_f
        X1, th1 = propagate(X, Fb, phase * dt, n)
        Fn = np.empty((dim + 1, n, 2))
        for r in range(dim + 1):
            Fn[r] = _rotate_rows(F_new, math.cos(th1[r]), math.sin(th1[r]))
        X2, th2 = propagate(X1, Fn, (1.0 - phase) * dt, n)
        th0 = th1[0] + th2[0]
    else:
        Fb[0] = F_new
        X2, th = propagate(X, Fb, dt, n)
        th0 = th[0]
    xn = X2[0].copy()
    J = np.empty((dim, dim))
    for r in range(dim):          # J[:, c] = (X2[c + 1] − xn) / fd[c]
        for c in range(dim):
            J[r, c] = (X2[c + 1, r] - xn[r]) / fd[c]
    return xn, J, _rotate_rows(F_new, math.cos(th0), math.sin(th0)), th0


@njit(cache=True)
def process_noise(P, xn, guess_var, dt, accel_sigma, kappa_walk, n):
    """The covariance part of the prediction, on J P Jᵀ in place: white acceleration noise per robot axis
    plus each guessed force's variance, κ's random walk along the distance travelled, symmetrised."""
    dim = P.shape[0]
    sa2 = accel_sigma * accel_sigma
    qpp, qpv, qvv = sa2 * dt ** 3 / 3.0, sa2 * dt ** 2 / 2.0, sa2 * dt
    for i in range(2 * n):
        g = guess_var[i // 2]
        P[i, i] += qpp + g * dt ** 4 / 4.0
        P[2 * n + i, 2 * n + i] += qvv + g * dt ** 2
        P[i, 2 * n + i] += qpv + g * dt ** 3 / 2.0
        P[2 * n + i, i] += qpv + g * dt ** 3 / 2.0
    mean_wx = 0.0
    for j in range(n):
        mean_wx += xn[2 * n + 2 * j]
    travelled = abs(mean_wx / n) * dt
    P[4 * n, 4 * n] += kappa_walk * kappa_walk * travelled + 1e-10
    for i in range(dim):
        for j in range(i + 1, dim):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    return P


@njit(cache=True)
def _lu_solve(A, B):
    """A⁻¹ B and log |det A| (LU with partial pivoting, as LAPACK's gesv); ok False when A is singular."""
    m = A.shape[0]
    LU = A.copy()
    X = B.copy()
    logdet = 0.0
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(LU[r, c]) > abs(LU[p, c]):
                p = r
        if LU[p, c] == 0.0:
            return X, 0.0, False
        if p != c:
            for j in range(m):
                LU[c, j], LU[p, j] = LU[p, j], LU[c, j]
            for j in range(X.shape[1]):
                X[c, j], X[p, j] = X[p, j], X[c, j]
        logdet += math.log(abs(LU[c, c]))
        for r in range(c + 1, m):
            f = LU[r, c] / LU[c, c]
            if f != 0.0:
                for j in range(c + 1, m):
                    LU[r, j] -= f * LU[c, j]
                for j in range(X.shape[1]):
                    X[r, j] -= f * X[c, j]
    for c in range(m - 1, -1, -1):
        for j in range(X.shape[1]):
            acc = X[c, j]
            for k in range(c + 1, m):
                acc -= LU[c, k] * X[k, j]
            X[c, j] = acc / LU[c, c]
    return X, logdet, True


@njit(cache=True)
def _push_through(P, hy, Lam, Pyy, b):
    """C = (I + Λ P_yy)⁻¹ [b | Λ P_yx] and log |det (I + Λ P_yy)| (:func:`_lu_solve`); ok False if singular."""
    dy = hy.size
    dim = P.shape[0]
    A = np.eye(dy)
    for a in range(dy):
        for c in range(dy):
            acc = 0.0
            for k in range(dy):
                acc += Lam[a, k] * Pyy[k, c]
            A[a, c] += acc
    rhs = np.zeros((dy, 1 + dim))
    for a in range(dy):
        rhs[a, 0] = b[a]
        for k in range(dy):
            lak = Lam[a, k]
            if lak != 0.0:
                for c in range(dim):
                    rhs[a, 1 + c] += lak * P[hy[k], c]
    return _lu_solve(A, rhs)


@njit(cache=True)
def fuse_frames(x, P, Q, var_centre, var_angle, var_dist, kappa, var_kappa, gates, floor_m2, n):
    """``agent.fusion.FormationFilter._fuse_frames`` compiled: the tick's frames gated and summed in
    information form (:func:`frames_information`), then one update of the state over y = (positions, κ):
    x⁺ = x + P_xy T b, P⁺ = P − P_xy T Λ P_yx with T = (I + Λ P_yy)⁻¹ (push-through identity), and the
    accepted frames' joint log-likelihood (Woodbury, determinant lemma) added to the rejected ones'.
    Returns (x, P, frames accepted, log-likelihood)."""
    dim = x.size
    dy = 2 * n + 1
    hy = np.empty(dy, dtype=np.int64)
    for i in range(2 * n):
        hy[i] = i
    hy[2 * n] = 4 * n
    yv = np.empty(dy)
    Pyy = np.empty((dy, dy))
    for a in range(dy):
        yv[a] = x[hy[a]]
        for c in range(dy):
            Pyy[a, c] = P[hy[a], hy[c]]
    Lam, b, quad, logdet_r, status, ll = frames_information(yv, Pyy, Q, var_centre, var_angle, var_dist, kappa,
                                                            var_kappa, gates, floor_m2)
    accepted = 0
    for f in range(status.size):
        if status[f] == 1:
            accepted += 1
    if not np.any(Lam != 0.0):
        return x, P, accepted, ll
    C, logdet_a, ok = _push_through(P, hy, Lam, Pyy, b)
    if not ok:
        return x, P, accepted, ll
    xn = x.copy()
    Pn = P.copy()
    for r in range(dim):
        acc = 0.0
        for a in range(dy):
            acc += P[r, hy[a]] * C[a, 0]
        xn[r] += acc
        for c in range(dim):
            acc = 0.0
            for a in range(dy):
                acc += P[r, hy[a]] * C[a, 1 + c]
            Pn[r, c] -= acc
    bpc = 0.0
    for a in range(dy):
        acc = 0.0
        for c in range(dy):
            acc += Pyy[a, c] * C[c, 0]
        bpc += b[a] * acc
    ll += -0.5 * (quad - bpc) - 0.5 * (logdet_r + logdet_a)
    for i in range(dim):
        for j in range(i + 1, dim):
            v = 0.5 * (Pn[i, j] + Pn[j, i])
            Pn[i, j] = v
            Pn[j, i] = v
    return xn, Pn, accepted, ll


def warm() -> None:
    """Compile (or load from the cache) every kernel once (``agent.kernels.warm`` calls it)."""
    n = 2
    Q = np.array([[[0.0, -1.0], [1.0, -1.2]], [[np.nan, np.nan], [1.0, -1.2]]])
    vc = np.full((2, n), 1e-4)
    frames_information(np.zeros(2 * n + 1), np.eye(2 * n + 1), Q, vc, np.full(2, 1e-5), np.full(2, 1e-5),
                       np.full(2, 0.1), np.full(2, 1e-3), np.full(2, 20.0), 1e-10)
    speed_updates(np.ones(4 * n + 1), np.eye(4 * n + 1), n, np.ones(n), np.full(n, 1e-4),
                  np.ones(n, dtype=np.bool_), 15.0)
    propagate(np.ones((3, 4 * n + 1)), np.ones((1, n, 2)), 0.02, n)
    propagate(np.ones((3, 4 * n + 1)), np.ones((3, n, 2)), 0.02, n)
    d = 4 * n + 1
    fd = np.full(d, 1e-6)
    for phase in (0.0, 0.9):
        xn, J, _, _ = predict_jacobian(np.zeros(d), np.zeros((n, 2)), np.ones((n, 2)), fd, phase, 0.02, n)
        process_noise(jpjt(J, np.eye(d)), xn, np.zeros(n), 0.02, 0.15, 0.15, n)
    fuse_frames(np.zeros(d), np.eye(d), Q, vc, np.full(2, 1e-5), np.full(2, 1e-5), np.full(2, 0.1),
                np.full(2, 1e-3), np.full(2, 20.0), 1e-10, n)
