"""Compiled single-run kernels: the hot operations of :mod:`ads.filters.mekf`, in place.

Why: one filter step is a few thousand flops (about a microsecond of arithmetic) but some forty
numpy calls on 3- and 9-element arrays, each costing about a microsecond of interpreter and
dispatch overhead; the step is then ~100x its arithmetic. These kernels are the same formulas as
:mod:`ads.filters.equations` (written out with loops, in the same order of operations), compiled
with Numba when it is installed (``pip install numba``, the ``[fast]`` extra), and they update
preallocated arrays in place. Without Numba, :func:`load` returns None and the filters call the
broadcasting equations directly (same results, slower). ``tests/ads/test_filters_fast.py``
checks the kernels against the equations to 1e-12; ``bench/bench_filter_step.py`` measures them.

The kernels assume valid arguments (the filter validates samples before calling them).

Covariance storage: ``P`` is the filter's (12, 12) array, the estimated state in ``[:n, :n]``
(``n`` = 6 or 9) and, when ``nc`` = 3, the Schmidt consider block of the magnetometer bias at
the fixed offset :data:`CB` (``C = P[:n, CB:CB+3]``, ``P_bb = P[CB:, CB:]``; equations module
docstring). With ``nc`` = 0 only ``P[:n, :n]`` is read or written (a (9, 9) array will do).
"""

from __future__ import annotations

import math

import numpy as np

_SMALL_ANGLE = 1e-2   # must equal equations._SMALL_ANGLE
CB = 9                # column of the consider block in the (12, 12) covariance storage
_loaded = None



def so3(t):
    t2 = t * t
    if t < _SMALL_ANGLE:
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        c = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        d = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        s = math.sin(t) / t
        c = (1.0 - math.cos(t)) / (t * t)
        d = (t - math.sin(t)) / (t * t * t)
    return s, c, d

def quat_step(q, wx, wy, wz, dt):
    # q <- normalise(q (x) exp(w dt)), as equations.propagate_quat / rotations.quat_from_rotvec
    px, py, pz = wx * dt, wy * dt, wz * dt
    angle = math.sqrt(px * px + py * py + pz * pz)
    half = 0.5 * angle
    if angle < 1e-6:
        k = 0.5 - angle * angle / 48.0
    else:
        k = math.sin(half) / angle
    dw, dx, dy, dz = math.cos(half), k * px, k * py, k * pz
    quat_mul_right(q, dw, dx, dy, dz)

def quat_mul_right(q, qw, qx, qy, qz):
    pw, px, py, pz = q[0], q[1], q[2], q[3]
    a = pw * qw - px * qx - py * qy - pz * qz
    b = pw * qx + px * qw + py * qz - pz * qy
    c = pw * qy - px * qz + py * qw + pz * qx
    d = pw * qz + px * qy - py * qx + pz * qw
    n = math.sqrt(a * a + b * b + c * c + d * d)
    q[0] = a / n
    q[1] = b / n
    q[2] = c / n
    q[3] = d / n

def phi_blocks(wx, wy, wz, dt, out11, outJ):
    # out11 = exp(-A) = I - s A + c A^2 ; outJ = (I - c A + d A^2) dt, A = skew(w dt)
    ax, ay, az = wx * dt, wy * dt, wz * dt
    t = math.sqrt(ax * ax + ay * ay + az * az)
    s, c, d = so3(t)
    A = np.empty((3, 3))
    A[0, 0] = 0.0
    A[0, 1] = -az
    A[0, 2] = ay
    A[1, 0] = az
    A[1, 1] = 0.0
    A[1, 2] = -ax
    A[2, 0] = -ay
    A[2, 1] = ax
    A[2, 2] = 0.0
    for i in range(3):
        for j in range(3):
            a2 = A[i, 0] * A[0, j] + A[i, 1] * A[1, j] + A[i, 2] * A[2, j]
            e = 1.0 if i == j else 0.0
            out11[i, j] = e - s * A[i, j] + c * a2
            outJ[i, j] = (e - c * A[i, j] + d * a2) * dt

def sandwich(P, Phi, Q, n):
    # P[:n, :n] <- sym(Phi P Phi^T + Q)
    T = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            f = Phi[i, k]
            if f != 0.0:
                for j in range(n):
                    T[i, j] += f * P[k, j]
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += T[i, k] * Phi[j, k]
            T2 = acc
            P[i, j] = T2
    for i in range(n):
        for j in range(i, n):
            v = 0.5 * ((P[i, j] + Q[i, j]) + (P[i, j] + Q[j, i]))
            P[i, j] = v
            P[j, i] = v

def cross_prop(P, Phi, n, nc):
    # consider cross-covariance C = P[:n, CB:CB+nc] <- Phi C (and its mirror); P_bb unchanged
    for l in range(nc):
        col = np.empty(n)
        for i in range(n):
            acc = 0.0
            for k in range(n):
                f = Phi[i, k]
                if f != 0.0:
                    acc += f * P[k, CB + l]
            col[i] = acc
        for i in range(n):
            P[i, CB + l] = col[i]
            P[CB + l, i] = col[i]

def prop_conv(q, P, w, dt, arw2, rrw2, stuck_var, nc):
    """Gyro-driven step (equations.propagate_quat, transition_conventional, process_noise_conventional)."""
    quat_step(q, w[0], w[1], w[2], dt)
    Phi = np.zeros((6, 6))
    J = np.empty((3, 3))
    P11 = np.empty((3, 3))
    phi_blocks(w[0], w[1], w[2], dt, P11, J)
    for i in range(3):
        for j in range(3):
            Phi[i, j] = P11[i, j]
            Phi[i, 3 + j] = -J[i, j]
        Phi[3 + i, 3 + i] = 1.0
    Q = np.zeros((6, 6))
    q11 = arw2 * dt + rrw2 * dt ** 3 / 3.0
    q12 = -0.5 * rrw2 * dt ** 2
    for i in range(3):
        Q[i, i] = q11 + stuck_var[i]
        Q[i, 3 + i] = q12
        Q[3 + i, i] = q12
        Q[3 + i, 3 + i] = rrw2 * dt
    sandwich(P, Phi, Q, 6)
    if nc > 0:
        cross_prop(P, Phi, 6, nc)

def euler_rhs(wx, wy, wz, J, tau):
    Jx, Jy, Jz = J[0], J[1], J[2]
    return ((Jy - Jz) * wy * wz / Jx + tau[0] / Jx,
            (Jz - Jx) * wz * wx / Jy + tau[1] / Jy,
            (Jx - Jy) * wx * wy / Jz + tau[2] / Jz)

def rk4(w, h, J, tau, out):
    wx, wy, wz = w[0], w[1], w[2]
    k1 = euler_rhs(wx, wy, wz, J, tau)
    k2 = euler_rhs(wx + 0.5 * h * k1[0], wy + 0.5 * h * k1[1], wz + 0.5 * h * k1[2], J, tau)
    k3 = euler_rhs(wx + 0.5 * h * k2[0], wy + 0.5 * h * k2[1], wz + 0.5 * h * k2[2], J, tau)
    k4 = euler_rhs(wx + h * k3[0], wy + h * k3[1], wz + h * k3[2], J, tau)
    for i in range(3):
        out[i] = w[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])

def prop_dyn(q, w, P, h, J, tau, rrw2, qdy, nc):
    """Dynamics step (equations.euler_rk4, propagate_quat, transition_dynamics, process_noise_dynamics)."""
    w1 = np.empty(3)
    rk4(w, h, J, tau, w1)
    mx, my, mz = 0.5 * (w[0] + w1[0]), 0.5 * (w[1] + w1[1]), 0.5 * (w[2] + w1[2])
    quat_step(q, mx, my, mz, h)
    P11 = np.empty((3, 3))
    Jr = np.empty((3, 3))
    phi_blocks(mx, my, mz, h, P11, Jr)
    ax, ay, az = (J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]
    F = np.zeros((3, 3))
    F[0, 1] = ax * mz * h
    F[0, 2] = ax * my * h
    F[1, 0] = ay * mz * h
    F[1, 2] = ay * mx * h
    F[2, 0] = az * my * h
    F[2, 1] = az * mx * h
    Phi = np.zeros((9, 9))
    p33 = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            f2 = F[i, 0] * F[0, j] + F[i, 1] * F[1, j] + F[i, 2] * F[2, j]
            p33[i, j] = (1.0 if i == j else 0.0) + F[i, j] + 0.5 * f2
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += Jr[i, k] * ((1.0 if k == j else 0.0) + p33[k, j])
            Phi[i, 6 + j] = -0.5 * acc
            Phi[i, j] = P11[i, j]
            Phi[6 + i, 6 + j] = p33[i, j]
        Phi[3 + i, 3 + i] = 1.0
    Q = np.zeros((9, 9))
    for i in range(3):
        Q[i, i] = qdy * h ** 3 / 3.0
        Q[i, 6 + i] = -0.5 * qdy * h ** 2
        Q[6 + i, i] = -0.5 * qdy * h ** 2
        Q[3 + i, 3 + i] = rrw2 * h
        Q[6 + i, 6 + i] = qdy * h
    sandwich(P, Phi, Q, 9)
    if nc > 0:
        cross_prop(P, Phi, 9, nc)
    for i in range(3):
        w[i] = w1[i]

def matmul_add(A, B, out):
    # out += A @ B (small dense matrices)
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * B[k, j]
            out[i, j] += acc

def update(P, n, H, Hb, Rd, y, dx, gate, nc):
    """Gate then fuse: S = H P H^T + R, nis = y^T S^-1 y (Cholesky); if nis <= gate:
    K = P H^T S^-1, dx = K y, P <- Joseph form, symmetrised. Returns nis (inf if S not PD).

    ``nc`` = 3: Schmidt consider update with the bias block of ``P`` (module docstring) and the
    residual's bias sensitivity ``Hb`` (m, 3) (zeros for the sun and gyro rows):
    ``S = H_aug P_aug H_aug^T + R``, ``K = (P H^T + C Hb^T) S^-1`` (consider rows zero),
    ``A = I - K H``, ``G = K Hb``, ``C <- A C - G P_bb``, ``P <- (A P - G C^T) A^T - C_new G^T
    + K R K^T`` (the Joseph form of the augmented problem, equations.joseph with that gain).
    """
    m = H.shape[0]
    PHt = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                h = H[j, k]
                if h != 0.0:
                    acc += P[i, k] * h
            PHt[i, j] = acc
    BHt = np.zeros((nc, m))         # consider rows of P_aug H_aug^T: C^T H^T + P_bb Hb^T
    if nc > 0:
        for l in range(nc):
            for j in range(m):
                acc = 0.0
                for k in range(n):
                    acc += P[CB + l, k] * H[j, k]
                for k in range(nc):
                    acc += P[CB + l, CB + k] * Hb[j, k]
                BHt[l, j] = acc
        for i in range(n):
            for j in range(m):
                acc = 0.0
                for k in range(nc):
                    acc += P[i, CB + k] * Hb[j, k]
                PHt[i, j] += acc
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                h = H[i, k]
                if h != 0.0:
                    acc += h * PHt[k, j]
            S[i, j] = acc
        S[i, i] += Rd[i]
    if nc > 0:
        matmul_add(Hb, BHt, S)
    for i in range(m):   # symmetric S (the equations' solve sees the same S up to rounding)
        for j in range(i + 1, m):
            v = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = v
            S[j, i] = v
    # Cholesky S = L L^T
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if acc <= 0.0:
                    return math.inf
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    # z = L^-1 y ; nis = |z|^2
    z = np.empty(m)
    for i in range(m):
        acc = y[i]
        for k in range(i):
            acc -= L[i, k] * z[k]
        z[i] = acc / L[i, i]
    d2 = 0.0
    for i in range(m):
        d2 += z[i] * z[i]
    if not d2 <= gate:
        return d2
    # K^T = S^-1 PHt^T by two triangular solves per state column
    K = np.empty((n, m))
    col = np.empty(m)
    for r in range(n):
        for i in range(m):
            acc = PHt[r, i]
            for k in range(i):
                acc -= L[i, k] * col[k]
            col[i] = acc / L[i, i]
        for i in range(m - 1, -1, -1):
            acc = col[i]
            for k in range(i + 1, m):
                acc -= L[k, i] * col[k]
            col[i] = acc / L[i, i]
        for i in range(m):
            K[r, i] = col[i]
    for r in range(n):
        acc = 0.0
        for i in range(m):
            acc += K[r, i] * y[i]
        dx[r] = acc
    # Joseph: A = I - K H ; P <- A P A^T + K R K^T
    A = np.zeros((n, n))
    for i in range(n):
        A[i, i] = 1.0
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * H[k, j]
            A[i, j] -= acc
    T = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            a = A[i, k]
            if a != 0.0:
                for j in range(n):
                    T[i, j] += a * P[k, j]
    G = np.zeros((n, nc))           # K Hb
    Cn = np.zeros((n, nc))          # A C - G P_bb
    if nc > 0:
        matmul_add(K, Hb, G)
        for i in range(n):
            for l in range(nc):
                acc = 0.0
                for k in range(n):
                    acc += A[i, k] * P[k, CB + l]
                for k in range(nc):
                    acc -= G[i, k] * P[CB + k, CB + l]
                Cn[i, l] = acc
        for i in range(n):          # T = A P - G C^T
            for j in range(n):
                acc = 0.0
                for k in range(nc):
                    acc += G[i, k] * P[j, CB + k]
                T[i, j] -= acc
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += T[i, k] * A[j, k]
            if nc > 0:
                for k in range(nc):
                    acc -= Cn[i, k] * G[j, k]
            kr = 0.0
            kr2 = 0.0
            for k in range(m):
                kr += K[i, k] * Rd[k] * K[j, k]
                kr2 += K[j, k] * Rd[k] * K[i, k]
            P[i, j] = 0.5 * ((acc + kr) + (acc + kr2))
    for i in range(n):
        for j in range(i):
            P[i, j] = P[j, i]
    if nc > 0:
        for i in range(n):
            for l in range(nc):
                P[i, CB + l] = Cn[i, l]
                P[CB + l, i] = Cn[i, l]
    return d2

def update_vector(q, P, n, b, r, sigma, dx, gate, nc, bnorm):
    """Unit-vector measurement (4)/(5): y = (I - p p^T)(b - p), p = C_bi r, H = [skew(p), 0].

    ``nc`` = 3 and ``bnorm`` > 0 (the magnetometer: measured field magnitude, T): consider
    update with ``Hb = (I - p p^T) / bnorm`` (equations.mag_bias_jacobian); ``bnorm`` = 0 (sun):
    ``Hb = 0``."""
    w, x, yq, zq = q[0], q[1], q[2], q[3]
    # C_bi = R(q)^T: pred = R^T r
    R00 = 1.0 - 2.0 * (yq * yq + zq * zq)
    R01 = 2.0 * (x * yq - w * zq)
    R02 = 2.0 * (x * zq + w * yq)
    R10 = 2.0 * (x * yq + w * zq)
    R11 = 1.0 - 2.0 * (x * x + zq * zq)
    R12 = 2.0 * (yq * zq - w * x)
    R20 = 2.0 * (x * zq - w * yq)
    R21 = 2.0 * (yq * zq + w * x)
    R22 = 1.0 - 2.0 * (x * x + yq * yq)
    px = R00 * r[0] + R10 * r[1] + R20 * r[2]
    py = R01 * r[0] + R11 * r[1] + R21 * r[2]
    pz = R02 * r[0] + R12 * r[1] + R22 * r[2]
    H = np.zeros((3, n))
    H[0, 1] = -pz
    H[0, 2] = py
    H[1, 0] = pz
    H[1, 2] = -px
    H[2, 0] = -py
    H[2, 1] = px
    # equations.vector_residual: (I - p p^T)(b - p)
    ex, ey, ez = b[0] - px, b[1] - py, b[2] - pz
    a = ex * px + ey * py + ez * pz
    yv = np.empty(3)
    yv[0] = ex - a * px
    yv[1] = ey - a * py
    yv[2] = ez - a * pz
    Rd = np.empty(3)
    Rd[:] = sigma * sigma
    Hb = np.zeros((3, 3))
    if nc > 0 and bnorm > 0.0:
        pv = np.empty(3)
        pv[0] = px
        pv[1] = py
        pv[2] = pz
        for i in range(3):
            for j in range(3):
                Hb[i, j] = ((1.0 if i == j else 0.0) - pv[i] * pv[j]) / bnorm
    return update(P, n, H, Hb, Rd, yv, dx, gate, nc)

def apply_reset(q, bias, wdy, dsum, dx, n):
    """q <- q (x) dq(dtheta) (renormalised), bias += dbias, omega_dy -= domega."""
    hx, hy, hz = 0.5 * dx[0], 0.5 * dx[1], 0.5 * dx[2]
    nn = math.sqrt(1.0 + hx * hx + hy * hy + hz * hz)
    quat_mul_right(q, 1.0 / nn, hx / nn, hy / nn, hz / nn)
    for i in range(3):
        bias[i] += dx[3 + i]
    if n == 9:
        for i in range(3):
            wdy[i] -= dx[6 + i]
            dsum[i] += dx[6 + i]


def dyn_step(x, P, dx, g, tau, c, info):
    """One dynamics-mode gyro sample, fused: ``nsub`` x :func:`prop_dyn` over ``h`` each, then
    the eq.-(7) update ``y = g - b - w`` on the rows in use (stuck axes dropped), gated, and the
    reset if accepted.

    ``x`` (13,): q [0:4], bias [4:7], omega_dy [7:10], domega sum [10:13] (in place).
    ``c`` (18,): h, nsub, J (3), rrw2, q_dy, R diag (3), rows in use (3, 1/0), gate by m (4),
    nc (consider columns, 0 or 3; the gyro rows have ``Hb = 0``).
    ``info`` <- [nis (-1 if no row), 1.0 if fused, max P_att diagonal, -].
    """
    q = x[0:4]
    b = x[4:7]
    w = x[7:10]
    dsum = x[10:13]
    h = c[0]
    nsub = int(c[1])
    J = c[2:5]
    nc = int(c[17])
    for _ in range(nsub):
        prop_dyn(q, w, P, h, J, tau, c[5], c[6], nc)
    m = 0
    for i in range(3):
        if c[10 + i] != 0.0:
            m += 1
    info[1] = 0.0
    if m == 0:
        info[0] = -1.0
    else:
        H = np.zeros((m, 9))
        y = np.empty(m)
        R = np.empty(m)
        j = 0
        for i in range(3):
            if c[10 + i] != 0.0:
                H[j, 3 + i] = 1.0
                H[j, 6 + i] = -1.0
                y[j] = g[i] - b[i] - w[i]
                R[j] = c[7 + i]
                j += 1
        gate = c[13 + m]
        d2 = update(P, 9, H, np.zeros((m, 3)), R, y, dx, gate, nc)
        info[0] = d2
        if d2 <= gate:
            apply_reset(q, b, w, dsum, dx, 9)
            info[1] = 1.0
    info[2] = max(P[0, 0], max(P[1, 1], P[2, 2]))


def conv_step(x, P, g, g_prev, omega_out, dt, c):
    """One gyro-driven step, fused (no stuck axis): ``w_mid = (g_prev + g)/2 - b``,
    :func:`prop_conv`, ``omega_out <- g - b``. ``x`` as in :func:`dyn_step`; ``c`` = [arw2, rrw2,
    nc]."""
    w = np.empty(3)
    for i in range(3):
        w[i] = 0.5 * (g_prev[i] + g[i]) - x[4 + i]
    prop_conv(x[0:4], P, w, dt, c[0], c[1], np.zeros(3), int(c[2]))
    for i in range(3):
        omega_out[i] = g[i] - x[4 + i]


def vec_step(x, P, Pprior, dx, meas, ref, c, info):
    """A unit-vector update, fused: keep the prior in ``Pprior``, :func:`update_vector`, and the
    reset when accepted and the attitude correction is at most ``sqrt(thr2)`` (a larger one is
    left to the filter's iterated update). ``x`` as in :func:`dyn_step`; ``c`` = [n, sigma,
    gate, thr2, nc, |B| (T; 0 for the sun)]. ``info[0]`` <- nis, ``info[1]`` <- 1 fused, 2
    accepted but to iterate, 0 rejected. ``Pprior`` (like ``P``) receives the whole prior."""
    n = int(c[0])
    nc = int(c[4])
    gate = c[2]
    if nc > 0:
        for i in range(P.shape[0]):
            for j in range(P.shape[1]):
                Pprior[i, j] = P[i, j]
    else:
        for i in range(n):
            for j in range(n):
                Pprior[i, j] = P[i, j]
    d2 = update_vector(x[0:4], P, n, meas, ref, c[1], dx, gate, nc, c[5])
    info[0] = d2
    if d2 <= gate:
        if dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2] > c[3]:
            info[1] = 2.0
        else:
            apply_reset(x[0:4], x[4:7], x[7:10], x[10:13], dx, n)
            info[1] = 1.0
    else:
        info[1] = 0.0


_ORDER = ["so3", "quat_mul_right", "quat_step", "phi_blocks", "sandwich", "cross_prop", "prop_conv", "matmul_add",
          "euler_rhs", "rk4", "prop_dyn", "update", "update_vector", "apply_reset",
          "dyn_step", "conv_step", "vec_step"]


class Kernels:
    """Namespace of the kernel functions (attributes named as the module functions)."""

    def __init__(self, funcs: dict):
        self.__dict__.update(funcs)


def python_kernels() -> Kernels:
    """The kernels uncompiled (slow; for tests of the formulas without Numba)."""
    return Kernels({name: globals()[name] for name in _ORDER})


def _compile():
    import types

    import numba

    # Copies of the module functions sharing one globals dict in which each name is replaced by
    # its jitted version, so that jitted kernels call jitted helpers.
    g = dict(globals())
    jitted: dict = {}
    for name in _ORDER:
        f = globals()[name]
        nf = types.FunctionType(f.__code__, g, name, f.__defaults__)
        jitted[name] = g[name] = numba.njit(cache=True, nogil=True)(nf)
    return Kernels(jitted)


def load():
    """The compiled kernels, or None when Numba is not installed (then the equations are used)."""
    global _loaded
    if _loaded is None:
        try:
            _loaded = _compile()
        except ImportError:
            _loaded = False
    return _loaded or None
