"""Flight configuration: TOML -> frozen dataclasses, validated with errors that say where.

One precedence, documented once: **built-in defaults < the TOML file < command-line overrides**
(``ads fly --set link.url=udpout:...``). The example :file:`ads/flight/flight.toml` ships with the
package and is what ``ads fly`` loads with no ``--config``; every key in it is documented there.
The resolved configuration is written at the head of every raw log (STYLE habit 8).

Errors (:class:`ConfigError`, a ``ValueError``) name the file and the table path::

    flight.toml: [link.rates_hz] unknown key 'estimat' (known: estimate, heartbeat, status)
    flight.toml: [filter] q_dy = -1.0 out of range (> 0)
    flight.toml: [sensors] no sensor of kind 'gyro': the filter needs a gyro

Each field carries its unit in its name (``_s``, ``_hz``, ``_T``, ``_rad``) or in
``metadata["unit"]``; ranges are in ``metadata`` (``gt``/``ge``/``le``/``choices``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - 3.10 installs tomli (pyproject)
    import tomli as tomllib

from ads import config as ads_config
from ads.flight.spacecraft import SpacecraftConfig, parse_spacecraft

EXAMPLE_CONFIG = "flight.toml"


class ConfigError(ValueError):
    """A configuration problem: the message names the file, the table and the key."""


def _f(default, unit: str = "", **limits):
    """A dataclass field with a default, a unit and range limits (gt, ge, le, lt, choices)."""
    return field(default=default, metadata={"unit": unit, **limits})


def _lst(default_factory, unit: str = "", **limits):
    return field(default_factory=default_factory, metadata={"unit": unit, **limits})


# ------------------------------------------------------------------------------ the schema
@dataclass(frozen=True)
class GyroConfig:
    """Rate gyro. ``q_bs``: sensor -> body mounting (scalar first, ``v_B = q_bs (x) v_S (x) q_bs*``)."""

    transport: str = _f("can", choices=("can", "serial"))
    rate_hz: float = _f(20.0, "Hz", gt=0, le=1000)
    can_id: int = _f(0x100, "", ge=0, le=0x7FF)     # first of the head's frames (DBC)
    q_bs: tuple = _f((1.0, 0.0, 0.0, 0.0), "", length=4)
    arw_rad_sqrt_s: float = _f(ads_config.GYRO_DEFAULT.arw_rad_sqrt_s, "rad/sqrt(s)", gt=0)
    rrw_rad_s_sqrt_s: float = _f(ads_config.GYRO_DEFAULT.rrw_rad_s_sqrt_s, "rad/s^1.5", ge=0)
    bias_init_sigma_rad_s: float = _f(ads_config.GYRO_DEFAULT.bias_init_sigma_rad_s, "rad/s", gt=0)
    range_rad_s: float = _f(ads_config.GYRO_DEFAULT.range_rad_s, "rad/s", gt=0)
    watchdog_s: float = _f(0.5, "s", gt=0, le=3600)


@dataclass(frozen=True)
class MagConfig:
    transport: str = _f("can", choices=("can", "serial"))
    rate_hz: float = _f(10.0, "Hz", gt=0, le=1000)
    can_id: int = _f(0x110, "", ge=0, le=0x7FF)
    q_bs: tuple = _f((1.0, 0.0, 0.0, 0.0), "", length=4)
    noise_T: float = _f(ads_config.MAG_DEFAULT.noise_T, "T", gt=0)
    bias_sigma_T: float = _f(ads_config.MAG_DEFAULT.bias_sigma_T, "T", ge=0)  # residual hard iron
    range_T: float = _f(ads_config.MAG_DEFAULT.range_T, "T", gt=0)
    watchdog_s: float = _f(1.0, "s", gt=0, le=3600)


@dataclass(frozen=True)
class SunHeadConfig:
    """One sun-sensor head: its boresight (the face's outward normal) and frame id."""

    id: int = _f(0, "", ge=0, le=15)
    face_B: tuple = _f((1.0, 0.0, 0.0), "", length=3)
    can_id: int = _f(0x120, "", ge=0, le=0x7FF)


def _default_heads() -> tuple:
    faces = ads_config.SUN_DEFAULT.faces_B
    return tuple(SunHeadConfig(id=i, face_B=tuple(float(c) for c in f), can_id=0x120 + 2 * i)
                 for i, f in enumerate(faces))


@dataclass(frozen=True)
class SunConfig:
    transport: str = _f("serial", choices=("can", "serial"))
    rate_hz: float = _f(10.0, "Hz", gt=0, le=1000)
    noise_rad: float = _f(ads_config.SUN_DEFAULT.noise_rad, "rad", gt=0)
    fov_half_angle_rad: float = _f(ads_config.SUN_DEFAULT.fov_half_angle_rad, "rad", gt=0, le=math.pi)
    heads: tuple = _lst(_default_heads, item=SunHeadConfig)
    watchdog_s: float = _f(1.0, "s", gt=0, le=3600)
    # The sun is "valid" (sun mode) while a sun vector was fused within this window: the
    # filter's sun timeout (ads.filters.FilterTuning.sun_timeout_s).
    valid_window_s: float = _f(0.5, "s", gt=0, le=3600)


@dataclass(frozen=True)
class SensorsConfig:
    gyro: GyroConfig | None = _f(None)
    mag: MagConfig | None = _f(None)
    sun: SunConfig | None = _f(None)


@dataclass(frozen=True)
class CanConfig:
    """A python-can bus: any interface string (socketcan on the board, slcan for a USB adapter)."""

    interface: str = _f("socketcan")
    # A full drivers transport string (``can:slcan:/dev/pts/5?sleep_after_open=0``) used as is
    # instead of interface/channel/bitrate when not empty (what ``ads sim`` prints for a pty).
    spec: str = _f("")
    channel: str = _f("can0")
    bitrate: int = _f(1_000_000, "bit/s", gt=0, le=8_000_000)


@dataclass(frozen=True)
class SerialConfig:
    port: str = _f("/dev/ttyS1")
    baudrate: int = _f(115_200, "Bd", gt=0, le=20_000_000)


@dataclass(frozen=True)
class RatesConfig:
    """Telemetry rates. ``estimate`` and ``status`` count sensor time (so a 10x simulation sends
    10x the wall-clock rate and every simulated second is equally covered); ``heartbeat`` counts
    wall time, because it says that the link and the process are alive (QGroundControl)."""

    estimate: float = _f(10.0, "Hz", gt=0, le=1000)
    status: float = _f(1.0, "Hz", gt=0, le=100)
    heartbeat: float = _f(1.0, "Hz", gt=0, le=10)
    # ADS_VECTORS goes out with an estimate (same time_usec), so at most at the estimate rate;
    # the default sends it with every one, which is what the ground's 3D view needs to move the
    # sun and field arrows with the box.
    vectors: float = _f(10.0, "Hz", gt=0, le=1000)


@dataclass(frozen=True)
class LinkConfig:
    """MAVLink 2 link. ``url`` is a pymavlink connection string: ``udpout:HOST:PORT``,
    ``udpin:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device path with
    ``baud``. An empty ``signing_key_file`` turns signing off. Commands are acted on only when
    signed, unless ``allow_unsigned_commands`` is true (no key: a bench or a simulation); with
    neither, telemetry goes out unsigned and every command is refused and counted."""

    url: str = _f("udpout:127.0.0.1:14550")
    baud: int = _f(57_600, "Bd", gt=0, le=20_000_000)
    sysid: int = _f(1, "", ge=1, le=255)
    signing_key_file: str = _f("")
    signing_link_id: int = _f(1, "", ge=0, le=255)
    allow_unsigned_commands: bool = _f(False)
    # The same STATUSTEXT at most once per this much wall time; repeats are counted and one
    # summary per interval says how many (ads/flight/statustext.py). 0 sends every one.
    statustext_repeat_s: float = _f(10.0, "s", ge=0, le=3600)
    rates_hz: RatesConfig = _lst(RatesConfig)


@dataclass(frozen=True)
class FilterConfig:
    """Filter choice and tuning (``ads.filters``). ``q_dy_rad2_s3``: the dynamics process noise
    Q_dy = q_dy I, as the filters take it: the continuous PSD of ``J^-1 d_tau`` in rad^2/s^3
    (``ads.filters.tuning``; its default 2.8e-8 is Table 3's torque over the smallest moment).
    ``gate_prob``: chi-square innovation gate probability. ``consider_mag_bias``: carry the
    magnetometer's residual bias ([sensors.mag] bias_sigma_T) as Schmidt consider states, so the
    reported covariance covers it (docs/filters.md); off folds it into the white noise instead,
    which makes the filter overconfident (3-sigma holds only 20-50 % of the time).
    ``gyro_fdir``, ``estimate_mag_bias``, ``estimate_dipole``: the options beyond the paper
    (docs/filters.md): gyro fault detection, isolation and recovery; the magnetometer bias as
    estimated states; the residual magnetic dipole in the dynamics model. ``adaptive``: the
    sensors' noise levels estimated online (``adapt_q_dy``: Q_dy too). Off by default: the
    shipped configuration is the paper's hybrid with the consider block."""

    name: str = _f("hybrid", choices=("hybrid", "conventional", "dynamics", "bias-aided", "fused"))
    q_dy_rad2_s3: float = _f(2.8e-8, "rad^2/s^3", gt=0)
    gate_prob: float = _f(0.999, "", gt=0.5, lt=1.0)
    consider_mag_bias: bool = _f(True)
    gyro_fdir: bool = _f(False)
    estimate_mag_bias: bool = _f(False)
    # the residual magnetic dipole as states of the rate model ([spacecraft] residual_dipole_A_m2
    # is its prior; ads.filters.FilterTuning.estimate_dipole)
    estimate_dipole: bool = _f(False)
    adaptive: bool = _f(False)
    adapt_q_dy: bool = _f(False)


@dataclass(frozen=True)
class MissionConfig:
    """Epoch and orbit of the onboard reference models (sun and magnetic field in ECI)."""

    epoch_utc: str = _f("2025-03-20T12:00:00Z")
    field: str = _f("igrf", choices=("igrf", "dipole", "tilted-dipole"))
    eclipse_model: str = _f("conical", choices=("conical", "cylindrical", "none"))
    # A TLE instead of the Keplerian elements below, when both lines are given.
    tle1: str = _f("")
    tle2: str = _f("")
    a_m: float = _f(ads_config.ORBIT_TABLE1.a_m, "m", gt=6.4e6)
    e: float = _f(ads_config.ORBIT_TABLE1.e, "", ge=0, lt=1)
    inc_rad: float = _f(ads_config.ORBIT_TABLE1.inc_rad, "rad", ge=0, le=math.pi)
    raan_rad: float = _f(ads_config.ORBIT_TABLE1.raan_rad, "rad")
    argp_rad: float = _f(ads_config.ORBIT_TABLE1.argp_rad, "rad")
    nu0_rad: float = _f(ads_config.ORBIT_TABLE1.nu0_rad, "rad")
    # Control torque known onboard (N m, body); zero for the passive CubeSat of the paper.
    tau_B: tuple = _f((0.0, 0.0, 0.0), "N m", length=3)


@dataclass(frozen=True)
class LoopConfig:
    """Sample handling. The CAN bus and the serial port deliver each sensor in time order, but
    not in step with each other; samples wait in a buffer and are processed in time order up to
    the *watermark*, the oldest newest-time over the sensors that are live (seen and not silent;
    a configured sensor not yet seen holds too). A sample is also let go after waiting
    ``reorder_hold_wall_s`` of wall time, so a sensor that stalls holds the others at most that
    long (and not at all once its watchdog declares it silent). A sample older than the newest
    time already processed is late: dropped and counted. With no sample at all for
    ``wall_watchdog_s`` (wall time), every sensor is declared silent, since sensor time itself
    has stopped. ``read_timeout_s`` is the longest one wait for the drivers lasts: the loop sees
    a stop request (SIGINT, SIGTERM) within it, so it is at most 1 s."""

    reorder_hold_wall_s: float = _f(0.25, "s", ge=0, le=5)
    max_buffered: int = _f(4096, "", ge=8, le=1_000_000)
    wall_watchdog_s: float = _f(2.0, "s", gt=0, le=3600)
    read_timeout_s: float = _f(0.05, "s", gt=0, le=1.0)


@dataclass(frozen=True)
class LogConfig:
    """Raw logging of every sensor frame for replay: CAN frames in BLF, serial bytes raw, and
    the decoded samples in the sensor-log CSV contract; files rotate at ``rotate_bytes`` and are
    flushed every ``flush_interval_s`` (so a kill -9 loses at most that much)."""

    enabled: bool = _f(True)
    dir: str = _f("rawlog")
    rotate_bytes: int = _f(16 * 1024 * 1024, "B", ge=4096, le=1 << 40)
    flush_interval_s: float = _f(0.5, "s", gt=0, le=1.0)
    can_format: str = _f("asc", choices=("asc", "blf"))
    csv: bool = _f(True)


@dataclass(frozen=True)
class ParamsConfig:
    """The MAVLink parameter protocol (:mod:`ads.flight.params`, docs/telemetry.md). Every value
    a ground station sets is kept in ``overlay_file`` (TOML in this file's own tables, rewritten
    atomically on each set), which ``ads fly`` reads back over the configuration file at the next
    start, so a restart keeps what was set: defaults < the file < the overlay < ``--set``.
    Relative to the working directory, like ``[log] dir``; "" keeps nothing (sets last until
    the process ends)."""

    overlay_file: str = _f("params-overlay.toml")


@dataclass(frozen=True)
class FlightConfig:
    """The whole flight configuration (``ads fly --config FILE``)."""

    mission: MissionConfig = _lst(MissionConfig)
    # [spacecraft]: parsed by ads.flight.spacecraft.parse_spacecraft (a 3x3 tensor, checked)
    spacecraft: SpacecraftConfig = _lst(SpacecraftConfig)
    sensors: SensorsConfig = _lst(SensorsConfig)
    can: CanConfig = _lst(CanConfig)
    serial: SerialConfig = _lst(SerialConfig)
    link: LinkConfig = _lst(LinkConfig)
    filter: FilterConfig = _lst(FilterConfig)
    loop: LoopConfig = _lst(LoopConfig)
    log: LogConfig = _lst(LogConfig)
    params: ParamsConfig = _lst(ParamsConfig)
    source: str = field(default="<defaults>", compare=False)
    # the parameter overlay read over the file at load ("" when none), and the keys it set
    overlay: str = field(default="", compare=False)
    overlay_keys: tuple = field(default=(), compare=False)

    def uses(self, transport: str) -> bool:
        """True if some configured sensor uses ``transport`` (``"can"`` or ``"serial"``)."""
        return any(s is not None and s.transport == transport
                   for s in (self.sensors.gyro, self.sensors.mag, self.sensors.sun))


# ------------------------------------------------------------------------------ the loader
def _loc(path: str) -> str:
    return f"[{path}]" if path else "[top level]"


def _check_range(path: str, name: str, v, meta: dict) -> None:
    for key, ok, text in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                          ("lt", lambda a, b: a < b, "<"), ("le", lambda a, b: a <= b, "<=")):
        if key in meta and not ok(v, meta[key]):
            raise ConfigError(f"{_loc(path)} {name} = {v!r} out of range ({text} {meta[key]})")
    if "choices" in meta and v not in meta["choices"]:
        raise ConfigError(f"{_loc(path)} {name} = {v!r} not one of "
                          f"{', '.join(map(repr, meta['choices']))}")


def _number(path: str, name: str, v, kind: type):
    if isinstance(v, bool) or not isinstance(v, (int, float) if kind is float else int):
        raise ConfigError(f"{_loc(path)} {name} must be {'a number' if kind is float else 'an integer'}"
                          f", got {v!r}")
    if kind is float:
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(f"{_loc(path)} {name} must be finite, got {v!r}")
    return v


def _convert(path: str, name: str, tp, meta: dict, v):
    """Check one TOML value against the field's type and limits; returns the converted value."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    sub = f"{path}.{name}" if path else name
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ConfigError(f"{_loc(path)} {name} must be a table, got {v!r}")
        return _build(tp, v, sub)
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{_loc(path)} {name} must be true or false, got {v!r}")
    elif tp in (int, float):
        v = _number(path, name, v, tp)
    elif tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"{_loc(path)} {name} must be a string, got {v!r}")
    elif tp is tuple:
        if not isinstance(v, list):
            raise ConfigError(f"{_loc(path)} {name} must be an array, got {v!r}")
        item = meta.get("item")
        if item is not None:  # an array of tables ([[sensors.sun.heads]])
            out = []
            for i, x in enumerate(v):
                if not isinstance(x, dict):
                    raise ConfigError(f"{_loc(path)} {name}[{i}] must be a table, got {x!r}")
                out.append(_build(item, x, f"{sub}[{i}]"))
            return tuple(out)
        if "length" in meta and len(v) != meta["length"]:
            raise ConfigError(f"{_loc(path)} {name} must have {meta['length']} numbers, got {len(v)}")
        return tuple(_number(path, name, x, float) for x in v)
    _check_range(path, name, v, meta)
    return v


#: keys that moved: (table path, key) -> where they are now
_MOVED = {("filter", "sun_timeout_s"): "[sensors.sun] valid_window_s (the one sun-validity window "
                                       "of the filter and the flight loop)"}


def _build(cls, table: dict, path: str):
    hints = typing.get_type_hints(cls)
    flds = {f.name: f for f in dataclasses.fields(cls)
            if f.init and f.name not in ("source", "overlay", "overlay_keys")}
    for k in table:
        if (path, k) in _MOVED:
            raise ConfigError(f"{_loc(path)} {k} is now {_MOVED[(path, k)]}")
        if k not in flds:
            raise ConfigError(f"{_loc(path)} unknown key {k!r} (known: {', '.join(sorted(flds))})")
    return cls(**{k: _convert(path, k, hints[k], dict(flds[k].metadata), v) for k, v in table.items()})


def _validate(cfg: FlightConfig) -> None:
    s = cfg.sensors
    if s.gyro is None:
        raise ConfigError("[sensors] no sensor of kind 'gyro': the filter propagates with it")
    if s.mag is None:
        raise ConfigError("[sensors] no sensor of kind 'mag': the filter needs the magnetometer "
                          "in every mode (eq. 12, 13)")
    if s.sun is not None:
        ids = [h.id for h in s.sun.heads]
        if not ids:
            raise ConfigError("[sensors.sun] heads is empty: give at least one head or drop [sensors.sun]")
        if len(set(ids)) != len(ids):
            raise ConfigError(f"[sensors.sun] head ids repeat: {ids}")
        for h in s.sun.heads:
            if math.hypot(*h.face_B) < 1e-9:
                raise ConfigError(f"[sensors.sun.heads] head {h.id}: face_B is zero")
    for name, sc in (("gyro", s.gyro), ("mag", s.mag)):
        n = math.sqrt(sum(c * c for c in sc.q_bs))
        if abs(n - 1.0) > 1e-6:
            raise ConfigError(f"[sensors.{name}] q_bs is not a unit quaternion (norm {n:.6g})")
    can_ids = {}
    for name, sc in (("gyro", s.gyro), ("mag", s.mag)):
        if sc.transport == "can":
            can_ids.setdefault(sc.can_id, []).append(name)
    if s.sun is not None and s.sun.transport == "can":
        for h in s.sun.heads:
            can_ids.setdefault(h.can_id, []).append(f"sun head {h.id}")
    clash = {k: v for k, v in can_ids.items() if len(v) > 1}
    if clash:
        k, v = next(iter(clash.items()))
        raise ConfigError(f"[sensors] CAN id 0x{k:X} used by {' and '.join(v)}")
    _check_url(cfg.link.url)
    if cfg.link.allow_unsigned_commands and cfg.link.signing_key_file:
        raise ConfigError("[link] allow_unsigned_commands = true with a signing_key_file: with a "
                          "key only signed commands are acted on; drop one of the two")
    r = cfg.link.rates_hz
    for name in ("status", "vectors"):
        if getattr(r, name) > r.estimate:
            raise ConfigError(f"[link.rates_hz] {name} = {getattr(r, name)} faster than "
                              f"estimate = {r.estimate}")


#: pymavlink connection schemes the flight link accepts, each followed by HOST:PORT
_URL_SCHEMES = ("udpout", "udpin", "udp", "tcp", "tcpin")


def _check_url(url: str) -> None:
    """A pymavlink connection string: SCHEME:HOST:PORT with a port 1..65535, or a serial device
    path (``/dev/ttyUSB0``, ``COM3``). pymavlink itself takes any other word for a serial port."""
    where = f"[link] url = {url!r}"
    scheme, sep, rest = url.partition(":")
    if sep and scheme in _URL_SCHEMES:
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not host:
            raise ConfigError(f"{where}: expected {scheme}:HOST:PORT")
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ConfigError(f"{where}: port {port!r} out of range (1..65535)")
        return
    if url.startswith("/") or (url[:3].upper() == "COM" and url[3:].isdigit()):
        return
    raise ConfigError(f"{where}: not a link: want udpout:HOST:PORT, udpin:HOST:PORT, "
                      f"tcp:HOST:PORT, tcpin:HOST:PORT or a serial device path (/dev/ttyUSB0)")


def from_dict(table: dict, source: str = "<dict>") -> FlightConfig:
    """Build and validate a :class:`FlightConfig` from a parsed TOML table."""
    try:
        rest = {k: v for k, v in table.items() if k != "spacecraft"}
        cfg = _build(FlightConfig, rest, "")
        try:
            cfg = dataclasses.replace(cfg, spacecraft=parse_spacecraft(table.get("spacecraft")))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        _validate(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return dataclasses.replace(cfg, source=source)


def example_path() -> Path:
    """Path of the example configuration shipped in the package."""
    return Path(str(resources.files("ads.flight").joinpath(EXAMPLE_CONFIG)))


def read_toml(p: Path) -> dict:
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        line = exc.object[:exc.start].count(b"\n") + 1
        raise ConfigError(f"{p}:{line}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at "
                          f"offset {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def load(path: str | Path | None = None, overrides: list[str] | None = None, *,
         overlay: bool = False) -> FlightConfig:
    """Load ``path`` (the shipped example when None), apply ``KEY.PATH=VALUE`` overrides, validate.

    An override's value is read as TOML (``link.sysid=3``, ``filter.name="hybrid"``; a bare word
    that is not valid TOML is taken as a string: ``link.url=udpout:127.0.0.1:14551``).

    ``overlay=True`` (``ads fly``): the parameter overlay (``[params] overlay_file``, when it
    exists) is read over the file before the overrides; it may hold only keys the parameter
    protocol sets (:data:`ads.flight.params.PARAMS`), anything else is an error naming it.
    """
    p = Path(path) if path is not None else example_path()
    base = read_toml(p)
    table = copy.deepcopy(base)
    for ov in overrides or ():
        apply_override(table, ov)
    if not overlay:
        return from_dict(table, source=str(p))
    where = table.get("params", {}).get("overlay_file", ParamsConfig.overlay_file) \
        if isinstance(table.get("params", {}), dict) else ""
    if not isinstance(where, str) or not where or not Path(where).is_file():
        return from_dict(table, source=str(p))
    from ads.flight.params import overlay_keys

    extra = read_toml(Path(where))
    keys = overlay_keys(extra, where)       # raises ConfigError naming a key it may not hold
    table = base                            # the file, then the overlay, then the overrides
    for dotted in keys:
        *parents, leaf = dotted.split(".")
        node, src = table, extra
        for part in parents:
            node = node.setdefault(part, {})
            src = src[part]
        node[leaf] = src[leaf]
    for ov in overrides or ():
        apply_override(table, ov)
    cfg = from_dict(table, source=f"{p} + {where}")
    return dataclasses.replace(cfg, overlay=where, overlay_keys=tuple(keys))


def with_value(cfg: FlightConfig, dotted: str, value) -> FlightConfig:
    """``cfg`` with one key changed (``"filter.q_dy_rad2_s3"``), checked as the loader checks a
    file's value (type, range, and the whole configuration's consistency); ConfigError if not."""
    *parents, leaf = dotted.split(".")
    chain = [cfg]
    for part in parents:
        chain.append(getattr(chain[-1], part))
    obj = chain[-1]
    if obj is None:
        raise ConfigError(f"[{'.'.join(parents)}] not configured")
    fld = {f.name: f for f in dataclasses.fields(obj)}[leaf]
    hint = typing.get_type_hints(type(obj))[leaf]
    v = _convert(".".join(parents), leaf, hint, dict(fld.metadata), value)
    new = dataclasses.replace(obj, **{leaf: v})
    for part, parent in zip(reversed(parents), reversed(chain[:-1])):
        new = dataclasses.replace(parent, **{part: new})
    _validate(new)
    return new


def apply_override(table: dict, text: str) -> None:
    """Set ``a.b.c=value`` in a nested dict (value parsed as TOML, else taken as a string)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r}: expected KEY.PATH=VALUE")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    parts = key.strip().split(".")
    node = table
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {text!r}: {part!r} is not a table")
    node[parts[-1]] = value


def to_toml(cfg) -> str:
    """The resolved configuration as TOML text (written at the head of each raw log)."""
    lines: list[str] = []

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def emit(obj, path: str):
        scalars, tables, arrays = [], [], []
        for f in dataclasses.fields(obj):
            if f.name in ("source", "overlay", "overlay_keys"):
                continue
            v = getattr(obj, f.name)
            if v is None:
                continue
            if dataclasses.is_dataclass(v):
                tables.append((f.name, v))
            elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
                arrays.append((f.name, v))
            else:
                scalars.append(f"{f.name} = {val(v)}")
        if path and (scalars or not tables):
            lines.append(f"[{path}]")
        lines.extend(scalars)
        for name, v in tables:
            emit(v, f"{path}.{name}" if path else name)
        for name, items in arrays:
            for it in items:
                lines.append(f"[[{path}.{name}]]")
                lines.extend(f"{f.name} = {val(getattr(it, f.name))}" for f in dataclasses.fields(it))

    emit(cfg, "")
    return "\n".join(lines) + "\n"
