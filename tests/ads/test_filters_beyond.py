"""The estimation beyond the paper (docs/filters.md): dipole and magnetometer-bias states, gyro
FDIR, gyro-less mode. Jacobians against finite differences of the core's own propagation,
fault latencies on the truth simulator, consistency (NEES) against chi-square bounds."""

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from ads import rotations as r
from ads.config import suite
from ads.filters import FilterTuning, core, make_filter
from ads.filters.layout import (I_ACTIVE, I_N, STATE, X_BIAS, X_DIP, X_Q, X_WDY,
                                block_position)
from ads.sim.scenarios import get_scenario
from ads.sim.truth import simulate, simulate_batch
from ads.study.batched import resolve, tuning_for

RATES = dict(gyro=10, mag=1, sun=1)      # paper-1000s sensor rates


def step_all(f, sim, k, gyro=None, run=None):
    """Row ``k`` of a SimResult into ``f.step`` (the flight loop's entry)."""
    pick = (lambda a: a) if run is None else (lambda a: a[run])
    g = pick(sim.gyro_B)[k] if gyro is None else gyro
    S, SI = pick(sim.sun_B)[k], pick(sim.sun_I)[k]
    sun = bool(sim.sun_row[k]) and bool(np.all(np.isfinite(S)))
    mag = bool(sim.mag_row[k])
    return f.step(float(sim.t[k]), gyro_B=g, mag_B=pick(sim.mag_B)[k] if mag else None,
                  mag_I=pick(sim.mag_I)[k] if mag else None, sun_B=S if sun else None,
                  sun_I=SI if sun else None, sun_valid=sun or not sim.sun_row[k])


# --- the dipole's transition against finite differences -----------------------------------------
def _mcopy(M):
    """A deep copy of the numpy backend's matrices (its view cache rebuilt on the copy)."""
    Mc = copy.deepcopy(M)
    for key in [key for key in Mc[-1] if isinstance(key, int)]:
        del Mc[-1][key]
    return Mc


def test_dynamics_transition_with_dipole_states_is_the_finite_difference_of_the_propagation():
    """Phi of one dynamics step with the dipole states (F_wm, F_wa, Phi_am: the torque
    m x B_B's sensitivities) against central differences of the core's own nominal propagation:
    perturb the state by the error-state convention (ads.filters.layout.ERR), propagate both,
    read the propagated difference back. A sign error in any block is a 200 % error; the
    first-order discretisation leaves a few %."""
    sim = simulate(get_scenario("paper-1000s", duration_s=60.0), seed=3, keep_heads=False)
    f = make_filter("hybrid", FilterTuning.from_suite(suite("default", **RATES),
                                                      estimate_dipole=True), backend="numpy")
    for k in range(300):
        step_all(f, sim, k)
    X, XI, M, PV = f._X, f._XI, f._M, f._PV
    assert f.active_blocks == ("att", "bias", "domega", "dipole")
    X[STATE.slice("dipole_B")] = [0.05, -0.03, 0.02]          # A m^2
    X[STATE.slice("field_I")] = [2e-5, -3e-5, 1.5e-5]         # T
    X[STATE.slice("omega_dy_B")] = [0.02, -0.05, 0.03]        # rad/s
    n = int(XI[I_N])
    pd = block_position(int(XI[I_ACTIVE]), 4)
    assert (n, pd) == (12, 9)
    dt, tau = 0.05, (1e-6, -2e-6, 5e-7)

    def prop(Xc, Mc):
        core.prop_dyn(Xc, list(XI), Mc, PV, dt, *tau)

    def error(Xp, Xa):
        Xp, Xa = np.asarray(Xp, float), np.asarray(Xa, float)
        e = np.zeros(n)
        e[0:3] = r.small_angle_error(Xp[X_Q:X_Q + 4], Xa[X_Q:X_Q + 4])
        e[3:6] = Xp[X_BIAS:X_BIAS + 3] - Xa[X_BIAS:X_BIAS + 3]
        e[6:9] = Xa[X_WDY:X_WDY + 3] - Xp[X_WDY:X_WDY + 3]      # domega = est - true
        e[9:12] = Xp[X_DIP:X_DIP + 3] - Xa[X_DIP:X_DIP + 3]
        return e

    Xa, Ma = list(X), _mcopy(M)
    prop(Xa, Ma)
    Phi = np.array(Ma[core.M_PHI][:n, :n])
    scale = np.r_[[1e-4] * 3, [1e-6] * 3, [1e-5] * 3, [1e-3] * 3]
    J = np.zeros((n, n))
    for j in range(n):
        side = []
        for s in (1.0, -1.0):
            dx = np.zeros(n)
            dx[j] = s * scale[j]
            Xp = list(X)
            core.apply_correction(Xp, XI, M, dx)
            prop(Xp, _mcopy(M))
            side.append(error(Xp, Xa))
        J[:, j] = (side[0] - side[1]) / (2 * scale[j])
    blocks = {"att": slice(0, 3), "bias": slice(3, 6), "domega": slice(6, 9), "dipole": slice(9, 12)}
    for rn, rs in blocks.items():
        for cn, cs in blocks.items():
            ref = np.abs(J[rs, cs]).max()
            if ref == 0.0:
                assert np.abs(Phi[rs, cs]).max() < 1e-12, (rn, cn)
                continue
            assert np.abs(Phi[rs, cs] - J[rs, cs]).max() <= 0.05 * ref, (rn, cn, J[rs, cs],
                                                                       Phi[rs, cs])
    # the dipole's own blocks are there and not negligible
    assert np.abs(Phi[6:9, 9:12]).max() > 1e-5
    assert np.abs(Phi[0:3, 9:12]).max() > 1e-7


# --- gyro FDIR on a pass -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pass300():
    """300 s of the ``pass`` scenario (20 Hz gyro, physical torques): sun to 119.85 s, then
    eclipse."""
    return simulate(get_scenario("pass", duration_s=300.0), seed=5, keep_heads=False)


def fly(name, sim, inject=None, watch=()):
    """Step a study filter (kind or variant, the scenario's flight tuning) through ``sim`` with
    an optional gyro fault ``inject(k, g) -> g``. Returns (errors deg, first time each watched
    counter became non-zero, the filter)."""
    kind, tu = resolve(name, tuning_for({"name": "pass", "grade": "default"},
                                        consider_mag_bias=True))
    f = make_filter(kind, tu)
    err = np.full(sim.t.size, np.nan)
    first = {}
    for k in range(sim.t.size):
        g = sim.gyro_B[k].copy()
        step_all(f, sim, k, gyro=g if inject is None else inject(k, g))
        if f.initialized:
            err[k] = math.degrees(float(r.attitude_error_angle(sim.q_ib[k], f.q_ib)))
        for c in watch:
            if c not in first and f.counters[c] > 0:
                first[c] = float(sim.t[k])
    return err, first, f


T_FAULT = 180.0     # 60 s into the eclipse


def test_a_frozen_gyro_axis_is_isolated_within_half_a_second(pass300):
    sim = pass300
    kf = int(np.searchsorted(sim.t, T_FAULT))
    hold = {}

    def stuck(k, g):
        if k >= kf:
            g[1] = hold.setdefault("v", g[1])
        return g

    lat, peak = {}, {}
    for name in ("hybrid", "hybrid+fdir"):
        err, first, f = fly(name, sim, stuck, ("gyro_faults",))
        lat[name] = first["gyro_faults"] - sim.t[kf]
        peak[name] = np.nanmax(err[kf:])
        assert f.counters["gyro_faults"] == 1 and f.counters["resets"] == 0
    assert lat["hybrid+fdir"] <= 0.5 + 1e-9, lat
    assert lat["hybrid"] > 1.5, lat              # the stuck window without FDIR (2 s)
    assert peak["hybrid+fdir"] < 1.5, peak


def test_a_gyro_spike_is_replaced_by_the_model_and_leaves_the_estimate_alone(pass300):
    sim = pass300
    kf = int(np.searchsorted(sim.t, T_FAULT))

    def spike(k, g):
        if k == kf:
            g[0] += 0.5                          # rad/s, one sample
        return g

    clean, _, _ = fly("hybrid+fdir", sim)
    err, first, f = fly("hybrid+fdir", sim, spike, ("gyro_spikes",))
    assert first["gyro_spikes"] == pytest.approx(sim.t[kf])
    assert f.counters["gyro_spikes"] == 1
    assert np.nanmax(np.abs(err - clean)) < 0.01


def test_a_gyro_bias_jump_in_eclipse_is_relearnt_not_a_divergence(pass300):
    """0.5 deg/s step on one axis 60 s into the eclipse. Without FDIR the hybrid's eq. (7)
    refuses the gyro and the model runs away (the test shows it); with FDIR the jump is
    detected, the bias variance re-opened and the new bias learnt."""
    sim = pass300
    kf = int(np.searchsorted(sim.t, T_FAULT))

    def jump(k, g):
        if k >= kf:
            g[2] += math.radians(0.5)
        return g

    plain, _, _ = fly("hybrid", sim, jump)
    err, first, f = fly("hybrid+fdir", sim, jump, ("gyro_bias_jumps",))
    assert first["gyro_bias_jumps"] - sim.t[kf] <= 0.5
    assert f.counters["gyro_bias_jumps"] == 1 and f.counters["resets"] == 0
    assert np.nanmax(err[kf:]) < 1.5
    assert np.nanmax(plain[kf:]) > 10.0
    b_true = sim.bias_B[-1][2] + math.radians(0.5)
    assert abs(f.bias_B[2] - b_true) < math.radians(0.05)


def test_gyro_less_the_filter_runs_on_the_dynamics_and_the_magnetometer(pass300):
    """The whole gyro lost at eclipse entry (NaN from then on): the hybrid carries the attitude
    on Euler's equation and the magnetometer. Bound: the paper's 10 deg through 180 s of
    eclipse (docs/filters.md gives the figures)."""
    sim = pass300
    ke = int(np.argmax(sim.eclipse))

    def lost(k, g):
        return g * np.nan if k >= ke else g

    err, first, f = fly("hybrid+fdir", sim, lost, ("gyro_lost",))
    assert first["gyro_lost"] - sim.t[ke] <= 0.5 + 0.05 + 1e-9
    assert f.counters["gyro_lost"] == 1 and f.counters["dead_reckoned"] > 100
    assert np.all(np.isfinite(err[ke:]))
    assert np.nanmax(err[ke:]) < 10.0


# --- consistency of the new states ---------------------------------------------------------------
def _nees_runs(kind_tuning, sim, N, ks, dx_of, idx):
    """Mean NEES over ``N`` runs at rows ``ks``; ``idx``: the error's entries in the canonical
    layout of :meth:`AttitudeFilter.covariance`."""
    kind, tu = kind_tuning
    out = {k: [] for k in ks}
    for i in range(N):
        f = make_filter(kind, tu)
        for k in range(sim.t.size):
            step_all(f, sim, k, run=i)
            if k in out:
                dx = dx_of(f, i, k)
                P = f.covariance()[np.ix_(idx, idx)]
                out[k].append(float(dx @ np.linalg.solve(P, dx)))
    return {k: float(np.mean(v)) for k, v in out.items()}


def test_estimated_magnetometer_bias_nees_inside_the_95_percent_band():
    """[dtheta, dbias, dmagb] (9 dof), the magnetometer bias estimated (not considered), 40 runs
    in sunlight on the raw (biased) field: the truth is the filter's model, so the band holds."""
    N = 40
    sim = simulate_batch(get_scenario("paper-1000s", duration_s=200.0), list(range(300, 300 + N)))
    su = suite("default", **RATES)
    tu = FilterTuning.from_suite(su, consider_mag_bias=True, estimate_mag_bias=True,
                                 mag_sigma_T=su.mag.noise_T)
    f0 = make_filter("conventional", tu)
    assert "magb" in f0.active_blocks

    def dx_of(f, i, k):
        return np.concatenate([r.small_angle_error(sim.q_ib[i, k], f.q_ib),
                               sim.bias_B[i, k] - f.bias_B, sim.mag_bias_B[i] - f._xs("magb_B")])

    means = _nees_runs(("conventional", tu), sim, N, (1000, 1999), dx_of, np.r_[0:6, 9:12])
    lo, hi = stats.chi2.ppf([0.025, 0.975], 9 * N) / N
    for k, m in means.items():
        assert lo <= m <= hi, (k, m, (lo, hi), means)


@pytest.mark.parametrize("variant", ["hybrid+dipole", "hybrid+fdir"])
def test_rate_model_variants_nees_is_not_overconfident_through_an_eclipse(variant):
    """[dtheta, dbias] (6 dof) of the hybrid with dipole states, and with the FDIR (both run
    the rate model in the sun too), 20 runs of the physical-torque pass (gravity gradient, drag
    and solar pressure stay in Q_dy), in the sun and 150 s into the eclipse: not overconfident
    (below the upper 97.5 % bound), not grossly pessimistic. Measured: 6.03 / 4.71 and
    5.97 / 4.84 against [4.58, 7.61]."""
    N = 20
    sim = simulate_batch(get_scenario("pass", duration_s=270.0), list(range(400, 400 + N)))
    kind, tu = resolve(variant, tuning_for({"name": "pass", "grade": "default"},
                                           consider_mag_bias=False))
    su = suite("default")
    tu = replace(tu, mag_sigma_T=su.mag.noise_T)
    mag_clean = sim.mag_B - sim.mag_bias_B[:, None, :]

    class View:
        pass

    v = View()
    v.t, v.sun_row, v.mag_row, v.gyro_B, v.sun_B, v.sun_I, v.mag_I = (
        sim.t, sim.sun_row, sim.mag_row, sim.gyro_B, sim.sun_B, sim.sun_I, sim.mag_I)
    v.mag_B = mag_clean

    def dx_of(f, i, k):
        return np.concatenate([r.small_angle_error(sim.q_ib[i, k], f.q_ib),
                               sim.bias_B[i, k] - f.bias_B])

    means = _nees_runs((kind, tu), v, N, (2000, 5399), dx_of, np.arange(6))
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * N) / N
    for k, m in means.items():
        assert 0.5 * lo <= m <= hi, (k, m, (lo, hi), means)


# --- the stress scenario ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stress():
    return simulate(get_scenario("stress"), seed=5, keep_heads=False)


def test_the_stress_scenario_writes_each_fault_at_its_stated_time(stress):
    from ads.sim.stress import STRESS

    sim, t = stress, stress.t
    clean = simulate(get_scenario("pass"), seed=5, keep_heads=False)
    assert dict((n, (a, b)) for n, a, b in STRESS)["gyro-lost"] == (600.0, 660.0)
    lost = (t >= 600.0) & (t < 660.0)
    assert np.all(np.isnan(sim.gyro_B[lost])) and np.all(np.isfinite(clean.gyro_B[lost]))
    k = int(np.searchsorted(t, 400.0))
    assert sim.gyro_B[k, 0] - clean.gyro_B[k, 0] == pytest.approx(0.5)
    late = t >= 700.0
    np.testing.assert_allclose(sim.gyro_B[late, 2] - clean.gyro_B[late, 2], math.radians(0.5))
    stuck = (t >= 300.0) & (t < 360.0)
    assert np.ptp(sim.gyro_B[stuck, 1]) == 0.0
    np.testing.assert_array_equal(sim.q_ib, clean.q_ib)          # the truth is untouched


@pytest.mark.parametrize("name, bound_deg", [("hybrid+fdir", 3.0), ("hybrid+all", 1.5)])
def test_through_the_stress_scenario_the_error_stays_bounded_and_every_fault_is_counted(
        stress, name, bound_deg):
    """Every fault of ads.sim.stress.STRESS in one pass. The paper's hybrid alone loses the
    attitude at the bias jump (measured: 180 deg, 51 resets; asserted below); with the FDIR
    the error stays under ``bound_deg`` (measured 2.27 and 0.96 deg, seed 5)."""
    sim = stress
    kind, tu = resolve(name, tuning_for({"name": "stress", "grade": "default"},
                                        consider_mag_bias=True))
    f = make_filter(kind, tu)
    err = np.full(sim.t.size, np.nan)
    for k in range(sim.t.size):
        step_all(f, sim, k)
        if f.initialized:
            err[k] = math.degrees(float(r.attitude_error_angle(sim.q_ib[k], f.q_ib)))
    c = f.counters
    assert np.nanmax(err[int(np.searchsorted(sim.t, 10.0)):]) < bound_deg
    assert c["resets"] == 0
    assert c["gyro_faults"] == 1 and c["gyro_bias_jumps"] == 1 and c["gyro_lost"] == 1
    assert c["gyro_spikes"] >= 1 and c["dead_reckoned"] > 0
    assert c["rejected"]["sun"] + c["sun_inconsistent"] >= 1        # the wrong sun vector
    assert c["invalid"]["mag"] > 0 and c["invalid"]["gyro"] > 0


def test_the_paper_hybrid_alone_does_not_survive_the_stress_scenario(stress):
    """The reason for the FDIR (the counterpart of the test above)."""
    sim = stress
    f = make_filter("hybrid", tuning_for({"name": "stress", "grade": "default"},
                                         consider_mag_bias=True))
    worst = 0.0
    for k in range(sim.t.size):
        step_all(f, sim, k)
        if f.initialized and sim.t[k] > 450.0:
            worst = max(worst, math.degrees(float(r.attitude_error_angle(sim.q_ib[k], f.q_ib))))
    assert worst > 10.0


# --- adaptive noise ------------------------------------------------------------------------------
def _specs_times(tu, f):
    return replace(tu, sun_sigma_rad=tu.sun_sigma_rad * f, mag_sigma_T=tu.mag_sigma_T * f,
                   gyro_arw_rad_sqrt_s=tu.gyro_arw_rad_sqrt_s * f,
                   gyro_dyn_sigma_rad_s=tu.gyro_dyn_sigma_rad_s * f)


@pytest.mark.parametrize("factor", [1 / 3, 3.0])
def test_adaptive_noise_finds_the_sensors_noise_from_specs_3x_off(pass300, factor):
    """Specs 3x too small and 3x too large for every sensor: the adaptive filter's noise levels
    come back to those of the right specs (the simulator's noise: the right specs' own estimate
    is the reference, since two sun heads seeing the sun at once average their noise), and the
    attitude error through the eclipse is within 15 % of the filter with the right specs."""
    sim = pass300
    base = tuning_for({"name": "pass", "grade": "default"}, consider_mag_bias=True)
    res = {}
    for name, tu in (("right", base), ("right+adaptive", replace(base, adaptive=True)),
                     ("off", _specs_times(base, factor)),
                     ("off+adaptive", replace(_specs_times(base, factor), adaptive=True))):
        f = make_filter("hybrid", tu)
        err = np.full(sim.t.size, np.nan)
        for k in range(sim.t.size):
            step_all(f, sim, k)
            if f.initialized:
                err[k] = math.degrees(float(r.attitude_error_angle(sim.q_ib[k], f.q_ib)))
        ecl = np.asarray(sim.eclipse, bool)
        res[name] = (np.nanmax(err[ecl]), f.noise_scale * (factor if "off" in name else 1.0))
    truth_scale = res["right+adaptive"][1]
    np.testing.assert_allclose(truth_scale[1:], 1.0, atol=0.1)     # magnetometer, gyro
    assert 0.7 < truth_scale[0] <= 1.05                              # sun heads averaged
    np.testing.assert_allclose(res["off+adaptive"][1], truth_scale, rtol=0.05)
    assert res["off+adaptive"][0] <= 1.15 * res["right"][0], res


def test_adaptive_noise_is_pessimistic_until_measured_whatever_the_specs(pass300):
    """Until a sensor's level is measured the adaptive filter fuses it at the bound (100x the
    configured variance); until 20 second differences are in, at the 95 % upper confidence
    bound of their mean, which depends on the data alone, not on the configured spec: the
    sigma in use is the same from specs 3x too small, right and 3x too large, and above the
    level the filter settles on; from 20 on it is the mean itself. (Fused at the configured
    level while it learnt, a filter started on specs / 3 was overconfident for a minute:
    tests/ads/test_adaptive_nees.py.)"""
    sim = pass300
    base = tuning_for({"name": "pass", "grade": "default"}, consider_mag_bias=True)
    sigma, final = {}, {}
    for factor in (1 / 3, 1.0, 3.0):
        f = make_filter("hybrid", replace(_specs_times(base, factor), adaptive=True))
        sigma[factor] = []
        for k in range(sim.t.size):
            step_all(f, sim, k)
            if sim.sun_row[k] and len(sigma[factor]) < 30:
                sigma[factor].append(f.noise_scale[0] * factor)   # over the right spec
        final[factor] = f.noise_scale[0] * factor
    s = np.array(sigma[1.0])
    assert s[0] == s[1] == pytest.approx(10.0)        # no difference yet: sqrt(bound)
    for factor in (1 / 3, 3.0):                        # the data's level, not the spec's
        np.testing.assert_allclose(sigma[factor][3:], s[3:], rtol=1e-9)
        assert final[factor] == pytest.approx(final[1.0], rel=0.05)
    # samples 3-21 carry 1-19 differences: the upper bound, above the settled level; from the
    # 22nd sample (20 differences) on, the mean
    assert np.all(s[2:21] > final[1.0]), (s, final[1.0])
    assert s[21] < s[20] and abs(s[21] / final[1.0] - 1.0) < 0.15


def test_gyro_less_through_a_whole_eclipse_with_the_dipole_states_under_2_deg():
    """The issue's goal: the gyro lost at eclipse entry of the 900 s pass (780 s of eclipse,
    default grade, physical torques): with the dipole and magnetometer-bias states (learnt in
    the 120 s of sun) and their Q_dy the attitude stays under 2 deg (measured 1.26 deg, seed
    5)."""
    sim = simulate(get_scenario("pass"), seed=5, keep_heads=False)
    ke = int(np.argmax(sim.eclipse))
    err, first, f = fly("hybrid+all", sim, lambda k, g: g * np.nan if k >= ke else g,
                        ("gyro_lost",))
    assert f.counters["gyro_lost"] == 1 and f.counters["resets"] == 0
    assert f.tuning.q_dy_rad2_s3 == pytest.approx(1e-10)
    assert np.nanmax(err[ke:]) < 2.0
