"""The composition root: a :class:`~ads.flight.config.FlightConfig` in, a running loop out.

This is the only module of ``ads`` that imports ``drivers`` (docs/conventions.md). It turns the flight
configuration into the drivers' :class:`~drivers.base.SensorLayout`, opens the CAN bus and the
serial port (each tapped for the raw log, :mod:`ads.flight.transports`) into the drivers'
multiplexing reader, builds the filter (:func:`ads.filters.make_filter`) with a tuning from the
configured sensor noise, the onboard reference models
(:class:`ads.models.environment.OnboardReference`), the MAVLink link and the raw log.

CAN ids: the frame layout is defined once, in ``drivers/sensors.dbc``; the configuration repeats
each sensor's first id so that a reader of the configuration sees the bus map, and :func:`build`
refuses to start when the two disagree (a config written for other hardware).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ads.flight.config import ConfigError, FlightConfig, to_toml


@dataclass
class Flight:
    """What :func:`build` made; ``loop.run()`` flies, ``close()`` releases everything."""

    loop: object
    reader: object
    link: object
    rawlog: object
    warm_up_s: float = 0.0    # s: filter kernels compiled or loaded, references evaluated once

    def close(self) -> None:
        self.loop.close()


def sensor_layout(cfg: FlightConfig):
    """The drivers' SensorLayout for this configuration (rates, ranges, mountings)."""
    from ads.rotations import rotmat
    from ads.samples import SensorKind
    from drivers.base import SensorConfig, SensorLayout, head_mounting

    s = cfg.sensors

    def R(q):
        return tuple(tuple(float(v) for v in row) for row in rotmat(list(q)))

    sensors = [SensorConfig(SensorKind.GYRO, 0, s.gyro.rate_hz, s.gyro.range_rad_s, R(s.gyro.q_bs)),
               SensorConfig(SensorKind.MAG, 0, s.mag.rate_hz, s.mag.range_T, R(s.mag.q_bs))]
    if s.sun is not None:
        # accept a little beyond the field of view, as the drivers' default layout does
        rng = min(s.sun.fov_half_angle_rad + math.radians(10.0), math.pi / 2)
        for h in s.sun.heads:
            sensors.append(SensorConfig(SensorKind.SUN, h.id, s.sun.rate_hz, rng,
                                        head_mounting(h.face_B)))
    return SensorLayout(tuple(sensors))


def check_can_ids(cfg: FlightConfig) -> None:
    """Raise ConfigError if a configured CAN id differs from the DBC's."""
    from ads.samples import SensorKind
    from drivers.codecs.can_frames import CanFrameCodec

    ids = CanFrameCodec().ids
    s = cfg.sensors
    want = []
    if s.gyro.transport == "can":
        want.append(("[sensors.gyro] can_id", (SensorKind.GYRO, 0), s.gyro.can_id))
    if s.mag.transport == "can":
        want.append(("[sensors.mag] can_id", (SensorKind.MAG, 0), s.mag.can_id))
    if s.sun is not None and s.sun.transport == "can":
        for h in s.sun.heads:
            want.append((f"[sensors.sun.heads] id {h.id} can_id", (SensorKind.SUN, h.id), h.can_id))
    for where, key, cid in want:
        if key not in ids:
            raise ConfigError(f"{cfg.source}: {where}: drivers/sensors.dbc has no frames for "
                              f"{key[0].value}{key[1]}")
        if ids[key][0] != cid:
            raise ConfigError(f"{cfg.source}: {where} = {cid} (0x{cid:X}) but drivers/sensors.dbc "
                              f"puts it at {ids[key][0]} (0x{ids[key][0]:X})")


def filter_tuning(cfg: FlightConfig):
    """:class:`ads.filters.FilterTuning` from the configured sensor noise and filter section."""
    from ads.filters import FilterTuning

    s = cfg.sensors
    sun_noise = s.sun.noise_rad if s.sun is not None else 1.0
    consider = cfg.filter.consider_mag_bias
    return FilterTuning(
        gyro_arw_rad_sqrt_s=s.gyro.arw_rad_sqrt_s,
        gyro_rrw_rad_s_sqrt_s=s.gyro.rrw_rad_s_sqrt_s,
        gyro_dyn_sigma_rad_s=s.gyro.arw_rad_sqrt_s * math.sqrt(s.gyro.rate_hz),
        sun_sigma_rad=sun_noise,
        # With consider states the bias has its own block; without, it is folded into R.
        mag_sigma_T=s.mag.noise_T if consider else math.hypot(s.mag.noise_T, s.mag.bias_sigma_T),
        consider_mag_bias=consider,
        mag_bias_sigma_T=s.mag.bias_sigma_T if consider else 0.0,
        q_dy_rad2_s3=cfg.filter.q_dy_rad2_s3,
        p0_bias_rad_s=s.gyro.bias_init_sigma_rad_s,
        gate_prob=cfg.filter.gate_prob,
        # one sun-validity window for the filter's mode and the loop's telemetry
        sun_timeout_s=s.sun.valid_window_s if s.sun is not None else 0.5,
        gyro_range_rad_s=s.gyro.range_rad_s,
        mag_range_T=math.sqrt(3.0) * s.mag.range_T,
        gyro_fdir=cfg.filter.gyro_fdir,
        estimate_mag_bias=cfg.filter.estimate_mag_bias,
        estimate_dipole=cfg.filter.estimate_dipole,
        adaptive=cfg.filter.adaptive,
        adapt_q_dy=cfg.filter.adapt_q_dy,
        dipole_sigma_A_m2=max(cfg.spacecraft.residual_dipole_A_m2, 1e-9),
    )


def onboard_reference(cfg: FlightConfig):
    from ads.config import OrbitSpec
    from ads.models.environment import OnboardReference, parse_epoch

    m = cfg.mission
    try:
        epoch = parse_epoch(m.epoch_utc)
    except ValueError as exc:
        raise ConfigError(f"{cfg.source}: [mission] epoch_utc = {m.epoch_utc!r}: {exc}") from None
    if m.tle1 and m.tle2:
        orbit = (m.tle1, m.tle2)
    else:
        orbit = OrbitSpec(a_m=m.a_m, e=m.e, inc_rad=m.inc_rad, raan_rad=m.raan_rad,
                          argp_rad=m.argp_rad, nu0_rad=m.nu0_rad)
    return OnboardReference(epoch, orbit, field=m.field, eclipse=m.eclipse_model)


def can_spec(cfg: FlightConfig) -> str:
    """The drivers' transport string for the configured CAN bus."""
    c = cfg.can
    if c.spec:
        return c.spec if c.spec.startswith("can:") else "can:" + c.spec
    opts = f"?bitrate={c.bitrate}" if c.interface not in ("virtual", "socketcan") else ""
    return f"can:{c.interface}:{c.channel}{opts}"


def open_reader(cfg: FlightConfig, rawlog=None, t0_s: float = 0.0):
    """The drivers' multiplexing reader over the configured transports, tapped for ``rawlog``."""
    from drivers.base import SensorGroup
    from drivers.can import CanSensorBus
    from drivers.registry import open_can_bus
    from drivers.serial import SerialSensorBus
    from ads.flight.transports import TappedCanBus, tapped_serial_port

    layout = sensor_layout(cfg)
    buses = []
    try:
        if cfg.uses("can"):
            inner = open_can_bus(can_spec(cfg))
            tapped = TappedCanBus(inner, rawlog.can_frame if rawlog is not None else None)
            bus = CanSensorBus(tapped, layout=layout, t0_s=t0_s)
            bus._tapped = tapped          # closed with the reader (the driver does not own it)
            buses.append(bus)
        if cfg.uses("serial"):
            port = tapped_serial_port(cfg.serial.port, cfg.serial.baudrate,
                                      rawlog.serial_bytes if rawlog is not None else None)
            bus = SerialSensorBus(port, layout=layout, t0_s=t0_s)
            bus._tapped = port
            buses.append(bus)
    except Exception:
        for b in buses:
            _close_bus(b)
        raise
    return _Reader(buses[0] if len(buses) == 1 else SensorGroup(buses), buses)


def _close_bus(bus) -> None:
    """Close a bus and its transport; a transport whose peer is gone (a pty hung up, an adapter
    unplugged) raises on close in python-can/pyserial: that is logged, never raised."""
    import logging

    t = getattr(bus, "_tapped", None)
    for close in (bus.close, None if t is None else (t.shutdown if hasattr(t, "shutdown") else t.close)):
        if close is None:
            continue
        try:
            close()
        except Exception as exc:  # noqa: BLE001 - closing must not fail the shutdown
            logging.getLogger("ads.flight").info("closing %r: %s", bus, exc)


class _Reader:
    """The drivers' reader plus ownership of the transports opened for it."""

    def __init__(self, inner, buses):
        self.inner = inner
        self.buses = buses
        self.poll = inner.poll
        self.health = inner.health
        self.events = inner.events

    def close(self) -> None:
        for b in self.buses:
            _close_bus(b)


def build(cfg: FlightConfig, *, link=True, log_dir: str | None = None,
          time_scale: float | str = "auto"):
    """Open everything for ``cfg`` and return a :class:`Flight` (``link=False``: no telemetry).

    Before any port is opened, every compiled filter kernel is compiled or loaded from its cache
    (:func:`ads.filters.warm_up`; the cache directory: :func:`ads.filters.backend.cache_dir`, a
    per-user one unless ``NUMBA_CACHE_DIR`` is set): a cold compile takes tens of CPU-seconds,
    which inside the running loop would stall the heartbeat and leave the sensors' frames piling
    up unread. So is the onboard reference's first evaluation (the field model's imports and
    first interpolation block, about a second). The time both took is logged and kept in
    :attr:`Flight.warm_up_s`.

    ``time_scale``: the expected speed of sensor time over wall time, by which the telemetry
    pacing scales the configured rates (:mod:`ads.flight.pacing`): 1.0 in flight, a
    simulation's speed-up, or ``"auto"`` (measured from the arrivals; conservative in the first
    second)."""
    import logging
    import time

    from ads.filters import make_filter, warm_up
    from ads.flight.link import TelemetryLink
    from ads.telemetry.signing import load_key
    from ads.flight.loop import FlightLoop
    from ads.flight.rawlog import RawLog

    check_can_ids(cfg)
    from ads.flight.spacecraft import spacecraft_spec

    tuning = filter_tuning(cfg)
    body = spacecraft_spec(cfg)
    name = cfg.filter.name
    # the first filter gets the compiled backend, which compiles or loads every kernel: timed
    t0 = time.perf_counter()
    make_filter(name, tuning, body)  # fail here, before any port is opened, on a bad tuning
    reference = onboard_reference(cfg)
    warm_up()
    reference.at(0.0)   # the field model's imports and first interpolation block (~1 s)
    warm_s = time.perf_counter() - t0
    logging.getLogger("ads.flight").info("filter kernels and onboard references ready in "
                                         "%.1f s", warm_s)
    rawlog = None
    if cfg.log.enabled:
        lc = cfg.log
        rawlog = RawLog(log_dir or lc.dir, to_toml(cfg), rotate_bytes=lc.rotate_bytes,
                        flush_interval_s=lc.flush_interval_s, can_format=lc.can_format, csv=lc.csv)
    tl = None
    reader = None
    try:
        if link:
            key = load_key(cfg.link.signing_key_file) if cfg.link.signing_key_file else None
            tl = TelemetryLink(cfg.link.url, sysid=cfg.link.sysid, baud=cfg.link.baud, key=key,
                               link_id=cfg.link.signing_link_id,
                               allow_unsigned_commands=cfg.link.allow_unsigned_commands)
        reader = open_reader(cfg, rawlog)
    except Exception:
        if tl is not None:
            tl.close()
        if rawlog is not None:
            rawlog.discard_if_empty()
        raise
    from ads.flight.params import FlightParams

    params = FlightParams(cfg, overlay_path=cfg.params.overlay_file or None)
    loop = FlightLoop(cfg, reader, tl, lambda: make_filter(name, tuning, body), reference,
                      rawlog, time_scale=time_scale, params=params)
    return Flight(loop, reader, tl, rawlog, warm_s)
