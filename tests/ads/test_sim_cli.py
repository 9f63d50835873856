"""``ads simulate``: the log it writes follows the contract and says how it was made."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from ads.models.environment import OnboardReference
from ads.sensorlog import read_log
from ads.sim.scenarios import get_scenario
from ads.sim.truth import simulate


def _run(*args):
    return subprocess.run([sys.executable, "-m", "ads", "simulate", *args],
                          capture_output=True, text=True, timeout=300)


def test_simulate_writes_contract_log_with_truth_references_and_config(tmp_path):
    out = tmp_path / "p.csv"
    p = _run("--scenario", "paper-1000s", "--tau", "1e-6", "--seed", "3", "--duration", "400",
             "--grade", "low-cost", "--out", str(out))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "4000 rows" in p.stdout
    log = read_log(out)
    assert len(log) == 4000 and log.has_truth and log.has_reference
    assert log.meta["seed"] == "3" and log.meta["grade"] == "low-cost"
    assert log.meta["tau_Nm"] == "1e-06" and log.meta["scenario"] == "paper-1000s"
    assert "epoch" in log.meta and "orbit" in log.meta
    assert log.tau_B is None                          # no control torque in this scenario
    assert {"bias_x", "tau_d_x"} <= set(log.extra)
    # the same numbers as the API (12 significant digits in the file)
    r = simulate(get_scenario("paper-1000s", tau_Nm=1e-6, duration_s=400, grade="low-cost"), 3)
    np.testing.assert_allclose(log.q_ib, r.q_ib, rtol=0, atol=1e-11)
    np.testing.assert_allclose(log.gyro_B, r.gyro_B, rtol=1e-11, atol=1e-16)
    np.testing.assert_allclose(log.mag_B, r.mag_B, rtol=1e-11, equal_nan=True)
    np.testing.assert_array_equal(log.eclipse, r.eclipse.astype(float))
    assert np.isnan(log.sun_B[log.t >= 300]).all() and (log.eclipse[log.t >= 300] == 1).all()
    # a filter without the reference columns can rebuild them from the header
    ref = OnboardReference.from_meta(log.meta)
    sun_I, mag_I, _ = ref.at(log.t[::97])
    np.testing.assert_allclose(sun_I, log.sun_I[::97], atol=1e-10)
    np.testing.assert_allclose(mag_I, log.mag_I[::97], rtol=1e-9, atol=1e-15)


def test_simulate_orbit_pass_header_and_bad_arguments(tmp_path):
    out = tmp_path / "pass.csv"
    p = _run("--scenario", "pass", "--duration", "30", "--out", str(out), "--quiet")
    assert p.returncode == 0 and p.stdout == ""
    log = read_log(out)
    assert len(log) == 600 and log.meta["field"] == "igrf" and float(log.meta["epoch_shift_s"]) > 0
    ref = OnboardReference.from_meta(log.meta)
    sun_I, mag_I, ecl = ref.at(log.t[::50])
    np.testing.assert_allclose(mag_I, log.mag_I[::50], rtol=1e-9)
    np.testing.assert_array_equal(ecl.astype(float), log.eclipse[::50])
    p = _run("--scenario", "nowhere", "--out", str(tmp_path / "x.csv"))
    assert p.returncode == 2 and "unknown scenario 'nowhere'" in p.stdout


def test_simulate_with_a_tle(tmp_path):
    tle = tmp_path / "v.tle"
    tle.write_text("VANGUARD 1\n"
                   "1 00005U 58002B   00179.78495062  .00000023  00000-0  28098-4 0  4753\n"
                   "2 00005  34.2682 348.7242 1859667 331.7664  19.3264 10.82419157413667\n")
    out = tmp_path / "t.csv"
    p = _run("--scenario", "orbit", "--duration", "10", "--tle", str(tle),
             "--epoch", "2000-06-27T18:50:19.734Z", "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stdout + p.stderr
    log = read_log(out)
    assert log.meta["orbit"] == "tle" and log.meta["tle1"].startswith("1 00005U")
    ref = OnboardReference.from_meta(log.meta)
    # at the TLE's own epoch the spacecraft is at SGP4-VER's tsince = 0 position, 7160.7 km out
    r, _ = ref.env.orbit.rv(0.0)
    assert np.linalg.norm(r) == pytest.approx(7160.674e3, rel=1e-6)
    np.testing.assert_allclose(ref.at(log.t)[1], log.mag_I, rtol=1e-9)
    bad = tmp_path / "bad.tle"
    bad.write_text("nothing here\n")
    p = _run("--scenario", "orbit", "--tle", str(bad), "--out", str(tmp_path / "b.csv"))
    assert p.returncode == 2 and "no two-line element set" in p.stdout


def test_simulate_with_a_known_control_torque(tmp_path):
    out = tmp_path / "c.csv"
    p = _run("--scenario", "paper-1000s", "--duration", "20", "--disturbance", "none",
             "--control", "1e-6,0,-2e-6", "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stdout + p.stderr
    log = read_log(out)
    np.testing.assert_array_equal(log.tau_B, np.tile([1e-6, 0.0, -2e-6], (200, 1)))
    # the torque acted: Euler's equation with J and the known torque predicts the rate change
    J = np.array([0.003, 0.007, 0.008])
    w = log.omega_B
    wdot = (w[2:] - w[:-2]) / 0.2
    pred = (np.cross(-w[1:-1], J * w[1:-1]) + log.tau_B[1:-1]) / J
    np.testing.assert_allclose(wdot, pred, atol=1e-7)
    p = _run("--scenario", "paper-1000s", "--control", "1,2", "--out", str(tmp_path / "x.csv"))
    assert p.returncode == 2 and "three comma-separated" in p.stdout
