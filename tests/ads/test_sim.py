"""Truth simulator: batch = single = stream, physics checks, scenario rules."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from ads.config import GRADES
from ads.rotations import quat_from_rotvec, quat_mul, rotate, rotate_inverse
from ads.samples import Sample, SensorKind, TruthSample
from ads.sim.scenarios import SCENARIOS, get_scenario
from ads.sim.truth import sample_stream, simulate, simulate_batch

FIELDS = ("gyro_B", "mag_B", "sun_B", "q_ib", "omega_B", "bias_B", "tau_B")
SHORT = get_scenario("paper-1000s", duration_s=120.0, sun_lost_after_s=60.0)


def test_batch_and_single_run_agree():
    seeds = [3, 11, 2024]
    b = simulate_batch(SHORT, seeds)
    assert b.gyro_B.shape == (3, 1200, 3) and b.q_ib.shape == (3, 1200, 4)
    assert b.sun_I.shape == (3, 1200, 3)
    for i, s in enumerate(seeds):
        r = simulate(SHORT, s)
        for f in FIELDS:
            np.testing.assert_allclose(getattr(r, f), getattr(b, f)[i], rtol=0, atol=1e-9,
                                       equal_nan=True, err_msg=f)
        np.testing.assert_array_equal(np.isnan(r.sun_B), np.isnan(b.sun_B[i]))
    # different seeds give different runs; the same seed the same run
    assert not np.allclose(b.q_ib[0], b.q_ib[1])
    np.testing.assert_array_equal(simulate(SHORT, 3).gyro_B, b.gyro_B[0])
    # a SeedSequence is accepted and not consumed
    ss = np.random.SeedSequence(77)
    a1 = simulate(SHORT, ss).gyro_B
    a2 = simulate(SHORT, ss).gyro_B
    np.testing.assert_array_equal(a1, a2)


def test_sample_stream_matches_simulate_and_is_ordered():
    scn = get_scenario("pass", duration_s=12.0)
    r = simulate(scn, 5)
    items = list(sample_stream(scn, 5, chunk_s=5.0))
    ts = [it.t_s for it in items]
    assert ts == sorted(ts)
    truth = [it for it in items if isinstance(it, TruthSample)]
    gyro = [it for it in items if isinstance(it, Sample) and it.kind is SensorKind.GYRO]
    mag = [it for it in items if isinstance(it, Sample) and it.kind is SensorKind.MAG]
    sun = [it for it in items if isinstance(it, Sample) and it.kind is SensorKind.SUN]
    assert len(truth) == len(gyro) == 240 and len(mag) == 120
    assert len(sun) == 120 * 5 and {s.sensor_id for s in sun} == set(range(5))
    np.testing.assert_array_equal(np.array([g.value for g in gyro]), r.gyro_B)
    np.testing.assert_array_equal(np.array([m.value for m in mag]), r.mag_B[r.mag_row])
    np.testing.assert_array_equal(np.array([tr.q_ib for tr in truth]), r.q_ib)
    assert [g.seq for g in gyro] == list(range(240))
    head2 = [s for s in sun if s.sensor_id == 2]
    assert [s.seq for s in head2] == list(range(120))
    heads = np.array([s.value for s in sun]).reshape(120, 5, 3)
    np.testing.assert_array_equal(heads, r.sun_heads_B[r.sun_row])
    for s in sun:
        assert s.valid == bool(np.isfinite(s.value).all())
    # incremental: the first item comes without simulating the whole scenario
    long = get_scenario("pass", duration_s=86400.0)
    t0 = time.perf_counter()
    first = list(itertools.islice(sample_stream(long, 1), 50))
    assert time.perf_counter() - t0 < 10.0 and len(first) == 50


def test_paper_scenario_rates_and_sun_loss():
    r = simulate("paper-1000s", 1)
    assert r.t.shape == (10000,) and r.t[1] - r.t[0] == pytest.approx(0.1)
    assert r.mag_row.sum() == 1000 and np.isfinite(r.mag_B[r.mag_row]).all()
    assert np.isnan(r.mag_B[~r.mag_row]).all()
    before = (r.t < 300) & r.sun_row
    after = r.t >= 300
    assert np.isfinite(r.sun_B[before]).all()          # all six faces: always seen before 300 s
    assert np.isnan(r.sun_B[after]).all()
    assert not r.eclipse[r.t < 300].any() and r.eclipse[after].all()
    # the sinusoid: fixed body direction, amplitude tau, at 1.85e-4 Hz
    tau = r.tau_B
    u = tau / np.linalg.norm(tau, axis=1, keepdims=True)
    assert np.abs(np.abs(u @ u[5000]) - 1).max() < 1e-9
    assert np.linalg.norm(tau, axis=1).max() <= 5e-7 * (1 + 1e-12)
    r2 = simulate(get_scenario("paper-1000s", tau_Nm=1e-6), 1)
    np.testing.assert_allclose(r2.tau_B, 2 * r.tau_B, rtol=1e-12)


def test_measurements_are_consistent_with_truth_frames():
    r = simulate(get_scenario("paper-1000s", duration_s=300.0), 2)
    g = GRADES["default"]
    # gyro = omega + bias + white noise
    w = r.gyro_B - r.omega_B - r.bias_B
    assert w.std() == pytest.approx(g.gyro.white_sigma_rad_s(10.0), rel=0.05)
    # mag = C_bi mag_I + hard iron + noise
    m = r.mag_row
    resid = r.mag_B[m] - rotate_inverse(r.q_ib[m], r.mag_I[m]) - r.mag_bias_B
    assert resid.std() == pytest.approx(g.mag.noise_T, rel=0.1)
    # sun: the body vector rotated into ECI is the sun direction, within the sensor noise
    s = r.sun_row & np.isfinite(r.sun_B[:, 0])
    ang = np.arccos(np.clip(np.sum(rotate(r.q_ib[s], r.sun_B[s]) * r.sun_I[s], 1), -1, 1))
    assert np.degrees(ang).max() < 1.0
    # initial rate: 2 deg/s
    assert np.degrees(np.linalg.norm(r.omega_B[0])) == pytest.approx(2.0)


def test_torque_free_motion_conserves_momentum_and_energy():
    scn = get_scenario("paper-1000s", disturbance="none", duration_s=1000.0)
    r = simulate(scn, 9)
    J = np.array([0.003, 0.007, 0.008])
    H_I = rotate(r.q_ib, J * r.omega_B)
    T = 0.5 * np.sum(J * r.omega_B ** 2, axis=1)
    assert np.abs(H_I - H_I[0]).max() / np.linalg.norm(H_I[0]) < 1e-9
    assert np.abs(T / T[0] - 1).max() < 1e-9
    assert np.abs(np.linalg.norm(r.q_ib, axis=1) - 1).max() < 1e-12
    # the motion is not trivial (the rate vector moves in the body)
    assert np.abs(r.omega_B - r.omega_B[0]).max() > 1e-3


def test_kinematics_sign_spin_about_a_principal_axis():
    # A spin about body z (a principal axis) stays constant; q(t) = q0 (x) exp(omega t / 2).
    scn = get_scenario("paper-1000s", disturbance="none", duration_s=50.0)
    from ads.sim.truth import _Engine
    eng = _Engine(scn, [0])
    w = np.array([0.0, 0.0, 0.05])
    eng.y[4:, 0] = w
    q0 = eng.y[:4, 0].copy()
    c = eng.chunk(500)
    q_expect = quat_mul(q0, quat_from_rotvec(np.outer(c["t"], w)))
    np.testing.assert_allclose(c["q_ib"][0], q_expect, atol=1e-12)


def test_a_100_run_batch():
    """The study's batch shape (its speed: bench/bench_sim_io.py)."""
    b = simulate_batch("paper-1000s", list(range(100)))
    assert b.gyro_B.shape == (100, 10000, 3)
    assert np.isfinite(b.gyro_B).all()


def test_scenarios_overrides_and_errors():
    assert set(SCENARIOS) >= {"paper-1000s", "orbit", "pass"}
    s = get_scenario("orbit", duration_s=10, grade="low-cost", tau_Nm=None)
    assert s.duration_s == 10 and s.grade == "low-cost" and s.tau_Nm == 5e-7
    with pytest.raises(ValueError, match="unknown scenario"):
        get_scenario("nope")
    with pytest.raises(ValueError, match="unknown sensor grade"):
        get_scenario("orbit", grade="military")
    with pytest.raises(ValueError, match="integer multiple"):
        get_scenario("orbit", mag_hz=3.0)
    with pytest.raises(ValueError, match="unknown scenario field"):
        get_scenario("orbit", colour="red")
    m = get_scenario("paper-1000s").meta(seed=4)
    assert m["seed"] == "4" and m["grade"] == "default" and m["epoch"].startswith("2025-03-20T12:00")


def test_pass_starts_shortly_before_eclipse_and_orbit_has_physical_torques():
    scn = get_scenario("pass", duration_s=300.0)
    r = simulate(scn, 1)
    ecl = r.eclipse
    entry = r.t[np.argmax(ecl)]
    assert not ecl[0] and 110.0 < entry < 130.0      # lead 120 s
    assert np.isnan(r.sun_B[ecl]).all()
    assert scn.epoch_shift_s > 0
    # physical torques: magnitude of Table 3's order (1e-9 .. 1e-6 N m)
    tau = np.linalg.norm(r.tau_B, axis=1)
    assert 1e-9 < np.median(tau) < 1e-6
    # blind zone / FOV: some sunlit sun rows may have no head, all measured ones are unit
    lit_rows = r.sun_row & ~ecl
    assert np.isfinite(r.sun_B[lit_rows]).mean() > 0.5
    ok = np.isfinite(r.sun_B[:, 0])
    assert np.allclose(np.linalg.norm(r.sun_B[ok], axis=1), 1.0)


@pytest.mark.slow
def test_one_orbit_eclipse_fraction_and_blind_zones():
    r = simulate("orbit", 1, keep_heads=False)
    frac = r.eclipse.mean()
    print(f"orbit: {r.t.size} rows, eclipse fraction {frac:.3f}")
    assert 0.35 < frac < 0.41
    lit_rows = r.sun_row & ~r.eclipse
    blind = np.isnan(r.sun_B[lit_rows, 0]).mean()
    print(f"sunlit sun rows without any head: {blind:.3f}")
    assert blind < 0.5
