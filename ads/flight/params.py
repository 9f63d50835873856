"""The MAVLink parameter protocol of the flight side: the filter's tuning, modes and rates as
named parameters that any ground station reads and sets (PARAM_REQUEST_LIST, PARAM_REQUEST_READ,
PARAM_SET, each answered with PARAM_VALUE; https://mavlink.io/en/services/parameter.html).

Each parameter is one key of the flight configuration (:mod:`ads.flight.config`): its type and
range are that key's, checked by the same code that checks a file, so a value refused in a
TOML file is refused over the link with the same words. What a parameter changes:

* ``tuning``: the running filter is retuned from the next sample on
  (:meth:`ads.filters.AttitudeFilter.retune`: the state and covariance are kept; a block that an
  option adds or drops is added with its prior or dropped);
* ``filter``: the filter kind; a new filter is built at once (a reset: TRIAD from the next sun
  and magnetometer pair), announced in a STATUSTEXT;
* ``rates``: the telemetry schedule from the next message on;
* ``mode``: ``ADS_MODE``, the forced mode of the ground command MAV_CMD_ADS_FORCE_MODE. It is not
  kept across a restart, on purpose: a spacecraft that reboots comes up in automatic mode.

Encoding (what MAVProxy and ArduPilot do): PARAM_VALUE's ``param_value`` is a float32; integer and
boolean parameters are sent as the float of their value (C cast; exact below 2^24), with
``param_type`` MAV_PARAM_TYPE_INT32 or _UINT8. A float parameter is kept at full precision on
board; a set whose float32 equals the float32 of the current value changes nothing (a ground
station writing back what it read does not perturb the tuning), and a new value is kept as the
shortest decimal with that float32 (``1e-9`` typed at the ground is 1e-9 on board, not
1.0000000031710769e-09).

A refused set (unknown name, a value out of range, a wrong type) is answered, as the protocol
says, with PARAM_VALUE of the current value, and a STATUSTEXT says why. PARAM_SET is a command:
with signing on it is acted on only when signed (:mod:`ads.flight.link`); the two reads are
answered to anyone, like the telemetry itself.

Every accepted set is written to the overlay file (``[params] overlay_file``: TOML in the
configuration's own tables, written to a temporary file, flushed and renamed over the old one,
so a crash leaves the old or the new overlay, never half of one); ``ads fly`` reads it back over
the configuration file at the next start (:func:`ads.flight.config.load` with ``overlay=True``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ads.flight import config as fc
from ads.telemetry import codec

mavlink = codec.mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
UINT8 = mavlink.MAV_PARAM_TYPE_UINT8
_TYPE_NAMES = {REAL32: "float", INT32: "int32", UINT8: "uint8"}

#: forced-mode values of ADS_MODE, as MAV_CMD_ADS_FORCE_MODE's param1 (ADS_MODE_REQUEST)
MODES = ("auto", "sun", "eclipse")


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its MAVLink name (at most 16 characters), the configuration key it is,
    its MAVLink type and what a change does (module docstring)."""

    name: str
    key: str            # dotted configuration path ("" for ADS_MODE, which is not configuration)
    ptype: int
    effect: str         # "tuning", "filter", "rates", "mode"
    doc: str


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("ADS_FILTER", "filter.name", INT32, "filter",
              "filter kind: 0 hybrid, 1 conventional, 2 dynamics, 3 bias-aided, 4 fused"),
    ParamSpec("ADS_MODE", "", UINT8, "mode", "forced mode: 0 auto, 1 sun, 2 eclipse (not kept)"),
    ParamSpec("ADS_Q_DY", "filter.q_dy_rad2_s3", REAL32, "tuning",
              "Q_dy, PSD of J^-1 d_tau, rad^2/s^3"),
    ParamSpec("ADS_GATE_PROB", "filter.gate_prob", REAL32, "tuning",
              "chi-square innovation gate probability"),
    ParamSpec("ADS_CONSIDER", "filter.consider_mag_bias", UINT8, "tuning",
              "magnetometer bias as consider states"),
    ParamSpec("ADS_FDIR", "filter.gyro_fdir", UINT8, "tuning", "gyro fault detection"),
    ParamSpec("ADS_MAGB_EST", "filter.estimate_mag_bias", UINT8, "tuning",
              "magnetometer bias estimated"),
    ParamSpec("ADS_DIPOLE_EST", "filter.estimate_dipole", UINT8, "tuning",
              "residual dipole states in the rate model"),
    ParamSpec("ADS_ADAPTIVE", "filter.adaptive", UINT8, "tuning", "noise levels estimated online"),
    ParamSpec("ADS_ADAPT_QDY", "filter.adapt_q_dy", UINT8, "tuning", "Q_dy estimated online"),
    ParamSpec("ADS_GYR_ARW", "sensors.gyro.arw_rad_sqrt_s", REAL32, "tuning",
              "gyro angle random walk, rad/s^0.5"),
    ParamSpec("ADS_GYR_RRW", "sensors.gyro.rrw_rad_s_sqrt_s", REAL32, "tuning",
              "gyro rate random walk, rad/s^1.5"),
    ParamSpec("ADS_GYR_BIAS0", "sensors.gyro.bias_init_sigma_rad_s", REAL32, "tuning",
              "gyro initial bias sigma, rad/s (at the next reset)"),
    ParamSpec("ADS_MAG_NOISE", "sensors.mag.noise_T", REAL32, "tuning",
              "magnetometer white noise per axis, T"),
    ParamSpec("ADS_MAG_BIAS", "sensors.mag.bias_sigma_T", REAL32, "tuning",
              "magnetometer residual bias sigma per axis, T"),
    ParamSpec("ADS_SUN_NOISE", "sensors.sun.noise_rad", REAL32, "tuning",
              "sun sensor noise per axis, rad"),
    ParamSpec("ADS_SUN_WIN", "sensors.sun.valid_window_s", REAL32, "tuning",
              "sun valid while one was fused this recently, s"),
    ParamSpec("ADS_RATE_EST", "link.rates_hz.estimate", REAL32, "rates",
              "estimate telemetry rate, Hz (sensor time)"),
    ParamSpec("ADS_RATE_STAT", "link.rates_hz.status", REAL32, "rates",
              "status telemetry rate, Hz (sensor time)"),
    ParamSpec("ADS_RATE_VEC", "link.rates_hz.vectors", REAL32, "rates",
              "ADS_VECTORS rate, Hz (sensor time)"),
    ParamSpec("ADS_RATE_HB", "link.rates_hz.heartbeat", REAL32, "rates", "HEARTBEAT rate, Hz (wall)"),
)
assert all(len(p.name) <= 16 for p in PARAMS)
_BY_KEY = {p.key: p for p in PARAMS if p.key}


def overlay_keys(table: dict, where: str) -> list[str]:
    """The dotted keys of an overlay table; ConfigError naming any key that is not a parameter's."""
    out: list[str] = []

    def walk(node: dict, path: str) -> None:
        for k, v in node.items():
            dotted = f"{path}.{k}" if path else k
            if isinstance(v, dict):
                walk(v, dotted)
            elif dotted in _BY_KEY:
                out.append(dotted)
            else:
                raise fc.ConfigError(f"{where}: {dotted} is not a parameter the overlay may hold "
                                     f"(parameters: {', '.join(sorted(_BY_KEY))})")

    walk(table, "")
    return out


def _get(cfg, dotted: str):
    """The value at a dotted key of the configuration; None where a table is absent (no sun
    sensor: no sun parameters)."""
    obj = cfg
    for part in dotted.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def _f32(v: float) -> float:
    return float(np.float32(v))


def _shortest(v: float) -> float:
    """The float32 a ground sent, as the shortest decimal that is that float32 (what its
    operator typed: ``1e-9`` arrives as 1.0000000031710769e-09 and is kept as 1e-09)."""
    return float(str(np.float32(v)))


class SetRefused(ValueError):
    """A PARAM_SET that was not applied; the message says why (sent in a STATUSTEXT)."""


class FlightParams:
    """The parameter table of one flight: the current configuration, the values as sent, the set
    with its checks, and the overlay file.

    ``cfg``: the configuration the flight started with (overlay included), replaced by each
    accepted set. :attr:`forced`: the forced mode (``None`` for automatic), which ADS_MODE
    reports and the flight loop applies.
    """

    def __init__(self, cfg, overlay_path: str | Path | None = None):
        self.cfg = cfg
        self.overlay_path = Path(overlay_path) if overlay_path else None
        self.specs = tuple(p for p in PARAMS if not p.key or _get(cfg, p.key) is not None)
        self._index = {p.name: i for i, p in enumerate(self.specs)}
        self.forced: str | None = None
        self.sets = 0
        self.refused = 0
        self.overlay_errors = 0

    # ---------------------------------------------------------------------------- reading
    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int:
        """Index of ``name``, or -1."""
        return self._index.get(name, -1)

    def value(self, spec: ParamSpec) -> float:
        """The value as PARAM_VALUE carries it (full precision; the encoder rounds to float32)."""
        if spec.effect == "mode":
            return float(MODES.index(self.forced or "auto"))
        v = _get(self.cfg, spec.key)
        if spec.key == "filter.name":
            return float(_choices(self.cfg, spec.key).index(v))
        if isinstance(v, bool):
            return 1.0 if v else 0.0
        return float(v)

    def messages(self, mav, which=None) -> list:
        """PARAM_VALUE for each parameter (``which``: indexes; all when None)."""
        n = len(self.specs)
        idx = range(n) if which is None else which
        return [codec.param_value_message(mav, self.specs[i].name, self.value(self.specs[i]),
                                          self.specs[i].ptype, n, i) for i in idx]

    # ---------------------------------------------------------------------------- setting
    def set(self, name: str, value: float, param_type: int | None = None) -> ParamSpec | None:
        """Apply one PARAM_SET to the table. Returns the parameter's spec when its value
        changed (the caller applies the effect), None when the value is the current one;
        raises :class:`SetRefused` (the table unchanged) when the set cannot be applied."""
        i = self.index(name)
        if i < 0:
            raise SetRefused(f"no parameter {name!r}")
        spec = self.specs[i]
        if param_type is not None and param_type != spec.ptype and param_type != 0:
            # a GCS that sends another type has another idea of the parameter: refuse, not guess
            raise SetRefused(f"{name} is {_TYPE_NAMES[spec.ptype]}, not type {param_type}")
        if not math.isfinite(value):
            raise SetRefused(f"{name} = {value!r}: not a finite number")
        if spec.ptype != REAL32:
            if value != round(value):
                raise SetRefused(f"{name} = {value!r}: not an integer")
            value = int(round(value))
        if spec.effect == "mode":
            if not 0 <= value < len(MODES):
                raise SetRefused(f"{name} = {value}: 0 auto, 1 sun or 2 eclipse")
            new_mode = None if value == 0 else MODES[value]
            if new_mode == self.forced:
                return None
            self.forced = new_mode
            self.sets += 1
            return spec
        current = _get(self.cfg, spec.key)
        if spec.key == "filter.name":
            names = _choices(self.cfg, spec.key)
            if not 0 <= value < len(names):
                raise SetRefused(f"{name} = {value}: 0..{len(names) - 1} ({', '.join(names)})")
            new = names[value]
        elif isinstance(current, bool):
            if value not in (0, 1):
                raise SetRefused(f"{name} = {value}: 0 or 1")
            new = bool(value)
        elif spec.ptype == REAL32:
            if _f32(value) == _f32(current):
                return None
            new = _shortest(value)
        else:
            new = value
        if new == current:
            return None
        try:
            cfg = fc.with_value(self.cfg, spec.key, new)
        except fc.ConfigError as exc:
            # "[filter] q_dy_rad2_s3 = -5.0 out of range (> 0)" -> "out of range (> 0)": the
            # STATUSTEXT has 50 characters, and the parameter's name says which key it is
            why = re.sub(r"^\[[^\]]*\] \S+ = \S+ ", "", str(exc))
            raise SetRefused(f"{name}={value:g} refused: {why}") from None
        self.cfg = cfg
        self.sets += 1
        self._write_overlay(spec.key, new)
        return spec

    def _write_overlay(self, key: str, value) -> None:
        """Add ``key = value`` to the overlay file, atomically (module docstring). A write that
        fails is counted in :attr:`overlay_errors` (the set still holds until the process ends)."""
        if self.overlay_path is None:
            return
        p = self.overlay_path
        try:
            table = fc.read_toml(p) if p.is_file() else {}
            keys = overlay_keys(table, str(p))
        except fc.ConfigError:
            table, keys = {}, []     # an unreadable overlay is replaced by the current values
        values = {k: _lookup(table, k) for k in keys}
        values[key] = value
        text = render_overlay(values)
        tmp = p.with_name(p.name + ".tmp")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, p)
        except OSError:
            self.overlay_errors += 1


def _choices(cfg, dotted: str) -> tuple:
    *parents, leaf = dotted.split(".")
    obj = _get(cfg, ".".join(parents)) if parents else cfg
    return {f.name: f for f in dataclasses.fields(obj)}[leaf].metadata["choices"]


def _lookup(table: dict, dotted: str):
    node = table
    for part in dotted.split("."):
        node = node[part]
    return node


def render_overlay(values: dict) -> str:
    """TOML text of the overlay: one table per configuration table, keys sorted."""
    by_table: dict[str, list[str]] = {}
    for dotted in sorted(values):
        table, _, leaf = dotted.rpartition(".")
        v = values[dotted]
        text = ("true" if v else "false") if isinstance(v, bool) else \
            (f'"{v}"' if isinstance(v, str) else repr(v))
        by_table.setdefault(table, []).append(f"{leaf} = {text}")
    lines = ["# cubesat-ads parameter overlay: the values set over MAVLink (PARAM_SET), written by",
             "# ads fly on each set and read back over the configuration file at the next start.",
             "# Delete this file to fly on the configuration file alone."]
    for table in sorted(by_table):
        lines.append(f"[{table}]")
        lines.extend(by_table[table])
    return "\n".join(lines) + "\n"
