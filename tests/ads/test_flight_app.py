"""The composition root: configuration -> drivers' layout, CAN ids checked against the DBC,
clear errors from ``ads fly`` for bad configuration and ports that cannot be opened."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from ads.flight import config as fc
from ads.flight.app import check_can_ids, filter_tuning, sensor_layout
from drivers.base import SensorLayout


def test_layout_of_the_example_matches_the_simulated_heads():
    ours = sensor_layout(fc.load())
    sim = SensorLayout.from_scenario("orbit")
    assert [s.key for s in ours.sensors] == [s.key for s in sim.sensors]
    for a, b in zip(ours.sensors, sim.sensors):
        assert a.rate_hz == b.rate_hz
        np.testing.assert_allclose(a.R_BS, b.R_BS, atol=1e-12)
        assert a.range_si == pytest.approx(b.range_si)


def test_mounting_quaternion_becomes_the_rotation():
    q = [float(np.cos(np.pi / 4)), 0.0, 0.0, float(np.sin(np.pi / 4))]   # 90 deg about z
    cfg = fc.load(overrides=[f"sensors.mag.q_bs={q!r}"])
    R = np.asarray(sensor_layout(cfg).sensors[1].R_BS)
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)


def test_can_ids_must_match_the_dbc():
    check_can_ids(fc.load())
    with pytest.raises(fc.ConfigError, match=r"\[sensors.mag\] can_id = 273 \(0x111\) but "
                                             r"drivers/sensors.dbc puts it at 272"):
        check_can_ids(fc.load(overrides=["sensors.mag.can_id=273"]))


def test_filter_tuning_from_the_configured_noise():
    cfg = fc.load(overrides=["filter.q_dy_rad2_s3=1e-6", "sensors.mag.bias_sigma_T=0.0"])
    t = filter_tuning(cfg)
    assert t.q_dy_rad2_s3 == 1e-6 and t.mag_sigma_T == cfg.sensors.mag.noise_T
    assert t.gyro_dyn_sigma_rad_s == pytest.approx(cfg.sensors.gyro.arw_rad_sqrt_s * np.sqrt(20.0))


@pytest.mark.parametrize("args,message", [
    (["--set", "link.sysid=0"], "[link] sysid = 0 out of range"),
    (["--set", "can.interface=virtual", "--set", "can.channel=t1", "--set",
      "serial.port=/dev/nonexistent-tty"], "[serial] port = '/dev/nonexistent-tty': cannot open"),
    (["--set", "link.signing_key_file=/nonexistent/key"], "signing key file /nonexistent/key"),
])
def test_ads_fly_reports_configuration_errors(tmp_path, args, message):
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--log-dir", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert not any(p.is_dir() for p in tmp_path.iterdir()), "no empty raw-log session left"
