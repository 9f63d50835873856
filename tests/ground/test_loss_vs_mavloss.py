"""The ground's packet loss equals pymavlink's on the same tlog: streams with synthetic drops
(bursts of 128 and more, sequence wrap, a restarted sender, two senders) go over real UDP on
127.0.0.1 into the station, which records the tlog; then pymavlink's own code counts that tlog:
``mavloss.py`` run as a program, and mavutil's own accounting (``mavfile.mav_loss``, what
mavloss.py and MAVProxy report) with the project's dialect."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pymavlink
from pymavlink import mavutil

from ads.telemetry import codec
from ground.app import Pipeline
from ground.receiver import Receiver
from ground.recorder import TlogWriter
from ground.synth import synth_stream
from replay.player import replay_tlog

from .conftest import UdpSender, free_udp_port, run_receiver

MAVLOSS = Path(pymavlink.__file__).parent / "tools" / "mavloss.py"


def standard_stream(n: int, sysid: int, first_seq: int = 0) -> list[bytes]:
    """``n`` standard frames (HEARTBEAT, ATTITUDE_QUATERNION, SYSTEM_TIME: known to mavloss.py's
    default dialect) with consecutive sequence numbers from ``first_seq``."""
    mav = codec.new_mav(None, sysid=sysid, compid=1)
    out = []
    for i in range(n):
        mav.seq = (first_seq + i) % 256
        k = i % 3
        if k == 0:
            m = codec.heartbeat_message(mav, "sun")
        elif k == 1:
            m = mav.attitude_quaternion_encode(i, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        else:
            m = mav.system_time_encode(1_800_000_000_000_000 + i, i)
        out.append(bytes(m.pack(mav)))
    return out


def drop(frames: list[bytes], bursts: list[tuple[int, int]], every: int = 0) -> tuple[list[bytes], int]:
    """``frames`` without the bursts ``(start, length)`` and without every ``every``-th frame
    elsewhere; returns the kept frames and the number dropped."""
    gone = set()
    for a, n in bursts:
        gone.update(range(a, a + n))
    if every:
        gone.update(i for i in range(5, len(frames), every) if i not in gone)
    kept = [f for i, f in enumerate(frames) if i not in gone]
    return kept, len(gone)


def receive(datagrams, tmp_path, n_ok):
    port = free_udp_port()
    rx = Receiver(f"udpin:127.0.0.1:{port}")
    pipe = Pipeline(recorder=TlogWriter(tmp_path / "pass.tlog"))
    sender = UdpSender(port, datagrams, rate_hz=3000.0)
    sender.start()
    try:
        run_receiver(rx, pipe, until=lambda: pipe.stats.received >= n_ok, timeout_s=60.0)
    finally:
        sender.join()
        pipe.close()
        rx.close()
    return pipe


def mavloss_program(tlog) -> tuple[int, int]:
    """``(packets, lost)`` from pymavlink's mavloss.py run on ``tlog``."""
    r = subprocess.run([sys.executable, str(MAVLOSS), str(tlog)], capture_output=True, text=True,
                       timeout=120, check=True)
    m = re.search(r"^Total: (\d+) packets, (\d+) lost", r.stdout, re.M)
    assert m, r.stdout
    return int(m.group(1)), int(m.group(2))


def mavutil_loss(tlog, dialect: bool) -> tuple[int, int]:
    """``(mav_count, mav_loss)``: mavutil's own accounting (``mavfile.post_message``) over the
    whole tlog, read by ``mavutil.mavlogfile``. (``mavlink_connection(path)`` picks the
    memory-mapped ``mavmmaplog`` for a .tlog, whose counters also take in a few messages twice:
    1148 packets and 1488 lost against 1145 and 1235 on the first test's tlog; mavloss.py keeps
    its own count in a message hook and is not affected.)"""
    conn = mavutil.mavlogfile(str(tlog))
    if dialect:
        codec.attach(conn)
    while conn.recv_match() is not None:
        pass
    conn.close()
    return conn.mav_count, conn.mav_loss


def test_standard_stream_bursts_wrap_restart_two_senders_equal_mavloss(tmp_path):
    a = standard_stream(1200, sysid=1)
    # bursts of 150 and 123 (the two of the report), 128, 200 and 255; wraps every 256 frames
    a, lost_a = drop(a, [(100, 150), (300, 123), (480, 128), (650, 200), (900, 255)], every=41)
    # the sender restarts (numbers from 0 again) after its frame 1200 (seq 1199 % 256 = 175)
    a2 = standard_stream(400, sysid=1)
    a2, lost_a2 = drop(a2, [(200, 130)], every=0)
    b = standard_stream(700, sysid=2, first_seq=77)
    b, lost_b = drop(b, [(300, 140)], every=29)
    stream = []
    for i in range(max(len(a) + len(a2), len(b))):
        if i < len(a) + len(a2):
            stream.append((a + a2)[i])
        if i < len(b):
            stream.append(b[i])
    n = len(a) + len(a2) + len(b)
    pipe = receive(stream, tmp_path, n_ok=n)
    tlog = tmp_path / "pass.tlog"
    restart = (0 - (175 + 1)) % 256           # the jump to the restarted sender's first number
    expected = lost_a + restart + lost_a2 + lost_b
    ground = pipe.stats.snapshot(pipe.stats.last_recv_s)
    packets, lost = mavloss_program(tlog)
    count, loss = mavutil_loss(tlog, dialect=False)
    print(f"ground: {ground.received} received, {ground.lost} lost; mavloss.py: {packets} "
          f"packets, {lost} lost; mavutil: {count}, {loss}; expected lost {expected}")
    assert ground.received == packets == count == n
    assert ground.lost == lost == loss == expected
    assert ground.seq_jumps >= 5
    r = replay_tlog(tlog)
    assert (r.received, r.lost) == (n, expected)


def test_dialect_stream_with_drops_and_a_restart_equals_mavutils_count(tmp_path):
    first = [p.data for p in synth_stream(40.0, seed=2)]          # 2440 packets, 9 wraps
    first, lost1 = drop(first, [(400, 150), (1000, 123), (1600, 128)], every=97)
    second = [p.data for p in synth_stream(20.0, seed=3)]         # a restarted flight loop
    second, lost2 = drop(second, [(300, 200)], every=0)
    stream = first + second
    pipe = receive(stream, tmp_path, n_ok=len(stream))
    tlog = tmp_path / "pass.tlog"
    count, loss = mavutil_loss(tlog, dialect=True)
    ground = pipe.stats.snapshot(pipe.stats.last_recv_s)
    print(f"ground: {ground.received} received, {ground.lost} lost; mavutil with the dialect: "
          f"{count} packets, {loss} lost")
    assert ground.received == count == len(stream)
    assert ground.lost == loss
    restart = (second[0][4] - (first[-1][4] + 1)) % 256     # header byte 4: the sequence number
    assert ground.lost == lost1 + restart + lost2
