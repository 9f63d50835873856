"""Hostile and broken input at the ground, made again over real UDP on 127.0.0.1 and with real
files: an absurd time field, datagrams that end inside a frame, unsigned frames on a signed
link, a full disk, damaged and foreign tlogs. Each test asserts what the ground does now: keeps
running, records every real packet, counts and reports the bad input, exits non-zero where the
result cannot be trusted."""

from __future__ import annotations

import hashlib
import os
import random
import socket
import struct
import subprocess
import sys
import time
from collections import Counter

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from ads.telemetry import codec
from ads.telemetry.signing import signing_timestamp
from ground.app import Pipeline
from ground.receiver import PacketKind, Receiver, packets_from_tlog
from ground.recorder import TlogWriter
from ground.synth import synth_stream
from ground.view import TelemetryView
from replay.player import replay_tlog

from .conftest import UdpSender, free_udp_port, run_receiver

KEY = bytes(range(32))
U64_MAX = 2 ** 64 - 1


def sensor_status_frame(time_usec: int, sysid: int = 1, seq: int = 0) -> bytes:
    mav = codec.new_mav(None, sysid=sysid, compid=1)
    mav.seq = seq
    m = mav.ads_sensor_status_encode(time_usec, 0.1, 1, 0, 0, 0, 0, 0, 0,
                                     codec.mavlink.ADS_SENSOR_KIND_GYRO, 0,
                                     codec.mavlink.ADS_SENSOR_HEALTH_OK, 0)
    return bytes(m.pack(mav))


def rrd_rows(path) -> Counter:
    rows = Counter()
    for ch in RrdReader(str(path)).stream():
        if not ch.is_static:
            rows[ch.entity_path] += ch.num_rows
    return rows


def tlog_raws(path) -> list[bytes]:
    return [p.raw for p in packets_from_tlog(path)]


def receive(port, datagrams, tmp_path, *, n_ok, key=None, rrd=False, rate_hz=3000.0):
    """Send ``datagrams`` over UDP to a Receiver + Pipeline (tlog, optional .rrd view); poll
    until ``n_ok`` packets decoded (or 60 s), then a short drain."""
    rec = None
    view = None
    if rrd:
        rec = rr.RecordingStream("cubesat-ads-test")
        rec.save(str(tmp_path / "pass.rrd"))
        view = TelemetryView(rec)
    receiver = Receiver(f"udpin:127.0.0.1:{port}", key=key)
    pipe = Pipeline(recorder=TlogWriter(tmp_path / "pass.tlog"), view=view)
    sender = UdpSender(port, datagrams, rate_hz=rate_hz)
    sender.start()
    try:
        try:
            run_receiver(receiver, pipe, until=lambda: pipe.stats.received >= n_ok,
                         timeout_s=60.0)
        except AssertionError:
            pass                     # the assertions below say what was missing
        sender.join()
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            packets, _ = receiver.poll(0.05)
            for p in packets:
                pipe.handle_packet(p)
    finally:
        pipe.close()
        receiver.close()
        if rec is not None:
            rec.flush()
            rec.disconnect()
    return pipe


# -- item 1: an absurd time field ------------------------------------------------------------
def test_time_usec_2_64_minus_1_is_refused_counted_and_the_real_stream_recorded_and_shown(tmp_path):
    port = free_udp_port()
    real = list(synth_stream(12.0, seed=4))
    datagrams = [p.data for p in real]
    # two ADS_SENSOR_STATUS with time_usec = 2^64-1 (as an attacker sent them), early on
    bad = [sensor_status_frame(U64_MAX, sysid=9, seq=0), sensor_status_frame(U64_MAX, sysid=9, seq=1)]
    datagrams[40:40] = bad
    pipe = receive(port, datagrams, tmp_path, n_ok=len(real) + 2, rrd=True)
    # every frame that arrived is in the tlog (it keeps what came, the bad two included)
    assert tlog_raws(tmp_path / "pass.tlog") == datagrams
    # the view holds every real sensor row: a row with an absurd time in a chunk makes Rerun
    # refuse the whole chunk ("Time columns had nulls"), the real rows with it
    n_gyro = sum(1 for p in real if p.name == "ADS_SENSOR_STATUS") // 7
    rows = rrd_rows(tmp_path / "pass.rrd")
    assert rows["/sensors/gyro0/age_s"] == n_gyro
    assert rows["/attitude/q"] == sum(1 for p in real if p.name == "ADS_ESTIMATE")
    # the two are refused where they enter, counted, and never reach the view
    assert pipe.refused == {"ADS_SENSOR_STATUS.time": 2}
    assert pipe.stats.snapshot(pipe.stats.last_recv_s).refused == 2


def _tlog_of(tmp_path, name, duration_s=30.0, seed=3):
    t0 = 1_800_000_000.0
    path = tmp_path / name
    with TlogWriter(path) as w:
        for i, p in enumerate(synth_stream(duration_s, seed=seed)):
            w.write(p.data, t0 + i * 0.01)
    return path


def test_replay_of_a_tlog_with_bit_flips_keeps_times_in_the_pass(tmp_path):
    good = _tlog_of(tmp_path, "good.tlog")
    data = bytearray(good.read_bytes())
    t_first = t_last = None
    for p in packets_from_tlog(good):
        t_first = p.recv_time_s if t_first is None else t_first
        t_last = p.recv_time_s
    # bit 62 of the timestamp of records 100 and 900 (years away), then 200 random flips
    offsets, off = [], 0
    for raw in tlog_raws(good):
        offsets.append(off)
        off += 8 + len(raw)
    for k in (100, 900):
        data[offsets[k]] ^= 0x40
    rng = random.Random(7)
    for _ in range(200):
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    flips = tmp_path / "flips.tlog"
    flips.write_bytes(bytes(data))
    from ground.receiver import TlogReader

    reader = TlogReader(flips)
    times = [p.recv_time_s for p in reader]
    assert reader.bad_times >= 2
    assert all(t_first - 1.0 <= t <= t_last + 1.0 for t in times)
    r = replay_tlog(flips, rrd=tmp_path / "flips.rrd", speed=1000.0)
    assert r.ok and r.received > 0.8 * len(offsets)
    assert r.bad["bad_time"] >= 2 and r.bad["crc"] > 0
    assert t_first - 1.0 <= r.t_first_s <= r.t_last_s <= t_last + 1.0
    rows = rrd_rows(tmp_path / "flips.rrd")
    assert rows["/attitude/q"] >= 0.8 * 300


def _ads(*args, timeout=120):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "ads", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_ads_replay_on_random_bytes_and_on_an_rrd_says_so_in_one_line_and_exits_non_zero(tmp_path):
    rnd = tmp_path / "random.tlog"
    rnd.write_bytes(random.Random(1).randbytes(200_000))
    r = _ads("replay", str(rnd), "--rrd", str(tmp_path / "r.rrd"))
    assert r.returncode == 1, r.stderr
    assert "no MAVLink packet decoded" in r.stderr and "Traceback" not in r.stderr
    good = _tlog_of(tmp_path, "good.tlog", duration_s=5.0)
    rrd = tmp_path / "good.rrd"
    assert replay_tlog(good, rrd=rrd).ok
    r = _ads("replay", str(rrd), "--rrd", str(tmp_path / "x.rrd"))
    assert r.returncode == 2
    assert r.stderr.strip() == f"ads replay: {rrd} is a Rerun recording (.rrd), not a MAVLink .tlog"


# -- item 2: one datagram's bytes swallow the next -------------------------------------------
@pytest.mark.parametrize("signed", [False, True], ids=["plain", "key"])
def test_header_only_datagrams_do_not_swallow_the_real_stream(tmp_path, signed):
    port = free_udp_port()
    key = KEY if signed else None
    real = [p.data for p in synth_stream(5.0, seed=6, key=key)]
    header_only = bytes([0xFD, 0xFF, 0x00, 0x00, 0x00, 0x01, 0x01, 0x00, 0x00, 0x00])
    datagrams = []
    for i, d in enumerate(real):       # two header-only datagrams before every real packet
        datagrams += [header_only, header_only, d]
    pipe = receive(port, datagrams, tmp_path, n_ok=len(real), key=key)
    assert tlog_raws(tmp_path / "pass.tlog") == real          # every real packet, nothing else
    c = pipe.stats.counts
    assert c[PacketKind.OK] == len(real)
    assert c[PacketKind.JUNK] == 2 * len(real)                # each header counted on its own
    assert c[PacketKind.UNKNOWN] == c[PacketKind.CRC] == 0


def test_a_truncated_frame_then_a_whole_one_in_separate_datagrams(tmp_path):
    port = free_udp_port()
    real = [p.data for p in synth_stream(3.0, seed=2)]
    datagrams = []
    for d in real:
        datagrams += [d[: len(d) // 2], d]                   # the first half, then the frame
    pipe = receive(port, datagrams, tmp_path, n_ok=len(real))
    assert tlog_raws(tmp_path / "pass.tlog") == real
    assert pipe.stats.counts[PacketKind.JUNK] == len(real)


# -- item 3: unsigned packets on a signed link -----------------------------------------------
def _unknown_frame(base: bytes, msgid: int = 46999) -> bytearray:
    b = bytearray(base)
    b[7], b[8], b[9] = msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16
    return b


def _signed_unknown(key: bytes, seq: int, ts: int, sysid: int = 5) -> bytes:
    mav = codec.new_mav(None, sysid=sysid, compid=1)
    hb = bytes(codec.heartbeat_message(mav, "sun").pack(mav))     # unsigned MAVLink 2 frame
    b = _unknown_frame(hb)
    b[2] |= 0x01                                                 # signed
    b[4] = seq
    b += bytes([1]) + ts.to_bytes(6, "little")
    b += hashlib.sha256(key + bytes(b)).digest()[:6]
    return bytes(b)


def test_a_signed_link_records_signed_packets_only_unknown_message_ids_too(tmp_path):
    port = free_udp_port()
    real = [p.data for p in synth_stream(3.0, seed=5, key=KEY)]
    mav = codec.new_mav(None, sysid=1, compid=1)
    unsigned_unknown = [bytes(_unknown_frame(codec.heartbeat_message(mav, "sun").pack(mav)))
                        for _ in range(100)]
    ts0 = signing_timestamp(time.time())
    forged_unknown = [_signed_unknown(bytes(32), i, ts0 + i, sysid=6) for i in range(20)]
    genuine_unknown = [_signed_unknown(KEY, i, ts0 + i, sysid=5) for i in range(10)]
    datagrams = list(real)
    for i, d in enumerate(unsigned_unknown + forged_unknown + genuine_unknown):
        datagrams.insert(3 * i + 1, d)
    pipe = receive(port, datagrams, tmp_path, n_ok=len(real), key=KEY)
    recorded = tlog_raws(tmp_path / "pass.tlog")
    assert set(recorded) == set(real) | set(genuine_unknown)
    assert len(recorded) == len(real) + len(genuine_unknown)
    c = pipe.stats.counts
    assert (c[PacketKind.UNSIGNED], c[PacketKind.FORGED], c[PacketKind.UNKNOWN]) == (100, 20, 10)
    # and the replay with the key verifies the recorded unknown frames again
    back = list(packets_from_tlog(tmp_path / "pass.tlog", key=KEY))
    assert Counter(p.kind for p in back) == {PacketKind.OK: len(real), PacketKind.UNKNOWN: 10}


def test_unsigned_junk_does_not_keep_a_lost_signed_link_alive():
    port = free_udp_port()
    rx = Receiver(f"udpin:127.0.0.1:{port}", key=KEY, link_timeout_s=0.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = codec.new_mav(None, sysid=1, compid=1)
    unsigned = bytes(codec.heartbeat_message(mav, "sun").pack(mav))
    events = []
    try:
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            sock.sendto(unsigned, ("127.0.0.1", port))
            _, ev = rx.poll(0.05)
            events += ev
    finally:
        sock.close()
        rx.close()
    assert [e.kind for e in events] == ["lost"]


# -- item 9: a full disk ---------------------------------------------------------------------
def test_a_failed_tlog_write_stops_recording_and_keeps_nothing_in_memory():
    w = TlogWriter("/dev/full", flush_interval_s=0.5)
    frame = sensor_status_frame(1_000_000)
    for _ in range(10):
        w.write(frame, 1.8e9)
    w.flush()
    assert isinstance(w.failed, OSError) and w.failed.errno == 28
    assert (w.recorded, w.not_recorded) == (0, 10)
    for _ in range(100_000):
        w.write(frame, 1.8e9)
    w.tick()
    assert len(w._buf) == 0                   # nothing held for a disk that will not take it
    assert (w.packets, w.recorded, w.not_recorded, w.write_errors) == (100_010, 0, 100_010, 1)
    w.close()


def test_ads_ground_with_tlog_on_a_full_disk_says_so_and_exits_1(tmp_path):
    port = free_udp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "ads", "ground", "--link",
                             f"udpin:127.0.0.1:{port}", "--tlog", "/dev/full", "--alarms",
                             "ground/alarms.toml", "--duration", "8"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    time.sleep(3.0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i, p in enumerate(synth_stream(30.0, seed=1)):
        sock.sendto(p.data, ("127.0.0.1", port))
        if i % 20 == 0:
            time.sleep(0.01)
    sock.close()
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err[-2000:]
    assert err.count("ERROR ground.recorder") == 1        # said once, not once per flush
    assert "recording STOPPED" in err
    assert "ALARM tlog_write_failed" in err
    assert "NOT complete" in err and "0 of " in err
    assert "packets recorded to" not in err
    assert err.strip().splitlines()[-1].startswith("ads ground: tlog /dev/full: write failed")


# -- item 8: memory with the live view -------------------------------------------------------
def test_live_rows_are_not_handed_to_the_sdk_while_no_viewer_listens():
    """Rerun's gRPC client keeps every row for a viewer it cannot reach (1.2 KB per packet
    measured with rerun-sdk 0.41, then it blocks the caller): the view drops them instead while
    the viewer's port is closed, and sends again once something listens there."""
    from ground.app import PortWatch

    port = free_udp_port()                     # a TCP port nobody listens on (yet)
    live = rr.RecordingStream("cubesat-ads-test", send_properties=False)
    live.set_sinks(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    sent = []
    real_send = live.send_columns
    live.send_columns = lambda *a, **k: (sent.append(a[0]), real_send(*a, **k))
    watch = PortWatch("127.0.0.1", port, period_s=0.0)
    view = TelemetryView(None, live=live, live_check=watch)
    pipe = Pipeline(view=view)
    mav = codec.new_mav(None)
    from ground.receiver import _raw_bytes, classify, parse_datagram

    def feed(packets, t0):
        for i, p in enumerate(packets):
            for m in parse_datagram(mav, p.data):
                pipe.handle_packet(classify(m, _raw_bytes(m), t0 + p.t_s))
        view.flush_live()

    feed(list(synth_stream(20.0, seed=1)), 1.8e9)
    assert sent == [] and view.live_dropped > 1000
    dropped = view.live_dropped
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)   # something listens now
    srv.bind(("127.0.0.1", port))
    srv.listen(512)
    try:
        feed(list(synth_stream(5.0, seed=2)), 1.8e9 + 30.0)
    finally:
        srv.close()
    assert view.live_dropped == dropped and len(sent) > 10
    live.disconnect()
