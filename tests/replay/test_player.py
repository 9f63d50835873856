"""CAN-log playback onto a real slcan link (pseudo-terminal pair), and the pacing rule."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest

from ads.cli import main as ads_main
from drivers.ptylink import PtyLink
from replay.player import Pacer, iter_can_log, parse_speed

CAN_LOG = Path(__file__).resolve().parent.parent / "data" / "pass_small" / "rawlog" / "can_0000.asc"


def _receive(bus, out: list, stop: threading.Event):
    while not stop.is_set():
        m = bus.recv(0.05)
        if m is not None:
            out.append((m.arbitration_id, bytes(m.data)))


@pytest.mark.parametrize("speed", ["max", "2"])
def test_ads_replay_can_puts_the_log_on_a_bus(speed):
    logged = [(m.arbitration_id, bytes(m.data)) for m in iter_can_log(CAN_LOG)
              if not (m.is_error_frame or m.is_remote_frame)]
    ts = [m.timestamp for m in iter_can_log(CAN_LOG)]
    span = ts[-1] - ts[0]
    assert len(logged) > 1000 and span > 3     # the log's receive times: 4 s of wall time
    got: list = []
    stop = threading.Event()
    with PtyLink() as link:
        rx = can.Bus(interface="slcan", channel=link.paths[1], sleep_after_open=0)
        th = threading.Thread(target=_receive, args=(rx, got, stop), daemon=True)
        th.start()
        try:
            t0 = time.monotonic()
            rc = ads_main(["replay", "can", str(CAN_LOG), "--speed", speed,
                           "--channel", f"can:slcan:{link.paths[0]}?sleep_after_open=0"])
            wall = time.monotonic() - t0
            assert rc == 0
            deadline = time.monotonic() + 10
            while len(got) < len(logged) and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(2)
            rx.shutdown()
    assert got == logged                         # every frame, in order, bit for bit
    if speed != "max":
        assert span / 2 * 0.9 < wall < span / 2 + 5.0


def test_pacer_hands_items_over_at_their_time_over_speed():
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    p = Pacer(4.0, clock=lambda: now[0], sleep=sleep)
    for t in (10.0, 10.0, 12.0, 18.0):
        p.wait(t)
    assert now[0] == pytest.approx(100.0 + 8.0 / 4.0)
    now[0] += 5.0                                # a slow sink: behind schedule
    p.wait(19.0)
    assert p.late_s == pytest.approx(5.0 - 0.25)
    assert parse_speed("max") == float("inf") and parse_speed("3") == 3.0
    with pytest.raises(ValueError):
        parse_speed("0")
