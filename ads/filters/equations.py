"""The filter equations as pure, broadcasting functions (paper eqs. 3-13).

Every function works on one run (a ``(3,)`` rate, a ``(9, 9)`` covariance) or on a stack of runs
(``(N, 3)``, ``(N, 9, 9)``: any leading axes), with ``@``/``np.matmul`` and ``...`` indexing and
no Python loop over runs. The single-run filters (:mod:`ads.filters.mekf`) and the batched Monte
Carlo filter use exactly these functions (the single-run fast kernels of
:mod:`ads.filters._kernels` are tested against them to 1e-12).

Error-state conventions (the signs every Jacobian below is derived with)
----------------------------------------------------------------------
State blocks: ``ATT = slice(0, 3)``, ``BIAS = slice(3, 6)``, ``DOMEGA = slice(6, 9)``.

* ``dtheta`` (ATT, rad, body frame): ``q_true = q_est (x) dq(dtheta)``, the body-frame
  multiplicative error of :mod:`ads.rotations`. The paper's inertial-frame ``psi`` with
  ``C_hat_b^i = (I - [psi x]) C_b^i`` is ``psi = -C_ib dtheta`` to first order, so the paper's
  ``psi_dot = -C_b^i (...)`` (eq. 3, 11-2) becomes ``dtheta_dot = -[w x] dtheta + (w_true - w_est)``
  here, and the paper's ``H = C_i^b R_ref`` (12, 13) becomes ``skew(C_bi r)`` (same information,
  opposite sign because ``psi`` and ``dtheta`` have opposite senses).
* ``dbias`` (BIAS, rad/s): ``dbias = b_true - b_est`` (the paper's ``eps``). The gyro model is
  ``omega_gy = omega_true + b_true + n`` with white ``n`` (ARW) and ``b_dot`` white (RRW).
* ``domega`` (DOMEGA, rad/s): ``domega = omega_dy_est - omega_true`` (the paper's
  ``d_omega_dy``), the sign for which the gyro-minus-dynamics measurement reads as eq. (7):
  ``dz = omega_gy - b_est - omega_dy_est = dbias - domega + n``, ``H = [0, I, -I]``.

Error dynamics used (continuous time):

* conventional, gyro-driven (6 states): ``omega_est = omega_gy - b_est`` so
  ``dtheta_dot = -[omega_est x] dtheta - dbias - n``, ``dbias_dot = u``.
* dynamics-aided (9 states, eq. 11): attitude propagated with ``omega_dy`` (eq. 11-2: no gyro
  term), so ``dtheta_dot = -[omega_dy x] dtheta - domega``, ``dbias_dot = u``,
  ``domega_dot = F33(omega_dy) domega - J^-1 d_tau`` (eq. 10 as corrected in PAPER.md, F33 of
  eq. 11-6), with ``J^-1 d_tau`` white of PSD ``q_dy``.

Discretisation
--------------
The nonlinear propagation is ``omega_{k+1} = RK4(omega_k)`` (Euler's equation (8) with the known
control torque held over the step) and ``q_{k+1} = q_k (x) exp(omega_mid dt)`` with
``omega_mid`` the mean of the rates at both ends (for the gyro: of the two bias-corrected
samples). The transition matrices are the Jacobians of exactly this discrete map:
``Phi_att = exp(-[omega_mid dt x])`` (exact), ``Phi_att,bias = -J_r(omega_mid dt) dt`` (exact,
``J_r`` the right Jacobian of SO(3)), ``Phi_domega = I + F33 dt + (F33 dt)^2 / 2`` (the RK4
Jacobian to second order; the third-order term is below 1e-6 relative at 1 rad/s and 20 Hz) and
``Phi_att,domega = -J_r dt (I + Phi_domega) / 2``. The process noise is the integrated random
walk of the white inputs over the step, neglecting the rotation of the error frame within one step
(an isotropic noise is invariant to it; the neglected part is ``O(|omega| dt)`` relative).

Schmidt-Kalman "consider" treatment of the magnetometer bias
--------------------------------------------------------------
The magnetometer reads ``m_B = C_bi m_I + b_mag + n`` with a constant residual hard-iron bias
``b_mag`` (T, body; about 200 nT per axis after calibration, drawn once per unit). It is not
averaged away like white noise, so folding it into R leaves the filter overconfident. Without
adding estimated states, the covariance is augmented with ``b_mag``'s block, which is carried but
never estimated: ``P_aug = [[P, C], [C^T, P_bb]]`` with ``P_bb = sigma_b^2 I3`` (constant bias:
``C <- Phi C``, ``P_bb`` unchanged over propagation). Every update uses the gain
``K_aug = P_aug H_aug^T S^-1`` with ``S = H_aug P_aug H_aug^T + R`` (so S holds the ``C`` and
``P_bb`` terms and the gate sees them) and its consider rows set to zero; the Joseph form is
valid for any gain, so ``P_aug <- (I - K_aug H_aug) P_aug (...)^T + K_aug R K_aug^T`` is the
exact covariance of the suboptimal (consider) filter. ``H_b``, the magnetometer residual's
sensitivity to ``b_mag``, is :func:`mag_bias_jacobian`; the sun and gyro-minus-dynamics rows
have ``H_b = 0`` (they change ``C`` only through the state part). ``N_CONSIDER = 3`` columns are
appended after the estimated state: the augmented matrices are ``(..., n + 3, n + 3)``.

Q_dy units: a continuous power spectral density in rad^2/s^3 per axis (the angular-acceleration
noise ``J^-1 d_tau`` is white with ``E[w(t) w(s)^T] = q_dy I delta(t - s)``), so
``||Q_dy|| = q_dy`` (spectral norm). The per-step covariance of the rate error it adds is
``q_dy dt``.
"""

from __future__ import annotations

import numpy as np

from ads.rotations import quat_from_rotvec, quat_from_small_angle, quat_mul, rotate_inverse, skew

__all__ = [
    "ATT", "BIAS", "DOMEGA", "N_CONV", "N_DYN",
    "euler_rhs", "euler_rk4", "f33",
    "so3_coefficients", "phi_att", "right_jacobian_dt",
    "propagate_quat", "transition_conventional", "transition_dynamics",
    "process_noise_conventional", "process_noise_dynamics",
    "vector_predict", "vector_residual", "vector_jacobian", "H_GYRO_DYN", "H_BIAS_ONLY",
    "kalman_gain", "nis", "joseph", "symmetrize", "reset_attitude",
    "augment_dynamics", "marginalize_dynamics",
    "N_CONSIDER", "mag_bias_jacobian", "augment_jacobian", "consider_propagate", "consider_gain",
    "augment_cross_dynamics",
]

ATT = slice(0, 3)
BIAS = slice(3, 6)
DOMEGA = slice(6, 9)
N_CONV = 6   # conventional / bias-aided error state: [dtheta, dbias]
N_DYN = 9    # dynamics-aided error state: [dtheta, dbias, domega]

_I3 = np.eye(3)
_SMALL_ANGLE = 1e-2  # below this rotation angle (rad) the SO(3) coefficients use their series

# --- Rigid-body dynamics (eq. 8, 9, 11-6) ----------------------------------------------------


def _inertia(J):
    """``J`` as a (..., 3, 3) tensor: (3,) principal moments (eq. 9) or a full (3, 3) tensor."""
    J = np.asarray(J, dtype=float)
    if J.shape[-1:] == (3,) and (J.ndim == 1 or J.shape[-2:] != (3, 3)):
        out = np.zeros(J.shape + (3,))
        out[..., 0, 0], out[..., 1, 1], out[..., 2, 2] = J[..., 0], J[..., 1], J[..., 2]
        return out
    return J


def euler_rhs(omega_B: np.ndarray, J_kg_m2: np.ndarray, tau_B: np.ndarray | None = None) -> np.ndarray:
    """Euler's rotation equation (8): ``omega_dot = J^-1 (tau - omega x J omega)``.

    ``omega_B`` (..., 3) rad/s, body; ``J_kg_m2``: (3,) principal moments (eq. 9, products of
    inertia neglected) or the full (3, 3) tensor in body axes, kg m^2; ``tau_B`` (..., 3) N m,
    body, or None. Returns rad/s^2.
    """
    w = np.asarray(omega_B, dtype=float)
    J = _inertia(J_kg_m2)
    h = np.einsum("...ij,...j->...i", J, w)
    u = -np.cross(w, h)
    if tau_B is not None:
        u = u + np.asarray(tau_B, dtype=float)
    return np.linalg.solve(J, u[..., None])[..., 0]


def euler_rk4(omega_B: np.ndarray, dt_s, J_kg_m2: np.ndarray, tau_B: np.ndarray | None = None) -> np.ndarray:
    """One classical RK4 step of eq. (8) over ``dt_s`` (scalar or (...,)), torque held constant."""
    dt = np.asarray(dt_s, dtype=float)[..., None]
    k1 = euler_rhs(omega_B, J_kg_m2, tau_B)
    k2 = euler_rhs(omega_B + 0.5 * dt * k1, J_kg_m2, tau_B)
    k3 = euler_rhs(omega_B + 0.5 * dt * k2, J_kg_m2, tau_B)
    k4 = euler_rhs(omega_B + dt * k3, J_kg_m2, tau_B)
    return omega_B + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def f33(omega_B: np.ndarray, J_kg_m2: np.ndarray) -> np.ndarray:
    """F33 of eq. (11-6): the Jacobian of eq. (8) w.r.t. omega at ``omega_B``; (..., 3, 3), 1/s.

    With the full tensor: ``d/dw [J^-1 (tau - w x J w)] = J^-1 ([J w x] - [w x] J)``; for the
    principal moments of eq. (9) this is the paper's matrix of ``(Jy - Jz) / Jx`` terms.
    """
    w = np.asarray(omega_B, dtype=float)
    J = _inertia(J_kg_m2)
    h = np.einsum("...ij,...j->...i", J, w)
    G = skew(h) - skew(w) @ J
    return np.linalg.solve(J, G)


# --- SO(3) pieces --------------------------------------------------------------------------


def so3_coefficients(angle: np.ndarray):
    """``(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3)`` for rotation angles ``t`` (rad).

    Series below ``_SMALL_ANGLE`` (the truncation error there is below 1e-13).
    """
    t = np.asarray(angle, dtype=float)
    small = t < _SMALL_ANGLE

    def series(t):
        t2 = t * t
        return (1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0)

    def closed(t):
        sn, t2 = np.sin(t), t * t
        return sn / t, (1.0 - np.cos(t)) / t2, (t - sn) / (t2 * t)

    # one branch when every angle falls on the same side (always so for a single run): half the
    # numpy calls of evaluating both
    if not small.any():
        return closed(t)
    if small.all():
        return series(t)
    ser, clo = series(t), closed(np.where(small, 1.0, t))
    return tuple(np.where(small, a, b) for a, b in zip(ser, clo))


def phi_att(omega_B: np.ndarray, dt_s) -> np.ndarray:
    """``exp(-[omega dt x])``: the attitude-error transition over one step; (..., 3, 3)."""
    return _so3_blocks(omega_B, dt_s)[0]


def right_jacobian_dt(omega_B: np.ndarray, dt_s) -> np.ndarray:
    """``J_r(omega dt) dt``: how a rate error over the step becomes an attitude error; (..., 3, 3), s."""
    return _so3_blocks(omega_B, dt_s)[1]


def _so3_blocks(omega_B: np.ndarray, dt_s):
    """``(phi_att, right_jacobian_dt)`` from one evaluation of the angle, skew matrix and
    coefficients (the transition matrices need both; computing them once halves the numpy calls
    of the single-run path without compiled kernels)."""
    dt = np.asarray(dt_s, dtype=float)
    phi = np.asarray(omega_B, dtype=float) * dt[..., None]
    s, c, d = so3_coefficients(np.linalg.norm(phi, axis=-1))
    A = skew(phi)
    A2 = A @ A
    s, c, d = s[..., None, None], c[..., None, None], d[..., None, None]
    return _I3 - s * A + c * A2, (_I3 - c * A + d * A2) * dt[..., None, None]


def propagate_quat(q_ib: np.ndarray, omega_B: np.ndarray, dt_s) -> np.ndarray:
    """``q (x) exp(omega dt)``, renormalised: the attitude kinematics with a constant body rate."""
    dq = quat_from_rotvec(np.asarray(omega_B, dtype=float) * np.asarray(dt_s, dtype=float)[..., None])
    q = quat_mul(q_ib, dq)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- Transition matrices and process noise -------------------------------------------------


def transition_conventional(omega_mid_B: np.ndarray, dt_s) -> np.ndarray:
    """Phi (..., 6, 6) of the gyro-driven error state ``[dtheta, dbias]`` (paper 2.1, eq. 3).

    ``omega_mid_B``: the bias-corrected gyro rate used over the step (rad/s).
    ``Phi = [[exp(-[w dt x]), -J_r(w dt) dt], [0, I]]``.
    """
    w = np.asarray(omega_mid_B, dtype=float)
    out = np.zeros(w.shape[:-1] + (6, 6))
    out[..., ATT, ATT], Jr = _so3_blocks(w, dt_s)
    out[..., ATT, BIAS] = -Jr
    out[..., BIAS, BIAS] = _I3
    return out


def transition_dynamics(omega_mid_B: np.ndarray, dt_s, J_kg_m2: np.ndarray) -> np.ndarray:
    """Phi (..., 9, 9) of ``[dtheta, dbias, domega]`` for the dynamics-aided filter (eq. 11).

    ``omega_mid_B``: mean of ``omega_dy`` at the start and end of the step (rad/s).
    """
    w = np.asarray(omega_mid_B, dtype=float)
    dt = np.asarray(dt_s, dtype=float)
    Fdt = f33(w, J_kg_m2) * dt[..., None, None]
    phi33 = _I3 + Fdt + 0.5 * (Fdt @ Fdt)
    out = np.zeros(w.shape[:-1] + (9, 9))
    out[..., ATT, ATT], Jr = _so3_blocks(w, dt)
    out[..., ATT, DOMEGA] = -0.5 * (Jr @ (_I3 + phi33))
    out[..., BIAS, BIAS] = _I3
    out[..., DOMEGA, DOMEGA] = phi33
    return out


def process_noise_conventional(dt_s, arw2: float, rrw2: float) -> np.ndarray:
    """Qd (..., 6, 6) of the gyro-driven state over ``dt_s``.

    ``arw2``: ARW PSD, rad^2/s (sigma_v^2); ``rrw2``: bias random-walk PSD, rad^2/s^3 (sigma_u^2).
    """
    dt = np.asarray(dt_s, dtype=float)[..., None, None]
    out = np.zeros(dt.shape[:-2] + (6, 6))
    out[..., ATT, ATT] = (arw2 * dt + rrw2 * dt ** 3 / 3.0) * _I3
    out[..., ATT, BIAS] = -0.5 * rrw2 * dt ** 2 * _I3
    out[..., BIAS, ATT] = -0.5 * rrw2 * dt ** 2 * _I3
    out[..., BIAS, BIAS] = rrw2 * dt * _I3
    return out


def process_noise_dynamics(dt_s, rrw2: float, q_dy: float) -> np.ndarray:
    """Qd (..., 9, 9) of the dynamics-aided state over ``dt_s``.

    ``rrw2``: bias random-walk PSD (rad^2/s^3); ``q_dy``: PSD of ``J^-1 d_tau`` (rad^2/s^3, eq. 11-5).
    The attitude error gets noise only through ``domega`` (eq. 11-2 has no gyro term).
    """
    dt = np.asarray(dt_s, dtype=float)[..., None, None]
    out = np.zeros(dt.shape[:-2] + (9, 9))
    out[..., ATT, ATT] = (q_dy * dt ** 3 / 3.0) * _I3
    out[..., ATT, DOMEGA] = -0.5 * q_dy * dt ** 2 * _I3
    out[..., DOMEGA, ATT] = -0.5 * q_dy * dt ** 2 * _I3
    out[..., BIAS, BIAS] = rrw2 * dt * _I3
    out[..., DOMEGA, DOMEGA] = q_dy * dt * _I3
    return out


# --- Measurements (eq. 4-7, 12-13) -----------------------------------------------------------


def vector_predict(q_ib: np.ndarray, ref_I: np.ndarray) -> np.ndarray:
    """Predicted body unit vector ``C_bi r / |r|`` of a reference ``ref_I`` (ECI), eq. (4)/(5)."""
    r = np.asarray(ref_I, dtype=float)
    return rotate_inverse(q_ib, r / np.linalg.norm(r, axis=-1, keepdims=True))


def vector_residual(meas_B: np.ndarray, pred_B: np.ndarray) -> np.ndarray:
    """Innovation of a unit-vector measurement, projected perpendicular to the prediction.

    ``y = (I - p p^T)(b - p)``. The component along ``p`` is ``b.p - 1``, second order in the
    attitude error (0.13 at 30 deg) and carries no attitude information: ``H^T p = 0`` so
    ``K p = 0`` and it never moves the state, but with ``R = sigma^2 I`` it would dominate the
    NIS and make the gate reject a large but correctable error. The projected innovation's NIS
    is chi-square with 2 dof.
    """
    y = np.asarray(meas_B, dtype=float) - pred_B
    return y - np.sum(y * pred_B, axis=-1, keepdims=True) * pred_B


def vector_jacobian(pred_B: np.ndarray, n_states: int) -> np.ndarray:
    """H (..., 3, n) of a unit-vector measurement: ``[skew(C_bi r), 0, ...]`` (body form of (12)).

    From ``C_bi,true = (I - [dtheta x]) C_bi,est``: ``b = b_est + [b_est x] dtheta``.
    """
    p = np.asarray(pred_B, dtype=float)
    out = np.zeros(p.shape[:-1] + (3, n_states))
    out[..., :, ATT] = skew(p)
    return out


def _gyro_rows(n_states: int, with_domega: bool) -> np.ndarray:
    H = np.zeros((3, n_states))
    H[:, BIAS] = _I3
    if with_domega:
        H[:, DOMEGA] = -_I3
    return H


H_GYRO_DYN = _gyro_rows(N_DYN, True)      # eq. (7): dz = dbias - domega + n, rows [0, I, -I]
H_BIAS_ONLY = _gyro_rows(N_CONV, False)   # eq. (6): dz = dbias + n, rows [0, I]
H_GYRO_DYN.setflags(write=False)
H_BIAS_ONLY.setflags(write=False)


# --- Update, reset, augmentation -------------------------------------------------------------


def kalman_gain(P: np.ndarray, H: np.ndarray, R: np.ndarray):
    """Gain and innovation covariance: ``S = H P H^T + R``, ``K = P H^T S^-1`` (by a solve).

    Returns ``(K (..., n, m), S (..., m, m))``.
    """
    PHt = P @ np.swapaxes(H, -1, -2)
    S = H @ PHt + R
    K = PHt @ spd_inverse(S)
    return K, S


def spd_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive-definite ``(..., m, m)`` innovation covariances.

    For m <= 3 (every measurement here: a gyro triple, a projected 2-dof vector, one scalar) the
    adjugate formula, elementwise over the stack: on a stack of 550 runs it is ~10x cheaper than
    ``np.linalg.solve``, which calls LAPACK once per matrix (bench/bench_study.py; the study's
    sweep spent a sixth of its time there). S = H P H^T + R with R > 0 is well conditioned, so
    the adjugate loses nothing measurable (tests/ads/test_filters_equations.py compares it with
    a solve). Larger m falls back to ``np.linalg.inv``.
    """
    m = S.shape[-1]
    if m == 1:
        return 1.0 / S
    if m == 2:
        a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
        det = a * d - b * c
        out = np.empty_like(S)
        out[..., 0, 0] = d
        out[..., 0, 1] = -b
        out[..., 1, 0] = -c
        out[..., 1, 1] = a
        return out / det[..., None, None]
    if m == 3:
        a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
        d, e, f = S[..., 1, 0], S[..., 1, 1], S[..., 1, 2]
        g, h, i = S[..., 2, 0], S[..., 2, 1], S[..., 2, 2]
        out = np.empty_like(S)
        out[..., 0, 0] = e * i - f * h
        out[..., 0, 1] = c * h - b * i
        out[..., 0, 2] = b * f - c * e
        out[..., 1, 0] = f * g - d * i
        out[..., 1, 1] = a * i - c * g
        out[..., 1, 2] = c * d - a * f
        out[..., 2, 0] = d * h - e * g
        out[..., 2, 1] = b * g - a * h
        out[..., 2, 2] = a * e - b * d
        det = a * out[..., 0, 0] + b * out[..., 1, 0] + c * out[..., 2, 0]
        return out / det[..., None, None]
    return np.linalg.inv(S)


def nis(y: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Normalised innovation squared ``y^T S^-1 y`` (...,), chi-square with m dof when consistent."""
    return np.einsum("...i,...ij,...j->...", y, spd_inverse(S), y)


def joseph(P: np.ndarray, K: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Joseph-form covariance update ``(I - K H) P (I - K H)^T + K R K^T``, symmetrised."""
    A = np.eye(P.shape[-1]) - K @ H
    return symmetrize(A @ P @ np.swapaxes(A, -1, -2) + K @ R @ np.swapaxes(K, -1, -2))


def symmetrize(P: np.ndarray) -> np.ndarray:
    """``(P + P^T) / 2``."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def reset_attitude(q_ib: np.ndarray, dtheta_B: np.ndarray) -> np.ndarray:
    """Multiplicative reset ``q <- q (x) dq(dtheta)``, renormalised."""
    q = quat_mul(q_ib, quat_from_small_angle(dtheta_B))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def augment_dynamics(P6: np.ndarray, gyro_var_rad2_s2: float) -> np.ndarray:
    """6 -> 9 states when ``omega_dy`` is initialised from the bias-corrected gyro.

    ``omega_dy = omega_gy - b_est`` gives ``domega = dbias + n``, so
    ``P_ww = P_bb + sigma_n^2 I``, ``P_w. = P_b.`` (the cross-covariance to attitude and bias).
    ``gyro_var_rad2_s2``: the white-noise variance of one gyro sample (rad^2/s^2).
    """
    out = np.zeros(P6.shape[:-2] + (9, 9))
    out[..., :6, :6] = P6
    out[..., :6, DOMEGA] = P6[..., :, BIAS]
    out[..., DOMEGA, :6] = P6[..., BIAS, :]
    out[..., DOMEGA, DOMEGA] = P6[..., BIAS, BIAS] + gyro_var_rad2_s2 * _I3
    return out


def marginalize_dynamics(P9: np.ndarray) -> np.ndarray:
    """9 -> 6 states: the marginal covariance of ``[dtheta, dbias]`` (drop DOMEGA)."""
    return np.array(P9[..., :6, :6])


# --- Schmidt "consider" magnetometer bias (module docstring) -----------------------------------

N_CONSIDER = 3   # consider parameters appended after the estimated state: b_mag (T, body)


def mag_bias_jacobian(pred_B: np.ndarray, field_norm_T) -> np.ndarray:
    """``H_b = d y / d b_mag = (I - p p^T) / |B|`` (..., 3, 3), 1/T: the projected unit-vector
    residual's sensitivity to a body-frame field bias.

    With ``b = m / |m|`` and ``m = |B| p + b_mag`` (the field the prediction stands for plus the
    bias), ``d b / d b_mag = (I - b b^T) / |m|``; :func:`vector_residual` projects with
    ``(I - p p^T)``, and at the prediction (``b = p``, the point every H here is evaluated at)
    the product is the projection divided by the field magnitude. ``pred_B`` (..., 3) unit,
    ``field_norm_T`` (...,) the measured field magnitude, T.
    """
    p = np.asarray(pred_B, dtype=float)
    proj = _I3 - p[..., :, None] * p[..., None, :]
    return proj / np.asarray(field_norm_T, dtype=float)[..., None, None]


def augment_jacobian(H: np.ndarray, H_b: np.ndarray | None = None) -> np.ndarray:
    """``H_aug = [H, H_b]`` (..., m, n + 3); ``H_b`` None: zeros (sun, gyro-minus-dynamics rows)."""
    H = np.asarray(H, dtype=float)
    if H_b is None:
        H_b = np.zeros(H.shape[:-1] + (N_CONSIDER,))
    return np.concatenate([H, np.broadcast_to(H_b, H.shape[:-1] + (N_CONSIDER,))], axis=-1)


def consider_propagate(P_aug: np.ndarray, Phi: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Propagate ``P_aug`` (..., n + 3, n + 3): ``P <- Phi P Phi^T + Q``, ``C <- Phi C``, ``P_bb``
    unchanged (constant bias), symmetrised. ``Phi``, ``Q`` (..., n, n) of the estimated state."""
    n = Phi.shape[-1]
    out = np.array(P_aug, dtype=float)
    PhiT = np.swapaxes(Phi, -1, -2)
    out[..., :n, :n] = Phi @ P_aug[..., :n, :n] @ PhiT + Q
    C = Phi @ P_aug[..., :n, n:]
    out[..., :n, n:] = C
    out[..., n:, :n] = np.swapaxes(C, -1, -2)
    return symmetrize(out)


def consider_gain(P_aug: np.ndarray, H_aug: np.ndarray, R: np.ndarray, n_est: int):
    """Schmidt-Kalman gain: :func:`kalman_gain` of the augmented problem with the consider rows
    (``n_est:``) set to zero. Returns ``(K_aug (..., n + 3, m), S (..., m, m))``; S includes the
    ``C`` and ``P_bb`` terms (use it for the gate). Update ``P_aug`` with :func:`joseph`."""
    K, S = kalman_gain(P_aug, H_aug, R)
    K[..., n_est:, :] = 0.0
    return K, S


def augment_cross_dynamics(C6: np.ndarray) -> np.ndarray:
    """6 -> 9 of the consider cross-covariance ``C`` (..., 6, k) -> (..., 9, k).

    ``domega = dbias + n`` at the switch (:func:`augment_dynamics`) with the gyro noise ``n``
    independent of ``b_mag``, so ``C_domega = C_bias``. (9 -> 6: drop the DOMEGA rows.)
    """
    return np.concatenate([C6, C6[..., BIAS, :]], axis=-2)
