"""Reception over real UDP loopback: MAVLink 2 signing (verified with the flight side's own link),
forged and unsigned packets, the link dropping and coming back, a TCP link reconnecting."""

from __future__ import annotations

import socket
import threading
import time

from ads.flight.link import TelemetryLink
from ads.telemetry import codec
from ground.app import Pipeline
from ground.receiver import PacketKind, Receiver
from ground.recorder import TlogWriter
from ground.receiver import packets_from_tlog
from ground.synth import synth_stream

from .conftest import UdpSender, free_udp_port, run_receiver

KEY = bytes(range(32))
WRONG = bytes(32)


def _collect(receiver, n, timeout_s=10.0):
    out, events = [], []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        p, e = receiver.poll(0.05)
        out += p
        events += e
    return out, events


def test_signed_telemetry_from_the_flight_link_verifies(tmp_path):
    port = free_udp_port()
    rx = Receiver(f"udpin:127.0.0.1:{port}", key=KEY)
    good = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=7, key=KEY)
    forger = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=7, key=WRONG)
    plain = TelemetryLink(f"udpout:127.0.0.1:{port}", sysid=7)
    try:
        for link in (good, forger, plain, good):
            link.send(codec.heartbeat_message(link.mav, "sun"))
            time.sleep(0.02)
        packets, _ = _collect(rx, 4)
    finally:
        for link in (good, forger, plain):
            link.close()
        rx.close()
    kinds = [p.kind for p in packets]
    assert kinds == [PacketKind.OK, PacketKind.FORGED, PacketKind.UNSIGNED, PacketKind.OK]
    assert all(p.signed for p in packets[:2]) and not packets[2].signed
    assert [p.recordable for p in packets] == [True, False, False, True]
    assert packets[0].msg.get_type() == "HEARTBEAT"


def test_forged_and_unsigned_are_counted_and_kept_out_of_the_tlog(tmp_path):
    port = free_udp_port()
    good = [p.data for p in synth_stream(3.0, key=KEY)]
    forged = [p.data for p in synth_stream(1.0, key=WRONG, seed=9)][:20]
    unsigned = [p.data for p in synth_stream(1.0, seed=8)][:10]
    datagrams = good[:50] + forged + good[50:100] + unsigned + good[100:]
    rx = Receiver(f"udpin:127.0.0.1:{port}", key=KEY)
    pipe = Pipeline(recorder=TlogWriter(tmp_path / "s.tlog"))
    sender = UdpSender(port, datagrams, rate_hz=3000)
    sender.start()
    run_receiver(rx, pipe, until=lambda: sum(pipe.stats.counts.values()) >= len(datagrams))
    sender.join()
    pipe.close()
    rx.close()
    s = pipe.stats.snapshot(pipe.stats.last_recv_s)
    assert (s.received, s.forged, s.unsigned, s.lost) == (len(good), 20, 10, 0)
    back = [p.raw for p in packets_from_tlog(tmp_path / "s.tlog")]
    assert back == good
    # Replay with the key verifies the recorded signatures again (it restarts the timestamps).
    assert all(p.kind is PacketKind.OK for p in packets_from_tlog(tmp_path / "s.tlog", key=KEY))


def test_link_lost_and_restored_on_udp():
    port = free_udp_port()
    data = [p.data for p in synth_stream(2.0)]
    rx = Receiver(f"udpin:127.0.0.1:{port}", link_timeout_s=0.3)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in data[:20]:
            sock.sendto(d, ("127.0.0.1", port))
        got, ev1 = _collect(rx, 20)
        t_end = time.monotonic() + 0.8          # silence longer than the timeout
        while time.monotonic() < t_end:
            _, e = rx.poll(0.05)
            ev1 += e
        for d in data[20:40]:
            sock.sendto(d, ("127.0.0.1", port))
        got2, ev2 = _collect(rx, 20)
    finally:
        sock.close()
        rx.close()
    assert len(got) == 20 and len(got2) == 20
    assert [e.kind for e in ev1] == ["lost"]
    assert [e.kind for e in ev2] == ["restored"]
    assert "restored after" in ev2[0].text


def test_tcp_link_reconnects_after_the_peer_goes_away():
    """A TCP telemetry server that drops the connection and comes back on the same port."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    data = [p.data for p in synth_stream(1.0)]

    def serve(chunk):
        conn, _ = srv.accept()
        conn.sendall(b"".join(chunk))
        time.sleep(0.2)
        conn.close()

    t = threading.Thread(target=lambda: (serve(data[:10]), serve(data[10:20])), daemon=True)
    t.start()
    rx = Receiver(f"tcp:127.0.0.1:{port}")
    try:
        got, events = _collect(rx, 20, timeout_s=15.0)
    finally:
        rx.close()
        srv.close()
    assert [p.raw for p in got] == data[:20]
    kinds = [e.kind for e in events]
    assert "error" in kinds and "reopened" in kinds


def test_serial_link_over_a_pty_pair():
    """A serial telemetry radio looks like a tty: a pseudo-terminal pair is the real transport."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    data = [p.data for p in synth_stream(2.0)]
    rx = Receiver(name, baud=57600)
    try:
        os.write(master, b"".join(data[:50]))
        os.write(master, b"\x00\xff\x13 line noise \x00")       # a glitch between frames
        os.write(master, b"".join(data[50:100]))
        got = []
        deadline = time.monotonic() + 5.0
        while sum(p.kind is PacketKind.OK for p in got) < 100 and time.monotonic() < deadline:
            got += rx.poll(0.05)[0]
    finally:
        rx.close()
        os.close(master)
        os.close(slave)
    ok = [p.raw for p in got if p.kind is PacketKind.OK]
    assert ok == data[:100]
    assert any(p.kind is PacketKind.JUNK for p in got)
