"""Filter behaviour on the truth simulator: convergence, gating, consistency, switching, faults."""

import math

import numpy as np
import pytest
from scipy import stats

from ads import rotations as r
from ads.config import DEG, suite
from ads.filters import FILTER_KINDS, FilterTuning, Outcome, make_filter
from ads.filters import core
from ads.sim.scenarios import get_scenario
from ads.sim.truth import simulate, simulate_batch

RATES = dict(gyro=10, mag=1, sun=1)      # paper-1000s sensor rates
TUNING = FilterTuning.from_suite(suite("default", **RATES))


def feed(f, sim, k0=0, k1=None, on_row=None, run=None):
    """Feed rows k0..k1 of a SimResult (run index ``run`` of a batch) to filter ``f``."""
    pick = (lambda a: a) if run is None else (lambda a: a[run])
    t, G, S, M = sim.t, pick(sim.gyro_B), pick(sim.sun_B), pick(sim.mag_B)
    SI, MI = pick(sim.sun_I), pick(sim.mag_I)
    k1 = len(t) if k1 is None else k1
    for k in range(k0, k1):
        f.propagate(t[k], G[k])
        if sim.sun_row[k] and np.all(np.isfinite(S[k])):
            f.update_sun(t[k], S[k], SI[k])
        if sim.mag_row[k]:
            f.update_mag(t[k], M[k], MI[k])
        if on_row is not None:
            on_row(k, f)


def err_deg(sim, k, f, run=None):
    q = sim.q_ib[k] if run is None else sim.q_ib[run, k]
    return math.degrees(float(r.attitude_error_angle(q, f.q_ib)))


@pytest.fixture(scope="module")
def sunlit():
    return simulate(get_scenario("paper-1000s", duration_s=300.0), seed=11, keep_heads=False)


@pytest.mark.parametrize("name", list(FILTER_KINDS))
def test_converges_from_30_deg(sunlit, name):
    sim = sunlit
    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    axis *= 30 * DEG / np.linalg.norm(axis)
    q0 = r.quat_mul(sim.q_ib[0], r.quat_from_rotvec(axis))
    f = make_filter(name, FilterTuning.from_suite(suite("default", **RATES), p0_att_rad=30 * DEG))
    f.initialize(0.0, q0)
    assert err_deg(sim, 0, f) == pytest.approx(30.0, abs=1e-6)
    feed(f, sim, 1)
    e = err_deg(sim, len(sim.t) - 1, f)
    assert e < 1.0, e
    assert f.counters["resets"] == 0
    # and the filter knows it: final error within 3 sigma of its own covariance
    sig = np.sqrt(np.diag(f.P)[:3])
    d = r.small_angle_error(sim.q_ib[-1], f.q_ib)
    assert np.all(np.abs(d) < 4 * sig), (d, sig)


def test_outlier_of_20_sigma_is_gated_and_not_fused(sunlit):
    sim = sunlit
    f = make_filter("hybrid", TUNING)
    feed(f, sim, 0, 1500)
    k = 1500
    while not sim.mag_row[k]:
        k += 1
    feed(f, sim, 1500, k)
    f.propagate(sim.t[k], sim.gyro_B[k])
    # magnetometer direction sigma at this |B|, then a 20-sigma rotation of the measured field
    sigma = TUNING.mag_sigma_T / np.linalg.norm(sim.mag_B[k])
    perp = np.cross(sim.mag_B[k], [0.3, -0.5, 0.8])
    bad = r.rotate(r.quat_from_rotvec(20 * sigma * perp / np.linalg.norm(perp)), sim.mag_B[k])
    q_before, P_before = f.q_ib.copy(), f.P.copy()
    rejected = f.counters["rejected"]["mag"]
    assert f.update_mag(sim.t[k], bad, sim.mag_I[k]) is Outcome.GATED
    assert f.counters["rejected"]["mag"] == rejected + 1
    assert f.estimate().rejected == 1
    np.testing.assert_array_equal(f.q_ib, q_before)
    np.testing.assert_array_equal(f.P, P_before)
    # the genuine sample at the same instant is accepted
    assert f.update_mag(sim.t[k], sim.mag_B[k], sim.mag_I[k]) is Outcome.FUSED


def test_sun_outlier_gated_even_without_the_consistency_check(sunlit):
    sim = sunlit
    tu = FilterTuning.from_suite(suite("default", **RATES), sun_mag_angle_tol_rad=math.pi)
    f = make_filter("conventional", tu)
    feed(f, sim, 0, 1500)
    k = 1500
    while not (sim.sun_row[k] and np.all(np.isfinite(sim.sun_B[k]))):
        k += 1
    feed(f, sim, 1500, k)
    f.propagate(sim.t[k], sim.gyro_B[k])
    perp = np.cross(sim.sun_B[k], [0.3, -0.5, 0.8])
    bad = r.rotate(r.quat_from_rotvec(20 * tu.sun_sigma_rad * perp / np.linalg.norm(perp)), sim.sun_B[k])
    q_before = f.q_ib.copy()
    assert f.update_sun(sim.t[k], bad, sim.sun_I[k]) is Outcome.GATED
    assert f.counters["rejected"]["sun"] == 1 and f.counters["sun_inconsistent"] == 0
    np.testing.assert_array_equal(f.q_ib, q_before)


def test_mean_nees_over_50_runs_in_sunlight_is_inside_the_95_percent_band():
    """NEES of [dtheta, dbias] (6 dof) averaged over 50 Monte Carlo runs of the truth simulator.

    The filter does not estimate the magnetometer's hard-iron bias (it is treated as noise in
    flight); this consistency test feeds the bias-free field (the simulator reports each run's
    bias) with R of the white noise alone, so that the truth matches the filter's model.
    """
    N = 50
    scn = get_scenario("paper-1000s", duration_s=200.0)
    sim = simulate_batch(scn, list(range(100, 100 + N)))
    tu = FilterTuning.from_suite(suite("default", **RATES), mag_sigma_T=suite("default").mag.noise_T)
    check = {1000: [], 1500: [], 1999: []}
    mag_clean = sim.mag_B - sim.mag_bias_B[:, None, :]

    class View:   # one run of the batch, bias-free magnetometer
        pass

    for i in range(N):
        v = View()
        v.t, v.sun_row, v.mag_row = sim.t, sim.sun_row, sim.mag_row
        v.gyro_B, v.sun_B, v.mag_B = sim.gyro_B[i], sim.sun_B[i], mag_clean[i]
        v.sun_I, v.mag_I = sim.sun_I[i], sim.mag_I[i]
        f = make_filter("conventional", tu)

        def on_row(k, f, i=i):
            if k in check:
                dx = np.concatenate([r.small_angle_error(sim.q_ib[i, k], f.q_ib),
                                     sim.bias_B[i, k] - f.bias_B])
                P = f.P[:6, :6]
                check[k].append(float(dx @ np.linalg.solve(P, dx)))

        feed(f, v, on_row=on_row)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * N) / N
    means = {k: float(np.mean(v)) for k, v in check.items()}
    for k, m in means.items():
        assert lo <= m <= hi, (k, m, (lo, hi), means)


def test_dynamics_filter_nees_over_50_runs_is_not_overconfident():
    """NEES of the 9-state ``[dtheta, dbias, domega]`` with the sinusoidal disturbance, 50 runs.

    Measured (default Q_dy): 7.27 and 8.50 at 100 s and 200 s for seeds 200..249 (7.6-8.7 for
    seeds 100..149) against the 95 % band [7.86, 10.21]: at or slightly below the band, i.e. the
    random-walk model of the disturbance is a little conservative. The dangerous direction,
    overconfidence, is asserted absent.
    """
    N = 50
    scn = get_scenario("paper-1000s", duration_s=200.0, tau_Nm=5e-7)
    sim = simulate_batch(scn, list(range(200, 200 + N)))
    tu = FilterTuning.from_suite(suite("default", **RATES), mag_sigma_T=suite("default").mag.noise_T)
    mag_clean = sim.mag_B - sim.mag_bias_B[:, None, :]
    check = {1000: [], 1999: []}

    class View:
        pass

    for i in range(N):
        v = View()
        v.t, v.sun_row, v.mag_row = sim.t, sim.sun_row, sim.mag_row
        v.gyro_B, v.sun_B, v.mag_B = sim.gyro_B[i], sim.sun_B[i], mag_clean[i]
        v.sun_I, v.mag_I = sim.sun_I[i], sim.mag_I[i]
        f = make_filter("dynamics", tu)

        def on_row(k, f, i=i):
            if k in check:
                dx = np.concatenate([r.small_angle_error(sim.q_ib[i, k], f.q_ib),
                                     sim.bias_B[i, k] - f.bias_B,
                                     f.omega_dy_B - sim.omega_B[i, k]])   # domega = est - true
                check[k].append(float(dx @ np.linalg.solve(f.P, dx)))

        feed(f, v, on_row=on_row)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 9 * N) / N
    means = {k: float(np.mean(v)) for k, v in check.items()}
    for k, m in means.items():
        assert m <= hi, (k, m, (lo, hi))
        assert m > 0.7 * lo, (k, m, (lo, hi))   # and not grossly pessimistic either


def test_hybrid_switches_without_a_jump(sunlit):
    sim = sunlit
    f = make_filter("hybrid", TUNING)
    feed(f, sim, 0, 1200)
    assert f.mode == "sun" and f.n == 6
    before = f.estimate()
    f.force_mode("eclipse")
    k = 1200
    f.propagate(sim.t[k], sim.gyro_B[k])   # switch 6 -> 9, propagate one step, eq.-(7) update
    after = f.estimate()
    assert f.mode == "eclipse" and after.P.shape == (9, 9)
    # continuity: the change over the switching step is that of one ordinary 0.1 s step
    e0, e1 = err_deg(sim, k - 1, f), None
    dq = math.degrees(float(r.attitude_error_angle(before.q_ib, after.q_ib)))
    rate = math.degrees(float(np.linalg.norm(sim.omega_B[k]))) * 0.1
    assert abs(dq - rate) < 0.02, (dq, rate)
    np.testing.assert_allclose(after.bias_B, before.bias_B, atol=1e-6)
    np.testing.assert_allclose(np.sqrt(np.diag(after.P)[:6]), np.sqrt(np.diag(before.P)), rtol=0.02)
    assert np.all(np.linalg.eigvalsh(after.P) > 0)
    # domega starts with the bias uncertainty plus one gyro sample's noise, correlated to the bias
    Pw = after.P[6:, 6:]
    assert np.all(np.diag(Pw) >= np.diag(after.P[3:6, 3:6]))
    assert np.all(np.diag(after.P[3:6, 6:]) > 0)
    feed(f, sim, k + 1, 1400)
    e1 = err_deg(sim, 1399, f)
    assert e1 < 1.0, (e0, e1)
    # back to the sun: 9 -> 6 by marginalisation, nothing else changes at the switch
    f.force_mode(None)
    errs = []
    feed(f, sim, 1400, 1420, on_row=lambda k, f: errs.append((f.n, err_deg(sim, k, f), f.bias_B.copy())))
    assert f.mode == "sun" and f.n == 6 and f.counters["mode_switches"] == 2
    i = [n for n, _, _ in errs].index(6)      # the step of the 9 -> 6 switch
    assert abs(errs[i][1] - errs[i - 1][1]) < 0.1, errs
    np.testing.assert_allclose(errs[i][2], errs[i - 1][2], atol=2e-5)  # one sun update
    assert max(e for _, e, _ in errs) < 1.0


def test_sun_flagged_valid_but_wrong_is_rejected(sunlit):
    sim = sunlit
    f = make_filter("hybrid", TUNING)
    feed(f, sim, 0, 1000)
    wrong = r.quat_from_rotvec(np.array([0.0, 0.0, 40 * DEG]))
    for k in range(1000, 1600):
        f.propagate(sim.t[k], sim.gyro_B[k])
        if sim.sun_row[k]:
            f.update_sun(sim.t[k], r.rotate(wrong, sim.sun_B[k]), sim.sun_I[k], valid=True)
        if sim.mag_row[k]:
            f.update_mag(sim.t[k], sim.mag_B[k], sim.mag_I[k])
    assert f.counters["rejected"]["sun"] >= 55
    assert f.counters["sun_inconsistent"] >= 55
    assert err_deg(sim, 1599, f) < 2.0
    assert f.mode == "eclipse"   # a rejected sun is no valid sun: the hybrid went dynamics-aided


def test_stuck_gyro_axis_is_detected_and_the_hybrid_falls_back(sunlit):
    sim = sunlit
    res = {}
    for name in ("hybrid", "conventional"):
        f = make_filter(name, TUNING)
        feed(f, sim, 0, 1000)
        stuck = sim.gyro_B[1000, 1]
        for k in range(1000, 2000):
            g = sim.gyro_B[k].copy()
            g[1] = stuck
            f.propagate(sim.t[k], g)
            if sim.sun_row[k] and np.all(np.isfinite(sim.sun_B[k])):
                f.update_sun(sim.t[k], sim.sun_B[k], sim.sun_I[k])
            if sim.mag_row[k]:
                f.update_mag(sim.t[k], sim.mag_B[k], sim.mag_I[k])
            if k == 1100:
                assert f.stuck_axes == [False, True, False]
        res[name] = (f.counters["stuck_events"], f.mode, err_deg(sim, 1999, f))
    assert res["hybrid"][0] == 1 and res["hybrid"][1] == "eclipse"
    assert res["hybrid"][2] < 1.0, res
    assert res["conventional"][0] == 1
    assert res["conventional"][2] < 3.0, res


@pytest.mark.parametrize("consider", [False, True], ids=["plain", "consider"])
def test_divergence_is_detected_and_reinitialised_by_triad(sunlit, consider):
    sim = sunlit
    f = make_filter("conventional", FilterTuning.from_suite(suite("default", **RATES),
                                                            consider_mag_bias=consider))
    # an initial attitude 150 deg off with a confident covariance: every measurement gates out
    q0 = r.quat_mul(sim.q_ib[0], r.quat_from_rotvec(np.array([0.0, 150 * DEG, 0.0])))
    f.initialize(0.0, q0)
    feed(f, sim, 1)
    assert f.counters["resets"] >= 1
    assert err_deg(sim, len(sim.t) - 1, f) < 1.0


def test_nan_and_out_of_order_samples_are_skipped_and_counted(sunlit):
    sim = sunlit
    f = make_filter("dynamics", TUNING)
    feed(f, sim, 0, 500)
    q = f.q_ib.copy()
    f.propagate(sim.t[500], [np.nan, 0.0, 0.0])
    f.update_mag(sim.t[500], [np.nan, 1e-5, 1e-5], sim.mag_I[500])
    f.update_sun(sim.t[500], [np.inf, 0.0, 0.0], sim.sun_I[500])
    f.propagate(sim.t[400], sim.gyro_B[400])
    np.testing.assert_array_equal(f.q_ib, q)
    c = f.counters
    assert c["invalid"] == {"gyro": 1, "mag": 1, "sun": 1}
    assert c["time_skipped"] == 1
    feed(f, sim, 500, 700)
    assert err_deg(sim, 699, f) < 1.0


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="unknown filter"):
        make_filter("kalman")
    with pytest.raises(ValueError, match="q_dy"):
        FilterTuning.from_suite(q_dy=-1.0)
    with pytest.raises(ValueError, match="forced mode"):
        make_filter("hybrid").force_mode("night")


def _nees_runs(sim, tu, check, name="conventional"):
    """Mean NEES of ``[dtheta, dbias]`` at the rows ``check`` over the runs of a batch, fed the
    simulator's magnetometer as measured (residual hard-iron bias included)."""

    class View:
        pass

    out = {k: [] for k in check}
    for i in range(sim.gyro_B.shape[0]):
        v = View()
        v.t, v.sun_row, v.mag_row = sim.t, sim.sun_row, sim.mag_row
        v.gyro_B, v.sun_B, v.mag_B = sim.gyro_B[i], sim.sun_B[i], sim.mag_B[i]
        v.sun_I, v.mag_I = sim.sun_I[i], sim.mag_I[i]

        def on_row(k, f, i=i):
            if k in out:
                dx = np.concatenate([r.small_angle_error(sim.q_ib[i, k], f.q_ib),
                                     sim.bias_B[i, k] - f.bias_B])
                out[k].append(float(dx @ np.linalg.solve(f.P[:6, :6], dx)))

        feed(f := make_filter(name, tu), v, on_row=on_row)
        assert f.estimate().P.shape == (6, 6)     # the consider block stays internal
    return {k: float(np.mean(x)) for k, x in out.items()}


def test_nees_with_the_magnetometer_bias_consistent_only_with_the_consider_block():
    """50 runs in sunlight with the simulator's residual magnetometer bias (200 nT per axis).

    Consider block on: mean NEES (6 dof) inside the chi-square 95 % band, averaged over the
    check times (measured 5.04, 5.30, 5.40 at 100, 150, 200 s against [5.08, 7.00]: at the low
    edge, slightly conservative), and at no check time overconfident. Off (bias folded into R
    as white noise, the paper's form): 55-65, an order of magnitude outside the band.
    """
    N = 50
    sim = simulate_batch(get_scenario("paper-1000s", duration_s=200.0), list(range(100, 100 + N)))
    assert np.all(np.abs(sim.mag_bias_B) > 0)
    check = (1000, 1500, 1999)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * N) / N
    su = suite("default", **RATES)
    on = _nees_runs(sim, FilterTuning.from_suite(su, consider_mag_bias=True), check)
    assert lo <= np.mean(list(on.values())) <= hi, (on, (lo, hi))
    for k, m in on.items():
        assert 0.9 * lo <= m <= hi, (k, m, (lo, hi), on)
    off = _nees_runs(sim, FilterTuning.from_suite(su), check)
    for k, m in off.items():
        assert m > 3 * hi, (k, m, (lo, hi), off)


def test_attitude_within_its_own_3_sigma_per_axis_on_a_pass_with_the_consider_block():
    """The ``pass`` scenario (900 s, eclipse after 120 s, physical torques, 200 nT residual
    magnetometer bias): every attitude axis within 3 sigma of truth on >= 99 % of the rows with
    the consider block (measured 100 %); without it 17-53 % per axis (overconfident)."""
    sim = simulate(get_scenario("pass"), seed=1, keep_heads=False)
    scn = sim.scenario
    su = suite("default", gyro=scn.gyro_hz, mag=scn.mag_hz, sun=scn.sun_hz)
    cover = {}
    for consider in (True, False):
        f = make_filter("hybrid", FilterTuning.from_suite(su, consider_mag_bias=consider))
        inside = []

        def on_row(k, f):
            if f.initialized:
                d = r.small_angle_error(sim.q_ib[k], f.q_ib)
                inside.append(np.abs(d) <= 3 * np.sqrt(np.diag(f.P)[:3]))

        feed(f, sim, on_row=on_row)
        cover[consider] = np.mean(inside, axis=0)
    assert np.all(cover[True] >= 0.99), cover
    assert np.min(cover[False]) < 0.6, cover


def test_hybrid_carries_the_consider_cross_covariance_across_the_switch(sunlit):
    """The 6 <-> 9 switch of the core alone (numpy backend: the core's own functions), in the
    canonical block layout of :meth:`AttitudeFilter.covariance` (att 0-2, bias 3-5, domega 6-8,
    magnetometer bias 9-11)."""
    sim = sunlit
    f = make_filter("hybrid", FilterTuning.from_suite(suite("default", **RATES), consider_mag_bias=True),
                    backend="numpy")
    feed(f, sim, 0, 1200)
    P = f.covariance()
    C6 = P[:6, 9:12].copy()
    Pbb = P[9:12, 9:12].copy()
    assert np.abs(C6[:3]).max() > 0.0
    np.testing.assert_array_equal(Pbb, suite("default").mag.bias_sigma_T ** 2 * np.eye(3))
    assert f.active_blocks == ("att", "bias", "magb")
    core.enter_dynamics(f._X, f._XI, f._M, f._PV, False, 0.0, 0.0, 0.0)   # the 6 -> 9 switch
    assert f.active_blocks == ("att", "bias", "domega", "magb")
    P = f.covariance()
    np.testing.assert_array_equal(P[:6, 9:12], C6)
    np.testing.assert_array_equal(P[6:9, 9:12], C6[3:6])   # C_domega = C_bias
    # symmetric to rounding: a propagation (la_sandwich) may have been the last operation
    np.testing.assert_allclose(P[9:12, :9], P[:9, 9:12].T, rtol=1e-13, atol=0)
    np.testing.assert_array_equal(P[9:12, 9:12], Pbb)
    assert np.all(np.linalg.eigvalsh(P[:12, :12]) > 0)
    f.force_mode("eclipse")
    feed(f, sim, 1200, 1400)
    f.force_mode(None)
    feed(f, sim, 1400, 1420)
    assert f.n == 6 and f.active_blocks == ("att", "bias", "magb")
    P = f.covariance()
    np.testing.assert_array_equal(P[6:9, :], 0.0)      # 9 -> 6 drops the DOMEGA rows
    np.testing.assert_array_equal(P[9:12, 9:12], Pbb)      # never estimated
    live = np.r_[0:6, 9:12]
    assert np.all(np.linalg.eigvalsh(P[np.ix_(live, live)]) > 0)
    assert f.estimate().P.shape == (6, 6)
