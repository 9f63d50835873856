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
    (["--set", "link.url=garbage"], "[link] url = 'garbage': not a link"),
    (["--set", "link.url=udpout:127.0.0.1:99999"], "[link] url = 'udpout:127.0.0.1:99999': port "
                                                   "'99999' out of range (1..65535)"),
    (["--set", "loop.read_timeout_s=1e9"], "[loop] read_timeout_s = 1000000000.0 out of range (<= 1.0)"),
    (["--set", "loop.wall_watchdog_s=1e9"], "[loop] wall_watchdog_s = 1000000000.0 out of range"),
    (["--set", "link.allow_unsigned_commands=true", "--set", "link.signing_key_file=/x/key"],
     "[link] allow_unsigned_commands = true with a signing_key_file"),
    (["--idle-exit", "nan"], "--idle-exit: must be a positive number of seconds"),
])
def test_ads_fly_reports_configuration_errors(tmp_path, args, message):
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--log-dir", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert not any(p.is_dir() for p in tmp_path.iterdir()), "no empty raw-log session left"


def _one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "no signing_key_file" not in ln]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], r.stderr


def test_ads_fly_log_dir_that_cannot_be_made_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--set", "log.dir=/proc/nope",
                        "--set", "can.spec=can:virtual:logdir", "--set", "serial.port=/dev/null"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    _one_line_error(r, "/proc/nope")


def test_ads_fly_non_utf8_config_is_one_line_naming_file_and_line(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(b"# flight\n[link]\nurl = \"udpout:127.0.0.1:14550\xff\xfe\"\n")
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    _one_line_error(r, f"{cfg}:3: not UTF-8 text (byte 0xff")


# ---- signals and --idle-exit on a real `ads fly` (virtual CAN, a serial pty, UDP loopback) ----


@pytest.fixture
def quiet_fly(tmp_path):
    """``ads fly`` on transports that open but never deliver a sample (a python-can virtual bus
    nobody writes to, one end of a pseudo-terminal pair nobody writes to), its HEARTBEATs on a
    UDP socket of the test: start(*args) -> (Popen, socket)."""
    import socket

    from drivers.ptylink import PtyLink

    pty = PtyLink()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    procs = []

    def start(*args):
        port = sock.getsockname()[1]
        proc = subprocess.Popen(
            [sys.executable, "-m", "ads", "fly", "--set", "can.spec=can:virtual:quiet",
             "--set", f"serial.port={pty.paths[1]}", "--set", f"link.url=udpout:127.0.0.1:{port}",
             "--log-dir", str(tmp_path / "raw"), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        procs.append(proc)
        return proc, sock

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    sock.close()
    pty.close()


def _wait_heartbeat(proc, sock, timeout=180.0):
    """Block until the flight loop's first datagram (it is in its loop then)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1]
        try:
            sock.recv(4096)
            return
        except OSError:
            continue
    raise AssertionError("no telemetry from ads fly")


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_ads_fly_stops_on_a_signal_with_the_longest_read_timeout(quiet_fly, sig):
    """read_timeout_s at its upper bound (1 s): a signal still stops the loop, exit 0."""
    import signal

    proc, sock = quiet_fly("--set", "loop.read_timeout_s=1.0")
    _wait_heartbeat(proc, sock)
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "steps" in err


def test_ads_fly_idle_exit_fires_when_no_sample_ever_arrives(quiet_fly):
    """--idle-exit counts from the start of the loop while no sample has arrived: it stops,
    says so, and exits 1 (nothing was flown)."""
    proc, sock = quiet_fly("--idle-exit", "2")
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 1, err
    assert "nothing flown: no filter step, no usable sensor data in 2 s" in err and "Traceback" not in err


def test_ads_fly_start_timeout_sets_the_first_wait_apart(quiet_fly):
    import time

    proc, sock = quiet_fly("--idle-exit", "1", "--start-timeout", "6")
    _wait_heartbeat(proc, sock)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 1 and "nothing flown: no filter step, no usable sensor data in 6 s" in err, err
    assert time.monotonic() - t0 > 3.0       # not stopped at the 1 s idle exit


def test_ads_fly_help_says_what_idle_exit_counts_from():
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--help"], capture_output=True,
                       text=True, timeout=60)
    text = " ".join(r.stdout.split())
    assert "counted from the last sample, or from the start of the loop while no sample has " \
           "arrived" in text
