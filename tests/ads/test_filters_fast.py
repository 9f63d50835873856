"""The single-run fast kernels give the broadcasting equations' results (to rounding).

Checked twice: the kernel functions run as plain Python (always) and compiled by Numba (when
installed; the [fast] extra is part of [dev], so CI runs it), and a whole filter run with the
kernels against the same run on the equations alone.
"""

import numpy as np
import pytest

from ads import rotations as r
from ads.filters import FILTERS, FilterTuning, _kernels
from ads.filters import equations as eq
from ads.config import suite

J = np.array([0.003, 0.007, 0.008])

KERNELS = [pytest.param(_kernels.python_kernels(), id="python")]
try:
    import numba  # noqa: F401
    KERNELS.append(pytest.param(_kernels.load(), id="numba"))
except ImportError:  # pragma: no cover
    KERNELS.append(pytest.param(None, id="numba", marks=pytest.mark.skip(
        reason="numba not installed (pip install -e '.[fast]')")))


def spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T * 1e-4 + np.eye(n) * 1e-7


@pytest.mark.parametrize("k", KERNELS)
@pytest.mark.parametrize("seed", range(5))
def test_kernels_match_equations(k, seed):
    rng = np.random.default_rng(seed)
    P = np.zeros((9, 9))
    P[:6, :6] = spd(rng, 6)
    q = r.random_quat(rng)
    w = rng.normal(size=3) * (0.3 if seed else 1e-4)   # seed 0: the small-angle series branch
    dt = 0.1
    stuck = np.array([0.0, 1e-6 if seed % 2 else 0.0, 0.0])
    # gyro-driven propagation
    q1, P1 = q.copy(), P.copy()
    k.prop_conv(q1, P1, w, dt, 3e-9, 1e-12, stuck, 0)
    Phi = eq.transition_conventional(w, dt)
    Q = eq.process_noise_conventional(dt, 3e-9, 1e-12) + np.diag(np.r_[stuck, np.zeros(3)])
    np.testing.assert_allclose(P1[:6, :6], eq.symmetrize(Phi @ P[:6, :6] @ Phi.T + Q), rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(q1, eq.propagate_quat(q, w, dt), rtol=0, atol=1e-15)
    # dynamics propagation
    P9 = spd(rng, 9)
    tau = rng.normal(size=3) * 1e-6
    q2, w2, P2 = q.copy(), w.copy(), P9.copy()
    k.prop_dyn(q2, w2, P2, dt, J, tau, 1e-12, 3e-8, 0)
    w_end = eq.euler_rk4(w, dt, J, tau)
    w_mid = 0.5 * (w + w_end)
    Phi9 = eq.transition_dynamics(w_mid, dt, J)
    Q9 = eq.process_noise_dynamics(dt, 1e-12, 3e-8)
    np.testing.assert_allclose(w2, w_end, rtol=1e-14, atol=1e-18)
    np.testing.assert_allclose(q2, eq.propagate_quat(q, w_mid, dt), rtol=0, atol=1e-15)
    np.testing.assert_allclose(P2, eq.symmetrize(Phi9 @ P9 @ Phi9.T + Q9), rtol=1e-12, atol=1e-20)
    # gyro-minus-dynamics update
    y = rng.normal(size=3) * 1e-3
    Rd = np.array([1e-6, 2e-6, 3e-6])
    P3, dx = P9.copy(), np.zeros(9)
    d2 = k.update(P3, 9, eq.H_GYRO_DYN, np.zeros((3, 3)), Rd, y, dx, 1e30, 0)
    K, S = eq.kalman_gain(P9, eq.H_GYRO_DYN, np.diag(Rd))
    assert d2 == pytest.approx(float(eq.nis(y, S)), rel=1e-12)
    np.testing.assert_allclose(dx, K @ y, rtol=1e-11, atol=1e-20)
    np.testing.assert_allclose(P3, eq.joseph(P9, K, eq.H_GYRO_DYN, np.diag(Rd)), rtol=1e-10, atol=1e-19)
    # a gated-out update leaves P untouched
    P4 = P9.copy()
    assert k.update(P4, 9, eq.H_GYRO_DYN, np.zeros((3, 3)), Rd, y, dx, 0.0, 0) > 0.0
    np.testing.assert_array_equal(P4, P9)
    # unit-vector update, 6 and 9 states
    for n, Pn in ((6, P), (9, P9)):
        ref = rng.normal(size=3)
        ref /= np.linalg.norm(ref)
        b = eq.vector_predict(q, ref) + rng.normal(size=3) * 1e-3
        P5, dx5 = Pn.copy(), np.zeros(9)
        d2 = k.update_vector(q, P5, n, b, ref, 2e-3, dx5, 1e30, 0, 0.0)
        pred = eq.vector_predict(q, ref)
        H = eq.vector_jacobian(pred, n)
        K, S = eq.kalman_gain(Pn[:n, :n], H, 4e-6 * np.eye(3))
        assert d2 == pytest.approx(float(eq.nis(eq.vector_residual(b, pred), S)), rel=1e-10)
        np.testing.assert_allclose(dx5[:n], K @ eq.vector_residual(b, pred), rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(P5[:n, :n], eq.joseph(Pn[:n, :n], K, H, 4e-6 * np.eye(3)),
                                   rtol=1e-9, atol=1e-18)
    # reset
    q6, bias, wdy, dsum = q.copy(), np.zeros(3), w.copy(), np.zeros(3)
    dx = rng.normal(size=9) * 1e-3
    k.apply_reset(q6, bias, wdy, dsum, dx, 9)
    np.testing.assert_allclose(q6, eq.reset_attitude(q, dx[:3]), atol=1e-15)
    np.testing.assert_allclose(wdy, w - dx[6:], atol=1e-18)
    np.testing.assert_allclose(bias, dx[3:6], atol=1e-18)


def augmented(rng, n):
    """A (12, 12) storage with an SPD augmented covariance on the indices [0:n] + [9:12]."""
    ia = np.r_[0:n, 9:12]
    Pa = np.zeros((12, 12))
    D = np.r_[np.ones(n), np.full(3, 2e-5)]     # bias rows in T: sigma ~ 200 nT
    Pa[np.ix_(ia, ia)] = spd(rng, n + 3) * np.outer(D, D)   # congruence: still SPD
    return Pa, ia


@pytest.mark.parametrize("k", KERNELS)
@pytest.mark.parametrize("seed", range(5))
def test_consider_kernels_match_equations(k, seed):
    """The Schmidt consider path (magnetometer bias block) of every kernel vs the equations."""
    rng = np.random.default_rng(100 + seed)
    q = r.random_quat(rng)
    w = rng.normal(size=3) * (0.3 if seed else 1e-4)
    dt = 0.1
    for n in (6, 9):
        Pa, ia = augmented(rng, n)
        A = Pa[np.ix_(ia, ia)]
        # propagation: C <- Phi C, P_bb unchanged
        P1, q1, w1 = Pa.copy(), q.copy(), w.copy()
        if n == 6:
            k.prop_conv(q1, P1, w, dt, 3e-9, 1e-12, np.zeros(3), 3)
            Phi = eq.transition_conventional(w, dt)
            Q = eq.process_noise_conventional(dt, 3e-9, 1e-12)
        else:
            tau = rng.normal(size=3) * 1e-6
            k.prop_dyn(q1, w1, P1, dt, J, tau, 1e-12, 3e-8, 3)
            w_mid = 0.5 * (w + eq.euler_rk4(w, dt, J, tau))
            Phi = eq.transition_dynamics(w_mid, dt, J)
            Q = eq.process_noise_dynamics(dt, 1e-12, 3e-8)
        ref = eq.consider_propagate(A, Phi, Q)
        np.testing.assert_allclose(P1[np.ix_(ia, ia)], ref, rtol=1e-12, atol=1e-24)
        np.testing.assert_array_equal(P1[9:, 9:], Pa[9:, 9:])
        # magnetometer update with H_b, and a sun update (H_b = 0)
        field = rng.normal(size=3)
        field *= 3e-5 / np.linalg.norm(field)
        for bnorm in (np.linalg.norm(field) * 1.01, 0.0):
            u = field / np.linalg.norm(field)
            b = eq.vector_predict(q, u) + rng.normal(size=3) * 1e-3
            b /= np.linalg.norm(b)
            P5, dx5 = Pa.copy(), np.zeros(9)
            d2 = k.update_vector(q, P5, n, b, u, 2e-3, dx5, 1e30, 3, bnorm)
            pred = eq.vector_predict(q, u)
            Hb = eq.mag_bias_jacobian(pred, bnorm) if bnorm else None
            Ha = eq.augment_jacobian(eq.vector_jacobian(pred, n), Hb)
            R = 4e-6 * np.eye(3)
            K, S = eq.consider_gain(A, Ha, R, n)
            y = eq.vector_residual(b, pred)
            assert d2 == pytest.approx(float(eq.nis(y, S)), rel=1e-10)
            np.testing.assert_allclose(dx5[:n], K[:n] @ y, rtol=1e-9, atol=1e-18)
            np.testing.assert_allclose(P5[np.ix_(ia, ia)], eq.joseph(A, K, Ha, R), rtol=1e-9,
                                       atol=1e-22)
            np.testing.assert_array_equal(P5[9:, 9:], Pa[9:, 9:])    # never estimated
        # gyro-minus-dynamics rows (H_b = 0)
        if n == 9:
            y = rng.normal(size=3) * 1e-3
            Rd = np.array([1e-6, 2e-6, 3e-6])
            P3, dx = Pa.copy(), np.zeros(9)
            d2 = k.update(P3, 9, eq.H_GYRO_DYN, np.zeros((3, 3)), Rd, y, dx, 1e30, 3)
            Ha = eq.augment_jacobian(eq.H_GYRO_DYN)
            K, S = eq.consider_gain(A, Ha, np.diag(Rd), 9)
            assert d2 == pytest.approx(float(eq.nis(y, S)), rel=1e-12)
            np.testing.assert_allclose(dx, K[:9] @ y, rtol=1e-11, atol=1e-20)
            np.testing.assert_allclose(P3, eq.joseph(A, K, Ha, np.diag(Rd)), rtol=1e-10, atol=1e-22)


@pytest.fixture(scope="module")
def log():
    from ads.sim.truth import simulate
    from ads.sim.scenarios import get_scenario

    return simulate(get_scenario("paper-1000s", duration_s=400.0, sun_lost_after_s=250.0), seed=3,
                    keep_heads=False)


@pytest.mark.skipif(_kernels.load() is None, reason="numba not installed (pip install -e '.[fast]')")
@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
@pytest.mark.parametrize("name", list(FILTERS))
def test_fast_filter_equals_generic_filter(log, name, consider):
    tuning = FilterTuning.from_suite(suite("default", gyro=10, mag=1, sun=1),
                                     consider_mag_bias=consider)
    runs = []
    for fast in (True, False):
        f = FILTERS[name](tuning, fast=fast)
        assert (f._kernels is not None) == fast
        qs = []
        for k in range(len(log.t)):
            t = log.t[k]
            f.propagate(t, log.gyro_B[k])
            if log.sun_row[k] and np.all(np.isfinite(log.sun_B[k])):
                f.update_sun(t, log.sun_B[k], log.sun_I[k])
            if log.mag_row[k]:
                f.update_mag(t, log.mag_B[k], log.mag_I[k])
            qs.append(f.q_ib.copy())
        runs.append((np.array(qs), f._Pa.copy(), f.bias_B.copy(), f.counters))
    (qa, Pa, ba, ca), (qb, Pb, bb, cb) = runs
    assert ca == cb
    np.testing.assert_allclose(qa, qb, atol=1e-9)
    np.testing.assert_allclose(Pa[:9, :9], Pb[:9, :9], rtol=1e-6, atol=1e-16)
    np.testing.assert_allclose(Pa[:9, 9:], Pb[:9, 9:], rtol=1e-6, atol=1e-20)   # C (rad T, ...)
    assert np.any(Pa[:9, 9:] != 0.0) == consider
    np.testing.assert_allclose(ba, bb, atol=1e-12)
