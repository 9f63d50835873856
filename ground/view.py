"""The Rerun view of the attitude telemetry: one sink for live reception and for replay.

Feed it exactly the same way from both::

    rec = rr.RecordingStream("cubesat-ads")          # then rec.save(...), rec.serve_grpc(), ...
    view = TelemetryView(rec)                        # logs the static scene and the blueprint
    for msg, recv_time_s in messages:                # pymavlink messages, UNIX receive time
        view.handle(msg, recv_time_s)                # (in replay: msg._timestamp from the tlog)
    view.log_link(link_snapshot)                     # optional: ground.linkstats.LinkSnapshot
    view.log_alarm(alarm_event)                      # optional: ground.alarms.AlarmEvent
    view.close()                                     # flushes the buffered columns

Timelines: ``onboard_time`` (duration, s of mission time, from ``time_usec``/``time_boot_ms``)
and ``recv_time`` (timestamp, UNIX time of reception; the ``.tlog`` timestamp in replay).
Rows without an onboard time of their own (link statistics, link events, alarms on link signals)
get the latest onboard time received so far, or none before the first telemetry message. Rerun's own ``log_time``/``log_tick`` are switched off, so a replay of a
``.tlog`` produces the same data as the live pass did.

Entity paths (all under the recording root):

=============================  =========  =========================================================
path                           archetype  content
=============================  =========  =========================================================
world                          (static)   ViewCoordinates RIGHT_HAND_Z_UP: the ECI frame
world/eci_axes                 Arrows3D   static ECI axes X_I, Y_I, Z_I
world/sat                      Transform  q_ib (body -> ECI) per estimate
world/sat/box                  Boxes3D    static CubeSat, 20 x 10 x 10 cm along body x, y, z
world/sat/axes                 Arrows3D   static body axes x_B, y_B, z_B
world/sat/sun_B                Arrows3D   measured sun direction (body), ADS_VECTORS (or log_vectors)
world/sat/mag_B                Arrows3D   measured magnetic field direction (body), ADS_VECTORS
                                          (HIGHRES_IMU for a sender without it, or log_vectors)
world/sun_I, world/mag_I       Arrows3D   the onboard models' sun and field (ECI), ADS_VECTORS:
                                          where the body arrows point when the estimate is right
attitude/q                     Scalars    q_ib w, x, y, z
attitude/euler_deg             Scalars    roll, pitch, yaw (deg, z-y-x, display only)
rates/omega_dps                Scalars    estimated body rate (deg/s)
gyro_bias/bias_dps             Scalars    estimated gyro bias x, y, z (deg/s)
gyro_bias/sigma3_dps           Scalars    3-sigma of the bias, from ADS_COVARIANCE (deg/s)
domega_dy/domega_dps           Scalars    d_omega_dy x, y, z (deg/s)
domega_dy/sigma3_dps           Scalars    3-sigma of d_omega_dy, from ADS_COVARIANCE (deg/s)
sigma3/att_deg                 Scalars    3-sigma attitude error per body axis (deg)
nis/value                      Scalars    NIS of the last fused measurement
nis/chi2_lower, nis/chi2_upper Scalars    two-sided 95 % chi-square bounds for its dof
tuning/<sensor>                Scalars    per complete window of that sensor's NIS (sun, mag,
                                          gyro): its mean, and the band of the tuning check
                                          (ads.tuning_check; ground.alarms.TuningSignals)
filter/mode                    Scalars    0 init, 1 sun, 2 eclipse, 3 other
filter/rejected                Scalars    sun, mag, dyn measurements gated out (cumulative)
sensors/<kind><id>/age_s       Scalars    time since that head's last sample (s)
vectors/sun_B                  Scalars    measured sun unit vector x, y, z (body), when valid
vectors/mag_B_uT               Scalars    measured magnetic field x, y, z (body, uT)
vectors/angle_deg/sun, /mag    Scalars    angle between the measurement and the reference turned
                                          into the body by the estimate of the same step (deg)
vectors/age_s/sun, /mag        Scalars    age of the measurement at the estimate's time (s)
loop/time_slip_s, loop/cpu_load, loop/latency_ms   Scalars   flight-loop health
status/healthy/<part>          Scalars    SYS_STATUS health bit (1 healthy, 0 error) of each part
                                          present: gyro, mag, sun, ahrs (codec.SYS_SENSOR_BITS);
                                          SYS_STATUS has no time: at the latest onboard time
status/test_ratio/mag, /sun    Scalars    ESTIMATOR_STATUS innovation test ratios (NIS / gate;
                                          above 1: the sample was gated out)
status/attitude_good           Scalars    ESTIMATOR_STATUS flag ESTIMATOR_ATTITUDE (0/1)
link/rate_hz                   Scalars    decoded packets per second (recv_time; onboard_time
                                          at the latest onboard time received)
link/loss_pct                  Scalars    packet loss from sequence numbers, last window, %
link/errors                    Scalars    crc, forged, unsigned, unknown, refused (cumulative
                                          counts; refused: a field out of range)
alarms/active                  Scalars    number of alarms raised and not cleared
events/mode                    TextLog    mode changes (sun/eclipse)
events/alarms                  TextLog    alarm raise / clear
events/link                    TextLog    link lost / restored / errors, bad packets
events/statustext              TextLog    STATUSTEXT from the spacecraft
events/sensors                 TextLog    sensor health changes
=============================  =========  =========================================================

Quaternions go to Rerun through :func:`ads.rotations.to_xyzw` only.

Chunks: every row (time series, arrows, transforms and text events alike) is buffered per entity
and sent with ``send_columns`` (Rerun's column API, its ``imu_signals`` example); a row-per-message
``log`` costs about 50 us per entity, the column form about 0.5 us per row, which is what lets a
30-minute ``.tlog`` replay in seconds. Two streams may be fed, each with its own policy:

* ``recording`` (the archive: the ``.rrd`` file) gets each entity's rows in chunks of
  ``chunk_rows`` (4096, the row limit of Rerun's own compaction, ``rerun rrd optimize``) or of
  ``chunk_span_s`` (300 s) of receive time, whichever comes first, and the rest at :meth:`close`.
  The boundaries depend on the rows alone, never on a clock, so a replay of the ``.tlog`` cuts the
  same chunks as the live pass did and ``rerun rrd compare`` finds the two recordings equal; and
  the live file needs no ``rerun rrd optimize`` (within 2x of its chunk count). A crash loses the
  rows not yet written (at most ``chunk_span_s``); the ``.tlog`` has them, and ``ads replay``
  rebuilds the same ``.rrd`` from it.
* ``live`` (a viewer: ``--serve`` / ``--spawn``) gets the new rows of every entity each
  ``flush_period_s`` (0.25 s) of receive time, at ``max_rows`` buffered rows, and at
  :meth:`idle` (the station calls it when no packet came), so a live viewer lags by about 0.25 s.
  The viewer compacts small chunks itself.

The recording's start time (its ``RecordingInfo``) is the first row's receive time, not the time
the process started, for the same reason.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ads.config import SNUSAT1, SpacecraftSpec
from ads.rotations import euler_zyx_from_quat, rotate_inverse, to_xyzw
from ads.telemetry.codec import SYS_SENSOR_BITS
from ground.decode import (BIAS, DOMEGA, SEVERITY_LEVEL, DecodeError, RangeError, check, decode,
                           nis_bounds, onboard_time_s, sensor_name, sigma)

log = logging.getLogger("ground.view")

ONBOARD = "onboard_time"
RECV = "recv_time"
MODE_CODE = {"init": 0.0, "sun": 1.0, "eclipse": 2.0}
_STANDARD_ATTITUDE = ("ATTITUDE_QUATERNION", "ATTITUDE_QUATERNION_COV")

# entity -> series names (for SeriesLines legends)
SERIES = {
    "attitude/q": ["w", "x", "y", "z"],
    "attitude/euler_deg": ["roll", "pitch", "yaw"],
    "rates/omega_dps": ["x", "y", "z"],
    "gyro_bias/bias_dps": ["bias x", "bias y", "bias z"],
    "gyro_bias/sigma3_dps": ["3σ x", "3σ y", "3σ z"],
    "domega_dy/domega_dps": ["dω x", "dω y", "dω z"],
    "domega_dy/sigma3_dps": ["3σ x", "3σ y", "3σ z"],
    "sigma3/att_deg": ["3σ x", "3σ y", "3σ z"],
    "nis/value": ["NIS"],
    "nis/chi2_lower": ["χ² 2.5 %"],
    "nis/chi2_upper": ["χ² 97.5 %"],
    **{f"tuning/{k}": [f"{k} window mean NIS", f"{k} band low", f"{k} band high"]
       for k in ("sun", "mag", "gyro")},
    "filter/mode": ["mode"],
    "filter/rejected": ["sun", "mag", "dyn"],
    "loop/time_slip_s": ["time slip"],
    "loop/cpu_load": ["cpu load"],
    "loop/latency_ms": ["latency max"],
    "status/test_ratio/mag": ["mag"],
    "status/test_ratio/sun": ["sun"],
    "status/attitude_good": ["attitude good"],
    **{f"status/healthy/{name}": [name] for name in ("gyro", "mag", "sun", "ahrs")},
    "link/rate_hz": ["rate"],
    "link/loss_pct": ["loss"],
    "link/errors": ["crc", "forged", "unsigned", "unknown", "refused"],
    "alarms/active": ["active"],
    "vectors/sun_B": ["sun x", "sun y", "sun z"],
    "vectors/mag_B_uT": ["B x", "B y", "B z"],
    "vectors/angle_deg/sun": ["sun"],
    "vectors/angle_deg/mag": ["field"],
    "vectors/age_s/sun": ["sun"],
    "vectors/age_s/mag": ["field"],
}
XYZ_COLORS = [[230, 60, 60], [60, 180, 60], [60, 110, 230]]
SUN_COLOR = [255, 200, 40]
MAG_COLOR = [230, 80, 230]
# path -> (label, colour, radius m, length m): measured arrows (on the box, body frame) solid;
# the models' (ECI) fainter, thinner and longer, so that when the estimate is right the measured
# arrow lies along the model's and both tips and labels stay visible.
ARROWS = {
    "world/sat/sun_B": ("sun_B", SUN_COLOR, 0.006, 0.3),
    "world/sat/mag_B": ("mag_B", MAG_COLOR, 0.006, 0.3),
    "world/sun_I": ("sun_I (model)", SUN_COLOR + [120], 0.0025, 0.42),
    "world/mag_I": ("mag_I (model)", MAG_COLOR + [120], 0.0025, 0.42),
}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two vectors (any length), in degrees (atan2 form: accurate near 0)."""
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))


def _ns(t_s: list[float]) -> np.ndarray:
    """Seconds -> integer nanoseconds, rounded (a float's truncation would turn 0.1 s of
    ``time_usec`` into 99999999 ns)."""
    return np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


class _Series:
    """Rows of one entity waiting to be sent; ``live_sent`` of them have gone to the live stream
    already, all of them go to the archive in one chunk."""

    __slots__ = ("path", "kind", "onboard", "t_on", "t_rx", "rows", "live_sent", "width")

    def __init__(self, path: str, kind: str, onboard: bool) -> None:
        self.path = path
        self.kind = kind          # "scalars" | "transform" | "arrow" | "text"
        self.onboard = onboard
        self.t_on: list[float] = []
        self.t_rx: list[float] = []
        self.rows: list = []
        self.live_sent = 0
        self.width: int | None = None


def default_blueprint():
    """The layout the viewer opens on: 3D CubeSat and events left, time series right."""
    import rerun.blueprint as rrb

    # The whole pass on the x axis (Rerun 0.41 otherwise opens plots on a window around the
    # time cursor).
    whole = rrb.TimeAxis(link="Independent", view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))

    def ts(**kw):
        return rrb.TimeSeriesView(axis_x=whole, **kw)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="CubeSat in ECI (estimate)", origin="/world",
                                  # close to the 20 cm box, from -Y_I and above: the sun near
                                  # an equinox (+X_I) and the field arrows run across the view
                                  eye_controls=rrb.EyeControls3D(
                                      kind=rrb.Eye3DKind.Orbital, position=[0.13, -0.5, 0.25],
                                      look_target=[0.0, 0.0, 0.0], eye_up=[0.0, 0.0, 1.0])),
                rrb.TextLogView(name="Mode, alarms, link events", origin="/events"),
                ts(name="Link: rate (Hz), loss (%), errors", origin="/link"),
                row_shares=[5, 3, 2],
            ),
            rrb.Grid(
                ts(name="Attitude q_ib", origin="/attitude/q"),
                ts(name="Euler z-y-x (deg)", origin="/attitude/euler_deg"),
                ts(name="Attitude 3σ (deg)", origin="/sigma3"),
                ts(name="Gyro bias and 3σ (deg/s)", origin="/gyro_bias"),
                ts(name="d_omega_dy and 3σ (deg/s)", origin="/domega_dy"),
                ts(name="NIS and χ² 95 % bounds", origin="/nis"),
                ts(name="Tuning check: window mean NIS and its band", origin="/tuning"),
                ts(name="Filter mode (1 sun, 2 eclipse)", origin="/filter/mode"),
                ts(name="Sensor age (s)", origin="/sensors"),
                ts(name="Measured vs estimate: sun, field (deg)", origin="/vectors/angle_deg"),
                ts(name="Field, body (µT)", origin="/vectors/mag_B_uT"),
                grid_columns=2,
            ),
            column_shares=[2, 3],
        ),
        # Collapsed to its time bar; "following" keeps a live view at the newest data.
        rrb.TimePanel(timeline=ONBOARD, state="collapsed", play_state="following"),
        collapse_panels=True,
    )


class TelemetryView:
    """Rerun sink for decoded telemetry (see the module docstring for paths and timelines).

    Parameters
    ----------
    recording : rerun.RecordingStream or None
        The archive stream (an ``.rrd`` file sink): large chunks, cut by the data alone.
    live : rerun.RecordingStream or None
        A stream to a viewer (served gRPC, spawned viewer): small chunks, about every
        ``flush_period_s``. Give it the same recording id as ``recording`` when both are used.
    spacecraft : SpacecraftSpec
        Box size for the 3D view (``size_m`` along body x, y, z).
    flush_period_s, max_rows : float (s of receive time), int
        The live stream's policy (module docstring).
    chunk_rows, chunk_span_s : int, float (s of receive time)
        The archive's chunk limits per entity (module docstring).
    send_blueprint : bool
        Send :func:`default_blueprint` as the recording's default layout.
    live_check : callable, optional
        ``live_check()`` -> True while a viewer is there to take the live stream
        (:class:`ground.app.PortWatch`). While it is False the live rows are dropped (counted in
        ``live_dropped``), never handed to the SDK: Rerun's gRPC client keeps whatever it is
        given for a viewer it cannot reach (1.2 KB per packet measured, without limit, and it
        blocks the caller once its queue is full), so a closed or absent viewer would make the
        station's memory grow and in the end stall the receive loop.
    """

    def __init__(self, recording=None, *, live=None, spacecraft: SpacecraftSpec = SNUSAT1,
                 flush_period_s: float = 0.25, max_rows: int = 8192, chunk_rows: int = 4096,
                 chunk_span_s: float = 300.0, send_blueprint: bool = True,
                 live_check=None) -> None:
        import rerun as rr

        if recording is None and live is None:
            raise ValueError("TelemetryView needs a recording, a live stream, or both")
        self.rr = rr
        self.rec = recording
        self.live = live
        self._streams = [s for s in (recording, live) if s is not None]
        self.flush_period_s = float(flush_period_s)
        self.max_rows = int(max_rows)
        self.chunk_rows = int(chunk_rows)
        self.chunk_span_s = float(chunk_span_s)
        self._series: dict[tuple[str, bool], _Series] = {}
        self.live_check = live_check
        self.live_dropped = 0                      # live rows not sent: no viewer there
        self._live_up = True
        self.last_onboard_s: float | None = None   # latest onboard time seen (s)
        self._live_rows = 0                        # rows not yet sent to the live stream
        self._live_flushed_rx: float | None = None # receive time of the last live flush
        self._started = False
        self._have_estimate = False
        self._have_vectors = False
        self._est_q: tuple[float, np.ndarray] | None = None   # (onboard s, q_ib) of the last estimate
        self._pending_std: list = []
        self._mode: str | None = None
        self._health: dict[str, str] = {}
        self.handled = 0           # messages turned into view data
        self.ignored = 0           # messages with nothing to show (still recorded in the tlog)
        self.undecodable = 0       # parsed, but content this dialect cannot read
        self.refused = 0           # a field out of range (ground.decode.check), by handle()
        self.bad_rows = 0          # rows of another width than their entity's (not logged)
        self._handlers = {
            "ADS_ESTIMATE": self._on_estimate,
            "ADS_COVARIANCE": self._on_covariance,
            "ADS_FILTER_STATUS": self._on_filter_status,
            "ADS_SENSOR_STATUS": self._on_sensor_status,
            "ADS_LOOP_STATUS": self._on_loop_status,
            "ADS_VECTORS": self._on_vectors,
            "SYS_STATUS": self._on_sys_status,
            "ESTIMATOR_STATUS": self._on_estimator_status,
            "ATTITUDE_QUATERNION": self._on_attitude,
            "ATTITUDE_QUATERNION_COV": self._on_attitude,
            "HIGHRES_IMU": self._on_imu,
            "STATUSTEXT": self._on_statustext,
        }
        for s in self._streams:
            s.set_log_time_enabled(False)
            s.set_log_tick_enabled(False)
            if send_blueprint:
                s.send_blueprint(default_blueprint())
        self._log_static(spacecraft)

    # -- static scene ------------------------------------------------------------------------
    def _log_static(self, sc: SpacecraftSpec) -> None:
        rr = self.rr

        def log(path, data, static):      # one row per entity: one chunk each, in any batching
            for s in self._streams:
                s.log(path, data, static=static)

        log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        L = 0.35
        log("world/eci_axes", rr.Arrows3D(vectors=np.eye(3) * L, colors=XYZ_COLORS,
                                          labels=["X_I", "Y_I", "Z_I"], radii=0.002), static=True)
        size = np.asarray(sc.size_m, dtype=float)
        log("world/sat/box", rr.Boxes3D(half_sizes=[size / 2.0], colors=[[200, 200, 210]],
                                        fill_mode="solid"), static=True)
        log("world/sat/axes", rr.Arrows3D(vectors=np.diag(size / 2.0 + 0.06), colors=XYZ_COLORS,
                                          labels=["x_B", "y_B", "z_B"], radii=0.003), static=True)
        for path, (label, color, radius, _) in ARROWS.items():
            log(path, rr.Arrows3D.from_fields(colors=[color], radii=[radius], labels=[label],
                                              show_labels=True), static=True)
        for path, names in SERIES.items():
            grey = path.startswith("nis/chi2")
            log(path, rr.SeriesLines(names=names, colors=[[150, 150, 150]] if grey else None),
                static=True)

    # -- buffering ---------------------------------------------------------------------------
    def _add(self, path: str, kind: str, t_on: float | None, t_rx: float, row) -> None:
        # Rows with and without an onboard time go out as separate chunks of the same entity:
        # Rerun shows a row on every timeline it has a time for.
        if not self._started:
            self._started = True
            for st in self._streams:
                st.send_recording_start_time_nanos(int(_ns([t_rx])[0]))
        key = (path, t_on is not None)
        s = self._series.get(key)
        if s is None:
            s = self._series[key] = _Series(path, kind, t_on is not None)
        if kind != "text":
            # one width per entity: a row of another (a message of another layout) would make
            # the whole chunk impossible to build; refused and counted instead
            w = len(row)
            if s.width is None:
                s.width = w
            elif w != s.width:
                self.bad_rows += 1
                return
        if t_on is not None:
            s.t_on.append(t_on)
        s.t_rx.append(t_rx)
        s.rows.append(row)
        self._live_rows += 1
        if self.rec is not None and (len(s.rows) >= self.chunk_rows
                                     or t_rx - s.t_rx[0] >= self.chunk_span_s):
            self._send(s, archive=True, live_up=self._live_up)
        if self.live is not None:
            if self._live_flushed_rx is None:
                self._live_flushed_rx = t_rx
            if self._live_rows >= self.max_rows or t_rx - self._live_flushed_rx >= self.flush_period_s:
                self.flush_live()
                self._live_flushed_rx = t_rx

    def _scalars(self, path: str, t_on, t_rx, values) -> None:
        # A row with a NaN (not available: the CPU load before its first interval, ...) is not
        # logged: a plot draws nothing for it either way, and `rerun rrd compare` takes NaN as
        # unequal to itself, so a recording holding one never compares equal, even to itself.
        if all(map(math.isfinite, values)):
            self._add(path, "scalars", t_on, t_rx, values)

    def _columns(self, s: _Series, start: int):
        rr = self.rr
        rows = s.rows[start:]
        idx = [rr.TimeColumn(RECV, timestamp=_ns(s.t_rx[start:]).astype("datetime64[ns]"))]
        if s.onboard:
            idx.insert(0, rr.TimeColumn(ONBOARD, duration=_ns(s.t_on[start:]).astype("timedelta64[ns]")))
        if s.kind == "scalars":
            cols = rr.Scalars.columns(scalars=np.asarray(rows, dtype=float))
        elif s.kind == "transform":
            cols = rr.Transform3D.columns(quaternion=np.asarray(rows, dtype=float))
        elif s.kind == "text":
            cols = rr.TextLog.columns(text=[r[0] for r in rows], level=[r[1] for r in rows])
        else:  # arrow: one arrow per row
            cols = rr.Arrows3D.columns(vectors=np.asarray(rows, dtype=float)).partition(
                [1] * len(rows))
        return idx, cols

    def _send(self, s: _Series, archive: bool, live_up: bool = True) -> None:
        """Send the live stream what it has not had of ``s`` (drop it while no viewer is up);
        with ``archive``, send all of ``s`` to the archive as one chunk and empty it."""
        if self.live is not None and len(s.rows) > s.live_sent:
            if live_up:
                idx, cols = self._columns(s, s.live_sent)
                self.live.send_columns(s.path, indexes=idx, columns=cols)
            else:
                self.live_dropped += len(s.rows) - s.live_sent
            self._live_rows -= len(s.rows) - s.live_sent
            s.live_sent = len(s.rows)
        if archive and s.rows:
            if self.rec is not None:
                idx, cols = self._columns(s, 0)
                self.rec.send_columns(s.path, indexes=idx, columns=cols)
            s.t_on.clear()
            s.t_rx.clear()
            s.rows.clear()
            s.live_sent = 0

    def _viewer_up(self) -> bool:
        up = True if self.live_check is None else bool(self.live_check())
        if up != self._live_up:
            self._live_up = up
            if up:
                log.warning("Rerun viewer back: live view resumed (%d rows were not sent to it; "
                            "the .rrd and the .tlog have them)", self.live_dropped)
            else:
                log.warning("no Rerun viewer listening: live rows are dropped until one is "
                            "back (the .rrd and the .tlog keep everything)")
        return up

    def flush_live(self) -> None:
        """Send the live stream every row it has not had (no effect on the archive's chunks)."""
        if self.live is None:
            return
        up = self._viewer_up()
        for s in self._series.values():
            self._send(s, archive=self.rec is None, live_up=up)
        self._live_rows = 0

    def idle(self) -> None:
        """Nothing arrived for a while (the station's receive loop says so): bring a live viewer
        up to date. The archive is not touched, so its chunks do not depend on the timing."""
        self.flush_live()

    def flush(self) -> None:
        """Send every buffered row to every stream now (ends the archive's current chunks)."""
        up = self.live is None or self._viewer_up()
        for s in self._series.values():
            self._send(s, archive=True, live_up=up)
        self._live_rows = 0

    def close(self) -> None:
        self._resolve_standard(None)
        self.flush()

    # -- text events -------------------------------------------------------------------------
    def log_event(self, path: str, text: str, level: str, recv_time_s: float,
                  onboard_s: float | None = None) -> None:
        """One TextLog line at ``events/<path>`` on recv_time, and on onboard_time at
        ``onboard_s`` (default: the latest onboard time received, if any)."""
        if onboard_s is None:
            onboard_s = self.last_onboard_s
        self._add(f"events/{path}", "text", onboard_s, recv_time_s, (text, level))

    # -- inputs ------------------------------------------------------------------------------
    def handle(self, msg, recv_time_s: float) -> bool:
        """Log one pymavlink message received at UNIX time ``recv_time_s``. True if shown.

        This is the entry point for live reception and for replay alike.
        """
        try:
            d = decode(msg)
        except DecodeError as exc:
            self.undecodable += 1
            if self.undecodable == 1:
                self.log_event("link", f"cannot decode: {exc}", "WARN", recv_time_s)
            return False
        t_on = onboard_time_s(msg)
        try:
            check(msg.get_type(), d, t_on)
        except RangeError as exc:
            self.refused += 1
            if self.refused == 1:
                self.log_event("link", f"refused: {exc}"[:300], "WARN", recv_time_s)
            return False
        return self.handle_decoded(msg.get_type(), d, t_on, recv_time_s)

    def handle_decoded(self, name: str, d, onboard_s: float | None, recv_time_s: float) -> bool:
        """As :meth:`handle`, for a message already decoded by :func:`ground.decode.decode`."""
        handler = self._handlers.get(name) if d is not None else None
        if handler is None:
            self.ignored += 1
            return False
        if onboard_s is not None:
            if self.last_onboard_s is None or onboard_s > self.last_onboard_s:
                self.last_onboard_s = onboard_s
            if self._pending_std and name not in _STANDARD_ATTITUDE:
                self._resolve_standard(onboard_s)
        handler(d, onboard_s, recv_time_s)
        self.handled += 1
        return True

    def _attitude(self, q_ib, t_on, t_rx) -> None:
        if t_on is None or not np.all(np.isfinite(q_ib)) or not np.any(q_ib):
            return
        q = q_ib / np.linalg.norm(q_ib)
        self._add("world/sat", "transform", t_on, t_rx, to_xyzw(q))
        self._scalars("attitude/q", t_on, t_rx, q)
        self._scalars("attitude/euler_deg", t_on, t_rx, np.degrees(euler_zyx_from_quat(q)))

    def _mode_change(self, mode: str, t_on, t_rx) -> None:
        if mode != self._mode:
            prev = self._mode
            self._mode = mode
            text = f"mode {mode}" if prev is None else f"mode {prev} -> {mode}"
            self.log_event("mode", text, "INFO", t_rx, t_on)
        self._scalars("filter/mode", t_on, t_rx, [MODE_CODE.get(mode, 3.0)])

    def _on_estimate(self, e, t_on, t_rx) -> None:      # ADS_ESTIMATE (codec.EstimateMsg)
        self._have_estimate = True
        self._pending_std.clear()
        self._est_q = (t_on, e.q_ib) if t_on is not None else None
        self._attitude(e.q_ib, t_on, t_rx)
        self._scalars("rates/omega_dps", t_on, t_rx, np.degrees(e.omega_B))
        self._scalars("gyro_bias/bias_dps", t_on, t_rx, np.degrees(e.bias_B))
        if np.all(np.isfinite(e.domega_B)):
            self._scalars("domega_dy/domega_dps", t_on, t_rx, np.degrees(e.domega_B))
        self._scalars("sigma3/att_deg", t_on, t_rx, np.degrees(3.0 * e.sigma_att))
        if math.isfinite(e.nis):
            lo, hi = nis_bounds(e.nis_dof)
            self._scalars("nis/value", t_on, t_rx, [e.nis])
            self._scalars("nis/chi2_lower", t_on, t_rx, [lo])
            self._scalars("nis/chi2_upper", t_on, t_rx, [hi])
        self._mode_change(e.mode, t_on, t_rx)

    def _on_covariance(self, c, t_on, t_rx) -> None:    # ADS_COVARIANCE (codec.CovarianceMsg)
        P = c.P
        self._scalars("gyro_bias/sigma3_dps", t_on, t_rx, np.degrees(3.0 * sigma(P[BIAS, BIAS])))
        if c.n_states >= 9:
            self._scalars("domega_dy/sigma3_dps", t_on, t_rx, np.degrees(3.0 * sigma(P[DOMEGA, DOMEGA])))

    def _on_filter_status(self, f, t_on, t_rx) -> None:  # ADS_FILTER_STATUS
        self._scalars("filter/rejected", t_on, t_rx, [f.rejected_sun, f.rejected_mag, f.rejected_dyn])
        self._mode_change(f.mode, t_on, t_rx)

    def _on_sensor_status(self, s, t_on, t_rx) -> None:  # ADS_SENSOR_STATUS, one head
        name = sensor_name(s)
        if math.isfinite(s.age_s):
            self._scalars(f"sensors/{name}/age_s", t_on, t_rx, [s.age_s])
        prev = self._health.get(name)
        if prev != s.health:
            self._health[name] = s.health
            if prev is not None or s.health not in ("ok", "unknown"):
                level = "INFO" if s.health == "ok" else "WARN"
                self.log_event("sensors", f"sensor {name}: {prev or 'unknown'} -> {s.health}",
                               level, t_rx, t_on)

    def _on_loop_status(self, s, t_on, t_rx) -> None:    # ADS_LOOP_STATUS
        self._scalars("loop/time_slip_s", t_on, t_rx, [s.time_slip_s])
        self._scalars("loop/cpu_load", t_on, t_rx, [s.cpu_load])
        self._scalars("loop/latency_ms", t_on, t_rx, [s.latency_max_s * 1e3])

    def _on_sys_status(self, s, t_on, t_rx) -> None:      # SYS_STATUS (codec.SysStatus)
        t_on = t_on if t_on is not None else self.last_onboard_s
        for name in SYS_SENSOR_BITS:
            ok = s.healthy(name)
            if ok is not None:
                self._scalars(f"status/healthy/{name}", t_on, t_rx, [float(ok)])

    def _on_estimator_status(self, e, t_on, t_rx) -> None:  # ESTIMATOR_STATUS
        self._scalars("status/test_ratio/mag", t_on, t_rx, [e.mag_ratio])
        self._scalars("status/test_ratio/sun", t_on, t_rx, [e.sun_ratio])
        self._scalars("status/attitude_good", t_on, t_rx, [float(e.attitude_good)])

    def _on_attitude(self, a, t_on, t_rx) -> None:        # ATTITUDE_QUATERNION(_COV)
        # The standard messages mirror ADS_ESTIMATE for standard tools and are sent just before
        # it in each step; they drive the view only for a sender without ADS_ESTIMATE. One is
        # held until a message of a later onboard time shows that no ADS_ESTIMATE of its step
        # came (or until flush), so the view never shows the same step twice.
        if self._have_estimate or t_on is None:
            return
        self._resolve_standard(t_on)
        self._pending_std.append((a, t_on, t_rx))

    def _resolve_standard(self, t_on: float | None) -> None:
        """Log held standard attitudes older than ``t_on`` (all if None), one row per step."""
        while self._pending_std and (t_on is None or self._pending_std[0][1] < t_on - 1e-3):
            t0 = self._pending_std[0][1]
            step = []
            while self._pending_std and abs(self._pending_std[0][1] - t0) < 1e-3:
                step.append(self._pending_std.pop(0))
            a, _, t_rx = step[0]
            self._attitude(a.q_ib, t0, t_rx)
            self._scalars("rates/omega_dps", t0, t_rx, np.degrees(a.omega_B))
            for b, _, _ in step:
                if b.P_att is not None:
                    self._scalars("sigma3/att_deg", t0, t_rx, np.degrees(3.0 * sigma(b.P_att)))
                    break

    def _on_imu(self, m, t_on, t_rx) -> None:             # HIGHRES_IMU
        # The field for a sender without ADS_VECTORS (which carries the one the filter used).
        if not self._have_vectors:
            self._vector("world/sat/mag_B", m.mag_B, t_on, t_rx)

    def _on_vectors(self, v, t_on, t_rx) -> None:          # ADS_VECTORS (codec.VectorsMsg)
        self._have_vectors = True
        if t_on is None:
            return
        # The estimate of the same step (sent just before) turns the references into the body.
        q = None
        if self._est_q is not None and abs(self._est_q[0] - t_on) < 1e-3:
            q = self._est_q[1]
        for name, m_B, r_I, age in (("sun", v.sun_B, v.sun_I, v.sun_age_s),
                                    ("mag", v.mag_B, v.mag_I, v.mag_age_s)):
            ok = bool(np.all(np.isfinite(m_B))) and float(np.linalg.norm(m_B)) > 0.0
            if ok:
                self._vector(f"world/sat/{name}_B", m_B, t_on, t_rx)
                if q is not None and np.all(np.isfinite(r_I)):
                    self._scalars(f"vectors/angle_deg/{name}", t_on, t_rx,
                                  [_angle_deg(m_B, rotate_inverse(q, r_I))])
            self._vector(f"world/{name}_I", r_I, t_on, t_rx)
            if math.isfinite(age):
                self._scalars(f"vectors/age_s/{name}", t_on, t_rx, [age])
        if np.all(np.isfinite(v.sun_B)):
            self._scalars("vectors/sun_B", t_on, t_rx, v.sun_B)
        if np.all(np.isfinite(v.mag_B)):
            self._scalars("vectors/mag_B_uT", t_on, t_rx, v.mag_B * 1e6)

    def _vector(self, path: str, v, t_on, t_rx) -> None:
        """One arrow along ``v`` (any scale), of its path's length in :data:`ARROWS`; nothing for
        a zero or NaN vector."""
        n = float(np.linalg.norm(v))
        if t_on is not None and math.isfinite(n) and n > 0.0:
            self._add(path, "arrow", t_on, t_rx, np.asarray(v) * (ARROWS[path][3] / n))

    def log_vectors(self, onboard_s: float, recv_time_s: float, *, sun_B=None, mag_B=None) -> None:
        """Measured sun direction and magnetic field (body frame, any scale) as arrows on the
        CubeSat, for callers that have the measurements outside the telemetry (replay of raw
        sensor logs); telemetry brings them in ADS_VECTORS."""
        if sun_B is not None:
            self._vector("world/sat/sun_B", sun_B, onboard_s, recv_time_s)
        if mag_B is not None:
            self._vector("world/sat/mag_B", mag_B, onboard_s, recv_time_s)

    def _on_statustext(self, m, t_on, t_rx) -> None:
        self.log_event("statustext", m.text, SEVERITY_LEVEL.get(m.severity, "INFO"), t_rx, t_on)

    def log_link(self, snap) -> None:
        """Link statistics (a :class:`ground.linkstats.LinkSnapshot`).

        On recv_time, and on onboard_time at the latest onboard time received so far (so the
        link panel lines up with the telemetry on either timeline).
        """
        t = snap.recv_time_s
        t_on = self.last_onboard_s
        self._scalars("link/rate_hz", t_on, t, [snap.rate_hz])
        self._scalars("link/loss_pct", t_on, t, [snap.loss_pct])
        self._scalars("link/errors", t_on, t, [snap.crc_errors, snap.forged, snap.unsigned,
                                               snap.unknown, snap.refused])

    def log_nis_window(self, fit, t_on, t_rx) -> None:
        """A complete NIS window (:class:`ads.tuning_check.WindowFit`), at its last value's time."""
        self._scalars(f"tuning/{fit.sensor}", t_on, t_rx, [fit.mean_nis, *fit.band])

    def log_alarm(self, ev, active: int) -> None:
        """An alarm raise/clear event (:class:`ground.alarms.AlarmEvent`) and the active count."""
        t_on = ev.onboard_s if ev.onboard_s is not None else self.last_onboard_s
        self.log_event("alarms", ev.text, ev.level, ev.recv_time_s, t_on)
        self._scalars("alarms/active", t_on, ev.recv_time_s, [float(active)])
