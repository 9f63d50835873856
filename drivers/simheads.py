"""Simulated sensor heads: the truth simulator's samples sent as the real heads would send them.

The chain, per sample of :func:`ads.sim.sample_stream` (body frame, SI, per-head ``seq``)::

    FaultInjector.sample   sensor faults (dropout, noise burst, stuck axis, time jump)
    SimHeads.reading       body -> sensor frame (R_BS^T of the layout), sensor time in ticks
    CanHeadWriter          DBC frames on any python-can bus  (+ CAN transport faults)
    SerialHeadWriter       COBS packets on any pyserial port (+ serial transport faults)

and two side channels written as the run goes (flushed every ``flush_s`` of wall time):

* ``truth``: a sensor log in the CSV contract (docs/conventions.md): what the heads sent (after sensor
  faults; a dropped sample is an empty cell), ``sun_x..z`` combined from the heads that saw the
  sun, the references ``sun_ref``/``mag_ref`` and the truth ``q``, ``w``, ``eclipse``, ``tau``;
  extra columns ``sun<i>_x..z`` per head.
* ``sent``: one row per sample the heads produced: ``t_s, kind, sensor_id, seq, route, sent,
  valid, x, y, z`` (body, before quantisation), ``t_sent_s`` (the time in the frame) and
  ``faults`` (``;``-separated: the sensor faults, plus ``damaged`` when a transport fault hit
  its bytes). Tests match what the reader returns against it.

Pacing: sample ``t_s`` is sent at wall time ``start + (t_s - t_first) / speed``;
``speed=math.inf`` sends as fast as the transports take it.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from ads.samples import Sample, SensorKind, TruthSample
from drivers.base import RawReading, RawTime, SensorLayout
from drivers.faults import FaultInjector


#: a head sends its time frame once per this much of its clock, s ...
TIME_FRAME_PERIOD_S = 1.0
#: ... and after every sample of this long after its boot, s (so a reader anchors at once)
TIME_FRAME_BURST_S = 1.0


class SimHeads:
    """Body-frame samples -> :class:`RawReading` in each head's frame and time ticks, and the
    heads' time frames (:meth:`time_frame`).

    ``boot`` is the heads' boot counter (modulo 256): a real head counts its boots in
    non-volatile memory; ``ads sim`` takes ``--boot`` or the wall clock's second modulo 256,
    so a restarted ``ads sim`` is a new boot.
    """

    def __init__(self, layout: SensorLayout, boot: int = 0,
                 frame_period_s: float = TIME_FRAME_PERIOD_S,
                 burst_s: float = TIME_FRAME_BURST_S):
        self.layout = layout
        self.boot = int(boot) % 256
        self.frame_period_s = frame_period_s
        self.burst_s = burst_s
        self._R_SB = {c.key: np.asarray(c.R_BS, dtype=float).T for c in layout.sensors}
        self._frames: dict = {}        # head -> (head time of its first sample, of its last frame)

    def booting(self, s: Sample) -> bool:
        """True before head ``s``'s first sample since boot: its first time frame goes before
        that sample, so that a reader knows of the new boot before any sample of it."""
        return (s.kind, s.sensor_id) not in self._frames

    def time_frame(self, s: Sample, tick_s: float, seq_mod: int, full_mod: int,
                   t_mod: int) -> RawTime | None:
        """The time frame head ``s`` sends with sample ``s`` (its clock, not a faulted
        timestamp), or None: before its first sample since boot, after every sample of its first
        ``burst_s``, then after one sample per ``frame_period_s``."""
        key = (s.kind, s.sensor_id)
        first, last = self._frames.get(key, (s.t_s, -math.inf))
        if s.t_s - first < self.burst_s or s.t_s - last >= self.frame_period_s - 1e-9:
            self._frames[key] = (first, s.t_s)
            return RawTime(s.kind, s.sensor_id, s.seq % seq_mod, seq_mod,
                           int(round(s.t_s / tick_s)) % full_mod, full_mod, t_mod, tick_s,
                           self.boot)
        self._frames.setdefault(key, (first, last))
        return None

    def reading(self, s: Sample, tick_s: float, seq_mod: int, t_mod: int) -> RawReading:
        R = self._R_SB.get((s.kind, s.sensor_id))
        if R is None:
            raise KeyError(f"{s.kind.value}{s.sensor_id} is not in the sensor layout "
                           f"(layout sensors: {[c.name for c in self.layout.sensors]})")
        v_S = R @ s.value if s.valid else np.full(3, np.nan)
        ticks = int(round(s.t_s / tick_s)) % t_mod
        return RawReading(s.kind, s.sensor_id, s.seq % seq_mod, seq_mod, ticks, t_mod, tick_s,
                          tuple(float(x) for x in v_S), bool(s.valid), False)


class CanHeadWriter:
    """Sends readings as DBC frames on a python-can bus."""

    route = "can"

    def __init__(self, bus, faults: FaultInjector | None = None, codec=None,
                 send_timeout_s: float = 2.0):
        import can

        from drivers.codecs.can_frames import FULL_TIME_MOD, SEQ_MOD, TIME_MOD, CanFrameCodec

        self._can = can
        self.bus = bus
        self.codec = codec or CanFrameCodec()
        self.faults = faults
        self.send_timeout_s = send_timeout_s
        self.tick_s, self.seq_mod, self.t_mod = self.codec.tick_s, SEQ_MOD, TIME_MOD
        self.full_mod = FULL_TIME_MOD
        self.frames_sent = 0
        self.send_errors = 0

    def send_time(self, rt: RawTime) -> bool:
        """Send a head's time frame; True if a transport fault damaged it."""
        return self._send_frames(self.codec.encode_time(rt))

    def send(self, raw: RawReading) -> bool:
        """Send one reading; True if a transport fault damaged one of its frames."""
        return self._send_frames(self.codec.encode(raw))

    def _send_frames(self, encoded) -> bool:
        damaged = False
        for fid, data in encoded:
            frames = [(fid, data)]
            if self.faults is not None:
                frames, hit = self.faults.can_frame(fid, data)
                damaged |= hit
            for f_id, f_data in frames:
                msg = self._can.Message(arbitration_id=f_id, data=f_data, dlc=len(f_data),
                                        is_extended_id=False)
                try:
                    self.bus.send(msg, timeout=self.send_timeout_s)
                    self.frames_sent += 1
                except self._can.CanError:
                    self.send_errors += 1      # a full TX queue drops the frame, as hardware does
        return damaged

    def flush(self) -> None:
        pass


class SerialHeadWriter:
    """Writes readings as COBS packets on a pyserial port (one write per time step)."""

    route = "serial"

    def __init__(self, port, faults: FaultInjector | None = None):
        from drivers.codecs import serial_frames as sf

        self._encode = sf.encode_packet
        self._encode_time = sf.encode_time_packet
        self.full_mod = sf.FULL_TIME_MOD
        self.port = port
        self.faults = faults
        self.tick_s, self.seq_mod, self.t_mod = sf.TICK_S, sf.SEQ_MOD, sf.TIME_MOD
        self._out = bytearray()
        self.bytes_sent = 0

    def send_time(self, rt: RawTime) -> bool:
        return self._send_packet(self._encode_time(rt))

    def send(self, raw: RawReading) -> bool:
        return self._send_packet(self._encode(raw))

    def _send_packet(self, pkt: bytes) -> bool:
        damaged = False
        if self.faults is not None:
            pkt, damaged = self.faults.serial_bytes(pkt)
        self._out += pkt
        return damaged

    def flush(self) -> None:
        if self._out:
            self.port.write(bytes(self._out))
            self.bytes_sent += len(self._out)
            self._out.clear()


SENT_COLUMNS = ("t_s", "kind", "sensor_id", "seq", "route", "sent", "valid", "x", "y", "z",
                "t_sent_s", "faults")


class TruthWriter:
    """The truth side channel: a sensor log in the CSV contract, one row per time step."""

    def __init__(self, path, n_sun: int, meta: dict | None = None):
        from ads.sensorlog import LogWriter

        self.n_sun = n_sun
        self._extra = [f"sun{i}_{a}" for i in range(n_sun) for a in "xyz"]
        self._w = LogWriter(path, groups=("sun_I", "mag_I", "q_ib", "omega_B", "eclipse",
                                          "tau_B"), meta=meta, extra=self._extra)
        self._rows: list[dict] = []
        self._row: dict | None = None

    def truth(self, ts: TruthSample) -> None:
        self._end_row()
        self._row = {"t": ts.t_s, "gyro_B": np.full(3, np.nan), "mag_B": np.full(3, np.nan),
                     "heads": np.full((self.n_sun, 3), np.nan), "sun_I": ts.sun_I,
                     "mag_I": ts.mag_I, "q_ib": ts.q_ib, "omega_B": ts.omega_B,
                     "eclipse": float(ts.eclipse), "tau_B": ts.tau_B}

    def sample(self, s: Sample) -> None:
        r = self._row
        if r is None or s.t_s != r["t"]:
            return                               # no truth for this step (truth off)
        if s.kind is SensorKind.GYRO:
            r["gyro_B"] = s.value
        elif s.kind is SensorKind.MAG:
            r["mag_B"] = s.value
        elif s.valid and s.sensor_id < self.n_sun:
            r["heads"][s.sensor_id] = s.value

    def _end_row(self) -> None:
        if self._row is not None:
            self._rows.append(self._row)
            self._row = None

    def flush(self, final: bool = False) -> None:
        if final:
            self._end_row()
        if not self._rows:
            return
        from ads.models.sensors import combine_sun_heads

        rows, self._rows = self._rows, []
        heads = np.stack([r["heads"] for r in rows])                 # (K, H, 3)
        arrays = {g: np.stack([np.asarray(r[g], dtype=float) for r in rows])
                  for g in ("gyro_B", "mag_B", "sun_I", "mag_I", "q_ib", "omega_B", "tau_B")}
        arrays["eclipse"] = np.array([r["eclipse"] for r in rows])
        arrays["sun_B"] = combine_sun_heads(heads)
        for i in range(self.n_sun):
            for j, a in enumerate("xyz"):
                arrays[f"sun{i}_{a}"] = heads[:, i, j]
        self._w.write(np.array([r["t"] for r in rows]), **arrays)

    def close(self) -> None:
        self.flush(final=True)
        self._w.close()


class SentLog:
    """What the heads produced, one CSV row per sample (see the module docstring)."""

    def __init__(self, path):
        self._f = open(path, "w", newline="", encoding="utf-8")
        self._w = csv.writer(self._f)
        self._w.writerow(SENT_COLUMNS)

    def row(self, s: Sample, sent: Sample | None, route: str, faults: list[str]) -> None:
        v = (sent or s).value
        self._w.writerow([repr(s.t_s), s.kind.value, s.sensor_id, s.seq, route,
                          int(sent is not None), int(s.valid), *(repr(float(x)) for x in v),
                          repr(sent.t_s) if sent is not None else "", ";".join(faults)])

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


@dataclass
class RunStats:
    samples: int = 0
    sent: int = 0
    damaged: int = 0
    time_frames: int = 0
    t_last_s: float = math.nan
    wall_s: float = 0.0
    max_lag_s: float = 0.0


def run_heads(stream: Iterable[Sample | TruthSample], layout: SensorLayout,
              writers: dict[SensorKind, object], *, speed: float = 1.0,
              faults: FaultInjector | None = None, truth: TruthWriter | None = None,
              sent_log: SentLog | None = None, flush_s: float = 0.2,
              clock: Callable[[], float] = time.monotonic, sleep=time.sleep,
              should_stop: Callable[[], bool] = lambda: False, boot: int = 0,
              time_frames: bool = True) -> RunStats:
    """Send ``stream`` through ``writers`` (sensor kind -> writer) at ``speed`` x real time,
    each head's time frames after its samples (``time_frames``) with boot counter ``boot``."""
    heads = SimHeads(layout, boot=boot)
    stats = RunStats()
    wall0 = clock()
    t0 = None
    last_flush = wall0
    used = {w for w in writers.values()}
    for item in stream:
        if should_stop():
            break
        if t0 is None:
            t0 = item.t_s
        if math.isfinite(speed):
            ahead = (item.t_s - t0) / speed - (clock() - wall0)   # s of wall time early
            if ahead > 0:
                for w in used:
                    w.flush()
                sleep(ahead)
            else:
                stats.max_lag_s = max(stats.max_lag_s, -ahead)
        if isinstance(item, TruthSample):
            if truth is not None:
                truth.truth(item)
            continue
        stats.samples += 1
        stats.t_last_s = item.t_s
        writer = writers.get(item.kind)
        hits: list[str] = []
        sent = item
        if faults is not None:
            sent, hits = faults.sample(item)
        if truth is not None and sent is not None:
            truth.sample(Sample(item.kind, item.t_s, sent.value, sent.valid, item.sensor_id,
                                item.seq))
        if writer is not None and sent is not None:
            raw = heads.reading(sent, writer.tick_s, writer.seq_mod, writer.t_mod)
            first = time_frames and heads.booting(item)
            rt = None
            if time_frames:
                rt = heads.time_frame(item, writer.tick_s, writer.seq_mod, writer.full_mod,
                                      writer.t_mod)
            hit = False
            if rt is not None and first:
                hit |= writer.send_time(rt)
            hit |= writer.send(raw)
            if rt is not None:
                if not first:
                    hit |= writer.send_time(rt)
                stats.time_frames += 1
            if hit:
                hits.append("damaged")
                stats.damaged += 1
            stats.sent += 1
        if sent_log is not None:
            sent_log.row(item, sent if writer is not None else None,
                         writer.route if writer is not None else "", hits)
        now = clock()
        if now - last_flush >= flush_s:
            for w in used:
                w.flush()
            if truth is not None:
                truth.flush()
            if sent_log is not None:
                sent_log.flush()
            last_flush = now
    for w in used:
        w.flush()
    stats.wall_s = clock() - wall0
    return stats
