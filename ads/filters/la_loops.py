"""The filter core's linear-algebra primitives as loops (compiled with Numba: the fast path).

Same contracts as :mod:`ads.filters.la_numpy`: every primitive works on the leading ``n x n``
(``n = XI[I_N]``) of the ``NP x NP`` work matrices of ``M`` (:data:`ads.filters.layout.MATS`),
in place; nothing allocates. They skip the structural zeros of the transition (whole 3 x 3
blocks: the error state is made of 3-blocks) and of H, and keep in local variables what they
reuse: every work matrix is a view of the one array ``M``, so the compiler must assume that a
store to one may change another and cannot keep a loaded value across it. Every sum is taken in
the order a plain loop over the column index takes it (the results do not depend on these
choices). Compiled together with :mod:`ads.filters.core` by
:mod:`ads.filters.backend`; as plain Python they are correct but slow (tests only).
"""

from __future__ import annotations

import math

from ads.filters.layout import (I_N, M_H, M_K, M_P, M_PBAK, M_PHI, M_Q, M_S, M_T, M_VEC, M_W, NP,
                                V_DX, V_KMASK, V_R, V_Y, X_BAK, X_BIAS, X_Q, X_W, X_WDY, XI_BAK)

__all__ = ["la_zero", "la_identity", "la_zero_rows", "la_sandwich", "la_gain", "la_solve_dx",
           "la_dx", "la_joseph", "la_checkpoint", "la_rollback", "la_state_finite"]

#: helpers compiled with ``inline="always"`` (ads.filters.backend): each call with a constant n
#: becomes its own copy with fixed loop bounds
INLINE = ("_sandwich_n", "_joseph3")


def la_zero(M, which, m):
    A = M[which]
    for i in range(m):
        for j in range(m):
            A[i, j] = 0.0


def la_identity(M, which, XI):
    A = M[which]
    n = XI[I_N]
    for i in range(n):
        for j in range(n):
            A[i, j] = 0.0
        A[i, i] = 1.0


def la_zero_rows(M, which, k, XI):
    A = M[which]
    n = XI[I_N]
    for r in range(k):
        for j in range(n):
            A[r, j] = 0.0


def _mul_sparse_left(A, B, C, n):
    """C[:n, :n] = A B with A sparse (rows of the transition or of I - K H): i-k-j order, the
    zeros of A skipped, contiguous inner loop."""
    for i in range(n):
        for j in range(n):
            C[i, j] = 0.0
        for k in range(n):
            a = A[i, k]
            if a != 0.0:
                for j in range(n):
                    C[i, j] += a * B[k, j]


def la_sandwich(M, XI):
    """``P <- Phi P Phi^T + Q`` in 3 x 3 blocks (the error state is made of 3-blocks, and most
    blocks of Phi are zero): T = Phi P by block rows, then the upper blocks of Phi T^T (P is
    symmetric, so T^T = P Phi^T), Q added symmetrised and the upper triangle mirrored (exactly
    symmetric). A zero block of Phi is skipped; within a block every product is summed in the
    order of the column index, as a plain loop would."""
    n = XI[I_N]
    # one copy of the loops per dimension that occurs: fixed trip counts let the compiler
    # unroll them (a third faster at n = 9)
    if n == 9:
        _sandwich_n(M, 9)
    elif n == 6:
        _sandwich_n(M, 6)
    elif n == 12:
        _sandwich_n(M, 12)
    elif n == 15:
        _sandwich_n(M, 15)
    else:
        _sandwich_n(M, n)


def _sandwich_n(M, n):
    """la_sandwich on the leading n x n (compiled inline: see INLINE)."""
    P = M[M_P]
    Phi = M[M_PHI]
    Q = M[M_Q]
    T = M[M_T]
    nb = n // 3
    nz = 0                              # bit I * 5 + K: block (I, K) of Phi is not zero
    for bi in range(nb):
        r = 3 * bi
        for i in range(3):
            for j in range(n):
                T[r + i, j] = 0.0
        for bk in range(nb):
            c = 3 * bk
            a00, a01, a02 = Phi[r, c], Phi[r, c + 1], Phi[r, c + 2]
            a10, a11, a12 = Phi[r + 1, c], Phi[r + 1, c + 1], Phi[r + 1, c + 2]
            a20, a21, a22 = Phi[r + 2, c], Phi[r + 2, c + 1], Phi[r + 2, c + 2]
            if a00 == 0.0 and a01 == 0.0 and a02 == 0.0 and a10 == 0.0 and a11 == 0.0 \
                    and a12 == 0.0 and a20 == 0.0 and a21 == 0.0 and a22 == 0.0:
                continue
            nz |= 1 << (bi * 5 + bk)
            for j in range(n):
                b0, b1, b2 = P[c, j], P[c + 1, j], P[c + 2, j]
                t = T[r, j]
                t += a00 * b0
                t += a01 * b1
                t += a02 * b2
                T[r, j] = t
                t = T[r + 1, j]
                t += a10 * b0
                t += a11 * b1
                t += a12 * b2
                T[r + 1, j] = t
                t = T[r + 2, j]
                t += a20 * b0
                t += a21 * b1
                t += a22 * b2
                T[r + 2, j] = t
    for bi in range(nb):
        r = 3 * bi
        for bj in range(bi, nb):
            c = 3 * bj
            s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = 0.0
            for bk in range(nb):
                if not (nz >> (bi * 5 + bk)) & 1:
                    continue
                o = 3 * bk
                for k in range(o, o + 3):
                    a0, a1, a2 = Phi[r, k], Phi[r + 1, k], Phi[r + 2, k]
                    t0, t1, t2 = T[c, k], T[c + 1, k], T[c + 2, k]
                    s00 += a0 * t0
                    s01 += a0 * t1
                    s02 += a0 * t2
                    s10 += a1 * t0
                    s11 += a1 * t1
                    s12 += a1 * t2
                    s20 += a2 * t0
                    s21 += a2 * t1
                    s22 += a2 * t2
            P[r, c], P[r, c + 1], P[r, c + 2] = s00, s01, s02
            P[r + 1, c], P[r + 1, c + 1], P[r + 1, c + 2] = s10, s11, s12
            P[r + 2, c], P[r + 2, c + 1], P[r + 2, c + 2] = s20, s21, s22
    for i in range(n):
        for j in range(i, n):
            v = P[i, j] + 0.5 * (Q[i, j] + Q[j, i])
            P[i, j] = v
            P[j, i] = v


def _gain3(H, W, K, S, V, n):
    """The rest of la_gain for three rows (every vector update, eq. (7) with no axis left out):
    the same sums in the same order as the general loops, S in one pass over the columns and
    every value kept in a local (all the matrices are views of one array: the compiler cannot
    keep what it loaded across a store to it)."""
    a_ = b_ = c_ = d_ = e_ = f_ = g_ = h_ = i_ = 0.0
    for j in range(n):
        w0, w1, w2 = W[0, j], W[1, j], W[2, j]
        h = H[0, j]
        if h != 0.0:
            a_ += h * w0
            b_ += h * w1
            c_ += h * w2
        h = H[1, j]
        if h != 0.0:
            d_ += h * w0
            e_ += h * w1
            f_ += h * w2
        h = H[2, j]
        if h != 0.0:
            g_ += h * w0
            h_ += h * w1
            i_ += h * w2
    a_ += V[V_R, 0]
    e_ += V[V_R, 1]
    i_ += V[V_R, 2]
    b_ = d_ = 0.5 * (b_ + d_)
    c_ = g_ = 0.5 * (c_ + g_)
    f_ = h_ = 0.5 * (f_ + h_)
    S[0, 0], S[0, 1], S[0, 2] = a_, b_, c_
    S[1, 0], S[1, 1], S[1, 2] = d_, e_, f_
    S[2, 0], S[2, 1], S[2, 2] = g_, h_, i_
    A = e_ * i_ - f_ * h_
    B = c_ * h_ - b_ * i_
    C = b_ * f_ - c_ * e_
    D = f_ * g_ - d_ * i_
    E = a_ * i_ - c_ * g_
    F = c_ * d_ - a_ * f_
    G = d_ * h_ - e_ * g_
    Hh = b_ * g_ - a_ * h_
    I_ = a_ * e_ - b_ * d_
    det = a_ * A + b_ * D + c_ * G
    u00, u01, u02 = A / det, B / det, C / det
    u10, u11, u12 = D / det, E / det, F / det
    u20, u21, u22 = G / det, Hh / det, I_ / det
    S[0, 3], S[0, 4], S[0, 5] = u00, u01, u02
    S[1, 3], S[1, 4], S[1, 5] = u10, u11, u12
    S[2, 3], S[2, 4], S[2, 5] = u20, u21, u22
    for i in range(n):
        km = V[V_KMASK, i]
        p0, p1, p2 = K[i, 3], K[i, 4], K[i, 5]
        K[i, 0] = (p0 * u00 + p1 * u10 + p2 * u20) * km
        K[i, 1] = (p0 * u01 + p1 * u11 + p2 * u21) * km
        K[i, 2] = (p0 * u02 + p1 * u12 + p2 * u22) * km


def la_gain(M, XI, k):
    """Gain of the ``k`` rows of H and the NIS of ``vec[V_Y, :k]`` (returned; see
    la_numpy.la_gain); K, S and S^-1 kept in M."""
    P = M[M_P]
    H = M[M_H]
    K = M[M_K]
    S = M[M_S]
    V = M[M_VEC]
    n = XI[I_N]
    # H P (= (P H^T)^T, P symmetric) by rows into the scratch W, zeros of H skipped, then P H^T
    # into K[:, 3:3+k] (kept for the Joseph update)
    W = M[M_W]
    for r in range(k):
        for i in range(n):
            W[r, i] = 0.0
        for j in range(n):
            h = H[r, j]
            if h != 0.0:
                for i in range(n):
                    W[r, i] += h * P[j, i]
        for i in range(n):
            K[i, 3 + r] = W[r, i]
    if k == 3:
        _gain3(H, W, K, S, V, n)
        return la_nis(M, 3)
    # S = H P H^T + R, symmetrised
    for r in range(k):
        for s in range(k):
            acc = 0.0
            for j in range(n):
                h = H[r, j]
                if h != 0.0:
                    acc += h * W[s, j]
            S[r, s] = acc
        S[r, r] += V[V_R, r]
    for r in range(k):
        for s in range(r + 1, k):
            v = 0.5 * (S[r, s] + S[s, r])
            S[r, s] = v
            S[s, r] = v
    # S^-1 by the adjugate into S[:k, 3:3+k] (k = 3 is _gain3's)
    if k == 1:
        S[0, 3] = 1.0 / S[0, 0]
    else:
        a_, b_, c_, d_ = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a_ * d_ - b_ * c_
        S[0, 3] = d_ / det
        S[0, 4] = -b_ / det
        S[1, 3] = -c_ / det
        S[1, 4] = a_ / det
    # K = P H^T S^-1 with the consider rows zeroed
    for i in range(n):
        km = V[V_KMASK, i]
        p0 = K[i, 3]
        p1 = K[i, 4] if k > 1 else 0.0
        for s in range(k):
            v = p0 * S[0, 3 + s]
            if k > 1:
                v += p1 * S[1, 3 + s]
            K[i, s] = v * km
    return la_nis(M, k)


def la_nis(M, k):
    V = M[M_VEC]
    S = M[M_S]
    acc = 0.0
    for r in range(k):
        row = 0.0
        for s in range(k):
            row += S[r, 3 + s] * V[V_Y, s]
        acc += V[V_Y, r] * row
    return acc


def la_solve_dx(M, XI, k, D):
    """``dx = K y`` into ``D`` (the V_DX row of ``vec``), returned."""
    V = M[M_VEC]
    K = M[M_K]
    n = XI[I_N]
    for i in range(n):
        acc = 0.0
        for r in range(k):
            acc += K[i, r] * V[V_Y, r]
        V[V_DX, i] = acc
    for i in range(n, NP):
        V[V_DX, i] = 0.0
    return D


def la_dx(M, D):
    return D        # D is the V_DX row already (la_numpy.la_dx)


def _joseph3(P, K, S, G, n):
    """la_joseph's three-row case on the leading n x n (compiled inline: see INLINE)."""
    # the usual case (every vector update, eq. (7) with no axis left out), unrolled with the
    # same order of operations as la_joseph's general loops
    s00, s01, s02 = S[0, 0], S[0, 1], S[0, 2]
    s10, s11, s12 = S[1, 0], S[1, 1], S[1, 2]
    s20, s21, s22 = S[2, 0], S[2, 1], S[2, 2]
    for i in range(n):
        a0, a1, a2 = K[i, 0], K[i, 1], K[i, 2]
        G[i, 0] = a0 * s00 + a1 * s10 + a2 * s20
        G[i, 1] = a0 * s01 + a1 * s11 + a2 * s21
        G[i, 2] = a0 * s02 + a1 * s12 + a2 * s22
    for i in range(n):
        g0, g1, g2 = G[i, 0], G[i, 1], G[i, 2]
        a0, a1, a2 = K[i, 0], K[i, 1], K[i, 2]
        p0, p1, p2 = K[i, 3], K[i, 4], K[i, 5]
        for j in range(i, n):
            b0, b1, b2 = K[j, 0], K[j, 1], K[j, 2]
            acc = 0.0
            acc += g0 * b0 - a0 * K[j, 3] - p0 * b0
            acc += g1 * b1 - a1 * K[j, 4] - p1 * b1
            acc += g2 * b2 - a2 * K[j, 5] - p2 * b2
            v = P[i, j] + acc
            P[i, j] = v
            P[j, i] = v


def la_joseph(M, XI, k):
    """The Joseph update ``(I - K H) P (I - K H)^T + K R K^T`` of the last gain, expanded:
    ``P - K (P H^T)^T - (P H^T) K^T + (K S) K^T`` with ``S = H P H^T + R`` (the same matrix for
    any gain, the consider one included; a third of the products). Upper triangle computed and
    mirrored. ``K S`` goes into the scratch matrix T (the transition is kept: its structure is
    reused by the next step)."""
    P = M[M_P]
    K = M[M_K]
    S = M[M_S]
    G = M[M_T]
    n = XI[I_N]
    if k == 3:
        if n == 9:
            _joseph3(P, K, S, G, 9)
        elif n == 6:
            _joseph3(P, K, S, G, 6)
        elif n == 12:
            _joseph3(P, K, S, G, 12)
        elif n == 15:
            _joseph3(P, K, S, G, 15)
        else:
            _joseph3(P, K, S, G, n)
        return
    for i in range(n):
        for s in range(k):
            acc = 0.0
            for r in range(k):
                acc += K[i, r] * S[r, s]
            G[i, s] = acc
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for r in range(k):
                acc += G[i, r] * K[j, r] - K[i, r] * K[j, 3 + r] - K[i, 3 + r] * K[j, r]
            v = P[i, j] + acc
            P[i, j] = v
            P[j, i] = v


def la_cov_finite(M, XI):
    """Whether the leading n x n of P is finite (``x - x`` is 0 exactly when x is finite; an
    and over the entries, which the compiler can vectorise, unlike a sum in order)."""
    P = M[M_P]
    n = XI[I_N]
    ok = True
    for i in range(n):
        for j in range(n):
            ok &= P[i, j] - P[i, j] == 0.0
    return ok


def la_copy_cov(M, dst, src, n):
    """``M[dst][:n, :n] = M[src][:n, :n]`` (beyond the packed state nothing is read)."""
    A = M[dst]
    B = M[src]
    for i in range(n):
        for j in range(n):
            A[i, j] = B[i, j]


def la_checkpoint(X, XI, M):
    """Checkpoint before a sample: X and XI into their backup halves, P into Pbak."""
    la_save(X, XI)
    la_copy_cov(M, M_PBAK, M_P, XI[I_N])


def la_rollback(X, XI, M):
    """Back to the checkpoint of la_checkpoint."""
    la_restore(X, XI)
    la_copy_cov(M, M_P, M_PBAK, XI[I_N])


def la_state_finite(X, XI, M):
    """Whether the attitude, bias, rates and the leading n x n of P are all finite."""
    for i in range(4):
        if not math.isfinite(X[X_Q + i]):
            return False
    for i in range(3):
        if not (math.isfinite(X[X_BIAS + i]) and math.isfinite(X[X_WDY + i])
                and math.isfinite(X[X_W + i])):
            return False
    return la_cov_finite(M, XI)


def la_save(X, XI):
    for i in range(X_BAK):
        X[X_BAK + i] = X[i]
    for i in range(XI_BAK):
        XI[XI_BAK + i] = XI[i]


def la_restore(X, XI):
    for i in range(X_BAK):
        X[i] = X[X_BAK + i]
    for i in range(XI_BAK):
        XI[i] = XI[XI_BAK + i]
