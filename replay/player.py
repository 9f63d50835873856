"""Logged passes played back: a ``.tlog`` into the ground tool's Rerun view, a CAN log onto a bus.

Telemetry (``ads replay PASS.tlog``)
------------------------------------
There is no replay view: :func:`replay_tlog` builds the ground tool's own
:class:`ground.app.Pipeline` (link statistics, :class:`ground.view.TelemetryView`, optional alarm
table and export) without a recorder, and feeds it the packets of the ``.tlog`` read by
:func:`ground.receiver.packets_from_tlog` (pymavlink's ``mavutil`` tlog reader, what
``mavutil.mavlink_connection(PASS.tlog)`` opens). Live and replay therefore go through one code
path and give the same entities, timelines (``onboard_time`` and ``recv_time`` = the tlog
timestamps) and alarms.

Link silences: live, the receiver reports the link lost after ``link_timeout_s`` without a
packet and restored at the next one (wall time). A tlog has the packet times, so the replay
raises the same two events at the same times for every gap longer than ``link_timeout_s``
between packets (give the live station's ``--link-timeout``). A silence before the first
packet or after the last one cannot be seen in the file and is not shown.

Pacing: ``speed`` = 1 plays the pass in its own time (packet ``k`` is handed over at wall time
``start + (t_rx[k] - t_rx[0]) / speed``), N plays it N times faster, ``math.inf`` ("max") as fast
as the view takes it. A silence longer than ``max_wait_s`` (10 s of wall time) is cut to that
and the pacing goes on from there. Pacing only decides *when* a packet goes in; the data logged
are the same at any speed because the view and the statistics use packet times only.

Damaged files: the tlog is read by :class:`ground.receiver.TlogReader`, which checks every
record's receive time, goes on past pymavlink errors and refuses a file that is plainly not a
tlog (an ``.rrd``) with :class:`ground.receiver.TlogFormatError`; every packet then meets the
ground's own checks (CRC, signature with a key, field ranges), each refusal counted.
:class:`TlogReplay` carries the counts; ``ok`` is false when nothing in the file decoded.

CAN (``ads replay can LOG --channel SPEC``)
-------------------------------------------
:func:`play_can_log` sends the frames of an onboard CAN log (``.asc``, ``.blf`` or any format
python-can's ``LogReader`` reads) onto a bus, timed by python-can's ``MessageSync`` from the
logged timestamps divided by ``speed``, so a flight loop on a bench sees a real pass arrive at
its real (or a sped-up) rate. The bus is any python-can interface string of
:mod:`drivers.registry` (``can:slcan:/dev/pts/3``, ``can:socketcan:can0``, ...).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable


def parse_speed(text: str | float) -> float:
    """``"1"``, ``"20"``, ``"max"`` (or ``inf``) -> a speed factor > 0 (``math.inf`` for max)."""
    if isinstance(text, (int, float)):
        v = float(text)
    elif str(text).strip().lower() in ("max", "inf", "fast"):
        return math.inf
    else:
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"speed {text!r} is not a number or 'max'") from None
    if not (v > 0):
        raise ValueError(f"speed must be > 0 (or 'max'), got {text!r}")
    return v


class Pacer:
    """Hands items over no earlier than their own time divided by ``speed`` (s of wall time).

    ``wait(t_s)`` sleeps until wall time ``start + (t_s - t_first) / speed``; with ``speed``
    infinite it never sleeps. A pacer that falls behind (a slow sink) does not try to catch up by
    bunching: it simply goes on at once, and ``late_s`` records the largest lag seen.
    """

    def __init__(self, speed: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, max_wait_s: float = 10.0):
        self.speed = float(speed)
        self.max_wait_s = float(max_wait_s)
        self._clock, self._sleep = clock, sleep
        self._t0: float | None = None
        self._w0 = 0.0
        self.late_s = 0.0

    def wait(self, t_s: float) -> None:
        if math.isinf(self.speed):
            return
        if self._t0 is None:
            self._t0, self._w0 = t_s, self._clock()
            return
        due = self._w0 + (t_s - self._t0) / self.speed
        now = self._clock()
        lag = now - due
        if lag < -self.max_wait_s:       # a long silence: wait max_wait_s, then pace from there
            self._sleep(self.max_wait_s)
            self._t0, self._w0 = t_s, now + self.max_wait_s
        elif lag < 0:
            self._sleep(-lag)
        else:
            self.late_s = max(self.late_s, lag)


@dataclass
class TlogReplay:
    """What :func:`replay_tlog` saw. Counts as in :class:`ground.linkstats.LinkStats`."""

    packets: int = 0
    received: int = 0            # decoded (OK) packets
    lost: int = 0                # missing by MAVLink sequence number
    decoded: int = 0             # messages of the dialect handed to the view
    view_handled: int = 0
    t_first_s: float = math.nan  # first / last receive time (UNIX s)
    t_last_s: float = math.nan
    onboard_last_s: float = math.nan
    wall_s: float = 0.0
    link_gaps: int = 0           # silences longer than the link timeout (shown as lost/restored)
    alarm_events: list = field(default_factory=list)
    rrd: str | None = None
    bad: dict = field(default_factory=dict)   # refused records by kind: crc, junk, forged,
    #                                           unsigned, bad_time, reader_error, refused (range)

    @property
    def ok(self) -> bool:
        """Something in the file decoded (an empty or foreign file is not a pass)."""
        return self.received > 0


def replay_tlog(tlog: str | Path, *, rrd: str | Path | None = None, spawn: bool = False,
                serve: str | None = None, speed: float = math.inf, alarms=None,
                export: str | Path | None = None, key: bytes | None = None,
                recording_id: str | None = None, pacer: Pacer | None = None,
                link_timeout_s: float = 3.0) -> TlogReplay:
    """Play ``tlog`` through the ground tool's pipeline into Rerun (module docstring).

    Parameters
    ----------
    tlog : the ``.tlog`` written by ``ads ground --tlog`` (or MAVProxy, QGroundControl).
    rrd, spawn, serve : the Rerun sinks, as ``ads ground`` takes them (none: statistics only).
    speed : pacing factor (``math.inf``: as fast as possible).
    alarms : a :class:`ground.alarms.AlarmTable` to evaluate on the packets, as live.
    export : also write the pass as one wide table (``.csv`` / ``.parquet``), as live.
    key : MAVLink 2 signing key: check signatures as the live station did.
    recording_id : Rerun recording id (default: a new one).
    link_timeout_s : a gap between packets longer than this is shown as link lost / restored.
    """
    from ground.app import Pipeline, open_recording
    from ground.receiver import LinkEvent, PacketKind, TlogReader

    path = Path(tlog)
    if not path.is_file():
        raise FileNotFoundError(f"no such tlog: {path}")
    reader = TlogReader(path, key=key)          # TlogFormatError for a file that is not a tlog
    sinks = open_recording(rrd=rrd, spawn=spawn, serve=serve, recording_id=recording_id)
    view = None
    if sinks is not None:
        from ground.view import TelemetryView

        view = TelemetryView(sinks.recording, live=sinks.live, live_check=sinks.live_watch)
    exporter = None
    if export:
        from ground.export import PassExporter

        exporter = PassExporter()
    pipe = Pipeline(recorder=None, view=view, alarms=alarms, exporter=exporter)
    pacer = pacer or Pacer(speed)
    out = TlogReplay(rrd=str(rrd) if rrd else None)
    w0 = time.monotonic()
    try:
        name = f"tlog {path.name}"
        t_prev = None
        for p in reader:
            pacer.wait(p.recv_time_s)
            t = p.recv_time_s
            if t_prev is not None and t - t_prev > link_timeout_s:
                pipe.handle_link_event(LinkEvent(
                    "lost", t_prev + link_timeout_s,
                    f"link {name} lost: no packet for {link_timeout_s:.1f} s"))
                pipe.handle_link_event(LinkEvent(
                    "restored", t, f"link {name} restored after {t - t_prev:.1f} s of silence"))
                out.link_gaps += 1
            t_prev = t
            pipe.handle_packet(p)
            out.packets += 1
            if out.packets == 1:
                out.t_first_s = p.recv_time_s
            out.t_last_s = p.recv_time_s
    finally:                             # (closing reports the final link statistics)
        pipe.close()
        if sinks is not None:
            sinks.close()
    snap = pipe.stats.snapshot(pipe.stats.last_recv_s)
    out.received, out.lost = snap.received, snap.lost
    counts = pipe.stats.counts
    out.bad = {k.value: counts[k] for k in (PacketKind.CRC, PacketKind.JUNK, PacketKind.FORGED,
                                           PacketKind.UNSIGNED)}
    out.bad.update(bad_time=reader.bad_times, reader_error=reader.reader_errors,
                   refused=snap.refused)
    out.decoded = pipe.decoded
    out.view_handled = view.handled if view is not None else 0
    if view is not None and view.last_onboard_s is not None:
        out.onboard_last_s = view.last_onboard_s
    out.alarm_events = list(pipe.alarm_events)
    out.wall_s = time.monotonic() - w0
    if exporter is not None:
        exporter.write(export)
    return out


# --- CAN --------------------------------------------------------------------------------------
@dataclass
class CanPlayback:
    frames: int = 0
    errors: int = 0          # frames the bus refused (counted, the playback goes on)
    skipped: int = 0         # error/remote frames of the log not sent
    log_span_s: float = 0.0      # receive-time span of the log, s
    wall_s: float = 0.0


def can_log_files(path: str | Path) -> list[Path]:
    """The CAN log files of ``path``: the file itself, or a raw-log session directory's
    ``can_NNNN.*`` in order (the flight logger rotates them by size)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.glob("can_*") if f.suffix in (".asc", ".blf", ".log", ".csv"))
        if not files:
            raise FileNotFoundError(f"{p}: no can_NNNN.asc/.blf files in this directory")
        return files
    if not p.is_file():
        raise FileNotFoundError(f"no such CAN log: {p}")
    return [p]


def iter_can_log(path: str | Path) -> Iterable:
    """python-can ``Message`` objects of a CAN log (file or session directory), in file order."""
    import can

    for f in can_log_files(path):
        reader = can.LogReader(str(f))
        try:
            yield from reader
        finally:
            stop = getattr(reader, "stop", None)
            if stop is not None:
                stop()


def play_can_log(path: str | Path, bus, *, speed: float = 1.0,
                 stop: Callable[[], bool] | None = None) -> CanPlayback:
    """Send the frames of a CAN log onto an open python-can ``bus`` (module docstring).

    Error and remote frames in the log are not sent (a bus does not transmit those on request).
    ``stop()`` is asked between frames; True ends the playback early.
    """
    import can

    out = CanPlayback()
    w0 = time.monotonic()
    t_first = t_last = None
    msgs = iter_can_log(path)
    if not math.isinf(speed):
        # MessageSync sleeps so that message k goes out (t_k - t_0) after the start; the logged
        # times are first compressed by ``speed``. skip=inf: never jump over a long silence (the
        # flight loop's watchdogs should see it as they would in flight).
        msgs = can.MessageSync(_time_scaled(msgs, speed), timestamps=True, gap=0.0,
                               skip=math.inf)
    for msg in msgs:
        if stop is not None and stop():
            break
        if t_first is None:
            t_first = msg.timestamp
        t_last = msg.timestamp
        if msg.is_error_frame or msg.is_remote_frame:
            out.skipped += 1
            continue
        tx = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), dlc=msg.dlc,
                         is_extended_id=msg.is_extended_id, is_fd=msg.is_fd)
        try:
            bus.send(tx, timeout=1.0)
            out.frames += 1
        except can.CanError:
            out.errors += 1
    # the timestamps seen here are compressed by ``speed`` (when paced): the log's own span
    scale = 1.0 if math.isinf(speed) else speed
    out.log_span_s = 0.0 if t_first is None else float(t_last - t_first) * scale
    out.wall_s = time.monotonic() - w0
    return out


def _time_scaled(msgs, speed: float):
    """The messages with their timestamps compressed ``speed`` times about the first one."""
    t0 = None
    for m in msgs:
        if t0 is None:
            t0 = m.timestamp
        if speed != 1.0:
            m.timestamp = t0 + (m.timestamp - t0) / speed
        yield m
