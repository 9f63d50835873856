"""The filter core's linear-algebra primitives as numpy calls (the path without Numba).

Each primitive works on the leading ``n x n`` (``n = XI[I_N]``, the packed active error state)
of the ``NP x NP`` matrices, the same contract as :mod:`ads.filters.la_loops` (the compiled
path); ``tests/ads/test_filters_core.py`` checks both against each other and against
:mod:`ads.filters.equations`.

State containers on this path are Python lists (floats for ``X``/``PV``, ints for ``XI``): the
core's scalar code is several times faster on them than on numpy scalars. ``M`` is a list of the
``NP x NP`` arrays named by :data:`ads.filters.layout.MATS` (built by :func:`new_mats`), and one
more entry: a cache of the views each ``n`` and ``k`` needs (slicing a numpy array costs as much
as a small product, and the active dimension changes only at a mode switch).

On this path the cost of a step is the number of numpy calls, not their arithmetic: a product
of two contiguous 6 x 6 blocks by ``ndarray.dot`` costs about as much as two copies, ``matmul``
on views of the ``NP x NP`` matrices or a ufunc with a transposed operand two to three times
that. So every product here takes contiguous operands (a primitive first copies the blocks it
reads into its scratch) and stacked ones, so that one product does what would take two calls:
``P Phi^T`` and Q in one operand of the sandwich; ``[H P ; K^T]`` and ``[K^T ; I / 2]`` in one
scratch block, ``[G^T ; P]`` in another, for the Joseph update; its exact symmetrisation
``Y + Y^T`` as a product with identity blocks. ``K^T`` is formed only when the sample is fused
(la_solve_dx). The work matrices the core never reads (``K``, ``S``, ``W``) are not used here.

The core is called with :func:`core_mats` of ``M``: the same buffers, with the matrices it
reads and writes element by element as memoryviews (half the cost of a numpy element access,
and Python floats out).
"""

from __future__ import annotations

import math
import struct

import numpy as np

from ads.filters.layout import (I_N, I_POSMAGB, M_H, M_P, M_PBAK, M_PHI, M_Q, M_T, M_VEC, MATS, NP,
                                V_DX, V_KMASK, V_R, V_Y, X_BAK, X_BIAS, X_Q, X_W, X_WDY, XI_BAK)

__all__ = ["la_zero", "la_identity", "la_zero_rows", "la_sandwich", "la_gain", "la_solve_dx",
           "la_dx", "la_joseph", "la_checkpoint", "la_rollback", "la_state_finite", "new_mats",
           "core_mats"]

_isfinite = math.isfinite
_UNPACK9 = struct.Struct("9d").unpack_from     # a contiguous 3 x 3 block as nine floats
_PACK27 = struct.Struct("27d").pack_into       # SB of a 3-row gain (la_gain)
_CACHE = MATS.size            # index of the view cache in M
assert V_Y == 0 and V_R == 1  # la_gain reads both rows in one call
# rows of -I for [S^-1 | -I | S / 2] (la_gain)
_NEG_I = [[[-1.0 if i == j else 0.0 for j in range(k)] for i in range(k)] for k in range(4)]


def new_mats():
    """The M list of one run on this path: the NP x NP matrices and the view cache (which also
    holds the matrices: the primitives take them from there, so they accept the list of
    :func:`core_mats` as well)."""
    mats = [np.zeros((NP, NP)) for _ in range(MATS.size)]
    return mats + [{"mats": mats}]


#: the matrices the core reads and writes element by element
_BY_ELEMENT = (M_P, M_PHI, M_Q, M_H, M_T)


def core_mats(M):
    """The M list to call the core with on this path: the same buffers and view cache as ``M``
    (:func:`new_mats`), the matrices the core reads and writes element by element as
    memoryviews (an element access costs half, and it yields a Python float, whose arithmetic
    is faster than numpy's scalars'); ``vec`` stays an array (the core passes its rows). Built
    once by the face that owns ``M`` (the cache holds no memoryview: ``M`` stays deep-copyable).
    The core also runs on ``M`` itself."""
    c = M[_CACHE]
    return [memoryview(a) if i in _BY_ELEMENT else a for i, a in enumerate(c["mats"])] + [c]


def _views(M, n):
    """Views and contiguous scratch of the leading n x n (and n x k, k x n) blocks, built once
    per n. Products take contiguous operands (``ndarray.dot`` on contiguous blocks costs half
    of ``matmul`` on views of the NP x NP matrices), so each primitive first copies what it
    reads into its scratch (a copy costs a sixth of a product)."""
    c = M[_CACHE]
    v = c.get(n)
    if v is None:
        M = c["mats"]
        V = M[M_VEC]
        v = c[n] = {
            "P": M[M_P][:n, :n], "dx": V[V_DX, :n], "dx_tail": V[V_DX, n:],
            "kmask_row": V[V_KMASK, :n], "eye": np.eye(n), "Pn": np.zeros((n, n)),
        }
        # the finiteness check: P copied into a contiguous block, summed as one dot product
        Pf = np.zeros((n, n))
        v["finite"] = (v["P"], Pf, Pf.reshape(n * n), np.ones(n * n))
        for i in range(len(MATS.fields)):
            v[i] = M[i][:n, :n]
        # the sandwich, [Phi | I] @ [P Phi^T ; Q] (one product adds Q): bs = [Phi^T ; I], whose
        # transpose is [Phi | I], and ub = [P Phi^T ; Q]
        bs = np.zeros((2 * n, n))
        bs[n:] = np.eye(n)
        ub = np.zeros((2 * n, n))
        v["sandwich"] = (v[M_PHI], v["P"], np.zeros((n, n)), bs[:n], bs.T, ub[:n], ub[n:],
                         v[M_Q], ub, v["Pn"])
        # the symmetrisation Y + Y^T as one product, [I | Y^T] @ [Y ; I]: W2 = [I ; Y ; I]
        W2 = np.zeros((3 * n, n))
        W2[:n] = np.eye(n)
        W2[2 * n:] = np.eye(n)
        v["sym"] = (W2[n:2 * n], W2[:2 * n].T, W2[n:])
        # per k: Z = [H P ; K^T ; I / 2] ((2k + n) x n), so that [H P ; K^T] and [K^T ; I / 2]
        # are each one operand; GP = [G^T ; P] ((k + n) x n), P copied in by la_gain;
        # SB = [S^-1 | -I | S / 2] as two contiguous blocks; S's scratch; H^T of H's copy
        per_k = [None] * 4
        for k in range(4):
            Z = np.zeros((2 * k + n, n))
            Z[2 * k:] = 0.5 * np.eye(n)
            GP = np.zeros((k + n, n))
            SB = np.zeros(3 * k * k)
            Hc = np.zeros((k, n))
            per_k[k] = (M[M_H][:k, :n], Hc, Z[:k], Z[k:2 * k], Z[:2 * k],
                        Z[k:].T, GP[:k], GP, GP[k:], V[V_Y:V_R + 1, :k], V[V_Y, :k], SB,
                        SB[:k * k].reshape(k, k), SB[k * k:].reshape(k, 2 * k),
                        np.zeros((k, k)), Hc.T)
        v["k"] = per_k
    return v


def la_zero(M, which, m):
    """``M[which][:m, :m] = 0``."""
    M[_CACHE]["mats"][which][:m, :m] = 0.0


def la_identity(M, which, XI):
    """``M[which]`` = identity on the leading block."""
    n = XI[I_N]
    v = M[_CACHE].get(n) or _views(M, n)
    v[which][...] = v["eye"]


def la_zero_rows(M, which, k, XI):
    """``M[which][:k, :n] = 0`` (H's rows from the view cache)."""
    n = XI[I_N]
    if which == M_H:
        (M[_CACHE].get(n) or _views(M, n))["k"][k][0].fill(0.0)
    else:
        M[_CACHE]["mats"][which][:k, :n] = 0.0


def la_sandwich(M, XI):
    """``P <- Phi P Phi^T + Q`` as ``[Phi | I] [P Phi^T ; Q]`` (two products; consider rows:
    Phi = I, Q = 0). Symmetric to rounding; the measurement update that follows symmetrises
    exactly (the compiled path mirrors the upper triangle instead: the two agree to 1e-16
    relative)."""
    n = XI[I_N]
    Phi, P, Pc, PhiT, PhiI, U, ubQ, Q, ub, Pn = (M[_CACHE].get(n) or _views(M, n))["sandwich"]
    Pc[...] = P
    PhiT[...] = Phi.T
    Pc.dot(PhiT, U)
    ubQ[...] = Q
    PhiI.dot(ub, Pn)
    P[...] = Pn


def _adjugate(S, k):
    """Inverse of a 1 x 1 or 2 x 2 SPD matrix (nested lists) by its adjugate, as nested lists;
    NaNs when singular (the NIS is then NaN and the sample is gated out). The 3 x 3 case is
    unrolled in la_gain, on the floats it already holds."""
    nan = math.nan
    if k == 1:
        a = S[0][0]
        return [[1.0 / a if a != 0.0 else nan]]
    (a, b), (c, d) = S
    det = a * d - b * c
    if det == 0.0:
        return [[nan, nan], [nan, nan]]
    return [[d / det, -b / det], [-c / det, a / det]]


def la_gain(M, XI, k):
    """Gain of the ``k`` rows in ``M[M_H]`` with ``R = diag(vec[V_R, :k])`` from P, and the NIS
    ``y^T S^-1 y`` of ``y = vec[V_Y, :k]`` (returned): ``S = H P H^T + R`` (symmetrised),
    ``K = P H^T S^-1`` with the consider rows (kmask 0) set to zero. Leaves ``H P``, a copy of
    P and ``SB = [S^-1 | -I | S / 2]`` in the scratch of the view cache for la_solve_dx, which
    forms ``K^T`` (so a sample gated out costs no product more), and la_joseph (both use those
    of the last gain; the core always solves for dx before the Joseph update). S is read out of
    its scratch and SB written into its own by :mod:`struct` (a third of the cost of
    ``tolist`` and of an assignment from a list)."""
    n = XI[I_N]
    v = M[_CACHE].get(n) or _views(M, n)
    H, Hc, HP, _, _, _, _, _, Pk, yr, _, SB, _, _, S_a, HcT = v["k"][k]
    Pk[...] = v["P"]
    Hc[...] = H
    Hc.dot(Pk, HP)
    HP.dot(HcT, S_a)
    y, r = yr.tolist()
    if k == 3:
        a, b, c, d, e, f, g, h, i = _UNPACK9(S_a)
        a += r[0]
        e += r[1]
        i += r[2]
        b = d = 0.5 * (d + b)
        c = g = 0.5 * (g + c)
        f = h = 0.5 * (h + f)
        A = e * i - f * h
        B = c * h - b * i
        C = b * f - c * e
        D = f * g - d * i
        E = a * i - c * g
        F = c * d - a * f
        G = d * h - e * g
        Hh = b * g - a * h
        I_ = a * e - b * d
        det = a * A + b * D + c * G
        if det == 0.0:
            A = B = C = D = E = F = G = Hh = I_ = math.nan
        else:
            A, B, C, D, E, F, G, Hh, I_ = (A / det, B / det, C / det, D / det, E / det, F / det,
                                           G / det, Hh / det, I_ / det)
        y0, y1, y2 = y
        acc = y0 * (A * y0 + B * y1 + C * y2)
        acc += y1 * (D * y0 + E * y1 + F * y2)
        acc += y2 * (G * y0 + Hh * y1 + I_ * y2)
        _PACK27(SB, 0, A, B, C, D, E, F, G, Hh, I_,
                -1.0, 0.0, 0.0, 0.5 * a, 0.5 * b, 0.5 * c,
                0.0, -1.0, 0.0, 0.5 * d, 0.5 * e, 0.5 * f,
                0.0, 0.0, -1.0, 0.5 * g, 0.5 * h, 0.5 * i)
        return acc
    S = S_a.tolist()
    for i in range(k):
        S[i][i] += r[i]
        for j in range(i):
            S[i][j] = S[j][i] = 0.5 * (S[i][j] + S[j][i])
    Si = _adjugate(S, k)
    acc = 0.0
    for i in range(k):
        row = 0.0
        for s in range(k):
            row += Si[i][s] * y[s]
        acc += y[i] * row
    flat = []
    for i in range(k):
        flat += Si[i]
    ni = _NEG_I[k]
    for i in range(k):
        flat += ni[i]
        flat += [0.5 * x for x in S[i]]
    SB[:] = flat
    return acc


def la_solve_dx(M, XI, k, D):
    """``dx = K y`` into ``vec[V_DX]``; returns it indexable (a list here). ``D`` is that row
    of ``vec``, which the compiled path returns (compiled without the reference-counting
    runtime, a function can only return an array it was given). On this path it forms
    ``K^T = S^-1 H P`` (consider rows zeroed) of the last la_gain first."""
    n = XI[I_N]
    v = M[_CACHE].get(n) or _views(M, n)
    _, _, HP, KT, _, _, _, _, _, _, y, _, Si_a, _, _, _ = v["k"][k]
    Si_a.dot(HP, KT)                                     # K^T = S^-1 H P
    if XI[I_POSMAGB] >= 0:
        KT *= v["kmask_row"]     # the consider rows (1.0 elsewhere: the rest unchanged)
    v["dx_tail"].fill(0.0)
    y.dot(KT, v["dx"])
    return D.tolist()


def la_dx(M, D):
    """The correction in ``vec[V_DX]``, indexable (``D``: what la_solve_dx returned)."""
    return M[_CACHE]["mats"][M_VEC][V_DX].tolist()


def la_joseph(M, XI, k):
    """The Joseph update of the last gain, expanded (la_loops.la_joseph):
    ``P <- P - K (P H^T)^T - (P H^T) K^T + (K S) K^T``, exactly symmetric: with
    ``G^T = S K^T / 2 - H P`` (one product, ``[-I | S / 2] [H P ; K^T]``) and
    ``Y = K G^T + P / 2`` (one product, ``[K | I / 2] [G^T ; P]``), the update is
    ``Y + Y^T``, taken as the product ``[I | Y^T] [Y ; I]`` (a sum of ``Y_ij``, ``Y_ji`` and
    exact zeros: the same number both ways; a product costs less than an add of a transposed
    view). P is the copy that la_gain took."""
    n = XI[I_N]
    v = M[_CACHE].get(n) or _views(M, n)
    _, _, _, _, HK, KI, GT, GP, _, _, _, _, _, JG, _, _ = v["k"][k]
    JG.dot(HK, GT)
    Y, IYt, YI = v["sym"]
    KI.dot(GP, Y)
    Pn = v["Pn"]
    IYt.dot(YI, Pn)          # Y + Y^T: every other term an exact zero
    v["P"][...] = Pn


def la_checkpoint(X, XI, M):
    """Checkpoint before a sample: the live halves of X and XI and P. On this path the copies of
    X and XI are lists in the view cache (half the cost of a slice assignment into the backup
    halves, which stay unused here)."""
    c = M[_CACHE]
    c["xbak"] = X[:X_BAK]
    c["xibak"] = XI[:XI_BAK]
    n = XI[I_N]
    v = c.get(n) or _views(M, n)
    v[M_PBAK][...] = v["P"]


def la_rollback(X, XI, M):
    """Back to the checkpoint of la_checkpoint."""
    c = M[_CACHE]
    X[:X_BAK] = c["xbak"]
    XI[:XI_BAK] = c["xibak"]
    n = XI[I_N]
    v = c.get(n) or _views(M, n)
    v["P"][...] = v[M_PBAK]


def la_state_finite(X, XI, M):
    """Whether the attitude, bias, rates and the leading n x n of P are all finite, as one
    sum: a sum of floats is finite exactly when every term is, unless the finite terms
    overflow (beyond 1e308: a state the divergence check has long refused; then the sample
    is refused as well). P is summed as the dot product of a contiguous copy with ones (a
    third of the cost of a reduction)."""
    n = XI[I_N]
    P, Pf, flat, ones = (M[_CACHE].get(n) or _views(M, n))["finite"]
    Pf[...] = P
    return _isfinite(X[X_Q] + X[X_Q + 1] + X[X_Q + 2] + X[X_Q + 3] + X[X_BIAS] + X[X_BIAS + 1]
                     + X[X_BIAS + 2] + X[X_WDY] + X[X_WDY + 1] + X[X_WDY + 2] + X[X_W]
                     + X[X_W + 1] + X[X_W + 2] + flat.dot(ones))
