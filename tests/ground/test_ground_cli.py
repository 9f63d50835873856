"""`ads ground` as a process: streamed at over UDP loopback, killed with SIGKILL mid-stream; the
.tlog must hold, intact, every packet received before the last flush (at most 1 s before the kill)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from ground.receiver import packets_from_tlog
from ground.synth import synth_stream

from .conftest import free_udp_port


def _start_ground(args, tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log = open(tmp_path / "ground.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "ads", "ground", *args], stdout=log,
                            stderr=subprocess.STDOUT, env=env)
    return proc, log


def _wait_listening(tmp_path, proc, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if "listening on" in (tmp_path / "ground.log").read_text():
            return
        assert proc.poll() is None, (tmp_path / "ground.log").read_text()
        time.sleep(0.05)
    raise AssertionError("ads ground did not start")


@pytest.mark.slow
def test_sigkill_mid_stream_leaves_an_intact_tlog(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "pass.tlog"
    proc, log = _start_ground(["--link", f"udpin:127.0.0.1:{port}", "--tlog", str(tlog)], tmp_path)
    try:
        _wait_listening(tmp_path, proc)
        packets = [p.data for p in synth_stream(120.0, seed=5)]     # ~6100 packets
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rate_hz = 1000.0
        sent_at = []
        t0 = time.monotonic()
        for i, d in enumerate(packets):
            delay = t0 + i / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sock.sendto(d, ("127.0.0.1", port))
            sent_at.append(time.monotonic())
            if sent_at[-1] - t0 > 3.0:        # mid-stream: 3 s in
                break
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        sock.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    assert proc.returncode == -signal.SIGKILL
    n_sent = len(sent_at)
    # pymavlink's own reader (mavlogfile, what mavlogdump uses) parses the whole file: every
    # record whole, no bad data, no partial record at the end.
    back = list(packets_from_tlog(tlog))
    assert back, "nothing was flushed"
    assert all(p.kind.value == "ok" for p in back)
    size = tlog.stat().st_size
    assert size == sum(8 + len(p.raw) for p in back)
    # A prefix of what was sent, in order, nothing missing inside it.
    assert [p.raw for p in back] == packets[:len(back)]
    # Lost at most the last second: everything sent more than 1 s before the kill is there.
    sent_before = sum(1 for t in sent_at if t < t_kill - 1.0)
    print(f"sent {n_sent}, sent >1 s before the kill {sent_before}, in the tlog {len(back)}")
    assert len(back) >= sent_before, (len(back), sent_before, n_sent)
    assert len(back) <= n_sent
    # mavlogdump itself reads it (as the standard tool would).
    conn = mavutil.mavlink_connection(str(tlog))
    n = 0
    while conn.recv_msg() is not None:
        n += 1
    assert n == len(back)


@pytest.mark.slow
def test_cli_records_views_exports_and_alarms(tmp_path):
    port = free_udp_port()
    tlog, rrd, out = tmp_path / "p.tlog", tmp_path / "p.rrd", tmp_path / "p.parquet"
    alarms = os.path.join(os.path.dirname(__file__), "..", "..", "ground", "alarms.toml")
    proc, log = _start_ground(["--link", f"udpin:127.0.0.1:{port}", "--tlog", str(tlog), "--rrd",
                               str(rrd), "--alarms", alarms, "--export", str(out), "--duration", "6"],
                              tmp_path)
    try:
        _wait_listening(tmp_path, proc)
        from ground.synth import send_udp
        n = send_udp(("127.0.0.1", port), 60.0, speed=30.0, seed=2)   # 60 s pass in 2 s
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    text = (tmp_path / "ground.log").read_text()
    assert proc.returncode == 0, text
    assert f"received {n} packets (0 lost" in text
    # The synthetic eclipse drives the attitude 3-sigma past 10 deg: raised and cleared.
    assert "ALARM attitude_3sigma" in text and "clear attitude_3sigma" in text
    import pyarrow.parquet as pq
    table = pq.read_table(out)
    assert table.num_rows == 600 and "q_w" in table.column_names
    assert sum(1 for _ in packets_from_tlog(tlog)) == n
    assert rrd.stat().st_size > 0


@pytest.mark.slow
def test_served_stream_on_loopback_and_gone_after_sigkill(tmp_path):
    from .test_recorder_sinks import _dead_port, _listen_addresses

    port, grpc = free_udp_port(), _dead_port()
    proc, log = _start_ground(["--link", f"udpin:127.0.0.1:{port}", "--serve", f"127.0.0.1:{grpc}"],
                              tmp_path)
    try:
        _wait_listening(tmp_path, proc)
        assert _listen_addresses(grpc) == {"127.0.0.1"}
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    deadline = time.monotonic() + 5.0
    while _listen_addresses(grpc) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _listen_addresses(grpc) == set()     # the server died with the station
