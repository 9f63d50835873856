"""Telemetry pacing (ads.flight.pacing) over a real UDP capture on 127.0.0.1.

The flight loop is fed the ``pass`` scenario's samples at 4x real time; after 2 s its reader
blocks for 3 s (what a loop stopped or starved of CPU sees), then hands over the backlog. The
capture reads every datagram with its kernel receive time (``SO_TIMESTAMPNS``), so the ground
side's own scheduling does not bunch the times. In every 1 s window, from the first packet on,
the flight side may send at most 1.5x the configured rates at that speed (HEARTBEAT and the
STATUSTEXTs of the stall on top).
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import threading
import time

import numpy as np
import pytest

# Python does not name it; Linux's asm-generic value (x86-64, arm64)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
SPEED = 4.0
ESTIMATE_ID = None   # set in the test from the dialect
STALL_AT_S, STALL_S = 2.0, 3.0


class _PacedReader:
    """Samples released at SPEED x wall time; blocks once for STALL_S; a backlog in chunks."""

    def __init__(self, samples, chunk=400):
        self.samples = samples
        self.i = 0
        self.w0 = None
        self.stalled = False
        self.chunk = chunk
        self.done = False

    def poll(self, timeout_s):
        now = time.monotonic()
        if self.w0 is None:
            self.w0 = now
        if not self.stalled and now - self.w0 >= STALL_AT_S:
            self.stalled = True
            time.sleep(STALL_S)
            now = time.monotonic()
        t_due = (now - self.w0) * SPEED
        j = self.i
        while j < len(self.samples) and j - self.i < self.chunk and self.samples[j].t_s <= t_due:
            j += 1
        out = self.samples[self.i:j]
        self.i = j
        if not out:
            self.done = self.i >= len(self.samples)
            time.sleep(min(timeout_s, 0.005))
        return out

    def health(self):
        return {}


def _msg_id(data: bytes) -> int:
    """The message id of a MAVLink 2 frame (bytes 7..9, little-endian)."""
    return data[7] | data[8] << 8 | data[9] << 16 if data[:1] == b"\xfd" else -1


def _capture(sock, out, stop):
    while not stop.is_set():
        try:
            data, anc, _, _ = sock.recvmsg(65535, 256)
        except socket.timeout:
            continue
        t = math.nan
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = struct.unpack("qq", payload[:16])
                t = sec + nsec * 1e-9
        out.append((t, data))


@pytest.mark.skipif(SO_TIMESTAMPNS is None, reason="needs SO_TIMESTAMPNS (Linux)")
@pytest.mark.parametrize("time_scale", [SPEED, "auto"])
def test_a_backlog_after_a_stall_is_paced_on_the_wire(tmp_path, time_scale):
    from ads.filters import make_filter, warm_up
    from ads.flight import config as fc
    from ads.flight.app import filter_tuning, onboard_reference
    from ads.flight.link import TelemetryLink
    from ads.flight.loop import FlightLoop
    from ads.sim.scenarios import get_scenario
    from replay.demo import configured_packets_per_s, flight_overrides

    try:
        from ads.sim import sample_stream
    except ImportError:
        from ads.sim.truth import sample_stream

    global ESTIMATE_ID
    from ads.telemetry import codec

    ESTIMATE_ID = codec.mavlink.MAVLINK_MSG_ID_ADS_ESTIMATE
    scn = get_scenario("pass", duration_s=40.0)
    samples = list(sample_stream(scn, 1, truth=False))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port = sock.getsockname()[1]
    ov = flight_overrides(scn, "can:virtual:unused", "loop://", port, tmp_path)
    ov = [o for o in ov if not o.startswith(("can.spec", "serial.port"))] + ["log.enabled=false"]
    cfg = fc.load(None, ov)
    cfg_file = tmp_path / "flight.toml"
    cfg_file.write_text(fc.to_toml(cfg), encoding="utf-8")
    tuning = filter_tuning(cfg)
    warm_up()
    ref = onboard_reference(cfg)
    ref.at(0.0)
    got: list = []
    stop = threading.Event()
    th = threading.Thread(target=_capture, args=(sock, got, stop), daemon=True)
    th.start()
    link = TelemetryLink(cfg.link.url, sysid=cfg.link.sysid)
    reader = _PacedReader(samples)
    loop = FlightLoop(cfg, reader, link, lambda: make_filter(cfg.filter.name, tuning), ref,
                      time_scale=time_scale)
    try:
        loop.run(duration_s=scn.duration_s - 1.0, idle_exit_s=2.0)
    finally:
        loop.close()
        time.sleep(0.5)
        stop.set()
        th.join(5)
        sock.close()
    t = np.array(sorted(x[0] for x in got))
    assert t.size > 1000 and np.all(np.isfinite(t))
    configured = configured_packets_per_s(cfg_file, SPEED)       # includes the HEARTBEAT
    j = np.searchsorted(t, t + 1.0, side="left")
    per_window = j - np.arange(t.size)
    # a few STATUSTEXTs and their statuses go out when the stall is noticed and when it ends
    slack = 20
    assert per_window.max() <= 1.5 * configured + slack, (per_window.max(), configured)
    # the bucket did work: without it the backlog would have gone out at once
    held = sum(p.deferred for p in loop.pacers.values())
    assert held > 0, {k: p.deferred for k, p in loop.pacers.items()}
    # deferred, not lost: every estimate the loop made went out
    assert all(p.dropped == 0 for p in loop.pacers.values())
    n_est = sum(1 for _, d in got if _msg_id(d) == ESTIMATE_ID)
    assert n_est == loop.estimates_sent - len(loop.pacers["estimate"].pending)
    # and the nominal flow is not starved: over the whole run about the configured count went
    wall = t[-1] - t[0]
    assert t.size > 0.5 * configured * (wall - STALL_S)
