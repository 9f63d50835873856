"""The .tlog writer (format and flush policy) and the Rerun sinks: a viewer that is not there,
a served stream bound to loopback."""

from __future__ import annotations

import socket
import struct
import time

import pytest
from pymavlink import mavutil

from ground.recorder import TlogWriter, tlog_timestamp_us
from ground.synth import synth_stream


def test_tlog_is_mavutils_format(tmp_path):
    packets = list(synth_stream(2.0))
    path = tmp_path / "a.tlog"
    t0 = 1_765_000_000.123456
    with TlogWriter(path) as w:
        for i, p in enumerate(packets):
            w.write(p.data, t0 + 0.01 * i)
    raw = path.read_bytes()
    # Record by record: 8-byte big-endian microseconds (low 2 bits clear), then the packet.
    off = 0
    for i, p in enumerate(packets):
        (us,) = struct.unpack(">Q", raw[off:off + 8])
        assert us == tlog_timestamp_us(t0 + 0.01 * i) and us & 3 == 0
        assert raw[off + 8:off + 8 + len(p.data)] == p.data
        off += 8 + len(p.data)
    assert off == len(raw)
    # pymavlink's reader gives the timestamps back (to its 4 us resolution).
    conn = mavutil.mavlogfile(str(path))
    ts = []
    while (m := conn.recv_msg()) is not None:
        ts.append(m._timestamp)
    assert len(ts) == len(packets)
    assert max(abs(t - (t0 + 0.01 * i)) for i, t in enumerate(ts)) < 5e-6


def test_flush_interval_whole_records_only(tmp_path):
    path = tmp_path / "b.tlog"
    w = TlogWriter(path, flush_interval_s=0.2)
    data = [p.data for p in synth_stream(1.0)]
    for d in data[:10]:
        w.write(d, 1e9)
    assert path.stat().st_size == 0            # waiting in memory, not yet at the kernel
    time.sleep(0.25)
    w.tick()
    assert path.stat().st_size == sum(8 + len(d) for d in data[:10])
    w.write(data[10], 1e9)
    w.tick()                                   # too soon: stays in memory
    assert path.stat().st_size == sum(8 + len(d) for d in data[:10])
    w.close()
    assert path.stat().st_size == sum(8 + len(d) for d in data[:11])
    with pytest.raises(ValueError, match="flush_interval_s"):
        TlogWriter(tmp_path / "c.tlog", flush_interval_s=0)


def _dead_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_viewer_not_there_still_records_the_rrd(tmp_path, caplog):
    """A gRPC viewer sink with nothing listening: the .rrd is still complete, nothing raises."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from ads.telemetry import codec
    from ground.app import Pipeline, RerunSinks
    from ground.receiver import classify
    from ground.view import TelemetryView

    rec = rr.RecordingStream("cubesat-ads-test")
    rrd = tmp_path / "v.rrd"
    rec.set_sinks(rr.FileSink(str(rrd)), rr.GrpcSink(f"rerun+http://127.0.0.1:{_dead_port()}/proxy"))
    pipe = Pipeline(view=TelemetryView(rec))
    mav = codec.new_mav()
    for p in synth_stream(5.0):
        for m in mav.parse_buffer(p.data):
            pipe.handle_packet(classify(m, p.data, 1e9 + p.t_s))
    pipe.close()
    with caplog.at_level("WARNING"):
        RerunSinks(rec).close(timeout_s=1.0)
    assert "rerun" in caplog.text            # the missing viewer was reported
    rows = sum(ch.num_rows for ch in RrdReader(str(rrd)).stream()
               if ch.entity_path == "/attitude/q" and not ch.is_static)
    assert rows == 50


def _listen_addresses(port: int) -> set[str]:
    out = set()
    for line in open("/proc/net/tcp").read().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if int(port_hex, 16) == port and state == "0A":       # LISTEN
            out.add(socket.inet_ntoa(struct.pack("<I", int(ip_hex, 16))))
    return out


@pytest.mark.slow
def test_served_stream_listens_on_loopback_only():
    from ground.app import open_recording

    port = _dead_port()
    sinks = open_recording(serve=f"127.0.0.1:{port}")
    try:
        assert _listen_addresses(port) == {"127.0.0.1"}
        assert sinks.recording is None      # no file: the viewer stream only
        sinks.live.log("x", __import__("rerun").Scalars([1.0]))
    finally:
        sinks.close()
    assert sinks.server.poll() is not None
    assert _listen_addresses(port) == set()      # the server itself is gone, not just a wrapper
