"""The Allan deviation and its IEEE Std 952 fit: synthetic gyros of known noise, allantools as the
independent reference of the estimator, and `ads tune allan` end to end (CSV and raw-log dir)."""

import json
import math

import numpy as np
import pytest

from ads.allan import FLOOR_FACTOR, fit_ieee952, overlapping_adev
from ads.cli import main

FS = 50.0
T = 4 * 3600.0
N_TRUE = 3e-4      # rad/sqrt(s)
K_TRUE = 2e-4      # rad/s^1.5


def synthetic(seed, n=int(T * FS), fs=FS, N=N_TRUE, K=K_TRUE):
    """White rate noise of ARW N plus a bias random walk of RRW K, three axes, and a bias."""
    rng = np.random.default_rng(seed)
    white = N * math.sqrt(fs) * rng.standard_normal((n, 3))
    walk = np.cumsum(K / math.sqrt(fs) * rng.standard_normal((n, 3)), axis=0)
    return white + walk + np.array([1e-3, -2e-3, 5e-4])


@pytest.fixture(scope="module")
def recording():
    return synthetic(11)


def test_recovers_known_coefficients_within_10_percent(recording):
    tau, adev, clusters = overlapping_adev(recording, FS)
    for axis in range(3):
        f = fit_ieee952(tau, adev[:, axis], clusters, T)
        assert f.arw_rad_sqrt_s == pytest.approx(N_TRUE, rel=0.10)
        assert f.rrw_rad_s_sqrt_s == pytest.approx(K_TRUE, rel=0.10)
        assert not f.rrw_from_floor
        # the floor: where white noise and the walk cross, sigma^2 = 2 N K / sqrt(3)
        floor = math.sqrt(2 * N_TRUE * K_TRUE / math.sqrt(3))
        assert f.bias_instability_rad_s * FLOOR_FACTOR == pytest.approx(floor, rel=0.10)


def test_overlapping_adev_equals_allantools(recording):
    allantools = pytest.importorskip("allantools")
    tau, adev, clusters = overlapping_adev(recording, FS)
    for axis in range(3):
        t2, a2, _, n2 = allantools.oadev(recording[:, axis], rate=FS, data_type="freq", taus=tau)
        assert np.array_equal(np.round(t2 * FS), np.round(tau[: t2.size] * FS))
        np.testing.assert_allclose(adev[: t2.size, axis], a2, rtol=1e-9)
        # and the fit on allantools' curve gives the same coefficients
        ours = fit_ieee952(tau, adev[:, axis], clusters, T)
        theirs = fit_ieee952(t2, a2, n2, T)
        assert theirs.arw_rad_sqrt_s == pytest.approx(ours.arw_rad_sqrt_s, rel=1e-3)
        assert theirs.rrw_rad_s_sqrt_s == pytest.approx(ours.rrw_rad_s_sqrt_s, rel=1e-2)
        assert theirs.bias_instability_rad_s == pytest.approx(ours.bias_instability_rad_s, rel=1e-6)


def test_white_noise_only_reads_arw_and_derives_rrw_from_the_floor():
    y = synthetic(3, n=int(600 * FS), K=0.0)
    tau, adev, clusters = overlapping_adev(y, FS)
    f = fit_ieee952(tau, adev[:, 0], clusters, 600.0)
    assert f.arw_rad_sqrt_s == pytest.approx(N_TRUE, rel=0.05)
    # white noise only: the curve falls to the end, so the floor is at the longest tau
    assert f.floor_tau_s == tau[np.argmin(adev[:, 0])]
    if f.rrw_from_floor:
        assert f.rrw_rad_s_sqrt_s == pytest.approx(
            f.bias_instability_rad_s * math.sqrt(3 / 1000.0))


def _write_csv(path, y, fs=FS):
    t = np.arange(y.shape[0]) / fs
    np.savetxt(path, np.column_stack([t, y]), fmt="%.10g", delimiter=",",
               header="t,gyro_x,gyro_y,gyro_z", comments="")


def test_cli_prints_paste_ready_toml_and_writes_the_png(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    y = synthetic(5, n=int(1800 * FS))
    _write_csv(tmp_path / "bench.csv", y)
    png = tmp_path / "allan.png"
    assert main(["tune", "allan", str(tmp_path / "bench.csv"), "--png", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert out["rate_hz"] == pytest.approx(FS)
    assert set(out["axes"]) == {"x", "y", "z"}
    # the printed lines are a [sensors.gyro] table the configuration loader accepts
    from ads.flight import config as fc

    table = fc.tomllib.loads(out["toml"])
    base = fc.tomllib.loads(fc.example_path().read_text())
    base["sensors"]["gyro"].update(table["sensors"]["gyro"])
    cfg = fc.from_dict(base)
    worst = max(a["arw_rad_sqrt_s"] for a in out["axes"].values())
    assert cfg.sensors.gyro.arw_rad_sqrt_s == pytest.approx(worst, rel=1e-4)
    assert cfg.sensors.gyro.arw_rad_sqrt_s == pytest.approx(N_TRUE, rel=0.10)
    assert cfg.sensors.gyro.rate_hz == fc.from_dict(fc.tomllib.loads(
        fc.example_path().read_text())).sensors.gyro.rate_hz      # the flight rate is kept


def test_cli_reads_a_raw_log_session_and_refuses_a_gap(tmp_path, capsys):
    """A raw-log session (samples_NNNN.csv: one row per sample of any sensor) gives the gyro
    rows; a gap in the recording is an error naming the time."""
    y = synthetic(6, n=int(300 * FS)).tolist()
    t = (np.arange(len(y)) / FS).tolist()
    sess = tmp_path / "session"
    sess.mkdir()
    cols = "t,gyro_x,gyro_y,gyro_z,mag_x,mag_y,mag_z,sun_x,sun_y,sun_z,kind,sensor_id,valid,seq"
    half = len(y) // 2
    for i, (a, b) in enumerate(((0, half), (half, len(y)))):
        with open(sess / f"samples_{i:04d}.csv", "w") as f:
            f.write(cols + "\n")
            for k in range(a, b):
                f.write(f"{t[k]!r},{y[k][0]!r},{y[k][1]!r},{y[k][2]!r},,,,,,,gyro,0,1,{k}\n")
                if k % 5 == 0:
                    f.write(f"{t[k]!r},,,,2e-5,1e-5,-3e-5,,,,mag,0,1,{k // 5}\n")
    assert main(["tune", "allan", str(sess), "--png", "none", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples"] == len(y)
    assert out["axes"]["x"]["arw_rad_sqrt_s"] == pytest.approx(N_TRUE, rel=0.10)

    tg = np.arange(len(y)) / FS
    tg[1000:] += 0.2                      # 0.2 s without samples after t = 19.98 s
    np.savetxt(tmp_path / "gap.csv", np.column_stack([tg, np.asarray(y)]), fmt="%.10g",
               delimiter=",", header="t,gyro_x,gyro_y,gyro_z", comments="")
    assert main(["tune", "allan", str(tmp_path / "gap.csv"), "--png", "none"]) == 2
    assert "a gap of 0.22 s after t = 19.98 s" in capsys.readouterr().err
