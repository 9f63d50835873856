"""The filter equations against finite differences of the nonlinear models (sign errors fail here).

Each Jacobian is compared with central differences of the *nonlinear* map it linearises: the
discrete propagation (RK4 of Euler's equation, quaternion kinematics), the unit-vector
measurement and the gyro-minus-dynamics measurement, over random states (Hypothesis seeds).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from ads import rotations as r
from ads.filters import equations as eq
from ads.filters.equations import ATT, BIAS, DOMEGA

J = np.array([0.003, 0.007, 0.008])
seeds = st.integers(0, 2**32 - 1)


def central_diff(f, n, eps):
    cols = []
    for j in range(n):
        e = np.zeros(n)
        e[j] = eps
        cols.append((f(e) - f(-e)) / (2 * eps))
    return np.stack(cols, axis=-1)


@given(seeds)
def test_f33_is_the_jacobian_of_euler_equation(seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3) * 0.5
    Jd = J * rng.uniform(0.5, 2.0, 3)
    fd = central_diff(lambda d: eq.euler_rhs(w + d, Jd), 3, 1e-6)
    np.testing.assert_allclose(eq.f33(w, Jd), fd, atol=1e-7)
    # and the paper's printed entries (eq. 11-6), written out independently
    Ix, Iy, Iz = Jd
    paper = np.array([[0, (Iy - Iz) / Ix * w[2], (Iy - Iz) / Ix * w[1]],
                      [(Iz - Ix) / Iy * w[2], 0, (Iz - Ix) / Iy * w[0]],
                      [(Ix - Iy) / Iz * w[1], (Ix - Iy) / Iz * w[0], 0]])
    np.testing.assert_allclose(eq.f33(w, Jd), paper, atol=1e-14)


def test_euler_rk4_conserves_energy_and_momentum_torque_free():
    w = np.array([0.3, -0.2, 0.25])
    h0 = np.linalg.norm(J * w)
    e0 = 0.5 * np.sum(J * w * w)
    for _ in range(2000):
        w = eq.euler_rk4(w, 0.05, J)
    assert abs(np.linalg.norm(J * w) - h0) / h0 < 1e-8
    assert abs(0.5 * np.sum(J * w * w) - e0) / e0 < 1e-8


def test_euler_torque_sign():
    w1 = eq.euler_rk4(np.zeros(3), 1.0, J, np.array([3e-3, 0.0, 0.0]))
    np.testing.assert_allclose(w1, [1.0, 0.0, 0.0], atol=1e-12)


@given(seeds)
@settings(max_examples=40)
def test_transition_conventional_vs_nonlinear_propagation(seed):
    rng = np.random.default_rng(seed)
    q = r.random_quat(rng)
    b = rng.normal(size=3) * 0.01
    g = rng.normal(size=3) * 0.6          # large rate and step so the rotation terms matter
    dt = 0.5

    def step(dx):
        q_true = r.quat_mul(q, r.quat_from_rotvec(dx[ATT]))
        b_true = b + dx[BIAS]
        q_true1 = eq.propagate_quat(q_true, g - b_true, dt)   # the gyro is the same sample
        q_est1 = eq.propagate_quat(q, g - b, dt)
        return np.concatenate([r.small_angle_error(q_true1, q_est1), dx[BIAS]])

    fd = central_diff(step, 6, 1e-6)
    np.testing.assert_allclose(eq.transition_conventional(g - b, dt), fd, atol=2e-7)


@given(seeds)
@settings(max_examples=40)
def test_transition_dynamics_vs_nonlinear_propagation(seed):
    rng = np.random.default_rng(seed)
    q = r.random_quat(rng)
    b = rng.normal(size=3) * 0.01
    w = rng.normal(size=3) * 0.3
    tau = rng.normal(size=3) * 1e-5
    dt = 0.1

    def prop(q0, w0):
        w1 = eq.euler_rk4(w0, dt, J, tau)
        return eq.propagate_quat(q0, 0.5 * (w0 + w1), dt), w1

    q_est1, w_est1 = prop(q, w)

    def step(dx):
        q_true = r.quat_mul(q, r.quat_from_rotvec(dx[ATT]))
        w_true = w - dx[DOMEGA]            # domega = omega_est - omega_true
        q_true1, w_true1 = prop(q_true, w_true)
        return np.concatenate([r.small_angle_error(q_true1, q_est1), dx[BIAS], w_est1 - w_true1])

    fd = central_diff(step, 9, 1e-6)
    w_mid = 0.5 * (w + w_est1)
    Phi = eq.transition_dynamics(w_mid, dt, J)
    # Phi_domega is the RK4 Jacobian to second order in F33 dt (~0.05 here): 3rd order ~ 2e-5
    np.testing.assert_allclose(Phi, fd, atol=5e-5)
    # the blocks a sign error would flip are far larger than the tolerance
    assert np.abs(Phi[ATT, DOMEGA] + dt * np.eye(3)).max() < 0.2 * dt


def test_process_noise_against_van_loan_at_zero_rate():
    """Qd = int Phi G Qc G^T Phi^T, exact when the rate is zero (van Loan's matrix exponential)."""
    dt = 0.7
    arw2, rrw2, qdy = 3e-7, 2e-9, 5e-6
    for n, F, Qc, Qd in [
        (6, np.block([[np.zeros((3, 3)), -np.eye(3)], [np.zeros((3, 6))]]),
         np.diag([arw2] * 3 + [rrw2] * 3), eq.process_noise_conventional(dt, arw2, rrw2)),
        (9, np.block([[np.zeros((3, 6)), -np.eye(3)], [np.zeros((6, 9))]]),
         np.diag([0.0] * 3 + [rrw2] * 3 + [qdy] * 3), eq.process_noise_dynamics(dt, rrw2, qdy)),
    ]:
        M = np.block([[-F, Qc], [np.zeros((n, n)), F.T]]) * dt
        E = expm(M)
        Phi = E[n:, n:].T
        ref = Phi @ E[:n, n:]
        np.testing.assert_allclose(Qd, ref, rtol=1e-10, atol=1e-18)


@given(seeds)
def test_vector_measurement_jacobian(seed):
    rng = np.random.default_rng(seed)
    q = r.random_quat(rng)
    ref = rng.normal(size=3)
    pred = eq.vector_predict(q, ref)
    for n in (6, 9):
        H = eq.vector_jacobian(pred, n)

        def h(dx):
            return eq.vector_predict(r.quat_mul(q, r.quat_from_rotvec(dx[ATT])), ref)

        np.testing.assert_allclose(H, central_diff(h, n, 1e-6), atol=1e-9)


@given(seeds)
def test_gyro_minus_dynamics_jacobians(seed):
    """eq. (7): predicted gyro = omega_true + b_true; residual model H dx; eq. (6) bias only."""
    rng = np.random.default_rng(seed)
    w, b = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.01

    def h9(dx):
        return (w - dx[DOMEGA]) + (b + dx[BIAS]) - (w + b)

    np.testing.assert_allclose(eq.H_GYRO_DYN, central_diff(h9, 9, 1e-6), atol=1e-9)

    def h6(dx):
        return (b + dx[BIAS]) - b

    np.testing.assert_allclose(eq.H_BIAS_ONLY, central_diff(h6, 6, 1e-6), atol=1e-9)


def random_spd(rng, n, scale=1e-4):
    A = rng.normal(size=(n, n))
    return A @ A.T * scale + np.eye(n) * scale * 1e-3


def test_joseph_equals_textbook_update_for_the_optimal_gain():
    rng = np.random.default_rng(3)
    P = random_spd(rng, 9)
    H = rng.normal(size=(3, 9))
    R = np.diag([1e-4, 2e-4, 3e-4])
    K, S = eq.kalman_gain(P, H, R)
    np.testing.assert_allclose(K, P @ H.T @ np.linalg.inv(S), rtol=1e-10)
    np.testing.assert_allclose(eq.joseph(P, K, H, R), P - K @ H @ P, atol=1e-14)
    y = rng.normal(size=3) * 1e-2
    assert eq.nis(y, S) == pytest.approx(y @ np.linalg.inv(S) @ y, rel=1e-10)


def test_augment_and_marginalize_are_the_linear_maps_they_claim():
    rng = np.random.default_rng(4)
    P6 = random_spd(rng, 6)
    var = 2.5e-8
    # omega_dy = gyro - b_est  =>  domega = dbias + n
    T = np.zeros((9, 6))
    T[:6, :6] = np.eye(6)
    T[DOMEGA, BIAS] = np.eye(3)
    ref = T @ P6 @ T.T
    ref[DOMEGA, DOMEGA] += var * np.eye(3)
    P9 = eq.augment_dynamics(P6, var)
    np.testing.assert_allclose(P9, ref, atol=1e-18)
    np.testing.assert_array_equal(eq.marginalize_dynamics(P9), P6)


def test_reset_attitude_moves_toward_the_truth():
    rng = np.random.default_rng(5)
    q = r.random_quat(rng)
    d = np.array([0.01, -0.02, 0.005])
    q_true = r.quat_mul(q, r.quat_from_rotvec(d))
    np.testing.assert_allclose(r.small_angle_error(q_true, q), d, atol=1e-12)
    # dq = normalise([1, d/2]) differs from exp(d) only at third order: ~|d|^3 / 12
    assert r.attitude_error_angle(q_true, eq.reset_attitude(q, d)) < 1e-5


def test_equations_broadcast_over_runs():
    """Stacks of runs give exactly the per-run results (the batched Monte Carlo relies on it)."""
    rng = np.random.default_rng(6)
    N = 5
    w = rng.normal(size=(N, 3)) * 0.3
    q = r.random_quat(rng, N)
    dt = np.full(N, 0.1)
    P = np.stack([random_spd(rng, 9) for _ in range(N)])
    refs = rng.normal(size=(N, 3))
    R = np.broadcast_to(1e-4 * np.eye(3), (N, 3, 3))
    batched = {
        "rk4": eq.euler_rk4(w, dt, J),
        "phi6": eq.transition_conventional(w, dt),
        "phi9": eq.transition_dynamics(w, dt, J),
        "q6": eq.process_noise_conventional(dt, 1e-7, 1e-10),
        "q9": eq.process_noise_dynamics(dt, 1e-10, 1e-8),
        "qp": eq.propagate_quat(q, w, dt),
        "pred": eq.vector_predict(q, refs),
    }
    H = eq.vector_jacobian(batched["pred"], 9)
    K, S = eq.kalman_gain(P, H, R)
    batched["K"], batched["Pj"] = K, eq.joseph(P, K, H, R)
    batched["nis"] = eq.nis(refs * 1e-2, S)
    for i in range(N):
        single = {
            "rk4": eq.euler_rk4(w[i], dt[i], J),
            "phi6": eq.transition_conventional(w[i], dt[i]),
            "phi9": eq.transition_dynamics(w[i], dt[i], J),
            "q6": eq.process_noise_conventional(dt[i], 1e-7, 1e-10),
            "q9": eq.process_noise_dynamics(dt[i], 1e-10, 1e-8),
            "qp": eq.propagate_quat(q[i], w[i], dt[i]),
            "pred": eq.vector_predict(q[i], refs[i]),
        }
        Hi = eq.vector_jacobian(single["pred"], 9)
        Ki, Si = eq.kalman_gain(P[i], Hi, R[i])
        single["K"], single["Pj"] = Ki, eq.joseph(P[i], Ki, Hi, R[i])
        single["nis"] = eq.nis(refs[i] * 1e-2, Si)
        for k, v in single.items():
            np.testing.assert_allclose(batched[k][i], v, rtol=1e-12, atol=1e-300, err_msg=k)


# --- Schmidt consider treatment of the magnetometer bias -----------------------------------


@given(seeds)
def test_mag_bias_jacobian_against_finite_differences_of_the_residual(seed):
    """H_b = d y / d b_mag for a body-frame field bias: the residual of the normalised biased field
    ``(C_bi m_I + b_mag) / |.|`` against the prediction, differenced in b_mag (T)."""
    rng = np.random.default_rng(seed)
    q = r.random_quat(rng)
    mag_I = rng.normal(size=3)
    mag_I *= rng.uniform(2e-5, 5e-5) / np.linalg.norm(mag_I)
    pred = eq.vector_predict(q, mag_I)
    field_B = r.rotate_inverse(q, mag_I)
    for noise in (np.zeros(3), rng.normal(size=3) * 5e-7):   # at the prediction, and off it

        def y(db):
            m = field_B + noise + db
            return eq.vector_residual(m / np.linalg.norm(m), pred)

        fd = central_diff(y, 3, 1e-9)
        norm = np.linalg.norm(field_B + noise)
        H_b = eq.mag_bias_jacobian(pred, norm)
        # exact at the prediction; off it, first order in the residual (|noise| / |B| ~ 3 %).
        # A sign error would be off by 2 / |B| per entry, far outside either tolerance.
        rel = 0.1 if noise.any() else 1e-6
        np.testing.assert_allclose(H_b, fd, atol=rel / norm)


def test_consider_update_equals_the_schmidt_block_formulas():
    """consider_gain + joseph on the augmented matrix = the textbook Schmidt-Kalman update."""
    rng = np.random.default_rng(7)
    n = 9
    D = np.r_[np.ones(n), np.full(3, 2e-5)]
    Pa = random_spd(rng, n + 3) * np.outer(D, D)
    P, C, Pbb = Pa[:n, :n], Pa[:n, n:], Pa[n:, n:]
    H = rng.normal(size=(3, n))
    Hb = rng.normal(size=(3, 3)) * 3e4
    R = np.diag([1e-4, 2e-4, 3e-4])
    Ha = eq.augment_jacobian(H, Hb)
    K, S = eq.consider_gain(Pa, Ha, R, n)
    S_ref = H @ P @ H.T + H @ C @ Hb.T + Hb @ C.T @ H.T + Hb @ Pbb @ Hb.T + R
    K_ref = (P @ H.T + C @ Hb.T) @ np.linalg.inv(S_ref)
    np.testing.assert_allclose(S, S_ref, rtol=1e-12)
    np.testing.assert_allclose(K[:n], K_ref, rtol=1e-9, atol=1e-20)
    np.testing.assert_array_equal(K[n:], 0.0)              # consider: never estimated
    new = eq.joseph(Pa, K, Ha, R)
    A, G = np.eye(n) - K_ref @ H, K_ref @ Hb
    C_ref = A @ C - G @ Pbb
    P_ref = A @ P @ A.T - A @ C @ G.T - G @ C.T @ A.T + G @ Pbb @ G.T + K_ref @ R @ K_ref.T
    np.testing.assert_allclose(new[:n, :n], P_ref, rtol=1e-8, atol=1e-16)
    np.testing.assert_allclose(new[:n, n:], C_ref, rtol=1e-8, atol=1e-20)
    np.testing.assert_array_equal(new[n:, n:], Pbb)
    # the consider update is no more confident than the optimal estimate of the augmented state
    Ko, _ = eq.kalman_gain(Pa, Ha, R)
    opt = eq.joseph(Pa, Ko, Ha, R)
    assert np.all(np.linalg.eigvalsh(new[:n, :n] - opt[:n, :n]) > -1e-15)
    # and with H_b = 0 and C = 0 it is the plain update of the state
    Pa0 = Pa.copy()
    Pa0[:n, n:] = Pa0[n:, :n] = 0.0
    K0, _ = eq.consider_gain(Pa0, eq.augment_jacobian(H), R, n)
    Kp, _ = eq.kalman_gain(P, H, R)
    np.testing.assert_allclose(K0[:n], Kp, rtol=1e-12)
    np.testing.assert_allclose(eq.joseph(Pa0, K0, eq.augment_jacobian(H), R)[:n, :n],
                               eq.joseph(P, Kp, H, R), rtol=1e-12, atol=1e-20)


def test_consider_propagation_and_switch_are_the_linear_maps_they_claim():
    rng = np.random.default_rng(8)
    D = np.r_[np.ones(6), np.full(3, 2e-5)]
    Pa6 = random_spd(rng, 9) * np.outer(D, D)
    Phi = eq.transition_conventional(rng.normal(size=3) * 0.3, 0.1)
    Q = eq.process_noise_conventional(0.1, 1e-7, 1e-10)
    Phi_a = np.eye(9)
    Phi_a[:6, :6] = Phi
    Q_a = np.zeros((9, 9))
    Q_a[:6, :6] = Q
    np.testing.assert_allclose(eq.consider_propagate(Pa6, Phi, Q), Phi_a @ Pa6 @ Phi_a.T + Q_a,
                               rtol=1e-12, atol=1e-24)
    # 6 -> 9: domega = dbias + n, n independent of b_mag
    C9 = eq.augment_cross_dynamics(Pa6[:6, 6:])
    T = np.zeros((12, 9))
    T[:6, :6] = np.eye(6)
    T[DOMEGA, BIAS] = np.eye(3)
    T[9:, 6:] = np.eye(3)
    np.testing.assert_array_equal(C9, (T @ Pa6 @ T.T)[:9, 9:])


def test_consider_equations_broadcast_over_runs():
    rng = np.random.default_rng(9)
    N, n = 4, 9
    D = np.r_[np.ones(n), np.full(3, 2e-5)]
    Pa = np.stack([random_spd(rng, n + 3) * np.outer(D, D) for _ in range(N)])
    q = r.random_quat(rng, N)
    refs = rng.normal(size=(N, 3))
    pred = eq.vector_predict(q, refs)
    norms = rng.uniform(2e-5, 5e-5, N)
    Ha = eq.augment_jacobian(eq.vector_jacobian(pred, n), eq.mag_bias_jacobian(pred, norms))
    R = np.broadcast_to(1e-4 * np.eye(3), (N, 3, 3))
    K, S = eq.consider_gain(Pa, Ha, R, n)
    Pj = eq.joseph(Pa, K, Ha, R)
    Phi = eq.transition_dynamics(rng.normal(size=(N, 3)) * 0.3, np.full(N, 0.1), J)
    Pp = eq.consider_propagate(Pa, Phi, eq.process_noise_dynamics(np.full(N, 0.1), 1e-10, 1e-8))
    for i in range(N):
        Hi = eq.augment_jacobian(eq.vector_jacobian(pred[i], n), eq.mag_bias_jacobian(pred[i], norms[i]))
        Ki, Si = eq.consider_gain(Pa[i], Hi, R[i], n)
        np.testing.assert_allclose(Ha[i], Hi, rtol=1e-14)
        np.testing.assert_allclose(K[i], Ki, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(Pj[i], eq.joseph(Pa[i], Ki, Hi, R[i]), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(Pp[i], eq.consider_propagate(Pa[i], Phi[i], eq.process_noise_dynamics(
            0.1, 1e-10, 1e-8)), rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_spd_inverse_matches_a_solve(m):
    """The adjugate inverse of the small innovation covariances equals LAPACK's, over a stack."""
    rng = np.random.default_rng(m)
    A = rng.normal(size=(200, m, m))
    S = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(m)
    want = np.linalg.solve(S, np.broadcast_to(np.eye(m), S.shape))
    got = eq.spd_inverse(S)
    np.testing.assert_allclose(got @ S, np.broadcast_to(np.eye(m), S.shape), atol=1e-8)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
    # single matrix too
    np.testing.assert_allclose(eq.spd_inverse(S[0]), want[0], rtol=1e-7, atol=1e-9 * np.abs(want[0]).max())
