"""The filter step, written once: every filter of :mod:`ads.filters`, one run or a stack of runs.

This module is the only implementation of the sample-driven filters (paper 2.1, eq. 6, 2.2,
Fig. 1, and the variants of :data:`ads.filters.FILTER_KINDS`): propagation, every measurement
update, the innovation gate and the iterated update, the Schmidt consider block of the
magnetometer bias, stuck gyro axes, divergence and TRIAD re-initialisation, the mode logic, and
the refusal of samples that would make the state non-finite. The single-run filter
(:class:`ads.filters.AttitudeFilter`: flight, ``ads estimate``, replay) and the batch of runs
(:class:`ads.filters.BatchedFilter`: the study) are thin faces that own the arrays and call
:func:`step` or :func:`run_rows`.

How it runs twice from one source
---------------------------------
The code below is a restricted Python: scalar arithmetic with :mod:`math`, element access to
the packed arrays of :mod:`ads.filters.layout` (by the named integer offsets defined there), and
calls to a handful of linear-algebra primitives (``la_*``: the covariance sandwich, the gain, the
Joseph update, copies). :mod:`ads.filters.backend` binds it twice:

* **compiled** (Numba, the ``[fast]`` extra): every function here is jitted together with the
  loop versions of the primitives (:mod:`ads.filters.la_loops`, which skip the inactive and
  structurally zero entries); nothing allocates in a step;
* **numpy** (no Numba, e.g. a 32-bit ARM board): the same functions run as plain Python on
  Python-float state lists, the primitives being numpy calls on the dense prefix of the
  covariance (:mod:`ads.filters.la_numpy`).

Both are tested against each other and against the broadcasting equations of
:mod:`ads.filters.equations` (the oracle that is itself tested against finite differences).
Rules for code here: no numpy calls, no Python objects, no slicing of the state (lists copy,
arrays view), integers for flags, every division guarded, every input checked where it enters.

Conventions and equations: :mod:`ads.filters.equations` (signs, discretisation, consider block),
layouts: :mod:`ads.filters.layout`.

Sample flow of one call of :func:`step` (the one feeding order, used by every caller): the gyro
sample first (propagation to ``t``; in a dynamics mode also the eq.-(7) update), then the
magnetometer, then the sun, each fused at the filter's time ``t``. A sample that the filter
refuses is counted and its :data:`ads.filters.layout.Outcome` says why; a sample whose update
would leave a non-finite number is rolled back (``Outcome.NUMERIC``).

Sun validity (one meaning for every caller): the sun is judged unusable when no sun vector has
been fused (or used for TRIAD) for more than ``sun_timeout_s``, or when a mode is forced. A sun
sample flagged invalid (a head that sees no sun) is counted (``FLAGGED``) and changes nothing
else: one head that does not see the sun says nothing about the others.
"""

from __future__ import annotations

import math

from ads.filters.layout import (  # the named offsets of every packed array
    B_ATT, B_BIAS, B_DIPOLE, B_DOMEGA, B_MAGB, C_BIASJUMPS, C_DEADRECK, C_FUSED, C_GAPS,
    C_GYROFAULTS, C_GYROLOST, C_INV_G, C_INV_M, C_INV_S, C_ITER, C_MODELRESTART, C_NUMERIC,
    C_REJ_G, C_REJ_M, C_REJ_S, C_RESETS, C_SPIKES, C_STEPS, C_STUCK, C_SUNINC, C_SWITCH,
    C_TIMESKIP, E_ATT, E_BIAS, E_DOMEGA, I_ACTIVE, I_AID, I_CONSEC, I_CONSECG, I_FORCED,
    I_GYROLOST, I_HASG, I_INIT, I_MODE, I_N, I_NSTUCK, I_OUT_G, I_OUT_M, I_OUT_S, I_PENDING,
    I_PHISTRUCT, I_POSMAGB, I_RELEARN, I_SAME, I_SPIKE, I_STEPDOF, I_STEPFUSED, I_STEPREJ, I_STUCK,
    I_STUCKN, I_SUNFLAG, M_H, M_P, M_PHI, M_Q, M_T, M_VEC, NP, N_BLOCKS, O_FLAGGED,
    O_FUSED, O_GAP, O_GATED, O_HELD, O_INCONSISTENT, O_INITIALIZED, O_INVALID, O_NONE,
    O_NUMERIC, O_PROPAGATED, O_STALE, P_ARW2, P_BIASAID, P_CONSIDER, P_CONSW, P_DIPEST,
    P_ADAPT, P_ADAPTB, P_ADAPTQ, P_ADAPTW, P_DIPRW2, P_DIPSIG, P_DIVCONS, P_DYNECL, P_DYNSUN, P_FDIR, P_FDIRH, P_FDIRK, P_FDIRLEARN, P_FDIRSPIKE,
    P_GATE1, P_GATE2, P_GATE3, P_GRANGE, P_GYROATTECL, P_GYROATTSUN, P_GYROTO, P_IEKFMAX,
    P_IEKFTHR, P_J, P_JINV, P_MAGBEST, P_MAGBRW2, P_MAGBSIG, P_MAGSIG, P_MAXGAP, P_MAXSUB,
    P_MAXTIME, P_MODEDYN, P_MRANGE, P_P0ATT, P_P0BIAS, P_P0DW, P_PAIRW, P_QDY, P_REINIT,
    P_RGYRO, P_RRW2, P_SIGLIM, P_STUCKDYN, P_STUCKSIG, P_STUCKW, P_SUNMAGTOL, P_SUNSIG, P_SUNTO,
    V_DELTA, V_DX, V_KMASK, V_R, V_Y, X_BIAS, X_CUSUMHI, X_CUSUMLO, X_DIP, X_DTNOM, X_DWSUM,
    X_FIELDI, X_GLAST, X_GPREV, X_MAGB, X_MAGBV, X_MAGQ, X_MAGR, X_MAGT, X_NIS_G, X_NIS_M,
    X_NIS_S, X_NVAR, X_IAEC, X_IAEH, X_IAEN, X_GPREV2, X_QVAR, X_QNIS, X_QN, X_RRWB, X_RRWM, X_RRWN, X_RRWT, X_RRWVAR, X_SHIST, X_MHIST, X_Q, X_STEPNIS, X_SUNB, X_SUNR, X_SUNT, X_T, X_TGYRO, X_TSUN, X_W, X_WAID, X_WDY,
)

# The primitives. These module-level names are the numpy versions; ads.filters.backend rebinds
# them (and every function of this module) for the compiled form.
from ads.filters.la_numpy import (  # noqa: E402
    la_checkpoint, la_dx, la_gain, la_identity, la_joseph, la_rollback, la_sandwich,
    la_solve_dx, la_state_finite, la_zero, la_zero_rows,
)

SMALL_ANGLE = 1e-2     # rad: below it the SO(3) coefficients use their series (equations too)
NAN = math.nan
INF = math.inf

# has-bits of a step call: which samples it carries
HAS_GYRO, HAS_MAG, HAS_SUN, HAS_TAU = 1, 2, 4, 8


# ============================================================================ small scalar math
def so3(t):
    """``(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3)``; series below SMALL_ANGLE."""
    if not math.isfinite(t):
        return NAN, NAN, NAN
    t2 = t * t
    if t < SMALL_ANGLE:
        return (1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0)
    s = math.sin(t)
    return s / t, (1.0 - math.cos(t)) / t2, (t - s) / (t2 * t)


def quat_mul_right(X, o, qw, qx, qy, qz):
    """``X[o:o+4] <- normalise(X[o:o+4] (x) q)``."""
    pw, px, py, pz = X[o], X[o + 1], X[o + 2], X[o + 3]
    a = pw * qw - px * qx - py * qy - pz * qz
    b = pw * qx + px * qw + py * qz - pz * qy
    c = pw * qy - px * qz + py * qw + pz * qx
    d = pw * qz + px * qy - py * qx + pz * qw
    n = math.sqrt(a * a + b * b + c * c + d * d)
    if n > 0.0:
        X[o] = a / n
        X[o + 1] = b / n
        X[o + 2] = c / n
        X[o + 3] = d / n


def quat_step(X, o, wx, wy, wz, dt):
    """``q <- normalise(q (x) exp(w dt))`` (equations.propagate_quat)."""
    px, py, pz = wx * dt, wy * dt, wz * dt
    angle = math.sqrt(px * px + py * py + pz * pz)
    if not math.isfinite(angle):
        X[o] = NAN        # refused by the step's finiteness check (rolled back)
        return
    half = 0.5 * angle
    if angle < 1e-6:
        k = 0.5 - angle * angle / 48.0
    else:
        k = math.sin(half) / angle
    quat_mul_right(X, o, math.cos(half), k * px, k * py, k * pz)


def quat_reset(X, o, ax, ay, az):
    """Multiplicative reset ``q <- normalise(q (x) normalise([1, dtheta/2]))``."""
    hx, hy, hz = 0.5 * ax, 0.5 * ay, 0.5 * az
    n = math.sqrt(1.0 + hx * hx + hy * hy + hz * hz)
    quat_mul_right(X, o, 1.0 / n, hx / n, hy / n, hz / n)


def rot(qw, qx, qy, qz, vx, vy, vz):
    """``R(q) v`` (body -> ECI for q_ib)."""
    return ((1.0 - 2.0 * (qy * qy + qz * qz)) * vx + 2.0 * (qx * qy - qw * qz) * vy
            + 2.0 * (qx * qz + qw * qy) * vz,
            2.0 * (qx * qy + qw * qz) * vx + (1.0 - 2.0 * (qx * qx + qz * qz)) * vy
            + 2.0 * (qy * qz - qw * qx) * vz,
            2.0 * (qx * qz - qw * qy) * vx + 2.0 * (qy * qz + qw * qx) * vy
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * vz)


def rot_inv(qw, qx, qy, qz, vx, vy, vz):
    """``R(q)^T v`` (ECI -> body for q_ib)."""
    return rot(qw, -qx, -qy, -qz, vx, vy, vz)


def euler_rhs(PV, wx, wy, wz, tx, ty, tz):
    """Euler's equation (8) with the full inertia tensor: ``J^-1 (tau - w x J w)``, rad/s^2."""
    j = P_J
    hx = PV[j] * wx + PV[j + 1] * wy + PV[j + 2] * wz
    hy = PV[j + 3] * wx + PV[j + 4] * wy + PV[j + 5] * wz
    hz = PV[j + 6] * wx + PV[j + 7] * wy + PV[j + 8] * wz
    ux = tx - (wy * hz - wz * hy)
    uy = ty - (wz * hx - wx * hz)
    uz = tz - (wx * hy - wy * hx)
    i = P_JINV
    return (PV[i] * ux + PV[i + 1] * uy + PV[i + 2] * uz,
            PV[i + 3] * ux + PV[i + 4] * uy + PV[i + 5] * uz,
            PV[i + 6] * ux + PV[i + 7] * uy + PV[i + 8] * uz)


def rk4(PV, wx, wy, wz, h, tx, ty, tz):
    """One RK4 step of eq. (8) over ``h`` with the torque held (equations.euler_rk4)."""
    k1x, k1y, k1z = euler_rhs(PV, wx, wy, wz, tx, ty, tz)
    k2x, k2y, k2z = euler_rhs(PV, wx + 0.5 * h * k1x, wy + 0.5 * h * k1y, wz + 0.5 * h * k1z,
                              tx, ty, tz)
    k3x, k3y, k3z = euler_rhs(PV, wx + 0.5 * h * k2x, wy + 0.5 * h * k2y, wz + 0.5 * h * k2z,
                              tx, ty, tz)
    k4x, k4y, k4z = euler_rhs(PV, wx + h * k3x, wy + h * k3y, wz + h * k3z, tx, ty, tz)
    c = h / 6.0
    return (wx + c * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            wy + c * (k1y + 2.0 * k2y + 2.0 * k3y + k4y),
            wz + c * (k1z + 2.0 * k2z + 2.0 * k3z + k4z))


def n_substeps(PV, dt):
    n = int(math.ceil(dt / PV[P_MAXSUB]))
    return n if n > 1 else 1


def write_att_blocks(A, r, c_att, c_rate, wx, wy, wz, dt, sign_rate):
    """Phi[att, att] = exp(-[w dt x]) at (r, c_att) and, at (r, c_rate), ``sign_rate * J_r dt``
    (the attitude's sensitivity to the rate error, equations.transition_*; not written when
    ``sign_rate`` is 0). Returns the nine entries of ``J_r dt`` (row-major)."""
    ax, ay, az = wx * dt, wy * dt, wz * dt
    s, c, d = so3(math.sqrt(ax * ax + ay * ay + az * az))
    # A = skew(a); A^2 = a a^T - |a|^2 I
    a2 = ax * ax + ay * ay + az * az
    m00, m01, m02 = ax * ax - a2, ax * ay, ax * az
    m11, m12, m22 = ay * ay - a2, ay * az, az * az - a2
    # exp(-A) = I - s A + c A^2
    A[r, c_att] = 1.0 + c * m00
    A[r, c_att + 1] = s * az + c * m01
    A[r, c_att + 2] = -s * ay + c * m02
    A[r + 1, c_att] = -s * az + c * m01
    A[r + 1, c_att + 1] = 1.0 + c * m11
    A[r + 1, c_att + 2] = s * ax + c * m12
    A[r + 2, c_att] = s * ay + c * m02
    A[r + 2, c_att + 1] = -s * ax + c * m12
    A[r + 2, c_att + 2] = 1.0 + c * m22
    # J_r dt = (I - c A + d A^2) dt
    j00 = dt * (1.0 + d * m00)
    j01 = dt * (c * az + d * m01)
    j02 = dt * (-c * ay + d * m02)
    j10 = dt * (-c * az + d * m01)
    j11 = dt * (1.0 + d * m11)
    j12 = dt * (c * ax + d * m12)
    j20 = dt * (c * ay + d * m02)
    j21 = dt * (-c * ax + d * m12)
    j22 = dt * (1.0 + d * m22)
    if sign_rate != 0.0:
        k = sign_rate
        A[r, c_rate] = k * j00
        A[r, c_rate + 1] = k * j01
        A[r, c_rate + 2] = k * j02
        A[r + 1, c_rate] = k * j10
        A[r + 1, c_rate + 1] = k * j11
        A[r + 1, c_rate + 2] = k * j12
        A[r + 2, c_rate] = k * j20
        A[r + 2, c_rate + 1] = k * j21
        A[r + 2, c_rate + 2] = k * j22
    return j00, j01, j02, j10, j11, j12, j20, j21, j22


def write_rate_block(A, PV, wx, wy, wz, dt):
    """Phi[domega, domega] = I + F dt + (F dt)^2 / 2 with F = F33 (eq. 11-6, full J):
    ``F = J^-1 ([J w x] - [w x] J)``. Returns its nine entries (row-major)."""
    j = P_J
    i = P_JINV
    hx = PV[j] * wx + PV[j + 1] * wy + PV[j + 2] * wz
    hy = PV[j + 3] * wx + PV[j + 4] * wy + PV[j + 5] * wz
    hz = PV[j + 6] * wx + PV[j + 7] * wy + PV[j + 8] * wz
    # G = [h x] - [w x] J, then F = J^-1 G, times dt
    g00 = -(wy * PV[j + 6] - wz * PV[j + 3])
    g01 = -hz - (wy * PV[j + 7] - wz * PV[j + 4])
    g02 = hy - (wy * PV[j + 8] - wz * PV[j + 5])
    g10 = hz - (wz * PV[j] - wx * PV[j + 6])
    g11 = -(wz * PV[j + 1] - wx * PV[j + 7])
    g12 = -hx - (wz * PV[j + 2] - wx * PV[j + 8])
    g20 = -hy - (wx * PV[j + 3] - wy * PV[j])
    g21 = hx - (wx * PV[j + 4] - wy * PV[j + 1])
    g22 = -(wx * PV[j + 5] - wy * PV[j + 2])
    f00 = dt * (PV[i] * g00 + PV[i + 1] * g10 + PV[i + 2] * g20)
    f01 = dt * (PV[i] * g01 + PV[i + 1] * g11 + PV[i + 2] * g21)
    f02 = dt * (PV[i] * g02 + PV[i + 1] * g12 + PV[i + 2] * g22)
    f10 = dt * (PV[i + 3] * g00 + PV[i + 4] * g10 + PV[i + 5] * g20)
    f11 = dt * (PV[i + 3] * g01 + PV[i + 4] * g11 + PV[i + 5] * g21)
    f12 = dt * (PV[i + 3] * g02 + PV[i + 4] * g12 + PV[i + 5] * g22)
    f20 = dt * (PV[i + 6] * g00 + PV[i + 7] * g10 + PV[i + 8] * g20)
    f21 = dt * (PV[i + 6] * g01 + PV[i + 7] * g11 + PV[i + 8] * g21)
    f22 = dt * (PV[i + 6] * g02 + PV[i + 7] * g12 + PV[i + 8] * g22)
    p00 = 1.0 + f00 + 0.5 * (f00 * f00 + f01 * f10 + f02 * f20)
    p01 = f01 + 0.5 * (f00 * f01 + f01 * f11 + f02 * f21)
    p02 = f02 + 0.5 * (f00 * f02 + f01 * f12 + f02 * f22)
    p10 = f10 + 0.5 * (f10 * f00 + f11 * f10 + f12 * f20)
    p11 = 1.0 + f11 + 0.5 * (f10 * f01 + f11 * f11 + f12 * f21)
    p12 = f12 + 0.5 * (f10 * f02 + f11 * f12 + f12 * f22)
    p20 = f20 + 0.5 * (f20 * f00 + f21 * f10 + f22 * f20)
    p21 = f21 + 0.5 * (f20 * f01 + f21 * f11 + f22 * f21)
    p22 = 1.0 + f22 + 0.5 * (f20 * f02 + f21 * f12 + f22 * f22)
    r = E_DOMEGA
    A[r, r] = p00
    A[r, r + 1] = p01
    A[r, r + 2] = p02
    A[r + 1, r] = p10
    A[r + 1, r + 1] = p11
    A[r + 1, r + 2] = p12
    A[r + 2, r] = p20
    A[r + 2, r + 1] = p21
    A[r + 2, r + 2] = p22
    return p00, p01, p02, p10, p11, p12, p20, p21, p22


def fresh_transition(M, XI, kind):
    """Make M_PHI the identity and M_Q zero unless they already hold the structure ``kind``
    (1 gyro-driven, 2 dynamics, 3 gyro attitude + rate) for this active set: every step of a
    structure writes the same entries, so only a mode switch needs the reset."""
    code = kind * 64 + XI[I_ACTIVE]
    if XI[I_PHISTRUCT] != code:
        la_identity(M, M_PHI, XI)
        la_zero(M, M_Q, NP)
        XI[I_PHISTRUCT] = code


def finite3(v):
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


# ============================================================================ active state set
def block_pos(mask, blk):
    """Packed position of block ``blk`` under the active set ``mask`` (-1: inactive); the same
    rule as layout.block_position."""
    if not (mask >> blk) & 1:
        return -1
    p = 0
    for b in range(blk):
        if (mask >> b) & 1:
            p += 3
    return p


def set_active(XI, M, PV, mask):
    """Make ``mask`` (B_* bits) the active error-state blocks: re-pack P (blocks active before
    and after keep their values, new ones start at zero), set the dimension, the position of the
    magnetometer-bias block and the gain mask (0 on consider rows)."""
    old = XI[I_ACTIVE]
    P = M[M_P]
    if old != mask:
        moved = False
        for b in range(N_BLOCKS):
            if ((old >> b) & 1) != ((mask >> b) & 1) or block_pos(old, b) != block_pos(mask, b):
                moved = True
        if moved:
            T = M[M_T]
            for i in range(NP):
                for j in range(NP):
                    T[i, j] = P[i, j]
                    P[i, j] = 0.0
            for a in range(N_BLOCKS):
                oa = block_pos(old, a)
                na = block_pos(mask, a)
                if oa < 0 or na < 0:
                    continue
                for b in range(N_BLOCKS):
                    ob = block_pos(old, b)
                    nb = block_pos(mask, b)
                    if ob < 0 or nb < 0:
                        continue
                    for i in range(3):
                        for j in range(3):
                            P[na + i, nb + j] = T[oa + i, ob + j]
    XI[I_ACTIVE] = mask
    XI[I_PHISTRUCT] = 0
    n = 0
    for b in range(N_BLOCKS):
        if (mask >> b) & 1:
            n += 3
    XI[I_N] = n
    pm = block_pos(mask, 3)
    XI[I_POSMAGB] = pm
    kmask = M[M_VEC]
    for i in range(NP):
        kmask[V_KMASK, i] = 1.0 if i < n else 0.0
    if pm >= 0 and PV[P_CONSIDER] != 0.0:
        for i in range(3):
            kmask[V_KMASK, pm + i] = 0.0


def base_mask(PV):
    """Blocks active in the gyro-driven (6-state) mode: attitude, bias (+ consider block)."""
    mask = B_ATT | B_BIAS
    if (PV[P_CONSIDER] != 0.0 or PV[P_MAGBEST] != 0.0) and PV[P_MAGBSIG] > 0.0:
        mask |= B_MAGB
    return mask


def rate_mask(PV):
    """Blocks the rate model brings: the rate error, and the dipole when it is estimated."""
    return B_DOMEGA | (B_DIPOLE if PV[P_DIPEST] != 0.0 else 0)


def refresh_magb_gain(X, XI, M, PV):
    """The magnetometer-bias rows of the gain: estimated while the sun is usable (observable:
    the sun fixes the attitude) when ``estimate_mag_bias``, else carried as consider states."""
    pm = XI[I_POSMAGB]
    if pm >= 0 and PV[P_MAGBEST] != 0.0:
        v = 0.0 if sun_invalid(X, XI, PV, X[X_T]) else 1.0
        V = M[M_VEC]
        V[V_KMASK, pm] = v
        V[V_KMASK, pm + 1] = v
        V[V_KMASK, pm + 2] = v


def zero_block(M, e):
    """Zero rows and columns ``e..e+2`` of P."""
    P = M[M_P]
    for i in range(3):
        for j in range(NP):
            P[e + i, j] = 0.0
            P[j, e + i] = 0.0


# ============================================================================ state setup
def reset_state(X, XI, M, PV):
    """A fresh, uninitialised run (keeps nothing; counters zero)."""
    for i in range(len(X)):
        X[i] = 0.0
    for i in range(len(XI)):
        XI[i] = 0
    X[X_Q] = 1.0
    X[X_T] = NAN
    X[X_TSUN] = -INF
    X[X_DTNOM] = NAN
    X[X_SUNT] = NAN
    X[X_MAGT] = NAN
    X[X_MAGQ] = NAN
    X[X_NIS_G] = NAN
    X[X_NIS_M] = NAN
    X[X_NIS_S] = NAN
    X[X_STEPNIS] = NAN
    for i in range(3):
        # adaptive: pessimistic (the bound) until a sensor's first difference is measured
        X[X_NVAR + i] = PV[P_ADAPTB] if PV[P_ADAPT] != 0.0 else 1.0
        X[X_GPREV2 + i] = NAN
    X[X_QVAR] = 1.0
    X[X_RRWVAR] = 1.0
    adapt_rrw_restart(X)
    for i in range(8):
        X[X_SHIST + i] = NAN
        X[X_MHIST + i] = NAN
    XI[I_STUCKN] = 40
    la_zero(M, M_P, NP)
    set_active(XI, M, PV, base_mask(PV))


def initialize(X, XI, M, PV, t, qw, qx, qy, qz, has_bias, bx, by, bz, has_omega, wx, wy, wz):
    """Start at ``t`` with attitude ``q`` (body -> ECI); bias and rate optional (see the face)."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    X[X_Q] = qw / n
    X[X_Q + 1] = qx / n
    X[X_Q + 2] = qy / n
    X[X_Q + 3] = qz / n
    if has_bias:
        X[X_BIAS], X[X_BIAS + 1], X[X_BIAS + 2] = bx, by, bz
    else:
        X[X_BIAS], X[X_BIAS + 1], X[X_BIAS + 2] = 0.0, 0.0, 0.0
    adapt_rrw_restart(X)            # the bias random walk's intervals start again
    P = M[M_P]
    a2 = PV[P_P0ATT] * PV[P_P0ATT]
    b2 = PV[P_P0BIAS] * PV[P_P0BIAS]
    set_active(XI, M, PV, base_mask(PV))
    la_zero(M, M_P, NP)
    for i in range(3):
        P[E_ATT + i, E_ATT + i] = a2
        P[E_BIAS + i, E_BIAS + i] = b2
    pm = XI[I_POSMAGB]
    if pm >= 0:
        s2 = PV[P_MAGBSIG] * PV[P_MAGBSIG]
        for i in range(3):
            P[pm + i, pm + i] = s2
    X[X_T] = t
    XI[I_PENDING] = 0
    XI[I_CONSEC] = 0
    if wants_dynamics(X, XI, PV, t):
        enter_dynamics(X, XI, M, PV, has_omega, wx, wy, wz)
        XI[I_INIT] = 1
    else:
        XI[I_INIT] = 1
        if has_omega:
            X[X_W], X[X_W + 1], X[X_W + 2] = wx, wy, wz
        elif XI[I_HASG]:
            for i in range(3):
                X[X_W + i] = X[X_GLAST + i] - X[X_BIAS + i]
        else:
            X[X_W], X[X_W + 1], X[X_W + 2] = 0.0, 0.0, 0.0
    update_mode(X, XI, PV)


def retune_fixup(X, XI, M, PV):
    """After PV was re-packed with a new tuning: the blocks the tuning now asks for (the consider
    or estimated magnetometer bias, the dipole with the rate model) added with their prior or
    dropped (a changed prior sigma restarts a block: its cross-covariance is cleared), the gain
    mask and the mode refreshed; an adaptation switched off gives back the configured level
    (and starts afresh, pessimistic, if switched on again). Everything else is read from PV at
    every step."""
    if PV[P_ADAPT] == 0.0:
        for i in range(3):
            X[X_NVAR + i] = 1.0
            X[X_IAEN + i] = 0.0
            X[X_IAEC + i] = 0.0
            X[X_IAEH + i] = 0.0
    else:
        for i in range(3):
            if X[X_IAEN + i] == 0.0:        # not measured yet: pessimistic (reset_state)
                X[X_NVAR + i] = PV[P_ADAPTB]
    if PV[P_ADAPTQ] == 0.0:
        X[X_QVAR] = 1.0
        X[X_QN] = 0.0
        X[X_QNIS] = 0.0
    if PV[P_ADAPT] == 0.0 or PV[P_MAGBEST] == 0.0:
        X[X_RRWVAR] = 1.0
        adapt_rrw_restart(X)
    act = XI[I_ACTIVE]
    want = base_mask(PV)
    if act & B_DOMEGA:
        want |= rate_mask(PV)
    P = M[M_P]
    s2 = PV[P_MAGBSIG] * PV[P_MAGBSIG]
    d2 = PV[P_DIPSIG] * PV[P_DIPSIG]
    set_active(XI, M, PV, want)
    pm = XI[I_POSMAGB]
    if pm >= 0 and XI[I_INIT] and (not (act & B_MAGB) or abs(P[pm, pm] - s2) > 1e-9 * s2) \
            and PV[P_MAGBEST] == 0.0:
        zero_block(M, pm)
        for i in range(3):
            P[pm + i, pm + i] = s2
    pd = block_pos(want, 4)
    if pd >= 0 and not (act & B_DIPOLE):
        zero_block(M, pd)
        for i in range(3):
            P[pd + i, pd + i] = d2
    update_mode(X, XI, PV)


# ============================================================================ modes
def sun_invalid(X, XI, PV, t):
    """Sun judged unusable at ``t``: forced eclipse, or nothing fused for > sun_timeout_s."""
    f = XI[I_FORCED]
    if f == 2:
        return True
    if f == 1:
        return False
    return t - X[X_TSUN] > PV[P_SUNTO]


def wants_dynamics(X, XI, PV, t):
    if XI[I_NSTUCK] > 0 and PV[P_STUCKDYN] != 0.0:
        return True
    if sun_invalid(X, XI, PV, t):
        return PV[P_DYNECL] != 0.0
    return PV[P_DYNSUN] != 0.0


def attitude_by_gyro(X, XI, PV, t):
    """With the rate states active: whether the gyro propagates the attitude (the kind's choice
    for the sun or its absence), or the dynamics model does (always, while an axis is faulty or
    the gyro lost: the model replaces it)."""
    if XI[I_NSTUCK] > 0 or XI[I_GYROLOST]:
        return False
    if sun_invalid(X, XI, PV, t):
        return PV[P_GYROATTECL] != 0.0
    return PV[P_GYROATTSUN] != 0.0


def update_mode(X, XI, PV):
    if not XI[I_INIT]:
        XI[I_MODE] = 0
    elif PV[P_MODEDYN] != 0.0:
        dyn_att = (XI[I_ACTIVE] & B_DOMEGA) and not attitude_by_gyro(X, XI, PV, X[X_T])
        XI[I_MODE] = 2 if dyn_att else 1
    else:
        XI[I_MODE] = 2 if sun_invalid(X, XI, PV, X[X_T]) else 1


def enter_dynamics(X, XI, M, PV, has_omega, wx, wy, wz):
    """6 -> 9: ``omega_dy`` from the given rate, else from the bias-corrected gyro with the
    covariance of eq.-(7) consistency (equations.augment_dynamics: ``P_ww = P_bb + r I``,
    ``P_w. = P_b.`` for every other active state, the consider block included)."""
    if XI[I_ACTIVE] & B_DOMEGA:
        return
    set_active(XI, M, PV, XI[I_ACTIVE] | rate_mask(PV))
    P = M[M_P]
    pd = block_pos(XI[I_ACTIVE], 4)
    if pd >= 0:
        d2 = PV[P_DIPSIG] * PV[P_DIPSIG]
        for i in range(3):
            P[pd + i, pd + i] = d2
    if has_omega:
        X[X_WDY], X[X_WDY + 1], X[X_WDY + 2] = wx, wy, wz
        s2 = PV[P_P0DW] * PV[P_P0DW]
        for i in range(3):
            P[E_DOMEGA + i, E_DOMEGA + i] = s2
    elif XI[I_HASG]:
        for i in range(3):
            X[X_WDY + i] = X[X_GLAST + i] - X[X_BIAS + i]
        n = XI[I_N]
        for i in range(3):
            for j in range(n):
                v = P[E_BIAS + i, j]
                P[E_DOMEGA + i, j] = v
                P[j, E_DOMEGA + i] = v
        for i in range(3):
            for k in range(3):
                P[E_DOMEGA + i, E_DOMEGA + k] = P[E_BIAS + i, E_BIAS + k]
            P[E_DOMEGA + i, E_DOMEGA + i] += PV[P_RGYRO] * X[X_NVAR + 2]
    else:
        X[X_WDY], X[X_WDY + 1], X[X_WDY + 2] = 0.0, 0.0, 0.0
        s2 = PV[P_P0DW] * PV[P_P0DW]
        for i in range(3):
            P[E_DOMEGA + i, E_DOMEGA + i] = s2
    for i in range(3):
        X[X_W + i] = X[X_WDY + i]
        X[X_DWSUM + i] = 0.0
    if XI[I_INIT]:
        XI[C_SWITCH] += 1


def leave_dynamics(X, XI, M, PV):
    """9 -> 6: marginalise (drop the rate-error rows and columns, the dipole's too)."""
    set_active(XI, M, PV, XI[I_ACTIVE] & ~(B_DOMEGA | B_DIPOLE))
    XI[C_SWITCH] += 1


def sun_ok(X, t):
    X[X_TSUN] = t


# ============================================================================ robustness
def check_stuck(X, XI, PV, gx, gy, gz):
    """Count bit-identical consecutive samples per axis; an axis whose raw output repeats for
    ``stuck_window_s`` while another axis moves is stuck (cleared when it moves again). With the
    gyro FDIR on, all three axes frozen is the whole gyro lost (gyro-less mode until one moves):
    returns whether that is so."""
    if not XI[I_HASG]:
        return False
    n = XI[I_STUCKN]
    any_moving = False
    for i in range(3):
        gi = gx if i == 0 else (gy if i == 1 else gz)
        if gi == X[X_GPREV + i]:
            XI[I_SAME + i] += 1
        else:
            XI[I_SAME + i] = 0
        if XI[I_SAME + i] < n:
            any_moving = True
    nst = 0
    for i in range(3):
        flag = 0
        if XI[I_SAME + i] >= n:
            for j in range(3):
                if j != i and XI[I_SAME + j] < n:
                    flag = 1
        if flag and not XI[I_STUCK + i]:
            XI[C_STUCK] += 1
            XI[C_GYROFAULTS] += 1
        XI[I_STUCK + i] = flag
        nst += flag
    if not any_moving:
        nst = 0
        for i in range(3):
            XI[I_STUCK + i] = 0
    XI[I_NSTUCK] = nst
    return (not any_moving) and PV[P_FDIR] != 0.0


def declare_divergence(X, XI, M, PV):
    """Re-inflate the attitude covariance (cross-covariances cleared) and wait for TRIAD."""
    XI[C_RESETS] += 1
    zero_block(M, E_ATT)
    P = M[M_P]
    s2 = PV[P_REINIT] * PV[P_REINIT]
    for i in range(3):
        P[E_ATT + i, E_ATT + i] = s2
    XI[I_PENDING] = 1
    XI[I_CONSEC] = 0


def frame_cols(ax, ay, az, bx, by, bz):
    """TRIAD frame of (a, b): columns t1 = a/|a|, t2 = a x b / |a x b|, t3 = t1 x t2; ok flag."""
    na = math.sqrt(ax * ax + ay * ay + az * az)
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    nc = math.sqrt(cx * cx + cy * cy + cz * cz)
    if not (na > 0.0 and nb > 0.0) or nc < 1e-9 * na * nb:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    t1x, t1y, t1z = ax / na, ay / na, az / na
    t2x, t2y, t2z = cx / nc, cy / nc, cz / nc
    t3x = t1y * t2z - t1z * t2y
    t3y = t1z * t2x - t1x * t2z
    t3z = t1x * t2y - t1y * t2x
    return True, t1x, t1y, t1z, t2x, t2y, t2z, t3x, t3y, t3z


def triad(b1x, b1y, b1z, b2x, b2y, b2z, r1x, r1y, r1z, r2x, r2y, r2z):
    """``q_ib`` by TRIAD (rotations.triad; Shepperd's conversion); (ok, qw, qx, qy, qz)."""
    okb, a1, a2, a3, a4, a5, a6, a7, a8, a9 = frame_cols(b1x, b1y, b1z, b2x, b2y, b2z)
    okr, c1, c2, c3, c4, c5, c6, c7, c8, c9 = frame_cols(r1x, r1y, r1z, r2x, r2y, r2z)
    if not (okb and okr):
        return False, 1.0, 0.0, 0.0, 0.0
    # C_ib = Mr Mb^T with columns (t1, t2, t3): R[i][j] = sum_k Mr[i][k] Mb[j][k]
    R00 = c1 * a1 + c4 * a4 + c7 * a7
    R01 = c1 * a2 + c4 * a5 + c7 * a8
    R02 = c1 * a3 + c4 * a6 + c7 * a9
    R10 = c2 * a1 + c5 * a4 + c8 * a7
    R11 = c2 * a2 + c5 * a5 + c8 * a8
    R12 = c2 * a3 + c5 * a6 + c8 * a9
    R20 = c3 * a1 + c6 * a4 + c9 * a7
    R21 = c3 * a2 + c6 * a5 + c9 * a8
    R22 = c3 * a3 + c6 * a6 + c9 * a9
    tr = R00 + R11 + R22
    if tr >= R00 and tr >= R11 and tr >= R22:
        w, x, y, z = 1.0 + tr, R21 - R12, R02 - R20, R10 - R01
    elif R00 >= R11 and R00 >= R22:
        w, x, y, z = R21 - R12, 1.0 + 2.0 * R00 - tr, R01 + R10, R02 + R20
    elif R11 >= R22:
        w, x, y, z = R02 - R20, R01 + R10, 1.0 + 2.0 * R11 - tr, R12 + R21
    else:
        w, x, y, z = R10 - R01, R02 + R20, R12 + R21, 1.0 + 2.0 * R22 - tr
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return True, w / n, x / n, y / n, z / n


def try_pair_init(X, XI, M, PV, t):
    """TRIAD from the last sun and magnetometer samples when they form a pair near ``t``."""
    w = PV[P_PAIRW]
    st = X[X_SUNT]
    mt = X[X_MAGT]
    if not (abs(st - mt) <= w and abs(t - st) <= w and abs(t - mt) <= w):
        return False
    ok, qw, qx, qy, qz = triad(X[X_SUNB], X[X_SUNB + 1], X[X_SUNB + 2],
                               X[X_MAGBV], X[X_MAGBV + 1], X[X_MAGBV + 2],
                               X[X_SUNR], X[X_SUNR + 1], X[X_SUNR + 2],
                               X[X_MAGR], X[X_MAGR + 1], X[X_MAGR + 2])
    if not ok:
        return False      # sun and field (anti)parallel: wait for a better pair
    sun_ok(X, st)
    if not XI[I_INIT]:
        initialize(X, XI, M, PV, t, qw, qx, qy, qz, False, 0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0)
    else:
        X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3] = qw, qx, qy, qz
        XI[I_PENDING] = 0
        XI[I_CONSEC] = 0
    return True


# ============================================================================ propagation
def conv_noise(X, XI, M, PV, dt, stuck_var):
    """Qd of the gyro-driven attitude and bias (equations.process_noise_conventional), the
    gyro's white-noise scale applied; ``stuck_var`` added on the attitude of a stuck axis."""
    Q = M[M_Q]
    arw2 = PV[P_ARW2] * X[X_NVAR + 2]
    rrw2 = PV[P_RRW2] * X[X_RRWVAR]
    q11 = arw2 * dt + rrw2 * dt * dt * dt / 3.0
    q12 = -0.5 * rrw2 * dt * dt
    for i in range(3):
        Q[E_ATT + i, E_ATT + i] = q11 + (stuck_var if XI[I_STUCK + i] else 0.0)
        Q[E_ATT + i, E_BIAS + i] = q12
        Q[E_BIAS + i, E_ATT + i] = q12
        Q[E_BIAS + i, E_BIAS + i] = rrw2 * dt


def prop_conv(X, XI, M, PV, dt, wx, wy, wz):
    """Gyro-driven step (paper 2.1, eq. 3): attitude by the mean bias-corrected rate; Phi and Qd
    of equations.transition_conventional / process_noise_conventional."""
    quat_step(X, X_Q, wx, wy, wz, dt)
    fresh_transition(M, XI, 1)
    write_att_blocks(M[M_PHI], E_ATT, E_ATT, E_BIAS, wx, wy, wz, dt, -1.0)
    conv_noise(X, XI, M, PV, dt, PV[P_STUCKSIG] * PV[P_STUCKSIG] * dt)
    magb_noise(XI, M, PV, dt)
    la_sandwich(M, XI)


def prop_dyn(X, XI, M, PV, dt, tx, ty, tz):
    """Dynamics-aided step (eq. 11): ``omega_dy`` by RK4 of eq. (8) in substeps no longer than
    max_substep_s, attitude by the mean Euler rate of each substep (eq. 11-2), Phi and Qd of
    equations.transition_dynamics / process_noise_dynamics."""
    nsub = n_substeps(PV, dt)
    h = dt / nsub
    qdy = PV[P_QDY] * X[X_QVAR]
    rrw2 = PV[P_RRW2] * X[X_RRWVAR]
    for _ in range(nsub):
        w0x, w0y, w0z = X[X_WDY], X[X_WDY + 1], X[X_WDY + 2]
        ux, uy, uz = model_torque(X, XI, tx, ty, tz)
        w1x, w1y, w1z = rk4(PV, w0x, w0y, w0z, h, ux, uy, uz)
        mx, my, mz = 0.5 * (w0x + w1x), 0.5 * (w0y + w1y), 0.5 * (w0z + w1z)
        quat_step(X, X_Q, mx, my, mz, h)
        fresh_transition(M, XI, 2)
        A = M[M_PHI]
        p00, p01, p02, p10, p11, p12, p20, p21, p22 = write_rate_block(A, PV, mx, my, mz, h)
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = write_att_blocks(A, E_ATT, E_ATT, E_DOMEGA,
                                                                       mx, my, mz, h, 0.0)
        # Phi[att, domega] = -J_r dt (I + Phi_33) / 2
        r = E_DOMEGA
        a = E_ATT
        A[a, r] = -0.5 * (j00 + j00 * p00 + j01 * p10 + j02 * p20)
        A[a, r + 1] = -0.5 * (j01 + j00 * p01 + j01 * p11 + j02 * p21)
        A[a, r + 2] = -0.5 * (j02 + j00 * p02 + j01 * p12 + j02 * p22)
        A[a + 1, r] = -0.5 * (j10 + j10 * p00 + j11 * p10 + j12 * p20)
        A[a + 1, r + 1] = -0.5 * (j11 + j10 * p01 + j11 * p11 + j12 * p21)
        A[a + 1, r + 2] = -0.5 * (j12 + j10 * p02 + j11 * p12 + j12 * p22)
        A[a + 2, r] = -0.5 * (j20 + j20 * p00 + j21 * p10 + j22 * p20)
        A[a + 2, r + 1] = -0.5 * (j21 + j20 * p01 + j21 * p11 + j22 * p21)
        A[a + 2, r + 2] = -0.5 * (j22 + j20 * p02 + j21 * p12 + j22 * p22)
        Q = M[M_Q]
        q11 = qdy * h * h * h / 3.0
        q13 = -0.5 * qdy * h * h
        for i in range(3):
            Q[E_ATT + i, E_ATT + i] = q11
            Q[E_ATT + i, E_DOMEGA + i] = q13
            Q[E_DOMEGA + i, E_ATT + i] = q13
            Q[E_BIAS + i, E_BIAS + i] = rrw2 * h
            Q[E_DOMEGA + i, E_DOMEGA + i] = qdy * h
        if XI[I_ACTIVE] & B_DIPOLE:
            write_dipole_blocks(X, XI, M, PV, h, (p00, p01, p02, p10, p11, p12, p20, p21, p22),
                                (j00, j01, j02, j10, j11, j12, j20, j21, j22), True)
        magb_noise(XI, M, PV, h)
        la_sandwich(M, XI)
        X[X_WDY], X[X_WDY + 1], X[X_WDY + 2] = w1x, w1y, w1z


def model_torque(X, XI, tx, ty, tz):
    """The torque of the dynamics model (N m, body): the known control torque plus, with the
    dipole states, ``m_B x B_B`` (the last field model rotated by the attitude estimate)."""
    if XI[I_ACTIVE] & B_DIPOLE:
        bx, by, bz = rot_inv(X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3],
                             X[X_FIELDI], X[X_FIELDI + 1], X[X_FIELDI + 2])
        mx, my, mz = X[X_DIP], X[X_DIP + 1], X[X_DIP + 2]
        tx += my * bz - mz * by
        ty += mz * bx - mx * bz
        tz += mx * by - my * bx
    return tx, ty, tz


def mat3(a0, a1, a2, a3, a4, a5, a6, a7, a8, b0, b1, b2, b3, b4, b5, b6, b7, b8):
    """Row-major 3x3 product A B."""
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def write_dipole_blocks(X, XI, M, PV, h, p, j, dyn_att):
    """The dipole's part of the transition over ``h`` (equations.transition_dipole):
    ``F_wm = J^-1 [B_B x]``, ``F_wa = -J^-1 [m x][B_B x]`` (the torque's sensitivity to the
    dipole error and to the attitude error), ``Phi_wm = (I + Phi_33) / 2 F_wm h``,
    ``Phi_wa = F_wa h``, and with the attitude by the model ``Phi_am = -J_r h Phi_wm / 2``;
    the dipole's random walk in Q. ``p``: Phi_33 (9, row-major); ``j``: J_r h (9)."""
    pd = block_pos(XI[I_ACTIVE], 4)
    if pd < 0:
        return
    bx, by, bz = rot_inv(X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3],
                         X[X_FIELDI], X[X_FIELDI + 1], X[X_FIELDI + 2])
    mx, my, mz = X[X_DIP], X[X_DIP + 1], X[X_DIP + 2]
    i = P_JINV
    # F_wm h = h J^-1 [B x]
    fm = mat3(h * PV[i], h * PV[i + 1], h * PV[i + 2], h * PV[i + 3], h * PV[i + 4],
              h * PV[i + 5], h * PV[i + 6], h * PV[i + 7], h * PV[i + 8],
              0.0, -bz, by, bz, 0.0, -bx, -by, bx, 0.0)
    # Phi_wm = (I + Phi_33) / 2 F_wm h
    pw = mat3(0.5 * (1.0 + p[0]), 0.5 * p[1], 0.5 * p[2], 0.5 * p[3], 0.5 * (1.0 + p[4]),
              0.5 * p[5], 0.5 * p[6], 0.5 * p[7], 0.5 * (1.0 + p[8]),
              fm[0], fm[1], fm[2], fm[3], fm[4], fm[5], fm[6], fm[7], fm[8])
    # F_wa h = -h J^-1 [m x][B x]
    mb = mat3(0.0, -mz, my, mz, 0.0, -mx, -my, mx, 0.0, 0.0, -bz, by, bz, 0.0, -bx, -by, bx, 0.0)
    fa = mat3(-h * PV[i], -h * PV[i + 1], -h * PV[i + 2], -h * PV[i + 3], -h * PV[i + 4],
              -h * PV[i + 5], -h * PV[i + 6], -h * PV[i + 7], -h * PV[i + 8],
              mb[0], mb[1], mb[2], mb[3], mb[4], mb[5], mb[6], mb[7], mb[8])
    A = M[M_PHI]
    for r in range(3):
        for c in range(3):
            A[E_DOMEGA + r, pd + c] = pw[3 * r + c]
            A[E_DOMEGA + r, E_ATT + c] = fa[3 * r + c]
    if dyn_att:
        pa = mat3(j[0], j[1], j[2], j[3], j[4], j[5], j[6], j[7], j[8],
                  pw[0], pw[1], pw[2], pw[3], pw[4], pw[5], pw[6], pw[7], pw[8])
        for r in range(3):
            for c in range(3):
                A[E_ATT + r, pd + c] = -0.5 * pa[3 * r + c]
    Q = M[M_Q]
    q = PV[P_DIPRW2] * h
    for r in range(3):
        Q[pd + r, pd + r] = q


def magb_noise(XI, M, PV, dt):
    """The estimated magnetometer bias's random walk into Q (consider: constant, none)."""
    pm = XI[I_POSMAGB]
    if pm >= 0 and PV[P_MAGBEST] != 0.0:
        Q = M[M_Q]
        q = PV[P_MAGBRW2] * dt
        for r in range(3):
            Q[pm + r, pm + r] = q


def rk4_sub(PV, wx, wy, wz, dt, tx, ty, tz):
    nsub = n_substeps(PV, dt)
    h = dt / nsub
    for _ in range(nsub):
        wx, wy, wz = rk4(PV, wx, wy, wz, h, tx, ty, tz)
    return wx, wy, wz


def prop_gyro_attitude(X, XI, M, PV, dt, wx, wy, wz, tx, ty, tz):
    """The ``fused`` variant (ads.study docs): attitude and bias propagated by the gyro as the
    conventional filter, beside them ``omega_dy`` (RK4 in substeps) and its error with Phi_33 of
    the mean Euler rate over the step; ``Phi = diag(Phi_conv, Phi_33)``, ``Qd = diag(Qd_conv,
    q_dy dt I)``."""
    ux, uy, uz = model_torque(X, XI, tx, ty, tz)
    quat_step(X, X_Q, wx, wy, wz, dt)
    w0x, w0y, w0z = X[X_WDY], X[X_WDY + 1], X[X_WDY + 2]
    w1x, w1y, w1z = rk4_sub(PV, w0x, w0y, w0z, dt, ux, uy, uz)
    fresh_transition(M, XI, 3)
    A = M[M_PHI]
    write_att_blocks(A, E_ATT, E_ATT, E_BIAS, wx, wy, wz, dt, -1.0)
    pr = write_rate_block(A, PV, 0.5 * (w0x + w1x), 0.5 * (w0y + w1y), 0.5 * (w0z + w1z), dt)
    conv_noise(X, XI, M, PV, dt, 0.0)
    Q = M[M_Q]
    for i in range(3):
        Q[E_DOMEGA + i, E_DOMEGA + i] = PV[P_QDY] * X[X_QVAR] * dt
    if XI[I_ACTIVE] & B_DIPOLE:
        write_dipole_blocks(X, XI, M, PV, dt, pr, pr, False)
    magb_noise(XI, M, PV, dt)
    la_sandwich(M, XI)
    X[X_WDY], X[X_WDY + 1], X[X_WDY + 2] = w1x, w1y, w1z


# ============================================================================ updates
def apply_correction(X, XI, M, dx):
    """Error-state reset after a fused measurement: multiplicative attitude, additive rest."""
    quat_reset(X, X_Q, dx[E_ATT], dx[E_ATT + 1], dx[E_ATT + 2])
    act = XI[I_ACTIVE]
    for i in range(3):
        X[X_BIAS + i] += dx[E_BIAS + i]
    if act & B_DOMEGA:
        for i in range(3):
            X[X_WDY + i] -= dx[E_DOMEGA + i]
            X[X_DWSUM + i] += dx[E_DOMEGA + i]
    pm = XI[I_POSMAGB]
    if pm >= 0:
        for i in range(3):
            X[X_MAGB + i] += dx[pm + i]      # zero while the block is only considered
    pd = block_pos(act, 4)
    if pd >= 0:
        for i in range(3):
            X[X_DIP + i] += dx[pd + i]


def count_fused(X, XI, d2, dof):
    XI[I_STEPFUSED] += 1
    XI[C_FUSED] += 1
    X[X_STEPNIS] = d2
    XI[I_STEPDOF] = dof


def fuse_gyro(X, XI, M, PV, y0, y1, y2, with_domega):
    """Eq. (7) (``with_domega``: ``dz = dbias - domega + n``, H = [0, I, -I]) or eq. (6)
    (``dz = dbias + n``, H = [0, I]) from ``y = omega_gy - b_est - omega_model``; stuck axes
    left out. Returns an Outcome."""
    la_zero_rows(M, M_H, 3, XI)
    H = M[M_H]
    V = M[M_VEC]
    if XI[I_GYROLOST]:
        return O_PROPAGATED          # the frozen gyro says nothing: the model alone
    refresh_magb_gain(X, XI, M, PV)
    k = 0
    for i in range(3):
        if XI[I_STUCK + i] or XI[I_SPIKE + i]:
            continue
        H[k, E_BIAS + i] = 1.0
        if with_domega:
            H[k, E_DOMEGA + i] = -1.0
        V[V_Y, k] = y0 if i == 0 else (y1 if i == 1 else y2)
        V[V_R, k] = PV[P_RGYRO] * X[X_NVAR + 2]
        k += 1
    if k == 0:
        return O_PROPAGATED
    gate = PV[P_GATE1] if k == 1 else (PV[P_GATE2] if k == 2 else PV[P_GATE3])
    d2 = la_gain(M, XI, k)
    X[X_NIS_G] = d2
    if with_domega and PV[P_ADAPTQ] != 0.0:
        adapt_qdy(X, PV, d2, k)
    if not d2 <= gate:
        XI[C_REJ_G] += 1
        XI[I_STEPREJ] += 1
        XI[I_CONSECG] += 1
        return O_GATED
    XI[I_CONSECG] = 0
    dx = la_solve_dx(M, XI, k, M[M_VEC][V_DX])
    la_joseph(M, XI, k)
    apply_correction(X, XI, M, dx)
    count_fused(X, XI, d2, k)
    return O_FUSED


def vector_rows(X, XI, M, PV, qw, qx, qy, qz, bx, by, bz, rx, ry, rz, sigma, bnorm):
    """Prediction, projected residual (equations.vector_residual), H = [skew(p), 0, H_b] and
    R = sigma^2 I of a unit-vector measurement at attitude q (body form of eq. 12/13)."""
    px, py, pz = rot_inv(qw, qx, qy, qz, rx, ry, rz)
    ux, uy, uz = bx - px, by - py, bz - pz
    dot = ux * px + uy * py + uz * pz
    la_zero_rows(M, M_H, 3, XI)
    H = M[M_H]
    V = M[M_VEC]
    V[V_Y, 0] = ux - dot * px
    V[V_Y, 1] = uy - dot * py
    V[V_Y, 2] = uz - dot * pz
    s2 = sigma * sigma
    V[V_R, 0] = s2
    V[V_R, 1] = s2
    V[V_R, 2] = s2
    a = E_ATT
    H[0, a + 1] = -pz
    H[0, a + 2] = py
    H[1, a] = pz
    H[1, a + 2] = -px
    H[2, a] = -py
    H[2, a + 1] = px
    e = XI[I_POSMAGB]
    if bnorm > 0.0 and e >= 0:
        # H_b = (I - p p^T) / |B| (equations.mag_bias_jacobian)
        H[0, e] = (1.0 - px * px) / bnorm
        H[0, e + 1] = -px * py / bnorm
        H[0, e + 2] = -px * pz / bnorm
        H[1, e] = -py * px / bnorm
        H[1, e + 1] = (1.0 - py * py) / bnorm
        H[1, e + 2] = -py * pz / bnorm
        H[2, e] = -pz * px / bnorm
        H[2, e + 1] = -pz * py / bnorm
        H[2, e + 2] = (1.0 - pz * pz) / bnorm


def fuse_vector(X, XI, M, PV, bx, by, bz, rx, ry, rz, sigma, is_sun, t, bnorm):
    """Unit-vector measurement (4)/(5), gated with 2 dof (the projected residual), iterated when
    the attitude correction exceeds iekf_threshold_rad. Returns an Outcome."""
    refresh_magb_gain(X, XI, M, PV)
    vector_rows(X, XI, M, PV, X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3], bx, by, bz, rx, ry, rz,
                sigma, bnorm)
    gate = PV[P_GATE2]
    d2 = la_gain(M, XI, 3)
    if is_sun:
        X[X_NIS_S] = d2
    else:
        X[X_NIS_M] = d2
    if not d2 <= gate:
        if is_sun:
            XI[C_REJ_S] += 1
        else:
            XI[C_REJ_M] += 1
        XI[I_STEPREJ] += 1
        XI[I_CONSEC] += 1
        if XI[I_CONSEC] >= PV[P_DIVCONS]:
            declare_divergence(X, XI, M, PV)
        return O_GATED
    XI[I_CONSEC] = 0
    dx = la_solve_dx(M, XI, 3, M[M_VEC][V_DX])
    thr = PV[P_IEKFTHR]
    if dx[E_ATT] * dx[E_ATT] + dx[E_ATT + 1] * dx[E_ATT + 1] + dx[E_ATT + 2] * dx[E_ATT + 2] \
            > thr * thr:
        iterate_vector(X, XI, M, PV, dx, bx, by, bz, rx, ry, rz, sigma, bnorm)
        dx = la_dx(M, dx)
        XI[C_ITER] += 1
    la_joseph(M, XI, 3)
    apply_correction(X, XI, M, dx)
    count_fused(X, XI, d2, 2)
    if is_sun:
        sun_ok(X, t)
        if (XI[I_ACTIVE] & B_DOMEGA) and not wants_dynamics(X, XI, PV, t):
            # the first rows of an update whose H has no DOMEGA column equal the 6-state update
            # on the marginal, so update-then-marginalise is exact
            leave_dynamics(X, XI, M, PV)
    return O_FUSED


def adapt_running_mean(X, PV, j, c, h):
    """One sample into sensor ``j``'s running means (window adapt_window samples; a plain mean
    until the window is full); returns the number of samples in them."""
    n = X[X_IAEN + j] + 1.0
    if n > PV[P_ADAPTW]:
        n = PV[P_ADAPTW]
    X[X_IAEN + j] = n
    X[X_IAEC + j] += (c - X[X_IAEC + j]) / n
    X[X_IAEH + j] += (h - X[X_IAEH + j]) / n
    return n


def adapt_upper(k):
    """``k / chi2_0.05(k)``: the factor from the mean of ``k`` chi-square degrees of freedom to
    the upper end of its one-sided 95 % confidence interval (Wilson-Hilferty; above the exact
    factor for k < 6, 1e300 for k <= 1: the bound then applies)."""
    a = 2.0 / (9.0 * k)
    c = 1.0 - a - 1.6448536269514722 * math.sqrt(a)
    if c <= 0.01:
        return 1e300
    return 1.0 / (c * c * c)


def adapt_level(X, PV, j, n, dof):
    """The variance scale of sensor ``j`` from its running mean of ``n`` samples of ``dof``
    degrees of freedom each: the mean once 20 samples are in, before that its 95 % upper
    confidence bound (a filter started on specs too small is not overconfident while the
    level is measured)."""
    m = X[X_IAEC + j]
    adapt_set(X, PV, j, m if n >= 20.0 else m * adapt_upper(dof * n))


def adapt_set(X, PV, j, v):
    """The variance scale of sensor ``j`` to ``v``, bounded to [1/adapt_bound, adapt_bound]."""
    b = PV[P_ADAPTB]
    if v < 1.0 / b:
        v = 1.0 / b
    elif v > b:
        v = b
    X[X_NVAR + j] = v


def adapt_diff(X, PV, j, o, t, vx, vy, vz, spec, k):
    """The white noise of a vector sensor (``j`` 0 sun, 1 mag) from the second differences of
    its samples, ``v_k - 2 v_(k-1) + v_(k-2)`` at equal spacing (the mean square successive
    difference; von Neumann 1941): its mean square is ``k spec`` at the configured noise
    (``k`` 12 for a unit vector with ``spec`` its angular variance per axis, 18 for a
    three-axis field with ``spec`` its per-axis variance). The true vector's change over two
    samples, ``|v| (omega dt)^2``, is orders of magnitude below the noise of these sensors at
    their rates. A difference beyond 10 sigma of the current level (a head switch, a spike) is
    left out. ``o``: the offset of the sensor's sample history in X."""
    t1, t2 = X[o], X[o + 4]
    if t1 == t1 and t2 == t2 and t > t1 and abs((t - t1) - (t1 - t2)) <= 0.01 * (t - t1):
        dx = vx - 2.0 * X[o + 1] + X[o + 5]
        dy = vy - 2.0 * X[o + 2] + X[o + 6]
        dz = vz - 2.0 * X[o + 3] + X[o + 7]
        e = (dx * dx + dy * dy + dz * dz) / (k * spec)
        if e <= 100.0 * X[X_NVAR + j]:
            adapt_level(X, PV, j, adapt_running_mean(X, PV, j, e, 0.0), k / 6.0)
    for i in range(4):
        X[o + 4 + i] = X[o + i]
    X[o], X[o + 1], X[o + 2], X[o + 3] = t, vx, vy, vz


def adapt_qdy(X, PV, d2, dof):
    """Q_dy from the eq.-(7) innovations (covariance matching in its scalar form: a consistent
    filter has ``E[NIS] = dof``): with the gyro's noise known (adapt_gyro), the excess or
    shortfall of the gyro-minus-dynamics NIS is the rate model's, so the Q_dy scale is driven
    to that fixed point by ``lambda <- lambda (1 + g (NIS / dof - 1))``, ``g = 2 /
    adapt_window`` (Sage-Husa's forgetting read as a step size), NIS clipped at 25 dof, the
    scale bounded like the noise scales."""
    x = d2 / dof
    if x > 25.0:
        x = 25.0
    n = X[X_QN] + 1.0
    if n > PV[P_ADAPTW]:
        n = PV[P_ADAPTW]
    X[X_QN] = n
    X[X_QNIS] += (x - X[X_QNIS]) / n
    v = X[X_QVAR] * (1.0 + 2.0 / PV[P_ADAPTW] * (x - 1.0))
    b = PV[P_ADAPTB]
    X[X_QVAR] = 1.0 / b if v < 1.0 / b else (b if v > b else v)


#: adapt_rrw: interval length (s), intervals in the running mean, settling intervals left out
#: after an initialisation, intervals in the mean before its level is used
RRW_L = 300.0
RRW_N = 8.0
RRW_SETTLE = 1.0
RRW_MIN = 2.0


def adapt_rrw_restart(X):
    """The RRW's intervals from scratch: the next gyro sample starts one, the first after it
    is left out (settling), the mean emptied; the level in use is kept."""
    X[X_RRWT] = NAN
    X[X_RRWN] = -RRW_SETTLE
    X[X_RRWM] = 0.0


def adapt_rrw(X, XI, PV, t):
    """The gyro's bias random walk from the filter's own bias estimate: over an interval ``L``
    long against the filter's bias time constant, the estimate follows the true bias, and
    ``E |b(t + L) - b(t)|^2 = 3 q_b L`` (plus the estimation error at both ends, which biases
    it high for a pessimistic filter and low for an overconfident one: read as a fixed point,
    the estimate of a filter run on it is closer to the truth each interval). Intervals of
    RRW_L seconds, the first RRW_SETTLE after an initialisation left out (the bias converging
    from its prior), the mean over the last RRW_N in use from RRW_MIN on, bounded like the
    noise scales; an interval beyond 100 times the current level (an undetected jump) left
    out once one is in, and while the FDIR re-learns an axis' bias after a detected jump the
    interval starts again at its end (a jump is not the random walk: with the jump of the stress
    scenario in the first measured interval the RRW went to the bound). Used only when the
    magnetometer bias is estimated: with it merely considered, the gyro-bias estimate carries
    part of the magnetometer's and its increments are not the random walk's (docs/filters.md,
    "Adaptive noise")."""
    if PV[P_RRW2] <= 0.0:
        return
    if XI[I_RELEARN] > 0 or XI[I_RELEARN + 1] > 0 or XI[I_RELEARN + 2] > 0:
        X[X_RRWT] = NAN
        return
    t0 = X[X_RRWT]
    if t0 == t0:
        L = t - t0
        if L < RRW_L:
            return
        dx = X[X_BIAS] - X[X_RRWB]
        dy = X[X_BIAS + 1] - X[X_RRWB + 1]
        dz = X[X_BIAS + 2] - X[X_RRWB + 2]
        e = (dx * dx + dy * dy + dz * dz) / (3.0 * L * PV[P_RRW2])
        if X[X_RRWN] < 1.0 or e <= 100.0 * X[X_RRWVAR]:
            n = X[X_RRWN] + 1.0
            if n > RRW_N:
                n = RRW_N
            X[X_RRWN] = n
            if n > 0.0:
                X[X_RRWM] += (e - X[X_RRWM]) / n
            if n >= RRW_MIN:
                b = PV[P_ADAPTB]
                v = X[X_RRWM]
                X[X_RRWVAR] = 1.0 / b if v < 1.0 / b else (b if v > b else v)
    X[X_RRWT] = t
    X[X_RRWB], X[X_RRWB + 1], X[X_RRWB + 2] = X[X_BIAS], X[X_BIAS + 1], X[X_BIAS + 2]


def adapt_gyro(X, XI, PV, gx, gy, gz):
    """The gyro's white noise from the second differences of its raw samples,
    ``g_k - 2 g_(k-1) + g_(k-2)``: variance ``6 sigma^2`` (the true rate's change over two
    samples is orders of magnitude below the noise), per axis, axes declared stuck or spiking
    left out, a difference beyond 10 sigma of the current level left out."""
    if X[X_GPREV2] != X[X_GPREV2]:
        return
    spec = PV[P_RGYRO]
    lvl = 6.0 * spec * X[X_NVAR + 2]
    for i in range(3):
        if XI[I_STUCK + i] or XI[I_SPIKE + i]:
            continue
        g = gx if i == 0 else (gy if i == 1 else gz)
        d = g - 2.0 * X[X_GPREV + i] + X[X_GPREV2 + i]
        if d * d > 100.0 * lvl:
            continue
        adapt_level(X, PV, 2, adapt_running_mean(X, PV, 2, d * d / (6.0 * spec), 0.0), 1.0)


def iterate_vector(X, XI, M, PV, dx, bx, by, bz, rx, ry, rz, sigma, bnorm):
    """Iterated EKF (Gauss-Newton) from the same prior P (not yet updated): relinearise about
    ``q (x) dq(delta)``, ``delta <- K_i (y_i + H_i[:, att] delta_att)``, up to iekf_max_iter
    times. A single linearised update from tens of degrees leaves degrees of linearisation
    error and a covariance collapsed about the wrong attitude. On return the gain, H and R of
    the last iteration are in place for the Joseph update, and the correction is returned."""
    V = M[M_VEC]
    for i in range(NP):
        V[V_DELTA, i] = dx[i]
    maxit = int(PV[P_IEKFMAX])
    for _ in range(maxit):
        # q_i = q (x) dq(delta_att)
        qw, qx, qy, qz = X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3]
        hx, hy, hz = 0.5 * V[V_DELTA, E_ATT], 0.5 * V[V_DELTA, E_ATT + 1], 0.5 * V[V_DELTA, E_ATT + 2]
        nn = math.sqrt(1.0 + hx * hx + hy * hy + hz * hz)
        dw, dxq, dyq, dzq = 1.0 / nn, hx / nn, hy / nn, hz / nn
        a = qw * dw - qx * dxq - qy * dyq - qz * dzq
        b = qw * dxq + qx * dw + qy * dzq - qz * dyq
        c = qw * dyq - qx * dzq + qy * dw + qz * dxq
        d = qw * dzq + qx * dyq - qy * dxq + qz * dw
        n = math.sqrt(a * a + b * b + c * c + d * d)
        vector_rows(X, XI, M, PV, a / n, b / n, c / n, d / n, bx, by, bz, rx, ry, rz, sigma, bnorm)
        H = M[M_H]
        # y_i + H_i[:, att] delta_att
        for r in range(3):
            V[V_Y, r] += (H[r, E_ATT] * V[V_DELTA, E_ATT] + H[r, E_ATT + 1] * V[V_DELTA, E_ATT + 1]
                          + H[r, E_ATT + 2] * V[V_DELTA, E_ATT + 2])
        la_gain(M, XI, 3)
        new = la_solve_dx(M, XI, 3, M[M_VEC][V_DX])
        step = 0.0
        for i in range(XI[I_N]):
            s = abs(new[i] - V[V_DELTA, i])
            if s > step:
                step = s
            V[V_DELTA, i] = new[i]
        if step < 1e-7:
            break
    # the R, H and K of the last iteration are in place; its correction (= delta) is in V_DX


def unit_pair(bx, by, bz, rx, ry, rz):
    """(ok, unit body, unit reference, |body|) of a vector measurement and its reference."""
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    nr = math.sqrt(rx * rx + ry * ry + rz * rz)
    if not (math.isfinite(nb) and math.isfinite(nr)) or nb == 0.0 or nr == 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return True, bx / nb, by / nb, bz / nb, rx / nr, ry / nr, rz / nr, nb


def stale_vector(X, XI, PV, t):
    """A vector sample is fused at the filter's time: one further from it than max_gap_s would
    be fused at the wrong attitude (a sample from another era of the mission): refused."""
    if XI[I_INIT] and abs(t - X[X_T]) > PV[P_MAXGAP]:
        XI[C_TIMESKIP] += 1
        return True
    return False


def update_sun(X, XI, M, PV, t, b, r, valid):
    """A sun sample (unit vector, body) with its ECI reference, eq. (4). Returns an Outcome."""
    if not valid:
        XI[I_SUNFLAG] = 0
        return O_FLAGGED
    ok, bx, by, bz, rx, ry, rz, nb = unit_pair(b[0], b[1], b[2], r[0], r[1], r[2])
    if not ok or abs(nb - 1.0) > 0.5:
        XI[C_INV_S] += 1
        return O_INVALID
    if stale_vector(X, XI, PV, t):
        return O_STALE
    if PV[P_ADAPT] != 0.0:
        adapt_diff(X, PV, 0, X_SHIST, t, bx, by, bz, PV[P_SUNSIG] * PV[P_SUNSIG], 12.0)
    XI[I_SUNFLAG] = 1
    # attitude-independent consistency with the magnetometer: the angle between the body
    # vectors against the angle between their references. The field sample is the one within
    # the pair window, or (initialised) one up to consistency_window_s old carried to now by the
    # filter's own attitude change (the absolute attitude error cancels).
    mt = X[X_MAGT]
    have = False
    mbx, mby, mbz = 0.0, 0.0, 0.0
    if abs(t - mt) <= PV[P_PAIRW]:
        mbx, mby, mbz = X[X_MAGBV], X[X_MAGBV + 1], X[X_MAGBV + 2]
        have = True
    elif XI[I_INIT] and math.isfinite(X[X_MAGQ]) and t - mt <= PV[P_CONSW]:
        ix, iy, iz = rot(X[X_MAGQ], X[X_MAGQ + 1], X[X_MAGQ + 2], X[X_MAGQ + 3],
                         X[X_MAGBV], X[X_MAGBV + 1], X[X_MAGBV + 2])
        mbx, mby, mbz = rot_inv(X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3], ix, iy, iz)
        have = True
    if have:
        cb = bx * mbx + by * mby + bz * mbz
        cr = rx * X[X_MAGR] + ry * X[X_MAGR + 1] + rz * X[X_MAGR + 2]
        ang_b = math.acos(max(-1.0, min(1.0, cb)))
        ang_r = math.acos(max(-1.0, min(1.0, cr)))
        if abs(ang_b - ang_r) > PV[P_SUNMAGTOL]:
            XI[C_REJ_S] += 1
            XI[C_SUNINC] += 1
            XI[I_STEPREJ] += 1
            return O_INCONSISTENT
    X[X_SUNT] = t
    X[X_SUNB], X[X_SUNB + 1], X[X_SUNB + 2] = bx, by, bz
    X[X_SUNR], X[X_SUNR + 1], X[X_SUNR + 2] = rx, ry, rz
    if gyro_lost_at(X, XI, PV, t) and not dead_reckon(X, XI, M, PV, t):
        XI[C_TIMESKIP] += 1
        return O_STALE
    if not XI[I_INIT] or XI[I_PENDING]:
        if try_pair_init(X, XI, M, PV, t):
            sun_ok(X, t)
            return O_INITIALIZED
        if not XI[I_INIT]:
            return O_HELD
    if not math.isfinite(X[X_T]):
        return O_STALE
    return fuse_vector(X, XI, M, PV, bx, by, bz, rx, ry, rz,
                       PV[P_SUNSIG] * math.sqrt(X[X_NVAR]), True, t, 0.0)


def update_mag(X, XI, M, PV, t, b, r):
    """A magnetometer sample (T, body) with the field model (T, ECI), eq. (5), the estimated
    bias (zero unless estimated) taken off first. Outcome."""
    raw = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    if not (raw <= PV[P_MRANGE]):
        XI[C_INV_M] += 1
        return O_INVALID
    ok, bx, by, bz, rx, ry, rz, nb = unit_pair(b[0] - X[X_MAGB], b[1] - X[X_MAGB + 1],
                                               b[2] - X[X_MAGB + 2], r[0], r[1], r[2])
    if not ok:
        XI[C_INV_M] += 1
        return O_INVALID
    if stale_vector(X, XI, PV, t):
        return O_STALE
    if PV[P_ADAPT] != 0.0:
        adapt_diff(X, PV, 1, X_MHIST, t, b[0], b[1], b[2], PV[P_MAGSIG] * PV[P_MAGSIG], 18.0)
    X[X_FIELDI], X[X_FIELDI + 1], X[X_FIELDI + 2] = r[0], r[1], r[2]
    if gyro_lost_at(X, XI, PV, t) and not dead_reckon(X, XI, M, PV, t):
        XI[C_TIMESKIP] += 1
        return O_STALE
    X[X_MAGT] = t
    X[X_MAGBV], X[X_MAGBV + 1], X[X_MAGBV + 2] = bx, by, bz
    X[X_MAGR], X[X_MAGR + 1], X[X_MAGR + 2] = rx, ry, rz
    if XI[I_INIT]:
        for i in range(4):
            X[X_MAGQ + i] = X[X_Q + i]
    else:
        X[X_MAGQ] = NAN
    if not XI[I_INIT] or XI[I_PENDING]:
        if try_pair_init(X, XI, M, PV, t):
            return O_INITIALIZED
        if not XI[I_INIT]:
            return O_HELD
    if not math.isfinite(X[X_T]):
        return O_STALE
    return fuse_vector(X, XI, M, PV, bx, by, bz, rx, ry, rz,
                       PV[P_MAGSIG] / nb * math.sqrt(X[X_NVAR + 1]), False, t, nb)


def fdir_screen(X, XI, M, PV, dt, gx, gy, gz, tx, ty, tz):
    """Gyro fault detection and isolation on one sample, before it is used (the rate model
    active). Each axis' residual against the model's rate at ``t`` is normalised by its
    predicted sigma (``P_bb - 2 P_bw + P_ww + r + q_dy dt``). A residual beyond fdir_spike_sigma
    is a spike: the axis is replaced by the model for this sample (propagation) and left out of
    eq. (7). A two-sided CUSUM of the residual (clipped at the spike level, drift fdir_cusum_k)
    beyond fdir_cusum_h is a bias jump: the axis' bias variance is re-opened to its prior, so
    the model re-learns it through eq. (7) within a few samples. Returns the sample to use."""
    ux, uy, uz = model_torque(X, XI, tx, ty, tz)
    px, py, pz = rk4_sub(PV, X[X_WDY], X[X_WDY + 1], X[X_WDY + 2], dt, ux, uy, uz)
    P = M[M_P]
    spk = PV[P_FDIRSPIKE]
    k = PV[P_FDIRK]
    h = PV[P_FDIRH]
    out0, out1, out2 = gx, gy, gz
    for i in range(3):
        XI[I_SPIKE + i] = 0
        if XI[I_STUCK + i]:
            continue
        gi = gx if i == 0 else (gy if i == 1 else gz)
        wi = px if i == 0 else (py if i == 1 else pz)
        if XI[I_RELEARN + i] > 0:
            # after a jump the axis' samples are used as they come: eq. (7) re-learns the bias
            XI[I_RELEARN + i] -= 1
            continue
        b = E_BIAS + i
        w = E_DOMEGA + i
        s2 = P[b, b] - 2.0 * P[b, w] + P[w, w] + PV[P_RGYRO] * X[X_NVAR + 2] + PV[P_QDY] * X[X_QVAR] * dt
        r = gi - X[X_BIAS + i] - wi
        z = r / math.sqrt(s2) if s2 > 0.0 else 0.0
        use = gi
        if abs(z) > spk:
            XI[I_SPIKE + i] = 1
            XI[C_SPIKES] += 1
            use = wi + X[X_BIAS + i]
        zc = max(-spk, min(spk, z))
        hi = max(0.0, X[X_CUSUMHI + i] + zc - k)
        lo = max(0.0, X[X_CUSUMLO + i] - zc - k)
        if hi > h or lo > h:
            # a bias jump: the bias variance re-opened to cover the step seen (at least its
            # prior), the axis left unscreened for fdir_relearn_s while eq. (7) learns it
            if XI[I_SPIKE + i]:
                XI[C_SPIKES] -= 1        # the sample is good: the bias moved
            XI[C_BIASJUMPS] += 1
            v = max(PV[P_P0BIAS] * PV[P_P0BIAS], r * r)
            if P[b, b] < v:
                P[b, b] = v
            hi = 0.0
            lo = 0.0
            XI[I_SPIKE + i] = 0
            if X[X_DTNOM] > 0.0:
                XI[I_RELEARN + i] = int(PV[P_FDIRLEARN] / X[X_DTNOM])
            use = gi
        X[X_CUSUMHI + i] = hi
        X[X_CUSUMLO + i] = lo
        if i == 0:
            out0 = use
        elif i == 1:
            out1 = use
        else:
            out2 = use
    return out0, out1, out2


def dead_reckon(X, XI, M, PV, t):
    """The gyro is lost (nothing usable for gyro_timeout_s): filters with a rate model carry the
    attitude on the dynamics alone up to the vector sample at ``t`` (gyro-less mode). Returns
    False when the filter cannot (no rate model in its kind): the sample is then stale."""
    if not (PV[P_DYNSUN] != 0.0 or PV[P_DYNECL] != 0.0):
        return False
    if not XI[I_GYROLOST]:
        XI[I_GYROLOST] = 1
        XI[C_GYROLOST] += 1
    if not (XI[I_ACTIVE] & B_DOMEGA):
        enter_dynamics(X, XI, M, PV, True, X[X_W], X[X_W + 1], X[X_W + 2])
    dt = t - X[X_T]
    if dt > 0.0:
        prop_dyn(X, XI, M, PV, dt, 0.0, 0.0, 0.0)
        X[X_T] = t
        XI[C_DEADRECK] += 1
    return True


def gyro_lost_at(X, XI, PV, t):
    """No usable gyro sample for more than gyro_timeout_s before ``t``."""
    return XI[I_INIT] != 0 and t - X[X_TGYRO] > PV[P_GYROTO]


def propagate(X, XI, M, PV, t, g, tau, has_tau):
    """One gyro sample (rad/s, body): advance to ``t`` and, in a dynamics mode, fuse eq. (7).
    ``tau`` (N m, body) is the known control torque held over the step. Returns an Outcome."""
    XI[I_STEPREJ] = 0
    XI[I_STEPFUSED] = 0
    XI[I_STEPDOF] = 0
    X[X_STEPNIS] = NAN
    gx, gy, gz = g[0], g[1], g[2]
    lim = PV[P_GRANGE]
    if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)) \
            or abs(gx) > lim or abs(gy) > lim or abs(gz) > lim:
        XI[C_INV_G] += 1
        return O_INVALID
    if not XI[I_INIT]:
        X[X_GPREV2], X[X_GPREV2 + 1], X[X_GPREV2 + 2] = NAN, NAN, NAN
        X[X_GPREV], X[X_GPREV + 1], X[X_GPREV + 2] = gx, gy, gz
        X[X_GLAST], X[X_GLAST + 1], X[X_GLAST + 2] = gx, gy, gz
        XI[I_HASG] = 1
        X[X_TGYRO] = t
        return O_HELD
    dt = t - X[X_T]
    if not dt > 0.0:
        if dt < 0.0 or dt != dt:
            XI[C_TIMESKIP] += 1
        return O_STALE
    tx, ty, tz = 0.0, 0.0, 0.0
    if has_tau and finite3(tau):
        tx, ty, tz = tau[0], tau[1], tau[2]
    if dt > PV[P_MAXGAP]:
        # a gap longer than the models can bridge: take the time, restart the attitude
        XI[C_GAPS] += 1
        if XI[I_ACTIVE] & B_DOMEGA:
            leave_dynamics(X, XI, M, PV)
        declare_divergence(X, XI, M, PV)
        X[X_T] = t
        X[X_TGYRO] = t
        XI[I_GYROLOST] = 0
        X[X_GPREV2], X[X_GPREV2 + 1], X[X_GPREV2 + 2] = NAN, NAN, NAN
        X[X_GPREV], X[X_GPREV + 1], X[X_GPREV + 2] = gx, gy, gz
        X[X_GLAST], X[X_GLAST + 1], X[X_GLAST + 2] = gx, gy, gz
        for i in range(3):
            X[X_W + i] = X[X_GLAST + i] - X[X_BIAS + i]
        XI[I_AID] = 0
        return O_GAP
    if X[X_DTNOM] != X[X_DTNOM]:
        X[X_DTNOM] = dt
        n = int(math.floor(PV[P_STUCKW] / dt + 0.5))
        XI[I_STUCKN] = n if n > 2 else 2
    frozen = check_stuck(X, XI, PV, gx, gy, gz)
    if frozen and not XI[I_GYROLOST]:
        XI[C_GYROLOST] += 1
    XI[I_GYROLOST] = 1 if frozen else 0     # a usable sample ends a loss by silence too
    X[X_TGYRO] = t
    XI[C_STEPS] += 1
    want = wants_dynamics(X, XI, PV, t)
    dyn = XI[I_ACTIVE] & B_DOMEGA
    if want and not dyn:
        X[X_GLAST], X[X_GLAST + 1], X[X_GLAST + 2] = gx, gy, gz   # the augmentation uses it
        enter_dynamics(X, XI, M, PV, False, 0.0, 0.0, 0.0)
    elif dyn and not want:
        leave_dynamics(X, XI, M, PV)
    if PV[P_FDIR] != 0.0 and (XI[I_ACTIVE] & B_DOMEGA) and not XI[I_GYROLOST]:
        gx, gy, gz = fdir_screen(X, XI, M, PV, dt, gx, gy, gz, tx, ty, tz)
    else:
        XI[I_SPIKE], XI[I_SPIKE + 1], XI[I_SPIKE + 2] = 0, 0, 0
    if PV[P_ADAPT] != 0.0 and not XI[I_GYROLOST]:
        adapt_gyro(X, XI, PV, gx, gy, gz)
        if PV[P_MAGBEST] != 0.0:
            adapt_rrw(X, XI, PV, t)
    out = O_PROPAGATED
    bx, by, bz = X[X_BIAS], X[X_BIAS + 1], X[X_BIAS + 2]
    if not (XI[I_ACTIVE] & B_DOMEGA):
        wx = 0.5 * (X[X_GPREV] + gx) - bx
        wy = 0.5 * (X[X_GPREV + 1] + gy) - by
        wz = 0.5 * (X[X_GPREV + 2] + gz) - bz
        prop_conv(X, XI, M, PV, dt, wx, wy, wz)
        X[X_W], X[X_W + 1], X[X_W + 2] = gx - bx, gy - by, gz - bz
        # the eq.-(6) aid starts at an eclipse *entry*: only after the sun has been valid once
        if PV[P_BIASAID] != 0.0 and X[X_TSUN] > -INF and sun_invalid(X, XI, PV, t):
            if not XI[I_AID]:
                for i in range(3):
                    X[X_WAID + i] = X[X_W + i]    # the rate estimate at eclipse entry
                XI[I_AID] = 1
            else:
                ax, ay, az = rk4_sub(PV, X[X_WAID], X[X_WAID + 1], X[X_WAID + 2], dt, tx, ty, tz)
                X[X_WAID], X[X_WAID + 1], X[X_WAID + 2] = ax, ay, az
                out = fuse_gyro(X, XI, M, PV, gx - X[X_BIAS] - ax, gy - X[X_BIAS + 1] - ay,
                                gz - X[X_BIAS + 2] - az, False)
        else:
            XI[I_AID] = 0
    elif attitude_by_gyro(X, XI, PV, t):
        wx = 0.5 * (X[X_GPREV] + gx) - bx
        wy = 0.5 * (X[X_GPREV + 1] + gy) - by
        wz = 0.5 * (X[X_GPREV + 2] + gz) - bz
        prop_gyro_attitude(X, XI, M, PV, dt, wx, wy, wz, tx, ty, tz)
        out = fuse_gyro(X, XI, M, PV, gx - X[X_BIAS] - X[X_WDY], gy - X[X_BIAS + 1] - X[X_WDY + 1],
                        gz - X[X_BIAS + 2] - X[X_WDY + 2], True)
        X[X_W], X[X_W + 1], X[X_W + 2] = gx - X[X_BIAS], gy - X[X_BIAS + 1], gz - X[X_BIAS + 2]
    else:
        prop_dyn(X, XI, M, PV, dt, tx, ty, tz)
        out = fuse_gyro(X, XI, M, PV, gx - X[X_BIAS] - X[X_WDY], gy - X[X_BIAS + 1] - X[X_WDY + 1],
                        gz - X[X_BIAS + 2] - X[X_WDY + 2], True)
    X[X_GPREV2], X[X_GPREV2 + 1], X[X_GPREV2 + 2] = X[X_GPREV], X[X_GPREV + 1], X[X_GPREV + 2]
    X[X_GPREV], X[X_GPREV + 1], X[X_GPREV + 2] = gx, gy, gz
    X[X_GLAST], X[X_GLAST + 1], X[X_GLAST + 2] = gx, gy, gz
    XI[I_HASG] = 1
    X[X_T] = t
    if XI[I_CONSECG] >= PV[P_DIVCONS] and (XI[I_ACTIVE] & B_DOMEGA):
        # the gyro and the rate model have disagreed beyond the gate for diverge_consecutive
        # samples in a row: the model is lost (a divergence, a restart after a gap); start it
        # again from the gyro, as at an eclipse entry
        XI[C_MODELRESTART] += 1
        XI[I_CONSECG] = 0
        leave_dynamics(X, XI, M, PV)
        XI[C_SWITCH] -= 1
        enter_dynamics(X, XI, M, PV, False, 0.0, 0.0, 0.0)
        XI[C_SWITCH] -= 1
    P = M[M_P]
    lim2 = PV[P_SIGLIM] * PV[P_SIGLIM]
    if P[E_ATT, E_ATT] > lim2 or P[E_ATT + 1, E_ATT + 1] > lim2 or P[E_ATT + 2, E_ATT + 2] > lim2:
        declare_divergence(X, XI, M, PV)
    return out


# ============================================================================ the step
def refresh_omega(X, XI, PV):
    """The reported rate: omega_dy in a dynamics mode (attitude by the model), else the newest
    gyro sample minus the bias estimate."""
    if (XI[I_ACTIVE] & B_DOMEGA) and not attitude_by_gyro(X, XI, PV, X[X_T]):
        for i in range(3):
            X[X_W + i] = X[X_WDY + i]
    elif XI[I_HASG] and XI[I_INIT]:
        for i in range(3):
            X[X_W + i] = X[X_GLAST + i] - X[X_BIAS + i]


def guarded(X, XI, M, out):
    """After one sample: keep it if every number is finite, else roll back to the checkpoint
    (whatever the outcome: a propagation can have run before a gated update)."""
    if not la_state_finite(X, XI, M):
        la_rollback(X, XI, M)
        XI[I_PHISTRUCT] = 0          # the work matrices are not checkpointed: rebuild them
        XI[C_NUMERIC] += 1
        return O_NUMERIC
    return out


def time_usable(XI, PV, t):
    """A sample time is usable when finite and within max_time_s (else counted, refused)."""
    if abs(t) <= PV[P_MAXTIME]:
        return True
    XI[C_TIMESKIP] += 1
    return False


def sample(X, XI, M, PV, t, kind, a, b, flag):
    """One sample of sensor ``kind`` (0 gyro: ``a`` rad/s, ``b`` the control torque, used when
    ``flag``; 1 magnetometer: ``a`` T body, ``b`` T ECI; 2 sun: ``a`` unit body, ``b`` unit ECI,
    ``flag`` 0 when the head sees no sun), checkpointed and rolled back if it leaves a
    non-finite number. Returns its Outcome (also in XI[I_OUT_G + kind])."""
    la_checkpoint(X, XI, M)
    if kind == 0:
        out = propagate(X, XI, M, PV, t, a, b, flag)
    elif kind == 1:
        out = update_mag(X, XI, M, PV, t, a, b)
    else:
        out = update_sun(X, XI, M, PV, t, a, b, flag)
    out = guarded(X, XI, M, out)
    XI[I_OUT_G + kind] = out
    return out


def step(X, XI, M, PV, t, has, g, tau, mb, mi, sb, si, sun_valid):
    """One time step of one run: the gyro sample (``has & HAS_GYRO``), then the magnetometer
    (``HAS_MAG``: ``mb`` T body, ``mi`` T ECI), then the sun (``HAS_SUN``: ``sb`` unit body,
    ``si`` unit ECI, ``sun_valid`` 0 when the head sees no sun), all at ``t``. ``tau`` (N m,
    body) is the known control torque when ``has & HAS_TAU``. Outcomes in XI[I_OUT_*]."""
    XI[I_OUT_G] = O_NONE
    XI[I_OUT_M] = O_NONE
    XI[I_OUT_S] = O_NONE
    if not time_usable(XI, PV, t):
        # no usable time (NaN, infinite or beyond any mission): every sample of the call refused
        if has & HAS_GYRO:
            XI[I_OUT_G] = O_STALE
        if has & HAS_MAG:
            XI[I_OUT_M] = O_STALE
        if has & HAS_SUN:
            XI[I_OUT_S] = O_STALE
        return
    if has & HAS_GYRO:
        sample(X, XI, M, PV, t, 0, g, tau, (has & HAS_TAU) != 0)
    if has & HAS_MAG:
        sample(X, XI, M, PV, t, 1, mb, mi, True)
    if has & HAS_SUN:
        sample(X, XI, M, PV, t, 2, sb, si, sun_valid)
    refresh_omega(X, XI, PV)
    update_mode(X, XI, PV)


def step1(X, XI, M, PV, t, kind, a, b, flag):
    """One sample of one sensor (:func:`sample`'s arguments), with the step's bookkeeping: the
    entry of the single-run face for a sample at a time (the flight loop). Returns its Outcome."""
    XI[I_OUT_G] = O_NONE
    XI[I_OUT_M] = O_NONE
    XI[I_OUT_S] = O_NONE
    if not time_usable(XI, PV, t):
        XI[I_OUT_G + kind] = O_STALE
        return O_STALE
    out = sample(X, XI, M, PV, t, kind, a, b, flag)
    refresh_omega(X, XI, PV)
    update_mode(X, XI, PV)
    return out


def write_row(X, XI, M, out, o):
    """The estimate row (:data:`ads.filters.layout.ROW`) into ``out[o:o + ROW.size]``."""
    for i in range(4):
        out[o + i] = X[X_Q + i]
    for i in range(3):
        out[o + 4 + i] = X[X_W + i]
        out[o + 7 + i] = X[X_BIAS + i]
        out[o + 10 + i] = X[X_DWSUM + i] if (XI[I_ACTIVE] & B_DOMEGA) else NAN
    P = M[M_P]
    for i in range(3):
        v = P[E_ATT + i, E_ATT + i]
        out[o + 13 + i] = math.sqrt(v) if v >= 0.0 else NAN
    out[o + 16] = X[X_STEPNIS]
    out[o + 17] = XI[I_STEPREJ]
    out[o + 18] = XI[I_MODE]
    for i in range(3):
        out[o + 19 + i] = math.sqrt(X[X_NVAR + i])
    out[o + 22] = X[X_QVAR]
    out[o + 23] = math.sqrt(X[X_RRWVAR])


def run_rows(X, XI, M, PV, runs, sim_of, T, HAS, G, TAU, MB, MI, SB, SI, SV, OUT, k0):
    """The feeding loop of logs and studies: runs ``runs`` (indices into the leading run axis of
    X, XI, M, PV) over rows ``k0 .. k0 + OUT.shape[1] - 1`` of their inputs. Run ``r`` reads
    input series ``sim_of[r]`` (several filter configurations share one simulated run).

    ``T`` (K,) s; ``HAS`` (K,) has-bits per row; ``G``/``TAU``/``MB``/``MI``/``SB``/``SI``
    (n_sim, K, 3); ``SV`` (n_sim, K) sun valid (1/0); ``OUT`` (n_runs, K_block, ROW.size): the
    estimate row after each row's samples (what the estimate CSV holds)."""
    kb = OUT.shape[1]
    for a in range(len(runs)):
        r = runs[a]
        s = sim_of[r]
        Xr = X[r]
        XIr = XI[r]
        Mr = M[r]
        PVr = PV[r]
        Gs, TAUs, MBs, MIs, SBs, SIs, SVs = G[s], TAU[s], MB[s], MI[s], SB[s], SI[s], SV[s]
        OUTa = OUT[a]
        for j in range(kb):
            k = k0 + j
            step(Xr, XIr, Mr, PVr, T[k], HAS[k], Gs[k], TAUs[k], MBs[k], MIs[k], SBs[k], SIs[k],
                 SVs[k] != 0.0)
            write_row(Xr, XIr, Mr, OUTa[j], 0)
