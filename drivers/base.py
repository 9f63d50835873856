"""The sensor interface: configuration, health counters, and the reader's template method.

How the pieces fit (python-can's pattern, ``can/bus.py``)::

    SensorBus.poll(timeout_s)            public, final: the shared work
      ├─ self._recv_raw(timeout_s)       private hook, one per transport backend
      │    CanSensorBus    (drivers.can)     python-can frames -> CanFrameDecoder -> RawReading
      │    SerialSensorBus (drivers.serial)  pyserial bytes    -> Deframer        -> RawReading
      └─ for each RawReading: SensorChannel.accept()
           sample time from the head's own chain and its time frames (docs/drivers.md,
           "Sample time"), time/sequence consistency (dropouts, stale, reorders, restarts,
           undecided), the kind's range check (GyroChannel, MagChannel, SunChannel),
           the mounting rotation into the body frame, the validity flag, the counters
           -> ads.samples.Sample (SI, body frame) in arrival order

A backend only turns bytes into :class:`RawReading` (sensor frame, SI, wrapped counters) and
counts what it could not decode; it never sees mounting, ranges or time. Bad hardware data is
counted and skipped, never raised (F Prime's rule); bad configuration raises
:class:`DriverConfigError` naming what is wrong.
"""

from __future__ import annotations

import abc
import math
import select
import time
from collections import deque
from dataclasses import dataclass, fields
from typing import Callable, Iterable, Mapping

import numpy as np

from ads.samples import Sample, SensorKind


class DriverConfigError(ValueError):
    """A configuration string or sensor layout is wrong (raised at open time, never in poll)."""


# --- Configuration ---------------------------------------------------------------------------

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def head_mounting(boresight_B) -> tuple:
    """Rotation ``R_BS`` (sensor -> body) of a sun head whose boresight (head +z) is ``boresight_B``.

    The head's x axis is ``normalize(a x n)`` with ``a`` the body z axis (body x when the
    boresight is within 25 deg of body z), y completes the right-handed triad. A real head's
    in-plane clocking comes from its mechanical drawing; put it in the layout's ``R_BS``.
    """
    n = np.asarray(boresight_B, dtype=float)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise DriverConfigError(f"sun head boresight {boresight_B!r} is not a non-zero 3-vector")
    n = n / np.linalg.norm(n)
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, n)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.column_stack([x, y, n])
    return tuple(tuple(float(v) for v in row) for row in R)


@dataclass(frozen=True)
class SensorConfig:
    """One sensor as the reader sees it.

    ``R_BS`` rotates a vector from the sensor's own frame into the body frame
    (``v_B = R_BS @ v_S``). ``rate_hz`` is the nominal sample rate (sequence/time consistency).
    ``range_si`` bounds each axis (gyro rad/s, magnetometer T); for a sun head it is the largest
    accepted angle from the boresight (rad).
    """

    kind: SensorKind
    sensor_id: int = 0
    rate_hz: float = 10.0
    range_si: float = math.inf
    R_BS: tuple = _IDENTITY

    def __post_init__(self):
        R = np.asarray(self.R_BS, dtype=float)
        where = f"{self.kind.value}{self.sensor_id}"
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise DriverConfigError(f"{where}: R_BS is not a proper rotation matrix: {self.R_BS!r}")
        if not (self.rate_hz > 0):
            raise DriverConfigError(f"{where}: rate_hz must be > 0, got {self.rate_hz!r}")
        if not (self.range_si > 0):
            raise DriverConfigError(f"{where}: range_si must be > 0, got {self.range_si!r}")

    @property
    def key(self) -> tuple[SensorKind, int]:
        return (self.kind, self.sensor_id)

    @property
    def name(self) -> str:
        return f"{self.kind.value}{self.sensor_id}"


@dataclass(frozen=True)
class SensorLayout:
    """All sensors of the spacecraft: what the reader expects and the simulated heads emit."""

    sensors: tuple[SensorConfig, ...]

    def __post_init__(self):
        keys = [s.key for s in self.sensors]
        if len(set(keys)) != len(keys):
            raise DriverConfigError(f"sensor layout lists a sensor twice: {keys}")

    @classmethod
    def from_suite(cls, suite=None, sun_margin_rad: float = 10 * math.pi / 180) -> "SensorLayout":
        """The layout of an :class:`ads.config.SensorSuite`: gyro 0, magnetometer 0, one sun
        head per face of ``suite.sun.faces_B`` (head ``i`` looks along face ``i``), all mounted as
        the suite says (gyro and magnetometer aligned with the body)."""
        from ads.config import SUITE_DEFAULT

        suite = suite or SUITE_DEFAULT
        sensors = [
            SensorConfig(SensorKind.GYRO, 0, suite.gyro.rate_hz, suite.gyro.range_rad_s),
            SensorConfig(SensorKind.MAG, 0, suite.mag.rate_hz, suite.mag.range_T),
        ]
        sun_range = min(suite.sun.fov_half_angle_rad + sun_margin_rad, math.pi / 2)
        for i, face in enumerate(suite.sun.faces_B):
            sensors.append(SensorConfig(SensorKind.SUN, i, suite.sun.rate_hz, sun_range,
                                        head_mounting(face)))
        return cls(tuple(sensors))

    @classmethod
    def from_scenario(cls, scenario) -> "SensorLayout":
        """The layout a simulated scenario's heads have (``ads.sim.scenarios``): its sensors, its
        rates and its sun faces (``sun_faces="all"`` puts a head on each of the six faces)."""
        from dataclasses import replace

        from ads.sim.scenarios import SUN_FACES_ALL, get_scenario

        scn = get_scenario(scenario) if isinstance(scenario, str) else scenario
        s = scn.sensor_suite()
        if scn.sun_faces == "all":
            s = replace(s, sun=replace(s.sun, faces_B=SUN_FACES_ALL))
        return cls.from_suite(s)

    @classmethod
    def from_dict(cls, d: Mapping) -> "SensorLayout":
        """From a parsed TOML/JSON table ``{"sensor": [{kind, id, rate_hz, range, R_BS |
        boresight_B}, ...]}``; ``grade`` (an ads.config grade) supplies what a sensor omits."""
        from ads.config import suite

        base = cls.from_suite(suite(d.get("grade", "default")))
        defaults = {s.key: s for s in base.sensors}
        out = []
        for i, entry in enumerate(d.get("sensor", [])):
            where = f"sensor[{i}]"
            try:
                kind = SensorKind(entry["kind"])
            except (KeyError, ValueError):
                raise DriverConfigError(f"{where}: kind must be one of "
                                        f"{[k.value for k in SensorKind]}") from None
            sid = int(entry.get("id", 0))
            dflt = defaults.get((kind, sid)) or SensorConfig(kind, sid)
            if "boresight_B" in entry:
                R = head_mounting(entry["boresight_B"])
            else:
                R = tuple(tuple(map(float, r)) for r in entry.get("R_BS", dflt.R_BS))
            unknown = set(entry) - {"kind", "id", "rate_hz", "range", "R_BS", "boresight_B"}
            if unknown:
                raise DriverConfigError(f"{where}: unknown keys {sorted(unknown)}")
            out.append(SensorConfig(kind, sid, float(entry.get("rate_hz", dflt.rate_hz)),
                                    float(entry.get("range", dflt.range_si)), R))
        return cls(tuple(out)) if out else base

    def get(self, kind: SensorKind, sensor_id: int = 0) -> SensorConfig:
        for s in self.sensors:
            if s.kind is kind and s.sensor_id == sensor_id:
                return s
        raise KeyError(f"no {kind.value}{sensor_id} in the sensor layout")


# --- The raw reading a codec produces ------------------------------------------------------

@dataclass(slots=True)
class RawReading:
    """What a frame says, before the reader interprets it.

    ``value_S``: 3 floats, SI, in the sensor's own frame. ``seq`` and ``t_ticks`` are the
    sensor's wrapped counters (modulo ``seq_mod`` and ``t_mod``); one tick is ``tick_s`` seconds.
    """

    kind: SensorKind
    sensor_id: int
    seq: int
    seq_mod: int
    t_ticks: int
    t_mod: int
    tick_s: float
    value_S: tuple
    valid: bool = True
    saturated: bool = False


@dataclass(slots=True)
class RawTime:
    """What a head's time frame says: its clock in full at the sample ``seq`` it follows.

    ``ticks`` is the head's clock (modulo ``full_mod``) in ticks of ``tick_s``, the same clock
    as the narrow ``t_ticks`` of its samples (modulo ``t_mod``); ``boot`` the head's boot
    counter (modulo ``boot_mod``): a new value means the head restarted.
    """

    kind: SensorKind
    sensor_id: int
    seq: int
    seq_mod: int
    ticks: int
    full_mod: int
    t_mod: int
    tick_s: float
    boot: int
    boot_mod: int = 256


# --- Health counters -----------------------------------------------------------------------

@dataclass
class SensorHealth:
    """Counters of one sensor since the reader opened (monotonic, never reset by the driver)."""

    frames: int = 0          # frames attributed to this sensor (CAN: each half; serial: packets)
    samples: int = 0         # samples returned to the caller
    invalid: int = 0         # ... of which flagged invalid by the sensor itself (no sun, saturated)
    decode_errors: int = 0   # wrong DLC / length for this sensor's frame, undecodable content
    crc_errors: int = 0      # end-to-end CRC failed (CAN: per frame; serial: see BusHealth)
    unpaired: int = 0        # CAN half-sample whose partner never came
    dropouts: int = 0        # samples missing by sequence number / sensor time
    stale: int = 0           # duplicate or not newer than the last accepted sample
    time_jumps: int = 0      # sensor time inconsistent with its sequence or with the bus time
    time_resyncs: int = 0    # the sensor's clock stepped and was re-acquired
    out_of_range: int = 0    # value outside the sensor's range or not finite
    time_frames: int = 0     # the head's time frames received (its clock in full + boot counter)
    restarts: int = 0        # the head restarted (new boot counter): its clock re-anchored
    reordered: int = 0       # samples older than one already returned, placed at their own time
    undecided: int = 0       # samples dropped because their time could not be decided
    bad_time_frames: int = 0  # time frames contradicted by the samples around them
    last_t_s: float = math.nan

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class BusHealth:
    """Counters of one transport: what could not be attributed to a sensor."""

    bytes_in: int = 0          # serial: every byte read
    bytes_framed: int = 0      # serial: bytes of packets that decoded (CRC good)
    bytes_discarded: int = 0   # serial: bytes thrown away (bad COBS, length, CRC, overlong junk)
    frames_in: int = 0         # CAN frames or serial packets seen
    unknown_id: int = 0        # CAN ID / serial message id that names no sensor
    bad_frames: int = 0        # CAN error/remote/FD-where-classic frames; serial bad COBS/length
    crc_errors: int = 0        # serial packets whose CRC failed (the sensor cannot be trusted)
    resyncs: int = 0           # serial: packets recovered from inside a damaged chunk
    unknown_sensor: int = 0    # decoded fine but the layout has no such sensor
    io_errors: int = 0         # transport raised (device gone, read error); retried next poll

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# --- Per-sensor interpretation (the kind-specific checks) ----------------------------------

class SensorChannel:
    """One sensor's state in the reader: time/sequence tracking, range check, mounting.

    Subclasses implement only :meth:`_in_range` (and may override :meth:`_to_body`).
    """

    kind: SensorKind

    def __init__(self, config: SensorConfig, health: SensorHealth | None = None,
                 time_tol_frac: float = 0.3):
        if config.kind is not self.kind:
            raise DriverConfigError(f"{type(self).__name__} given a {config.kind.value} config")
        self.config = config
        self.health = health if health is not None else SensorHealth()
        self._R = np.asarray(config.R_BS, dtype=float)
        self._period_s = 1.0 / config.rate_hz
        self._tol_s = max(time_tol_frac * self._period_s, 1e-3)
        self._last: tuple[float, int, int] | None = None   # (t_s, seq wrapped, seq unwrapped)
        self._candidate: tuple[float, int] | None = None   # a rejected (t_s, seq): clock step?
        self._held: tuple[RawReading, float] | None = None  # first reading, awaiting its second
        # the head's own time chain (docs/drivers.md, "Sample time"): every placement is made
        # from the newest placed sample or time frame of this head, in integer head ticks
        self._chain_tol_s = time_tol_frac * self._period_s
        self._ref: tuple[int, int, int] | None = None   # (head ticks, seq wrapped, seq unwrapped)
        self._seq_u_last: int | None = None              # newest unwrapped seq returned
        self._offset_s = 0.0            # mission time - head time, s (0: the head keeps mission time)
        self.frames = False             # the head's time is taken from its time frames
        self._boot: int | None = None   # boot counter of the anchored clock
        self._cand: tuple[int, int, int] | None = None   # (ticks, seq, boot): an unconfirmed frame
        self._pending: list[RawReading] = []             # samples waiting for a time frame
        self._max_pending = int(4 * config.rate_hz) + 8  # 4 s of samples
        self._recent: deque = deque(maxlen=32)           # (seq, narrow ticks) returned lately
        self.events: list[str] = []     # what an operator should hear (restart, re-anchor)
        self._tick_s = 1e-5             # the head's tick, s (set by its frames)
        self.legacy_after = int(3 * config.rate_hz) + 2   # samples with no time frame: legacy

    # the kind's hooks ------------------------------------------------------------------------
    def _in_range(self, x: float, y: float, z: float) -> bool:  # pragma: no cover - abstract
        """Is the finite sensor-frame value (x, y, z) within the sensor's range?"""
        raise NotImplementedError

    def _to_body(self, x: float, y: float, z: float) -> np.ndarray:
        """The body-frame (3,) value of a sensor-frame reading."""
        return self._R @ (x, y, z)

    # the shared work -------------------------------------------------------------------------
    def _steps(self, t_s: float, seq: int, t0_s: float, seq0: int, seq_mod: int) -> int:
        """Sample periods from (t0, seq0) to (t, seq): k >= 1, or 0 when time and sequence
        disagree. The time must sit on the sensor's sample grid (tolerance 0.3 period plus 1 %
        of the gap, for a sensor clock off its nominal rate); a gap shorter than half the
        sequence wrap must also match the sequence counter."""
        dt = t_s - t0_s
        k = round(dt / self._period_s)
        if k < 1 or abs(dt - k * self._period_s) > self._tol_s + 0.01 * dt:
            return 0
        if k < seq_mod // 2 and (seq - seq0) % seq_mod != k:
            return 0
        return k

    def accept(self, raw: RawReading, t_s: float, bus_ok: bool = True, anchored: bool = True,
               may_resync: bool | None = None) -> tuple[Sample, ...]:
        """Judge one reading already placed on the bus time axis.

        Parameters
        ----------
        raw : the decoded reading; ``t_s`` its unwrapped time, s.
        bus_ok : the time agrees with the bus (:class:`TimeBase`).
        anchored : the bus has a time reference. Until it has, a channel's first reading is
            held until its second confirms it (time and sequence agree), so that one bad
            timestamp cannot set the reference; both are then returned together.
        may_resync : whether a clock step may be re-acquired now (default: ``bus_ok``).

        Returns
        -------
        The samples released (none, one, or two at start-up), body frame; rejections counted.
        """
        h = self.health
        if may_resync is None:
            may_resync = bus_ok
        held = None
        if self._last is None:
            k, seq_u = (1, raw.seq) if bus_ok else (0, 0)
            if self._held is not None:
                held_raw, held_t = self._held
                self._held = None
                kh = self._steps(t_s, raw.seq, held_t, held_raw.seq, raw.seq_mod)
                if kh:                            # the two agree: release both
                    held = self._judge(held_raw, held_t, held_raw.seq)
                    k, seq_u = kh, held_raw.seq + kh
                    h.dropouts += kh - 1
                else:
                    h.time_jumps += 1             # one of the two is wrong: drop the older
                    if not anchored:
                        self._held = (raw, t_s)
                        return ()
            elif not anchored:
                self._held = (raw, t_s)
                return ()
        else:
            t0, seq0, seq_u0 = self._last
            if raw.seq == seq0 and abs(t_s - t0) <= self._tol_s:
                h.stale += 1                       # the same sample again
                return ()
            k = self._steps(t_s, raw.seq, t0, seq0, raw.seq_mod) if bus_ok else 0
            seq_u = seq_u0 + k
            if k:
                h.dropouts += k - 1
        if k == 0:
            cand = self._candidate
            if cand is not None and may_resync and \
                    self._steps(t_s, raw.seq, cand[0], cand[1], raw.seq_mod):
                # two readings agree with each other but not with the past, and the bus does
                # not contradict them: the sensor clock stepped (reset, resync). Re-acquire
                # rather than reject it forever.
                h.time_resyncs += 1
                seq_u = raw.seq if self._last is None else self._last[2] + 1
            else:
                self._candidate = (t_s, raw.seq)
                if self._last is not None and bus_ok and t_s <= self._last[0]:
                    h.stale += 1                   # older than what we already have
                else:
                    h.time_jumps += 1
                return ()
        self._candidate = None
        s = self._judge(raw, t_s, seq_u)
        if held is None:
            return () if s is None else (s,)
        return tuple(x for x in (held, s) if x is not None)

    def release_held(self, bus_ok: bool) -> tuple[Sample, ...]:
        """The bus just got its time reference: judge a held first reading against it."""
        if self._held is None or self._last is not None:
            return ()
        raw, t_s = self._held
        self._held = None
        if not bus_ok:
            self.health.time_jumps += 1
            self._candidate = (t_s, raw.seq)
            return ()
        s = self._judge(raw, t_s, raw.seq)
        return () if s is None else (s,)

    # --- time from the head's own chain and its time frames ---------------------------------
    #: how far back (samples) a sample may be placed behind its head's newest: a reorder of a
    #: head's own output (CAN transmit buffers of different priority) is a few samples at most
    MAX_REORDER = 4

    def _chain(self, ref: tuple, raw: RawReading, max_back: int = MAX_REORDER
               ) -> tuple[int, int] | None:
        """``(head ticks, sample steps)`` of ``raw`` placed from ``ref`` (ticks, seq, ...), or
        None when its narrow time and its sequence counter do not agree on one placement.

        Forward: the narrow time gap ``d`` (modulo the field's wrap) must be a whole number
        ``j >= 1`` of sample periods (within 0.3 period) and ``j`` must equal the sequence step
        modulo the counter's wrap. A gap of a whole number of time wraps changes ``j`` by a
        non-multiple of the counter's wrap (CAN: 838.86 gyro periods per wrap, 256 per counter
        wrap; the first alias is 625 wraps, 7.3 h) so it is refused, not placed a wrap off.
        Backward (a reordered older sample): the same, up to ``max_back`` samples (held
        samples judged against the time frame that came after them: half the counter's wrap).
        Steps 0: the same sample as the reference (the sample a time frame follows).
        """
        W, m = raw.t_mod, raw.seq_mod
        p = self._period_s / raw.tick_s
        tol = self._chain_tol_s / raw.tick_s
        r_ticks, r_seq = ref[0], ref[1]
        d = (raw.t_ticks - r_ticks) % W
        g = (raw.seq - r_seq) % m
        if d == 0:
            return (r_ticks, 0) if g == 0 else None
        j = round(d / p)
        if j >= 1 and abs(d - j * p) <= tol and j % m == g:
            return r_ticks + d, j
        b = W - d
        jb = round(b / p)
        if 1 <= jb <= min(max_back, m // 2 - 1) and 2 * b <= W and abs(b - jb * p) <= tol \
                and jb == (r_seq - raw.seq) % m:
            return r_ticks - b, -jb
        return None

    def _agrees(self, ref: tuple, ticks: int, seq: int, seq_mod: int, tick_s: float) -> int | None:
        """Sample steps from ``ref`` to a time frame (full-width ``ticks``, ``seq``), or None
        when the frame is not on the head's sample grid at the step its sequence says."""
        G = ticks - ref[0]
        p = self._period_s / tick_s
        j = round(G / p)
        if abs(G - j * p) <= self._chain_tol_s / tick_s and j % seq_mod == (seq - ref[1]) % seq_mod:
            return j
        return None

    def offer(self, raw: RawReading, tb: "TimeBase") -> tuple[Sample, ...]:
        """A sample of a head that sends time frames (:attr:`frames`): placed from the head's
        own chain, or held until a time frame decides it (then released at its own time), or
        dropped and counted ``undecided``. Never placed from the reader's clock."""
        h = self.health
        if (raw.seq, raw.t_ticks) in self._recent:
            h.stale += 1
            return ()
        ref, cand = self._ref, self._cand
        pr = self._chain(ref, raw) if ref is not None else None
        if cand is None:
            if pr is not None:
                return self._place(raw, pr)
            return self._hold(raw)
        pc = self._chain(cand, raw)
        if pc is not None and pr is None:          # the sample confirms the new time frame
            out = self._confirm(tb)
            placed = self._chain(self._ref, raw)
            return out + (self._place(raw, placed) if placed is not None else self._hold(raw))
        if pr is not None and pc is None:          # the sample contradicts it: a bad frame
            self._cand = None
            h.bad_time_frames += 1
            return self._place(raw, pr) + self._resolve_pending()
        return self._hold(raw)

    def time_frame(self, rt: RawTime, tb: "TimeBase") -> tuple[Sample, ...]:
        """A time frame: the head's clock in full at sample ``rt.seq``, and its boot counter.

        One that continues the head's chain (same boot, on the sample grid at the step its
        sequence says) becomes the reference, bridging a gap of any length. One that does not
        (a restart, a clock step, a corrupted frame, the first one) is a candidate, confirmed
        by the next time frame or sample that agrees with it and not with the old chain.
        """
        h = self.health
        h.time_frames += 1
        self.frames = True
        self._tick_s = rt.tick_s
        ticks = rt.ticks
        ref = self._ref
        base = ref[0] if ref is not None else (self._cand[0] if self._cand is not None else None)
        if base is not None:                        # unwrap the full-width field (127 days)
            half = rt.full_mod // 2
            ticks = base + (rt.ticks - base + half) % rt.full_mod - half
        if ref is not None:
            j = self._agrees(ref, ticks, rt.seq, rt.seq_mod, rt.tick_s)
            if j is not None and j >= 0:            # going back in time is a restart
                if rt.boot != self._boot and self._boot is not None:
                    # a new boot whose clock and counter go on where the chain is: counted
                    # and said, nothing to re-anchor (its samples already chain)
                    h.restarts += 1
                    self._event(f"{self.config.name} restart b{self._boot}->{rt.boot}: "
                                f"clock goes on")
                self._boot = rt.boot
                self._cand = None
                if j > 0:
                    self._ref = (ticks, rt.seq, ref[2] + j)
                return self._resolve_pending()
        cand = self._cand
        if cand is not None and rt.boot == cand[2]:
            j = self._agrees(cand, ticks, rt.seq, rt.seq_mod, rt.tick_s)
            if j is not None and j >= 0:
                out = self._confirm(tb)
                r = self._ref
                j = self._agrees(r, ticks, rt.seq, rt.seq_mod, rt.tick_s)
                if j is not None and j > 0:
                    self._ref = (ticks, rt.seq, r[2] + j)
                return out + self._resolve_pending()
        self._cand = cand = (ticks, rt.seq, rt.boot)
        # a held sample that agrees with the new frame and not with the old chain confirms it
        # (at start-up and after a restart: the sample the frame follows is already held)
        for raw in self._pending:
            if self._chain(cand, raw, raw.seq_mod // 2) is not None and \
                    (ref is None or self._chain(ref, raw) is None):
                return self._confirm(tb)
        return ()

    def _confirm(self, tb: "TimeBase") -> tuple[Sample, ...]:
        """The candidate time frame becomes the head's reference (first anchor, restart or
        clock step) and the held samples are judged against it."""
        h = self.health
        ticks, seq, boot = self._cand
        self._cand = None
        t_head = ticks * self._tick_s
        name = self.config.name
        first = self._boot is None and self._ref is None
        off = 0.0
        if first:
            what = None    # the first clock a head shows keeps mission time (it is disciplined)
        else:
            # a restart (new boot counter) or a step of the head's clock: its time is
            # re-anchored to the bus's mission time now (the newest accepted time plus the
            # reader's clock since; 0 offset if the head's clock is within max_skew_s of that),
            # kept after the head's newest sample, and said.
            pred = tb.predicted()
            if abs(pred - t_head) > tb.max_skew_s:
                off = pred - t_head
            # heads that restarted together (one unit, one boot counter) share one offset, so
            # that their samples stay in step with each other
            known = tb.boot_offsets.get(boot)
            if known is not None and tb.clock() - known[1] <= tb.shared_boot_s \
                    and abs(t_head + known[0] - pred) <= tb.shared_boot_s:
                off = known[0]
            last = h.last_t_s
            if last == last and t_head + off <= last:
                off = last + self._period_s - t_head
            if self._boot is not None and boot != self._boot:
                h.restarts += 1
                what = f"restart b{self._boot}->{boot}"
            else:
                h.time_resyncs += 1
                what = "clock step"
            # one line an event, short enough for a STATUSTEXT (50 characters)
            if off:
                self._event(f"{name} {what} re-anchored {off:+.2f} s")
            else:
                self._event(f"{name} {what}: clock agrees")
        if not first:
            tb.boot_offsets[boot] = (off, tb.clock())
        self._offset_s = off
        self._boot = boot
        seq_u = seq if self._seq_u_last is None else self._seq_u_last + 1
        self._ref = (ticks, seq, seq_u)
        return self._resolve_pending()

    def _event(self, text: str) -> None:
        if len(self.events) < 64:
            self.events.append(text)

    def _hold(self, raw: RawReading) -> tuple[Sample, ...]:
        self._pending.append(raw)
        if len(self._pending) > self._max_pending:
            self._pending.pop(0)
            self.health.undecided += 1
        return ()

    def _resolve_pending(self) -> tuple[Sample, ...]:
        """Judge the held samples against the (new) reference; what does not chain is counted
        ``undecided``."""
        if not self._pending or self._ref is None:
            return ()
        pend, self._pending = self._pending, []
        out: list[Sample] = []
        for raw in pend:
            if (raw.seq, raw.t_ticks) in self._recent:
                self.health.stale += 1
                continue
            placed = self._chain(self._ref, raw, raw.seq_mod // 2)
            if placed is None:
                self.health.undecided += 1
                continue
            out.extend(self._place(raw, placed))
        return tuple(out)

    def _place(self, raw: RawReading, placed: tuple[int, int]) -> tuple[Sample, ...]:
        ticks, steps = placed
        ref = self._ref
        seq_u = ref[2] + steps
        newer = steps > 0
        if newer:
            self._ref = (ticks, raw.seq, seq_u)
        self._recent.append((raw.seq, raw.t_ticks))
        s = self._judge(raw, ticks * raw.tick_s + self._offset_s, seq_u, newer, ticks)
        return () if s is None else (s,)

    def _judge(self, raw: RawReading, t_s: float, seq_u: int, newer: bool = True,
               ticks: int | None = None) -> Sample | None:
        """Range, validity and mounting of a reading whose time is accepted."""
        h = self.health
        last_u = self._seq_u_last
        if last_u is None or seq_u > last_u:
            if last_u is not None and self.frames:
                h.dropouts += seq_u - last_u - 1
            self._seq_u_last = seq_u
        elif self.frames:
            h.reordered += 1
            if h.dropouts > 0:
                h.dropouts -= 1                    # counted missing when the gap was passed
        if newer:
            self._last = (t_s, raw.seq, seq_u)
            if ticks is None:
                ticks = round((t_s - self._offset_s) / raw.tick_s)
            if not self.frames:
                self._ref = (ticks, raw.seq, seq_u)
        x, y, z = raw.value_S
        valid = raw.valid and not raw.saturated
        # plain floats, not numpy, for the checks: this runs for every sample (~10 us budget)
        if valid and not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
                          and self._in_range(x, y, z)):
            h.out_of_range += 1                    # a genuine frame: its counters still count
            return None
        h.samples += 1
        if not t_s <= h.last_t_s:
            h.last_t_s = t_s
        if valid:
            value = self._to_body(x, y, z)
        else:
            h.invalid += 1
            value = np.full(3, np.nan)
        return Sample(self.kind, t_s, value, valid, self.config.sensor_id, seq_u)


class GyroChannel(SensorChannel):
    """Rate gyro: ``omega_BN_B`` in rad/s; each axis within ``range_si``."""

    kind = SensorKind.GYRO

    def _in_range(self, x, y, z):
        r = self.config.range_si
        return abs(x) <= r and abs(y) <= r and abs(z) <= r


class MagChannel(GyroChannel):
    """Magnetometer: ``mag_B`` in T; each axis within ``range_si``."""

    kind = SensorKind.MAG


class SunChannel(SensorChannel):
    """Sun head: unit ``sHat_B``; must be a unit vector (1e-3) within ``range_si`` of the
    boresight (head +z). The returned vector is renormalised after the mounting rotation."""

    kind = SensorKind.SUN

    def __init__(self, config, health=None, time_tol_frac=0.3):
        super().__init__(config, health, time_tol_frac)
        self._cos_max = math.cos(config.range_si) if config.range_si < math.pi else -1.0

    def _in_range(self, x, y, z):
        n = math.sqrt(x * x + y * y + z * z)
        return abs(n - 1.0) <= 1e-3 and z / n >= self._cos_max - 1e-9

    def _to_body(self, x, y, z):
        v = self._R @ (x, y, z)
        return v / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


CHANNELS: dict[SensorKind, type[SensorChannel]] = {
    SensorKind.GYRO: GyroChannel, SensorKind.MAG: MagChannel, SensorKind.SUN: SunChannel,
}


# --- The reader ----------------------------------------------------------------------------

class TimeBase:
    """The bus's mission time now (newest accepted time + the reader's clock since), and, for
    heads that send no time frames only, their wrapped times put on one mission-time axis.
    Heads with time frames are placed by their own chain (:meth:`SensorChannel.offer`); this
    prediction then only re-anchors a restarted head's clock.

    A wrapped tick count is unwrapped to the value nearest (modulo the wrap) to the bus's
    predicted time: the newest accepted sample time plus the reader's monotonic time elapsed
    since. So unwrapping survives any silence as long as the sensor clocks and the reader's
    clock agree to within half a wrap (21 s for CAN frames, 36 min for serial packets); a
    sensor-time speed-up (``ads sim --speed``) shortens that to half a wrap of wall time / speed.

    The reference is set only by accepted samples (the first ones after each channel's first
    two agree), moves forward only, and is re-anchored when a clock step is re-acquired. A clock
    step may be re-acquired by a channel whose time disagrees with the bus only once the bus
    has accepted nothing for ``quiet_s`` of wall time (a whole-bus step, e.g. a resync of the
    heads' clocks); a single sensor whose clock is off while the others agree never is.
    """

    #: a restart within this long (wall s) of another head's with the same boot counter, whose
    #: offset puts it within this long of the predicted time, takes that offset
    shared_boot_s = 10.0

    def __init__(self, t0_s: float = 0.0, clock: Callable[[], float] = time.monotonic,
                 max_skew_s: float = 1.0, quiet_s: float = 2.0):
        self._clock = clock
        self.clock = clock
        #: boot counter -> (offset s, reader clock) of the last re-anchor with it; shared by
        #: the buses of a SensorGroup
        self.boot_offsets: dict[int, tuple[float, float]] = {}
        self.t_ref_s = float(t0_s)
        self._wall_ref = None
        self.max_skew_s = max_skew_s
        self.quiet_s = quiet_s

    @property
    def anchored(self) -> bool:
        return self._wall_ref is not None

    def predicted(self) -> float:
        if self._wall_ref is None:
            return self.t_ref_s
        return self.t_ref_s + (self._clock() - self._wall_ref)

    def quiet(self) -> bool:
        """Nothing accepted for ``quiet_s`` (or never): a clock step may be re-acquired."""
        return self._wall_ref is None or self._clock() - self._wall_ref > self.quiet_s

    def place(self, raw: RawReading) -> tuple[float, bool]:
        """(t_s, agrees): the unwrapped time and whether it is within ``max_skew_s`` of the
        prediction (always True before the first accepted sample)."""
        pred = self.predicted()
        period = raw.t_mod * raw.tick_s
        t_raw = raw.t_ticks * raw.tick_s
        t_s = t_raw + period * round((pred - t_raw) / period)
        agrees = self._wall_ref is None or abs(t_s - pred) <= self.max_skew_s
        return t_s, agrees

    def advance(self, t_s: float, reanchor: bool = False) -> None:
        if reanchor or self._wall_ref is None or t_s > self.t_ref_s:
            self.t_ref_s = t_s
        if reanchor or self._wall_ref is None or t_s >= self.t_ref_s:
            self._wall_ref = self._clock()


#: ``time_frames`` of :class:`SensorBus`: the bus's time source at open
TIME_FRAME_MODES = {"auto": None, "required": "frames", "none": "legacy"}


class SensorBus(abc.ABC):
    """All sensors on one transport (one CAN bus or one serial port), read as one stream.

    The flight loop calls :meth:`poll`; a backend implements only :meth:`_recv_raw`.

    Parameters
    ----------
    layout : SensorLayout
        Which sensors exist, their rates, ranges and mounting (default: ads.config's suite).
    t0_s : float
        Mission time near which the first sensor timestamp lies (wrap disambiguation).
    clock : callable
        Monotonic wall clock, s (the reader's; tests may inject one).
    max_skew_s : float
        A sample whose time is further than this from the bus's predicted time is a time jump.
    quiet_s : float
        After this long (wall s) with no sample accepted, a clock step of the heads may be
        re-acquired (see :class:`TimeBase`; heads without time frames only).
    time_frames : str
        ``"auto"`` (default): samples wait until the first time frame on the bus (then every
        head's time comes from its own chain and time frames) or until one head has sent 3 s of
        samples without one (then the bus is read as heads without time frames, the reader's
        clock unwrapping their time as before); ``"required"``: time frames from the start;
        ``"none"``: no time frames (the reader's clock). docs/drivers.md, "Sample time".
    """

    #: what the backend says it is, e.g. "can:virtual:chan0"
    channel_info: str = "unknown"

    def __init__(self, layout: SensorLayout | None = None, *, t0_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic, max_skew_s: float = 1.0,
                 quiet_s: float = 2.0, time_frames: str = "auto"):
        if time_frames not in TIME_FRAME_MODES:
            raise DriverConfigError(f"time_frames must be one of {sorted(TIME_FRAME_MODES)}, "
                                    f"got {time_frames!r}")
        self.layout = layout or SensorLayout.from_suite()
        self.bus_health = BusHealth()
        self.sensor_health: dict[tuple[SensorKind, int], SensorHealth] = {}
        self._channels: dict[tuple[SensorKind, int], SensorChannel] = {}
        for cfg in self.layout.sensors:
            h = self.sensor_health[cfg.key] = SensorHealth()
            self._channels[cfg.key] = CHANNELS[cfg.kind](cfg, h)
        self.timebase = TimeBase(t0_s, clock, max_skew_s, quiet_s)
        self._clock = clock
        self._mode: str | None = TIME_FRAME_MODES[time_frames]
        if self._mode == "frames":
            for ch in self._channels.values():
                ch.frames = True
        self._startup: list[RawReading] = []
        self._startup_n: dict = {}
        self._max_startup = 4096

    # the hook ---------------------------------------------------------------------------------
    @abc.abstractmethod
    def _recv_raw(self, timeout_s: float | None) -> Iterable[RawReading]:
        """Wait up to ``timeout_s`` (None: forever) for input, return the readings decoded from
        what arrived (maybe none). Count undecodable input in ``bus_health`` /
        ``sensor_health``; never raise for bad data."""

    # the public API -----------------------------------------------------------------------
    def poll(self, timeout_s: float | None = 0.0) -> list[Sample]:
        """Samples that arrived, in arrival order, waiting up to ``timeout_s`` for the first.

        Returns an empty list on timeout. Only samples that passed every check are returned;
        ``valid=False`` ones are sensor-declared unusable (sun not in view, saturation) with a
        NaN value. Everything dropped is counted in :meth:`health`.
        """
        deadline = None if timeout_s is None else self._clock() + max(timeout_s, 0.0)
        out: list[Sample] = []
        while True:
            remaining = None if deadline is None else max(deadline - self._clock(), 0.0)
            for raw in self._recv_raw(remaining):
                out.extend(self._accept(raw))
            if out or (deadline is not None and self._clock() >= deadline):
                return out

    def _accept(self, raw) -> tuple[Sample, ...]:
        ch = self._channels.get((raw.kind, raw.sensor_id))
        if ch is None:
            self.bus_health.unknown_sensor += 1
            return ()
        mode = self._mode
        if mode is None:                 # not known yet whether the heads send time frames
            if isinstance(raw, RawTime):
                return self._decide("frames", raw)
            self._startup.append(raw)
            n = self._startup_n[ch.config.key] = self._startup_n.get(ch.config.key, 0) + 1
            if n >= ch.legacy_after or len(self._startup) > self._max_startup:
                return self._decide("legacy")
            return ()
        tb = self.timebase
        if isinstance(raw, RawTime):
            out = ch.time_frame(raw, tb)
        elif ch.frames:
            out = ch.offer(raw, tb)
        else:
            return self._legacy(ch, raw)
        if out:
            tb.advance(max(s.t_s for s in out))
        return out

    def _decide(self, mode: str, raw=None) -> tuple[Sample, ...]:
        """The bus's time source is known: judge the readings held until now, in arrival order."""
        self._mode = mode
        if mode == "frames":
            for ch in self._channels.values():
                ch.frames = True
        queue, self._startup = self._startup, []
        out: list[Sample] = []
        for r in queue:
            out.extend(self._accept(r))
        if raw is not None:
            out.extend(self._accept(raw))
        return tuple(out)

    def _legacy(self, ch: SensorChannel, raw: RawReading) -> tuple[Sample, ...]:
        """A head that sends no time frames (older heads, logs made before them): its chain
        when the sample continues it, otherwise the bus's time base (newest accepted time plus
        the reader's clock), which is right only while the reader and the heads agree to within
        half a wrap (docs/drivers.md)."""
        tb = self.timebase
        if ch._ref is not None and ch._last is not None:
            placed = ch._chain(ch._ref, raw)
            if placed is not None and placed[1] > 0:
                ch.health.dropouts += placed[1] - 1
                ch._candidate = None
                out = ch._place(raw, placed)
                if out:
                    tb.advance(out[-1].t_s)
                return out
        t_s, agrees = tb.place(raw)
        resyncs = ch.health.time_resyncs
        was_anchored = tb.anchored
        out = ch.accept(raw, t_s, agrees, was_anchored, agrees or tb.quiet())
        if out:
            tb.advance(out[-1].t_s, reanchor=ch.health.time_resyncs != resyncs)
            if not was_anchored:
                # the first confirmed sensor set the reference: the others' held first
                # readings need not wait for their second any more
                pred = tb.predicted()
                for other in self._channels.values():
                    if other is not ch and other._held is not None:
                        # held for up to one of its periods: allow for that much age
                        age = pred - other._held[1]
                        ok = -tb.max_skew_s <= age <= tb.max_skew_s + other._period_s
                        out += other.release_held(ok)
        return out

    @property
    def time_source(self) -> str:
        """``"frames"`` (the heads' time frames), ``"legacy"`` (the reader's clock) or
        ``"undecided"`` (no time frame yet, and fewer than 3 s of samples of any head)."""
        return self._mode or "undecided"

    def events(self) -> list[str]:
        """What happened to the heads' clocks since the last call (restarts, re-anchors), one
        line each, for the operator (the flight loop sends them as STATUSTEXT)."""
        out: list[str] = []
        for ch in self._channels.values():
            if ch.events:
                out.extend(ch.events)
                ch.events.clear()
        return out

    def health(self) -> dict[str, dict]:
        """``{"bus": {...}, "gyro0": {...}, "mag0": {...}, "sun0": {...}, ...}`` (counters)."""
        out = {"bus": self.bus_health.as_dict()}
        for (kind, sid), h in self.sensor_health.items():
            out[f"{kind.value}{sid}"] = h.as_dict()
        return out

    def close(self) -> None:
        """Release the transport (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return f"{type(self).__name__}({self.channel_info!r})"


class SensorGroup:
    """Several :class:`SensorBus` read as one (e.g. gyro+magnetometer on CAN, sun on a UART).

    :meth:`poll` waits on every member; samples keep each bus's arrival order and are merged
    in the order the members were polled. With file descriptors available (socketcan, serial)
    it sleeps in ``select``; otherwise it polls the members in turn in slices of 2 ms.
    """

    def __init__(self, buses: Iterable[SensorBus], clock: Callable[[], float] = time.monotonic):
        self.buses = list(buses)
        if not self.buses:
            raise DriverConfigError("SensorGroup needs at least one bus")
        self._clock = clock
        self.layout = self.buses[0].layout
        self.channel_info = " + ".join(b.channel_info for b in self.buses)
        shared: dict = {}
        for b in self.buses:               # one unit's heads on two transports restart together
            b.timebase.boot_offsets = shared

    def poll(self, timeout_s: float | None = 0.0) -> list[Sample]:
        """As :meth:`SensorBus.poll`, over every member."""
        deadline = None if timeout_s is None else self._clock() + max(timeout_s, 0.0)
        while True:
            out: list[Sample] = []
            for b in self.buses:
                out.extend(b.poll(0.0))
            if out:
                return out
            remaining = None if deadline is None else deadline - self._clock()
            if remaining is not None and remaining <= 0:
                return out
            try:
                # every member has a descriptor (socketcan, slcan, serial): sleep in select
                select.select([b.fileno() for b in self.buses], [], [], remaining)
            except Exception:   # no descriptor (virtual, loop://) or a port just closed
                step = 0.002 if remaining is None else min(0.002, remaining)
                out.extend(self.buses[0].poll(step))
                if out:
                    return out

    def health(self) -> dict[str, dict]:
        """Bus counters as ``bus0``, ``bus1``...; a sensor's counters summed over the buses."""
        out: dict[str, dict] = {}
        for i, b in enumerate(self.buses):
            for name, d in b.health().items():
                if name == "bus":
                    out[f"bus{i}"] = d
                elif name not in out:
                    out[name] = dict(d)
                else:
                    acc = out[name]
                    for key, v in d.items():
                        if key == "last_t_s":
                            acc[key] = v if math.isnan(acc[key]) else max(acc[key], v)
                        else:
                            acc[key] += v
        return out

    def events(self) -> list[str]:
        """As :meth:`SensorBus.events`, over every member."""
        return [e for b in self.buses for e in b.events()]

    def close(self) -> None:
        for b in self.buses:
            b.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = [
    "BusHealth", "DriverConfigError", "GyroChannel", "MagChannel", "RawReading", "RawTime",
    "SensorBus",
    "SensorChannel", "SensorConfig", "SensorGroup", "SensorHealth", "SensorLayout",
    "SunChannel", "TimeBase", "head_mounting",
]
