"""The flight estimator loop: sensor samples in, filter steps, MAVLink telemetry out.

What it does with each batch the drivers return (PX4 ``EKF2.cpp`` is the model: the filter
library has no I/O; this loop feeds it samples, owns time and reports its own health):

1. **Ingest** (sensor time, not wall time). Each transport delivers its sensors in time order,
   but the CAN bus and the serial port are not in step (a burst on one, a read of the other a
   few ms later; at 10x speed-up a few ms of wall time are tenths of a second of sensor time).
   Samples wait in a heap and are processed in time order up to the *watermark*: the oldest
   newest-time over the live sensors (seen and not silent; a configured sensor not seen yet
   holds too). A sample also goes after waiting ``loop.reorder_hold_wall_s`` of wall time, so a
   stalled sensor delays the others at most that long, and not at all once its watchdog has
   declared it silent; but not past a sensor that is still delivering (it came in the latest
   batch): after the loop was starved of CPU, each transport has a backlog and a read takes a
   different span of sensor time from each (up to 1024 CAN frames, 4096 serial bytes), so
   samples wait longer than the hold while the slower one catches up, and go in time order
   rather than making its samples late. A sample that arrives after the newest time already processed is *late*:
   dropped and counted; one that arrives older than the newest seen but still in time is *out of
   order*: counted and put back in order. At equal times the gyro comes first (the filter
   propagates to ``t`` and then fuses the vectors at ``t``).
2. **Process** in time order, each sample through the filter's one entry
   (:meth:`ads.filters.AttitudeFilter.step`): a gyro sample propagates the filter, a
   magnetometer sample is fused with the onboard field model, a sun sample with the onboard sun
   ephemeris; what the filter did with it comes back as an outcome (fused, gated, ...). Sun
   validity is the filter's own rule, the same in flight, replay and the studies: the sun is
   usable while a sun vector was fused within ``sensors.sun.valid_window_s`` (a head that sees
   no sun says nothing about the others; every head silent means no sun); the hybrid filter
   then switches to its dynamics-aided mode (paper Fig. 1).
3. **Watchdog** (sensor time): a sensor with no sample for its ``watchdog_s`` while others go on
   (and nothing from it for ``loop.reorder_hold_wall_s`` of wall time) is *silent*: STATUSTEXT,
   its ``ADS_SENSOR_STATUS.health``, a flag in ``ADS_FILTER_STATUS``, HEARTBEAT
   ``system_status`` CRITICAL while the gyro or magnetometer is silent. All sun heads silent
   forces the sun invalid (eclipse mode). With no sample at all for ``wall_watchdog_s`` (wall
   time: sensor time itself has stopped) every sensor is declared silent. While the gyro is
   silent the filter is not propagated and vector samples are not fused (they would be fused at
   a stale filter time); they are counted in ``ADS_SENSOR_STATUS.invalid``.
4. **Telemetry**: the estimate at ``link.rates_hz.estimate`` and the status at ``status``, both in
   sensor time (every simulated second is covered equally at any speed-up). The status group is
   ADS_FILTER_STATUS, one ADS_SENSOR_STATUS per head, ADS_LOOP_STATUS, and the common dialect's
   SYS_STATUS (sensor present/enabled/health bits, load, receive errors) and ESTIMATOR_STATUS
   (ESTIMATOR_ATTITUDE, the magnetometer's and the sun's innovation test ratios), which a stock
   GCS shows (:meth:`FlightLoop._fill_standard_status`, docs/telemetry.md); ADS_VECTORS (the
   last sun and magnetometer measurements offered to the filter and their onboard references)
   right after an estimate, on its own ``vectors`` grid, with that estimate's time; HEARTBEAT at
   ``heartbeat`` in wall time (it says the process is alive); STATUSTEXT and an immediate status
   on every mode change, watchdog and command acted on. The same STATUSTEXT goes out at most
   once per ``link.statustext_repeat_s`` of wall time, its repeats counted and summarised
   (:mod:`ads.flight.statustext`).
5. **Commands** from the ground (:mod:`ads.flight.link`): reset the filter, set Q_dy, force a
   mode; each answered with COMMAND_ACK, its result as the common dialect's MAV_RESULT defines
   it (:meth:`FlightLoop.handle_command`), and a STATUSTEXT. A TIMESYNC request is answered by
   the link itself (:meth:`ads.flight.link.TelemetryLink.poll`), with the monotonic clock.
6. **Parameters** (:mod:`ads.flight.params`): the tuning, modes and rates read and set with the
   MAVLink parameter protocol (:meth:`FlightLoop.handle_param`), a set taking effect from the next
   sample and kept in the overlay file. The Q_dy and force-mode commands are those parameters'
   sets: one setting, whichever way it was changed.

Pacing: the estimate (with its ADS_VECTORS) and status streams also pass a token bucket in wall
time (:mod:`ads.flight.pacing`): in any 1 s at most 1.5x their configured rates times the
expected speed of sensor time, so a backlog worked through after a stall does not burst onto the
link; a group without a token waits in a queue (counted in :attr:`FlightLoop.pacers`).

Time slip (``ADS_LOOP_STATUS.time_slip``): sensor time that gyro propagation had to bridge in one
step because samples were missing (the excess of each gap over one nominal period), accumulated;
``missed_samples`` counts the gyro periods in those gaps.

Hot path: no per-sample allocation beyond the sample object the driver made and the heap entry;
the onboard reference is evaluated once per distinct sample time (sun and magnetometer share it);
telemetry messages are built only at their rates.
"""

from __future__ import annotations

import heapq
import logging
import math
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from ads.filters import Outcome
from ads.flight.pacing import Pacer, SensorSpeed
from ads.flight.params import FlightParams, SetRefused
from ads.flight.statustext import RepeatLimiter
from ads.samples import Sample, SensorKind
from ads.telemetry import codec

log = logging.getLogger("ads.flight")
mavlink = codec.mavlink

_ORDER = {SensorKind.GYRO: 0, SensorKind.MAG: 1, SensorKind.SUN: 2}
_NAN3 = np.full(3, np.nan)
_REFUSED = (Outcome.GATED, Outcome.INCONSISTENT)     # counted as rejected in ADS_SENSOR_STATUS
_ACCEPTED = (Outcome.FUSED, Outcome.INITIALIZED)
_TESTED = (Outcome.FUSED, Outcome.GATED)            # the filter computed an innovation test
SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_NOTICE = mavlink.MAV_SEVERITY_NOTICE
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL


def _ratio(f, sensor: str, recent: bool) -> float:
    """The filter's innovation test ratio of ``sensor`` while its last test is ``recent``; 0 (no
    test: what PX4 sends for an aiding source not in use) otherwise or before the first."""
    r = f.test_ratio(sensor) if recent else 0.0
    return r if r == r else 0.0


class SensorTrack:
    """Per-head bookkeeping: the telemetry status record plus watchdog state."""

    __slots__ = ("status", "watchdog_s", "period_s", "last_t", "newest_t", "last_rx_wall", "silent",
                 "name")

    def __init__(self, kind: SensorKind, sensor_id: int, rate_hz: float, watchdog_s: float):
        self.status = codec.SensorStatus(kind=kind, sensor_id=sensor_id)
        self.watchdog_s = watchdog_s
        self.period_s = 1.0 / rate_hz
        self.last_t = math.nan       # newest processed sample time
        self.newest_t = -math.inf    # newest arrived sample time (the watermark's input)
        self.last_rx_wall = -math.inf  # wall time of the newest arrival
        self.silent = False
        self.name = f"{kind.value}{sensor_id}"


class FlightLoop:
    """The loop. Built by :func:`ads.flight.app.build` from a configuration (the composition
    root); every collaborator is passed in, so tests can give real transports or stand-ins.

    Parameters
    ----------
    cfg : ads.flight.config.FlightConfig
    reader : object with ``poll(timeout_s) -> list[Sample]`` (and optionally ``health()``,
        ``close()``): the drivers' multiplexing reader.
    link : ads.flight.link.TelemetryLink or None (no telemetry).
    make_filter : callable returning a fresh filter (``ads.filters`` API); called again on reset.
    reference : object with ``at(t_s) -> (sun_I, mag_I, eclipse)`` (ads.models.environment).
    rawlog : ads.flight.rawlog.RawLog or None.
    wall, cpu : clocks (s): monotonic wall time and process CPU time.
    on_step : called as ``on_step(filter, step)`` before each gyro step with the state of the
        step before (all its vector updates included: what the estimate telemetry sends);
        replay records its estimates there.
    time_scale : wall-time pacing of the telemetry (:mod:`ads.flight.pacing`): the expected
        speed of sensor time over wall time (1.0 in flight, a simulation's speed-up), ``"auto"``
        to measure it from the arrivals, or None for no pacing (offline runs, unit tests that
        feed samples as fast as they can).
    params : ads.flight.params.FlightParams or None: the parameter table (with its overlay
        file); None makes one on ``cfg`` that keeps nothing across a restart.
    """

    def __init__(self, cfg, reader, link, make_filter: Callable, reference, rawlog=None,
                 wall: Callable[[], float] = time.monotonic,
                 cpu: Callable[[], float] = time.process_time,
                 on_step: Callable | None = None, time_scale: float | str | None = None,
                 params: FlightParams | None = None):
        self.cfg = cfg
        self.params = params if params is not None else FlightParams(cfg)
        # the tuning fields the parameters changed, applied to every filter made from now on
        self._tuning_delta: dict = {}
        self.reader = reader
        self.link = link
        self.make_filter = make_filter
        self.reference = reference
        self.rawlog = rawlog
        self.wall = wall
        self.cpu = cpu
        self.filter = make_filter()
        self.on_step = on_step
        s = cfg.sensors
        self.tracks: dict[tuple[SensorKind, int], SensorTrack] = {}
        self.tracks[(SensorKind.GYRO, 0)] = SensorTrack(SensorKind.GYRO, 0, s.gyro.rate_hz, s.gyro.watchdog_s)
        self.tracks[(SensorKind.MAG, 0)] = SensorTrack(SensorKind.MAG, 0, s.mag.rate_hz, s.mag.watchdog_s)
        self.sun_ids: tuple[int, ...] = ()
        if s.sun is not None:
            self.sun_ids = tuple(h.id for h in s.sun.heads)
            for h in s.sun.heads:
                self.tracks[(SensorKind.SUN, h.id)] = SensorTrack(SensorKind.SUN, h.id, s.sun.rate_hz,
                                                                  s.sun.watchdog_s)
        self._track_list = list(self.tracks.values())
        self._gyro = self.tracks[(SensorKind.GYRO, 0)]
        self._mag = self.tracks[(SensorKind.MAG, 0)]
        self._sun_window = s.sun.valid_window_s if s.sun is not None else math.inf
        self._gyro_period = 1.0 / s.gyro.rate_hz
        self._tau_B = np.asarray(cfg.mission.tau_B, dtype=float) if any(cfg.mission.tau_B) else None
        # status records (telemetry schema objects, updated in place)
        self.fstatus = codec.FilterStatus(q_dy=cfg.filter.q_dy_rad2_s3)
        self.lstatus = codec.LoopStatus()
        self.sys_status = codec.SysStatus()
        self.est_status = codec.EstimatorStatus()
        bits = codec.SYS_SENSOR_BITS
        self.sys_status.present = self.sys_status.enabled = (
            bits["gyro"] | bits["mag"] | bits["ahrs"] | (bits["sun"] if s.sun is not None else 0))
        # the newest sample of each vector sensor that the filter tested (fused or gated) and
        # how long its test ratio stands for the sensor (its watchdog)
        self._mag_tested_t = -math.inf
        self._sun_tested_t = -math.inf
        self._sun_watchdog = s.sun.watchdog_s if s.sun is not None else math.inf
        if link is not None and link.signing:
            self.fstatus.flags |= mavlink.ADS_STATUS_FLAGS_SIGNING
        # reorder buffer
        self._heap: list = []
        self._arrivals = 0
        self._hold_wall = cfg.loop.reorder_hold_wall_s
        self._batch_wall = math.nan     # wall time of the latest batch ingested
        self._max_buffered = cfg.loop.max_buffered
        self.t_newest = -math.inf       # newest sensor time seen
        self.t_done = -math.inf         # newest sensor time processed
        self.t_first = math.nan
        self._last_gyro_t = math.nan
        self._last_valid_sun_t = -math.inf
        # reference cache
        self._ref_t = math.nan
        self._sun_I = _NAN3
        self._mag_I = _NAN3
        self._eclipse = False
        # ADS_VECTORS: the last measurements offered to the filter and their references,
        # copied in place (no allocation per sample)
        self.vectors = codec.VectorsMsg()
        self._sun_B_last = np.full(3, np.nan)
        self._vec_sun_t = math.nan
        self._vec_mag_t = math.nan
        # filter counters carried over resets
        self._base = {"fused": 0, "sun": 0, "mag": 0, "gyro": 0, "resets": 0}
        self._cmd_resets = 0
        self._mode = "init"
        # gyro FDIR state last reported (AttitudeFilter.gyro_faults) and counts of earlier filters
        self._faults = ((0, 0, 0, 0), (False, False, False), False)
        self._fault_base = [0, 0, 0, 0]
        # telemetry schedule
        rates = cfg.link.rates_hz
        self._est_period = 1.0 / rates.estimate
        self._status_period = 1.0 / rates.status
        self._hb_period = 1.0 / rates.heartbeat
        self._texts = RepeatLimiter(cfg.link.statustext_repeat_s)
        self._vec_period = 1.0 / rates.vectors
        # wall-time pacing of the sensor-time streams (ads.flight.pacing)
        self._speed = SensorSpeed()
        if time_scale not in (None, "auto") and not (float(time_scale) > 0):
            raise ValueError(f"time_scale must be > 0, 'auto' or None, got {time_scale!r}")
        self._pace = time_scale is not None
        self._time_scale = None if time_scale in (None, "auto") else float(time_scale)
        # (ADS_VECTORS goes in its estimate's group: the same token)
        self.pacers = {"estimate": Pacer(rates.estimate), "status": Pacer(rates.status)}
        self._next_est = -math.inf
        self._next_vec = -math.inf
        self._next_status = -math.inf
        self._next_hb_wall = -math.inf
        self._next_cmd_wall = -math.inf
        self.estimates_sent = 0
        self.step = 0
        # wall watchdog and loop health
        self._last_rx_wall = math.nan
        self._stalled = False
        self._next_stalled_status_wall = -math.inf
        self.loop_gaps = 0              # times the loop did not run for wall_watchdog_s
        self.longest_loop_gap_s = 0.0
        self._rep_wall = math.nan
        self._rep_cpu = math.nan
        self._rep_t = math.nan
        self._lat_max = 0.0
        self.stop_requested = False
        self._silence_changed = False
        self._log_errors_told = 0
        self.last_estimate = None
        self._last_nis = (math.nan, 0)

    # ============================================================================== run
    def run(self, duration_s: float | None = None, idle_exit_s: float | None = None,
            start_timeout_s: float | None = None) -> int:
        """Run until stopped (:attr:`stop_requested`, e.g. by a signal handler), until
        ``duration_s`` of sensor time has been processed, or until no sample has arrived for
        ``idle_exit_s`` wall seconds since the last one. While none has arrived yet, the wait is
        ``start_timeout_s`` from the start (``idle_exit_s`` when None). Returns 0."""
        if start_timeout_s is None:
            start_timeout_s = idle_exit_s
        timeout = self.cfg.loop.read_timeout_s
        wall_watchdog = self.cfg.loop.wall_watchdog_s
        start_wall = self.wall()
        self._rep_wall, self._rep_cpu = start_wall, self.cpu()
        self._service(start_wall)
        last_cycle = start_wall
        try:
            while not self.stop_requested:
                samples = self.reader.poll(timeout)
                now = self.wall()
                if now - last_cycle > wall_watchdog:
                    self._on_loop_gap(now - last_cycle)
                last_cycle = now
                if samples:
                    self._last_rx_wall = now
                    if self._stalled:
                        self._stalled = False
                        self._text("sensor data flowing again", SEV_NOTICE)
                    self.ingest(samples, now)
                elif self._last_rx_wall == self._last_rx_wall:  # not NaN: data was seen
                    self.release(now)
                    idle = now - self._last_rx_wall
                    if idle > wall_watchdog:
                        self._on_stall(now, idle)
                    if idle_exit_s is not None and idle > idle_exit_s:
                        log.info("no sensor data for %.1f s: stopping", idle)
                        break
                elif start_timeout_s is not None and now - start_wall > start_timeout_s:
                    log.warning("no sensor data at all in %.1f s: stopping", now - start_wall)
                    break
                self._service(now)
                if duration_s is not None and self.t_first == self.t_first \
                        and self.t_done - self.t_first >= duration_s:
                    break
        finally:
            self.drain()
        return 0

    def drain(self) -> None:
        """Process every buffered sample (at the end, or when sensor time has stopped)."""
        now = self.wall()
        while self._heap:
            self._process(heapq.heappop(self._heap)[3], now)

    # =========================================================================== ingest
    def ingest(self, samples: list[Sample], now_wall: float) -> None:
        """Take one batch from the reader (arrival order) and process what the window releases."""
        heap = self._heap
        self._batch_wall = now_wall
        for s in samples:
            tr = self.tracks.get((s.kind, s.sensor_id))
            if tr is None:
                continue  # the drivers return only sensors of the layout; nothing to count here
            t = s.t_s
            st = tr.status
            st.samples += 1
            self._speed.arrived(t, now_wall)
            if t < self.t_done:
                st.late += 1
                self.lstatus.late += 1
                if self.rawlog is not None:
                    self.rawlog.late(s)
                continue
            if t < self.t_newest:
                st.out_of_order += 1
                self.lstatus.out_of_order += 1
            else:
                self.t_newest = t
            if t > tr.newest_t:
                tr.newest_t = t
            tr.last_rx_wall = now_wall
            if self.t_first != self.t_first:
                self.t_first = t
            self._arrivals += 1
            heapq.heappush(heap, (t, _ORDER[s.kind], self._arrivals, s, now_wall))
            if len(heap) > self._max_buffered:
                self.lstatus.overruns += 1
                item = heapq.heappop(heap)
                self._process(item[3], item[4])
        self.release(now_wall)

    def watermark(self) -> float:
        """Sensor time up to which every live sensor has delivered (see the module docstring)."""
        w = math.inf
        for tr in self._track_list:
            if not tr.silent and tr.newest_t < w:
                w = tr.newest_t
        return w

    def _delivering_mark(self) -> float:
        """Sensor time up to which every live sensor that came in the latest batch has delivered:
        the wall-time hold never releases a sample past it (module docstring)."""
        w = math.inf
        b = self._batch_wall
        for tr in self._track_list:
            if not tr.silent and tr.last_rx_wall == b and tr.newest_t < w:
                w = tr.newest_t
        return w

    def release(self, now_wall: float) -> None:
        """Process the buffered samples that the watermark or the wall-time hold lets go."""
        heap = self._heap
        if not heap:
            return
        w = self.watermark()
        oldest_ok = now_wall - self._hold_wall
        d = None
        while heap:
            top = heap[0]
            if top[0] > w:
                if top[4] > oldest_ok:
                    break
                if d is None:
                    d = self._delivering_mark()
                if top[0] > d:
                    break
            item = heapq.heappop(heap)
            self._process(item[3], item[4])
            if self._silence_changed:
                self._silence_changed = False
                w = self.watermark()
                d = None

    # ========================================================================== process
    def _process(self, s: Sample, arrived_wall: float) -> None:
        t = s.t_s
        if t < self.t_done:  # can only happen for samples forced out of a full buffer
            tr = self.tracks[(s.kind, s.sensor_id)]
            tr.status.late += 1
            self.lstatus.late += 1
            if self.rawlog is not None:
                self.rawlog.late(s)
            return
        self.t_done = t
        tr = self.tracks[(s.kind, s.sensor_id)]
        st = tr.status
        tr.last_t = t
        if tr.silent:
            tr.silent = False
            self._silence_changed = True
            self._text(f"{tr.name} back after silence", SEV_NOTICE)
            self._update_silent_flags()
        st.health = "ok" if s.valid else "invalid"
        if self.rawlog is not None:
            self.rawlog.sample(s)
        kind = s.kind
        f = self.filter
        if kind is SensorKind.GYRO:
            self._gyro_step(s, t)
        elif self._gyro.silent:
            st.invalid += 1   # no propagation: not fused (module docstring)
        elif kind is SensorKind.MAG:
            if s.valid:
                self._ref(t)
                out = f.step(t, mag_B=s.value, mag_I=self._mag_I).mag
                if out in _TESTED:
                    self._mag_tested_t = t
                gated = out in _REFUSED
                if gated:
                    st.rejected += 1
                elif out is Outcome.INVALID:
                    st.invalid += 1
                v = self.vectors
                v.mag_B[:] = s.value
                v.mag_I[:] = self._mag_I
                v.mag_rejected = gated
                self._vec_mag_t = t
            else:
                st.invalid += 1
        else:  # sun head
            if s.valid:
                self._ref(t)
                out = f.step(t, sun_B=s.value, sun_I=self._sun_I).sun
                if out in _TESTED:
                    self._sun_tested_t = t
                gated = out in _REFUSED
                if gated:
                    st.rejected += 1
                elif out is Outcome.INVALID:
                    st.invalid += 1
                if out in _ACCEPTED:
                    self._last_valid_sun_t = t
                self._sun_B_last[:] = s.value
                self.vectors.sun_rejected = gated
                self.vectors.sun_id = s.sensor_id
                self._vec_sun_t = t
            else:
                st.invalid += 1
                f.step(t, sun_valid=False)      # a head that sees no sun: counted, nothing else
        now = self.wall()
        lat = now - arrived_wall
        if lat > self._lat_max:
            self._lat_max = lat
        if now >= self._next_hb_wall:
            # a long batch (a backlog after a stall) must not hold the heartbeat back
            self._heartbeat(now)
        self._check_watchdogs(t)
        m = f.mode
        if m != self._mode:
            self._on_mode_change(self._mode, m, t)

    def _gyro_step(self, s: Sample, t: float) -> None:
        f = self.filter
        # telemetry of the state at the previous step (all its vector updates included)
        # (the schedules are grids in sensor time; 1 us of slack absorbs the float sums of
        # sample times, so a 10 Hz estimate lands on every 0.1 s sample, not on alternate ones)
        if f.t_s == f.t_s:
            if self.on_step is not None:
                self.on_step(f, self.step)
            if f.t_s >= self._next_est - 1e-6:
                self._send_estimate()
                self._next_est = (math.floor(f.t_s / self._est_period + 1e-6) + 1) * self._est_period
            if f.t_s >= self._next_status - 1e-6:
                self._send_status(f.t_s)
                self._next_status = (math.floor(f.t_s / self._status_period + 1e-6) + 1) * self._status_period
        elif t >= self._next_status - 1e-6:
            # not initialised (no sun yet: a start or a reset in eclipse): the status still goes
            # out on the gyro's time, so the ground sees the sensors and the filter waiting
            self._send_status(t)
            self._next_status = (math.floor(t / self._status_period + 1e-6) + 1) * self._status_period
        last = self._last_gyro_t
        if last == last:
            dt = t - last
            if dt > 1.5 * self._gyro_period:
                self.lstatus.missed_samples += int(round(dt / self._gyro_period)) - 1
                self.lstatus.time_slip_s += dt - self._gyro_period
        self._last_gyro_t = t
        if not s.valid:
            self._gyro.status.invalid += 1
            return
        out = f.step(t, gyro_B=s.value, tau_B=self._tau_B).gyro
        if out is Outcome.INVALID:
            self._gyro.status.invalid += 1
        self.lstatus.steps += 1
        self.step += 1
        faults = f.gyro_faults()
        if faults != self._faults:
            self._on_gyro_faults(self._faults, faults, t)

    def _on_gyro_faults(self, old: tuple, new: tuple, t: float) -> None:
        """The filter's gyro FDIR changed something: a STATUSTEXT per event (repeats limited),
        the counters and flags into ADS_FILTER_STATUS, an immediate status on isolation and
        loss."""
        (c0, axes0, lost0), (c1, axes1, lost1) = old, new
        self._faults = new
        names = "xyz"
        urgent = False
        for i in range(3):
            if axes1[i] and not axes0[i]:
                self._text(f"gyro {names[i]} axis faulty (stuck) at t={t:.1f} s: replaced by the "
                           f"dynamics model", SEV_WARNING)
                urgent = True
            elif axes0[i] and not axes1[i]:
                self._text(f"gyro {names[i]} axis moving again at t={t:.1f} s: taken back",
                           SEV_NOTICE)
        if c1[1] > c0[1]:
            self._text(f"gyro spike replaced by the model at t={t:.1f} s ({c1[1]} in all)",
                       SEV_WARNING)
        if c1[2] > c0[2]:
            self._text(f"gyro bias jump detected at t={t:.1f} s: bias re-learnt ({c1[2]} in all)",
                       SEV_WARNING)
        if lost1 and not lost0:
            self._text(f"gyro lost at t={t:.1f} s: attitude on the dynamics model (gyro-less)",
                       SEV_CRITICAL)
            urgent = True
        elif lost0 and not lost1:
            self._text(f"gyro back at t={t:.1f} s", SEV_NOTICE)
        fs = self.fstatus
        fs.gyro_faults, fs.gyro_spikes, fs.gyro_bias_jumps, fs.gyro_lost = (
            self._fault_base[k] + c1[k] for k in range(4))
        fl = fs.flags & ~(mavlink.ADS_STATUS_FLAGS_GYRO_AXIS_FAULT | mavlink.ADS_STATUS_FLAGS_GYRO_LOST)
        if any(axes1):
            fl |= mavlink.ADS_STATUS_FLAGS_GYRO_AXIS_FAULT
        if lost1:
            fl |= mavlink.ADS_STATUS_FLAGS_GYRO_LOST
        fs.flags = fl
        if urgent:
            self._send_status(t)

    def _ref(self, t: float) -> None:
        if t != self._ref_t:
            self._sun_I, self._mag_I, self._eclipse = self.reference.at(t)
            self._ref_t = t

    # ========================================================================= watchdog
    def _check_watchdogs(self, t: float) -> None:
        """Silent: no sample for ``watchdog_s`` of sensor time while the others went on, *and*
        nothing from it for ``reorder_hold_wall_s`` of wall time. The second condition is always
        met at real time (the hold is shorter than any watchdog); at a 10x+ speed-up it keeps a
        few tens of ms of transport jitter (a second of sensor time) from reading as silence."""
        now = -math.inf
        for tr in self._track_list:
            if tr.silent:
                continue
            last = tr.last_t if tr.last_t == tr.last_t else self.t_first
            if t - last > tr.watchdog_s:
                if now == -math.inf:
                    now = self.wall()
                if now - tr.last_rx_wall > self._hold_wall:
                    self._declare_silent(tr, t - last)

    def _declare_silent(self, tr: SensorTrack, for_s: float) -> None:
        tr.silent = True
        self._silence_changed = True
        tr.status.health = "silent"
        tr.status.silent_events += 1
        sev = SEV_CRITICAL if tr.status.kind is not SensorKind.SUN else SEV_WARNING
        self._text(f"{tr.name} silent for {for_s:.1f} s", sev)
        self._update_silent_flags()
        self._send_status(self.t_done)

    def _update_silent_flags(self) -> None:
        fl = self.fstatus.flags & ~(mavlink.ADS_STATUS_FLAGS_GYRO_SILENT | mavlink.ADS_STATUS_FLAGS_MAG_SILENT
                                    | mavlink.ADS_STATUS_FLAGS_SUN_SILENT)
        if self._gyro.silent:
            fl |= mavlink.ADS_STATUS_FLAGS_GYRO_SILENT
        if self._mag.silent:
            fl |= mavlink.ADS_STATUS_FLAGS_MAG_SILENT
        if self.sun_ids and all(self.tracks[(SensorKind.SUN, i)].silent for i in self.sun_ids):
            fl |= mavlink.ADS_STATUS_FLAGS_SUN_SILENT
        self.fstatus.flags = fl

    def _on_loop_gap(self, gap_s: float) -> None:
        """The loop itself did not run for ``gap_s`` of wall time (the process was stopped or
        starved): the sensors' backlog comes next, at its own sample times."""
        self.loop_gaps += 1
        self.longest_loop_gap_s = max(self.longest_loop_gap_s, gap_s)
        if self._last_rx_wall == self._last_rx_wall:
            self._last_rx_wall += gap_s   # nothing could be read meanwhile: not sensor silence
        # STATUSTEXT carries 50 characters
        self._text(f"loop stalled {gap_s:.1f} s: catching up", SEV_CRITICAL)

    def _on_stall(self, now: float, idle_s: float) -> None:
        """No sample at all for the wall watchdog: sensor time has stopped."""
        if not self._stalled:
            self._stalled = True
            self.drain()
            self._text(f"no sensor data for {idle_s:.1f} s", SEV_CRITICAL)
            for tr in self._track_list:
                if not tr.silent:
                    self._declare_silent(tr, idle_s)
        if now >= self._next_stalled_status_wall:   # status keeps flowing in wall time
            self._send_status(self.t_done if self.t_done > -math.inf else 0.0)
            self._next_stalled_status_wall = now + self._status_period

    # ========================================================================= telemetry
    def _on_mode_change(self, old: str, new: str, t: float) -> None:
        self._mode = new
        self.fstatus.mode_changes += 1
        sev = SEV_NOTICE if new in ("sun", "eclipse") else SEV_WARNING
        self._text(f"mode {old} -> {new} at t={t:.1f} s", sev)
        self._send_status(t)

    def _text(self, text: str, severity: int) -> None:
        """Log ``text`` and send it as STATUSTEXT, unless it is a repeat held back by the
        limiter (then it is logged at debug level, and counted in the next summary)."""
        self._send_texts(self._texts.admit(text, self.wall()), severity, text)

    def _send_texts(self, texts: list[str], severity: int, held: str | None = None) -> None:
        if held is not None and held not in texts:
            log.debug("%s (repeat held back)", held)
        for t in texts:
            log.log(logging.WARNING if severity <= SEV_WARNING else logging.INFO, "%s", t)
            if self.link is not None:
                self.link.send(codec.statustext_message(self.link.mav, t, severity))

    def _send_estimate(self) -> None:
        est = self.filter.estimate()
        self.last_estimate = est
        if est.nis == est.nis:
            self._last_nis = (float(est.nis), int(est.nis_dof))
        if self.link is not None and est.mode != "init":
            group = codec.estimate_messages(self.link.mav, est, self.step)
            self.estimates_sent += 1
            t = est.t_s
            if t >= self._next_vec - 1e-6:
                self._next_vec = (math.floor(t / self._vec_period + 1e-6) + 1) * self._vec_period
                group.append(codec.vectors_message(self.link.mav, self._fill_vectors(t)))
            self._paced("estimate", group)

    def _paced(self, stream: str, group: list) -> None:
        """Send a message group now, or through its stream's pacer (module docstring)."""
        if not self._pace:
            for m in group:
                self.link.send(m)
            return
        now = self.wall()
        self.pacers[stream].offer(group, now, self._pace_speed(now), self.link.send)

    def _fill_vectors(self, t: float) -> codec.VectorsMsg:
        """The ADS_VECTORS record at estimate time ``t``. The sun vector is the last *valid* one
        offered to the filter and is NaN once it is older than ``sensors.sun.valid_window_s``,
        the same window that decides sun mode, so the ground never draws a stale sun in eclipse;
        its age keeps counting (the operator sees how long the sun has been gone)."""
        v = self.vectors
        v.t_s = t
        v.step = self.step
        v.sun_age_s = t - self._vec_sun_t        # NaN until the first (NaN propagates)
        v.mag_age_s = t - self._vec_mag_t
        if v.sun_age_s <= self._sun_window:
            v.sun_B[:] = self._sun_B_last
        else:
            v.sun_B[:] = math.nan
        v.sun_I[:] = self._sun_I
        v.eclipse = bool(self._eclipse)
        return v

    def _fill_filter_status(self, t: float) -> None:
        f = self.filter
        c = f.counters
        b = self._base
        fs = self.fstatus
        fs.t_s = t
        fs.mode = f.mode
        fs.mode_request = self.params.forced or "auto"
        fs.nis, fs.nis_dof = self._last_nis
        fs.q_dy = f.tuning.q_dy_rad2_s3   # what the running filter computes with
        fs.fused_total = b["fused"] + c["fused"]
        fs.rejected_sun = b["sun"] + c["rejected"]["sun"]
        fs.rejected_mag = b["mag"] + c["rejected"]["mag"]
        fs.rejected_dyn = b["gyro"] + c["rejected"]["gyro"]
        fs.resets = b["resets"] + c["resets"] + self._cmd_resets
        fs.noise_scale = tuple(f.noise_scale.tolist())
        fs.q_dy_scale = f.qdy_scale
        fs.rrw_scale = f.rrw_scale
        fl = fs.flags & ~(mavlink.ADS_STATUS_FLAGS_SUN_VALID | mavlink.ADS_STATUS_FLAGS_MODE_FORCED
                          | mavlink.ADS_STATUS_FLAGS_DYNAMICS)
        if t - self._last_valid_sun_t <= self._sun_window:
            fl |= mavlink.ADS_STATUS_FLAGS_SUN_VALID
        if self.params.forced:
            fl |= mavlink.ADS_STATUS_FLAGS_MODE_FORCED
        if f.dynamics_active:
            fl |= mavlink.ADS_STATUS_FLAGS_DYNAMICS
        fs.flags = fl
        if self.link is not None:
            lc = self.link.counters
            fs.cmd_rejected_unsigned = lc.rejected_unsigned
            fs.cmd_rejected_badsig = lc.rejected_badsig_cmd

    def _fill_loop_status(self, t: float) -> None:
        ls = self.lstatus
        now, cpu = self.wall(), self.cpu()
        ls.t_s = t
        d_wall = now - self._rep_wall
        d_t = t - self._rep_t if self._rep_t == self._rep_t else math.nan
        # speed and load over at least half a status period of sensor time: a status sent at
        # once (a mode change, a command) right after a regular one would divide by almost
        # nothing (a CPU load of 2.8e11 went out once); until then the last values stand
        if not d_t < 0.5 * self._status_period:       # (NaN: the first status)
            if d_wall > 0 and d_t == d_t:
                ls.speed = d_t / d_wall
            if d_t == d_t and d_t > 0:
                ls.cpu_load = (cpu - self._rep_cpu) / d_t
            if d_wall > 0:
                self.sys_status.load = (cpu - self._rep_cpu) / d_wall   # per wall s: SYS_STATUS.load
            self._rep_wall, self._rep_cpu, self._rep_t = now, cpu, t
        ls.latency_max_s = self._lat_max
        self._lat_max = 0.0
        if self.rawlog is not None:
            ls.log_bytes = self.rawlog.bytes
            ls.log_errors = self.rawlog.errors
            ls.log_files = self.rawlog.files
        if self.link is not None:
            ls.tx_dropped = self.link.counters.tx_dropped

    def attitude_good(self) -> bool:
        """The attitude estimate is usable: the filter is initialised and not waiting to
        re-initialise after a divergence, and it is being propagated (the gyro is not silent,
        sensor data flows). ESTIMATOR_ATTITUDE and the AHRS health bit of SYS_STATUS."""
        f = self.filter
        return (f.initialized and not f.reinit_pending and not self._gyro.silent
                and not self._stalled)

    def _fill_standard_status(self, t: float) -> None:
        """SYS_STATUS and ESTIMATOR_STATUS, the common dialect's status (docs/telemetry.md,
        "Standard status")."""
        bits = codec.SYS_SENSOR_BITS
        ss = self.sys_status
        good = self.attitude_good()
        _, axes, lost = self._faults
        health = 0
        if not self._gyro.silent and not any(axes) and not lost:
            health |= bits["gyro"]
        if not self._mag.silent:
            health |= bits["mag"]
        if self.sun_ids and not any(self.tracks[(SensorKind.SUN, i)].silent for i in self.sun_ids):
            health |= bits["sun"]
        if good:
            health |= bits["ahrs"]
        ss.health = health
        if self.link is not None:
            lc = self.link.counters
            ss.errors_comm = lc.rx_bad_data
            ss.drop_rate = lc.rx_bad_data / lc.rx_packets if lc.rx_packets else 0.0
        es = self.est_status
        es.t_s = t
        es.flags = mavlink.ESTIMATOR_ATTITUDE if good else 0
        f = self.filter
        es.mag_ratio = _ratio(f, "mag", t - self._mag_tested_t <= self._mag.watchdog_s)
        es.sun_ratio = _ratio(f, "sun", t - self._sun_tested_t <= self._sun_watchdog)

    def _fill_driver_errors(self) -> None:
        health = getattr(self.reader, "health", None)
        if health is None:
            return
        h = health()
        for tr in self._track_list:
            d = h.get(tr.name)
            if d:
                tr.status.driver_errors = (d.get("decode_errors", 0) + d.get("crc_errors", 0)
                                           + d.get("out_of_range", 0) + d.get("time_jumps", 0)
                                           + d.get("undecided", 0))
                tr.status.seq_gaps = d.get("dropouts", 0)

    def _send_status(self, t: float) -> None:
        self._fill_filter_status(t)
        self._fill_loop_status(t)
        self._fill_standard_status(t)
        self._fill_driver_errors()
        for tr in self._track_list:
            st = tr.status
            st.t_s = t
            # a head's newest sample may be up to a sample ahead of the loop's time
            st.age_s = max(0.0, t - tr.last_t) if tr.last_t == tr.last_t else math.nan
        if self.link is None:
            return
        mav = self.link.mav
        group = [codec.filter_status_message(mav, self.fstatus)]
        group += [codec.sensor_status_message(mav, tr.status) for tr in self._track_list]
        group.append(codec.loop_status_message(mav, self.lstatus))
        group.append(codec.sys_status_message(mav, self.sys_status))
        group.append(codec.estimator_status_message(mav, self.est_status))
        self._paced("status", group)

    def _pace_speed(self, now: float) -> float:
        """The speed the pacers scale the configured rates by; 0.0: no pacing."""
        if not self._pace:
            return 0.0
        return self._time_scale if self._time_scale is not None else self._speed.speed(now)

    def _heartbeat(self, now: float) -> None:
        """HEARTBEAT (wall time). Sent from :meth:`_service` between reads and from
        :meth:`_process` between samples, so no amount of buffered work delays it by more than
        one sample's processing."""
        if self.link is not None:
            critical = self._gyro.silent or self._mag.silent or self._stalled
            self.link.send(codec.heartbeat_message(self.link.mav, self.filter.mode, critical))
        self._next_hb_wall = now + self._hb_period

    def _service(self, now: float) -> None:
        """Wall-clock duties: heartbeat, ground commands, raw-log flush, the drivers' events
        (a head restarted, its clock re-anchored) as STATUSTEXT."""
        summaries = self._texts.due(now)
        if summaries:
            self._send_texts(summaries, SEV_NOTICE)
        events = getattr(self.reader, "events", None)
        if events is not None:
            for text in events():
                self._text(text, SEV_WARNING)
        if self.link is not None:
            if self._pace:
                speed = self._pace_speed(now)
                for p in self.pacers.values():
                    p.flush(now, speed, self.link.send)
            if now >= self._next_hb_wall:
                self._heartbeat(now)
            if now >= self._next_cmd_wall:
                for req in self.link.poll():
                    if isinstance(req, codec.ParamRequest):
                        self.handle_param(req)
                    else:
                        self.handle_command(req)
                self._next_cmd_wall = now + 0.02
        if self.rawlog is not None:
            self.rawlog.tick(now)
            if self.rawlog.errors != self._log_errors_told:
                self._log_errors_told = self.rawlog.errors
                self._text(f"raw log write error ({self.rawlog.errors} so far)", SEV_WARNING)

    # ========================================================================== commands
    def handle_command(self, cmd: codec.Command) -> int:
        """Act on one ground command (already authenticated by the link); answer it with
        COMMAND_ACK. Returns the MAV_RESULT sent, as the common dialect defines them:

        * ``MAV_RESULT_ACCEPTED``: a command of the dialect with valid parameters, executed;
        * ``MAV_RESULT_DENIED``: a command of the dialect with an invalid parameter (Q_dy not
          positive and finite, an unknown mode request): retrying it will not work;
        * ``MAV_RESULT_COMMAND_LONG_ONLY``: a command of the dialect sent as COMMAND_INT;
        * ``MAV_RESULT_UNSUPPORTED``: a command id this flight software does not know (a GCS's
          REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, ...).

        Only an accepted command sends the status at once (a refusal changes nothing but a
        counter, which the next regular status carries).
        """
        ok = True
        result = mavlink.MAV_RESULT_ACCEPTED
        if cmd.kind == "reset":
            self._reset_filter()
            self._text("filter reset by ground command", SEV_NOTICE)
        elif cmd.kind == "set_q_dy":
            v = cmd.value
            if isinstance(v, float) and math.isfinite(v) and v > 0:
                ok = self._set_param("ADS_Q_DY", v, count=False)
                if ok:
                    self._text(f"Q_dy set to {v:.3g} by ground command", SEV_NOTICE)
            else:
                ok = False
        elif cmd.kind == "force_mode":
            if cmd.value in ("auto", "sun", "eclipse"):
                self._set_param("ADS_MODE", float(("auto", "sun", "eclipse").index(cmd.value)),
                                count=False)
                self._text(f"mode request {cmd.value} by ground command", SEV_NOTICE)
            else:
                ok = False
        else:
            ok = False
        if ok:
            self.fstatus.cmd_accepted += 1
        else:
            if cmd.kind in codec.COMMAND_IDS:
                result = mavlink.MAV_RESULT_DENIED
                why = f"refused: bad parameter {cmd.value!r}"
            elif cmd.kind == "command_int" and cmd.command_id in codec.COMMAND_KINDS:
                result = mavlink.MAV_RESULT_COMMAND_LONG_ONLY
                why = "refused: send it as COMMAND_LONG"
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
                why = "unsupported"
            self.fstatus.cmd_invalid += 1
            self._text(f"command {cmd.command_id} {why}", SEV_WARNING)
        if self.link is not None:
            self.link.send(codec.command_ack_message(self.link.mav, cmd, result))
        if ok:
            self._send_status(self.t_done if self.t_done > -math.inf else 0.0)
        return result

    # ======================================================================== parameters
    def handle_param(self, req: codec.ParamRequest) -> None:
        """Answer one request of the parameter protocol (:mod:`ads.flight.params`): PARAM_VALUE
        for every parameter (list), for one (read; an unknown name or index gets no answer, as
        the protocol says), or for the one set, with its new value if the set was applied and
        its current one if not (then a STATUSTEXT says why)."""
        p = self.params
        send = self.link.send if self.link is not None else None
        mav = self.link.mav if self.link is not None else None
        if req.kind == "list":
            if send is not None:
                for m in p.messages(mav):
                    send(m)
            return
        i = req.index if req.kind == "read" and req.index >= 0 else p.index(req.name)
        if req.kind == "set":
            self._set_param(req.name, req.value, req.param_type)
        if 0 <= i < len(p) and send is not None:
            send(p.messages(mav, [i])[0])

    def _set_param(self, name: str, value: float, param_type: int | None = None,
                   count: bool = True) -> bool:
        """One set, through the table's checks; its effect applied at once. True if applied
        (or already the value). ``count``: counted in the status's accepted/refused commands,
        announced in a STATUSTEXT and followed by a status at once; False for a ground command
        that sets a parameter (the command is counted, announced and answered as itself)."""
        p = self.params
        old_cfg = p.cfg
        try:
            spec = p.set(name, value, param_type)
        except SetRefused as exc:
            p.refused += 1
            if count:
                self.fstatus.cmd_invalid += 1
            self._text(f"param {exc}", SEV_WARNING)   # "param ADS_Q_DY=-5 refused: out of range (> 0)"
            return False
        if count:
            self.fstatus.cmd_accepted += 1
        if spec is None:
            return True
        if spec.effect == "mode":
            self.filter.force_mode(p.forced)
        elif spec.effect == "tuning":
            self._retune(old_cfg, p.cfg)
        elif spec.effect == "rates":
            self._apply_rates(p.cfg.link.rates_hz)
        elif spec.effect == "filter":
            self.make_filter = self._filter_from_params
            self._reset_filter()
            self._text(f"filter {old_cfg.filter.name} -> {p.cfg.filter.name}: new filter",
                       SEV_NOTICE)
        self.cfg = p.cfg
        if p.overlay_errors:
            self._text(f"param overlay {p.overlay_path} not written ({p.overlay_errors})",
                       SEV_WARNING)
        if count:
            self._text(f"param {name} = {p.value(spec):.4g}", SEV_NOTICE)
            self._send_status(self.t_done if self.t_done > -math.inf else 0.0)
        return True

    def _retune(self, old_cfg, new_cfg) -> None:
        """The tuning fields that ``new_cfg`` changes into the running filter and every later one
        (the rest of the filter's tuning, whoever made it, is kept)."""
        from ads.flight.app import filter_tuning

        a, b = filter_tuning(old_cfg), filter_tuning(new_cfg)
        for fld in a.__dataclass_fields__:
            if getattr(a, fld) != getattr(b, fld):
                self._tuning_delta[fld] = getattr(b, fld)
        if new_cfg.sensors.sun is not None:
            self._sun_window = new_cfg.sensors.sun.valid_window_s
        self._apply_tuning()

    def _apply_tuning(self) -> None:
        """The parameters' tuning changes into the running filter (it computes the next step
        with them)."""
        f = self.filter
        if not self._tuning_delta:
            return
        t = replace(f.tuning, **self._tuning_delta)
        if t != f.tuning:
            f.retune(t)

    def _apply_rates(self, rates) -> None:
        self._est_period = 1.0 / rates.estimate
        self._status_period = 1.0 / rates.status
        self._hb_period = 1.0 / rates.heartbeat
        self._vec_period = 1.0 / rates.vectors
        self.pacers["estimate"].rate_hz = float(rates.estimate)
        self.pacers["status"].rate_hz = float(rates.status)
        self._next_est = self._next_vec = self._next_status = -math.inf

    def _filter_from_params(self):
        """A new filter of the configured kind, tuning and spacecraft (ADS_FILTER changed)."""
        from ads.filters import make_filter
        from ads.flight.app import filter_tuning
        from ads.flight.spacecraft import spacecraft_spec

        c = self.params.cfg
        return make_filter(c.filter.name, filter_tuning(c), spacecraft_spec(c))

    def _reset_filter(self) -> None:
        c = self.filter.counters
        b = self._base
        b["fused"] += c["fused"]
        b["sun"] += c["rejected"]["sun"]
        b["mag"] += c["rejected"]["mag"]
        b["gyro"] += c["rejected"]["gyro"]
        b["resets"] += c["resets"]
        self._cmd_resets += 1
        for k in range(4):
            self._fault_base[k] += self._faults[0][k]
        self._faults = ((0, 0, 0, 0), (False, False, False), False)
        self.filter = self.make_filter()
        self._apply_tuning()
        self.filter.force_mode(self.params.forced)
        self._last_gyro_t = math.nan
        self.step = 0

    # ============================================================================ close
    def close(self) -> None:
        self._send_texts(self._texts.flush(), SEV_NOTICE)   # repeats still held: say how many
        for obj in (self.rawlog, self.link, self.reader):
            close = getattr(obj, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # closing must not mask the real outcome
                    log.warning("closing %r: %s", obj, exc)
