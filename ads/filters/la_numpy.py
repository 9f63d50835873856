"""The filter core's linear-algebra primitives as numpy calls (the path without Numba).

Each primitive works on the leading ``n x n`` (``n = XI[I_N]``, the packed active error state)
of the ``NP x NP`` matrices, the same contract as :mod:`ads.filters.la_loops` (the compiled
path); ``tests/ads/test_filters_core.py`` checks both against each other and against
:mod:`ads.filters.equations`.

State containers on this path are Python lists (floats for ``X``/``PV``, ints for ``XI``): the
core's scalar code is several times faster on them than on numpy scalars. ``M`` is a list of the
``NP x NP`` arrays named by :data:`ads.filters.layout.MATS`, and one more entry: a cache of the
views each ``n`` and ``k`` needs (slicing a numpy array costs as much as a small product, and
the active dimension changes only at a mode switch).
"""

from __future__ import annotations

import math

import numpy as np

from ads.filters.layout import (I_N, I_POSMAGB, M_H, M_K, M_P, M_PHI, M_Q, M_S, M_T, M_VEC,
                                MATS, V_DX, V_KMASK, V_R, V_Y, X_BAK, XI_BAK)

__all__ = ["la_zero", "la_identity", "la_zero_rows", "la_sandwich", "la_gain", "la_nis",
           "la_solve_dx", "la_dx", "la_joseph", "la_cov_finite", "la_copy_cov", "la_save",
           "la_restore"]

_matmul = np.matmul
_CACHE = MATS.size            # index of the view cache in M


def _views(M, n):
    """Views of the leading n x n (and n x k, k x n) blocks, built once per n."""
    c = M[_CACHE]
    v = c.get(n)
    if v is None:
        V = M[M_VEC]
        v = c[n] = {
            "P": M[M_P][:n, :n], "Phi": M[M_PHI][:n, :n], "Q": M[M_Q][:n, :n],
            "T": M[M_T][:n, :n], "dx": V[V_DX, :n], "dx_tail": V[V_DX, n:],
            "kmask": V[V_KMASK, :n, None],
            "H": [M[M_H][:k, :n] for k in range(4)], "K": [M[M_K][:n, :k] for k in range(4)],
            "PHt": [M[M_K][:n, 3:3 + k] for k in range(4)],
            "S": [M[M_S][:k, :k] for k in range(4)], "Si": [M[M_S][:k, 3:3 + k] for k in range(4)],
            "y": [V[V_Y, :k] for k in range(4)], "r": [V[V_R, :k] for k in range(4)],
            "eye": np.eye(n), "Ht": [M[M_H][:k, :n].T for k in range(4)],
        }
        # stacked scratch for the sandwich, [Phi P | Q] @ [Phi | I]^T (one product adds Q),
        # and for the Joseph update, [G | P] @ [K | I / 2]^T (a product and the halving)
        ws = np.zeros((n, 2 * n))
        bs = np.zeros((2 * n, n))
        bs[n:] = np.eye(n)
        v["ws"], v["ws_T"], v["ws_Q"] = ws, ws[:, :n], ws[:, n:]
        v["bs"], v["bs_PhiT"] = bs, bs[:n]
        for k in range(1, 4):
            wj = np.zeros((n, k + n))
            bj = np.zeros((k + n, n))
            bj[k:] = 0.5 * np.eye(n)
            v[("wj", k)], v[("wj_G", k)], v[("wj_P", k)] = wj, wj[:, :k], wj[:, k:]
            v[("bj", k)], v[("bj_Kt", k)] = bj, bj[:k]
            v[("y2", k)] = np.zeros((n, n))
        for i in range(len(MATS.fields)):
            v[i] = M[i][:n, :n]
    return v


def la_zero(M, which, m):
    """``M[which][:m, :m] = 0``."""
    M[which][:m, :m] = 0.0


def la_identity(M, which, XI):
    """``M[which]`` = identity on the leading block."""
    v = _views(M, XI[I_N])
    v[which][...] = v["eye"]


def la_zero_rows(M, which, k, XI):
    M[which][:k, :XI[I_N]] = 0.0


def la_sandwich(M, XI):
    """``P <- Phi P Phi^T + Q`` as ``[Phi P | Q] [Phi | I]^T`` (two products; consider rows:
    Phi = I, Q = 0). Symmetric to rounding; the measurement update that follows symmetrises
    exactly (the compiled path mirrors the upper triangle instead: the two agree to 1e-16
    relative)."""
    v = _views(M, XI[I_N])
    Phi = v["Phi"]
    _matmul(Phi, v["P"], out=v["ws_T"])
    v["ws_Q"][...] = v["Q"]
    v["bs_PhiT"][...] = Phi.T
    _matmul(v["ws"], v["bs"], out=v["P"])


def _adjugate(S, k):
    """Inverse of a small SPD matrix (nested lists, k <= 3) by its adjugate, as nested lists;
    NaNs when singular (the NIS is then NaN and the sample is gated out)."""
    nan = math.nan
    if k == 1:
        a = S[0][0]
        return [[1.0 / a if a != 0.0 else nan]]
    if k == 2:
        (a, b), (c, d) = S
        det = a * d - b * c
        if det == 0.0:
            return [[nan, nan], [nan, nan]]
        return [[d / det, -b / det], [-c / det, a / det]]
    (a, b, c), (d, e, f), (g, h, i) = S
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
        return [[nan] * 3 for _ in range(3)]
    return [[A / det, B / det, C / det], [D / det, E / det, F / det],
            [G / det, Hh / det, I_ / det]]


def la_gain(M, XI, k):
    """Gain of the ``k`` rows in ``M[M_H]`` with ``R = diag(vec[V_R, :k])`` from P:
    ``S = H P H^T + R`` (symmetrised), ``K = P H^T S^-1`` with the consider rows (kmask 0) set
    to zero. Keeps K in ``M[M_K][:, :k]`` and P H^T in ``M[M_K][:, 3:3+k]``; S and S^-1 (as
    lists) and ``S / 2`` (an array) in the view cache (la_nis, la_joseph)."""
    v = _views(M, XI[I_N])
    PHt = v["PHt"][k]
    _matmul(v["P"], v["Ht"][k], out=PHt)
    S = _matmul(v["H"][k], PHt).tolist()
    r = v["r"][k].tolist()
    for i in range(k):
        S[i][i] += r[i]
        for j in range(i):
            S[i][j] = S[j][i] = 0.5 * (S[i][j] + S[j][i])
    Si = _adjugate(S, k)
    c = M[_CACHE]
    c["Si"] = Si
    both = np.array([Si[i] + [0.5 * x for x in S[i]] for i in range(k)])   # [S^-1 | S / 2]
    c["Sh"] = both[:, k:]
    K = v["K"][k]
    _matmul(PHt, both[:, :k], out=K)
    if XI[I_POSMAGB] >= 0:
        K *= v["kmask"]          # the consider rows (1.0 elsewhere: the rest unchanged)


def la_nis(M, k):
    """``y^T S^-1 y`` of the rows of the last gain."""
    y = M[M_VEC][V_Y].tolist()
    Si = M[_CACHE]["Si"]
    acc = 0.0
    for r in range(k):
        row = 0.0
        for s in range(k):
            row += Si[r][s] * y[s]
        acc += y[r] * row
    return acc


def la_solve_dx(M, XI, k, D):
    """``dx = K y`` into ``vec[V_DX]``; returns it indexable (a list here). ``D`` is that row
    of ``vec``, which the compiled path returns (compiled without the reference-counting
    runtime, a function can only return an array it was given)."""
    v = _views(M, XI[I_N])
    v["dx_tail"][...] = 0.0
    _matmul(v["K"][k], v["y"][k], out=v["dx"])
    return D.tolist()


def la_dx(M, D):
    """The correction in ``vec[V_DX]``, indexable (``D``: what la_solve_dx returned)."""
    return M[M_VEC][V_DX].tolist()


def la_joseph(M, XI, k):
    """The Joseph update of the last gain, expanded (la_loops.la_joseph):
    ``P <- P - K (P H^T)^T - (P H^T) K^T + (K S) K^T``, exactly symmetric: with
    ``G = K S / 2 - P H^T`` and ``Y = P / 2 + G K^T`` (one product of stacked blocks), the
    update is ``Y + Y^T``."""
    v = _views(M, XI[I_N])
    K = v["K"][k]
    G = v[("wj_G", k)]
    _matmul(K, M[_CACHE]["Sh"], out=G)
    G -= v["PHt"][k]
    P = v["P"]
    v[("wj_P", k)][...] = P
    v[("bj_Kt", k)][...] = K.T
    Y = v[("y2", k)]
    _matmul(v[("wj", k)], v[("bj", k)], out=Y)
    np.add(Y, Y.T, out=P)


def la_cov_finite(M, XI):
    return math.isfinite(float(_views(M, XI[I_N])["P"].sum()))


def la_copy_cov(M, dst, src, n):
    v = _views(M, n)
    v[dst][...] = v[src]


def la_save(X, XI):
    """Checkpoint: the live halves of X and XI into their backup halves."""
    X[X_BAK:] = X[:X_BAK]
    XI[XI_BAK:] = XI[:XI_BAK]


def la_restore(X, XI):
    X[:X_BAK] = X[X_BAK:]
    XI[:XI_BAK] = XI[XI_BAK:]
