"""Telemetry messages into named SI quantities for the view, the alarms and the export.

The dialect's own messages, and the common SYS_STATUS and ESTIMATOR_STATUS the flight side
fills, are decoded by the project's codec (:func:`ads.telemetry.codec.decode`: one schema for
flight, ground and replay); this module adds the standard messages the ground
shows (ATTITUDE_QUATERNION, ATTITUDE_QUATERNION_COV, HIGHRES_IMU, STATUSTEXT), the onboard time of
any message, and the chi-square bounds the NIS is plotted against. Works on pymavlink message
objects from any source (live link or ``.tlog``).

Names follow the project (``q_ib`` scalar first body->ECI, ``omega_B`` rad/s body, ``P``
error-state covariance with blocks ATT, BIAS[, DOMEGA]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ads.config import SUITE_DEFAULT
from ads.telemetry import codec

ATT = slice(0, 3)
BIAS = slice(3, 6)
DOMEGA = slice(6, 9)

GAUSS = 1.0e-4  # T

# MAV_SEVERITY -> Rerun TextLog level.
SEVERITY_LEVEL = {0: "CRITICAL", 1: "CRITICAL", 2: "CRITICAL", 3: "ERROR", 4: "WARN",
                  5: "INFO", 6: "INFO", 7: "DEBUG"}

# Two-sided 95 % bounds of a chi-square variable with k degrees of freedom: the band a
# consistent filter's NIS falls in 95 % of the time (Bar-Shalom, Li & Kirubarajan, 5.4.2).
# Values from scipy.stats.chi2.ppf(0.025 / 0.975, k), scipy 1.17.1.
_CHI2_95 = {
    1: (0.000982069, 5.02389),
    2: (0.0506356, 7.37776),
    3: (0.215795, 9.3484),
    4: (0.484419, 11.1433),
    5: (0.831212, 12.8325),
    6: (1.23734, 14.4494),
    7: (1.68987, 16.0128),
    8: (2.17973, 17.5345),
    9: (2.70039, 19.0228),
    10: (3.24697, 20.4832),
    11: (3.81575, 21.92),
    12: (4.40379, 23.3367),
}


def nis_bounds(dof: int) -> tuple[float, float]:
    """95 % two-sided chi-square bounds ``(lower, upper)`` for NIS with ``dof`` degrees of freedom.

    ``(nan, nan)`` for ``dof`` 0 (no measurement). Beyond the table, the Wilson-Hilferty
    approximation (relative error below 1e-3 for k > 12).
    """
    if dof <= 0:
        return math.nan, math.nan
    if dof in _CHI2_95:
        return _CHI2_95[dof]
    z = 1.959964
    a = 2.0 / (9.0 * dof)
    return (dof * (1 - a - z * math.sqrt(a)) ** 3, dof * (1 - a + z * math.sqrt(a)) ** 3)


def onboard_time_s(msg) -> float | None:
    """Onboard (mission) time of a message in s, from ``time_usec`` or ``time_boot_ms``; None if
    neither. Not range-checked: :func:`check` does that."""
    d = msg.__dict__
    if "time_usec" in d:
        return d["time_usec"] * 1.0e-6
    if "time_boot_ms" in d:
        return d["time_boot_ms"] * 1.0e-3
    return None


def sigma(P_block: np.ndarray) -> np.ndarray:
    """1-sigma per axis (sqrt of the diagonal, negative round-off clipped) of a covariance block."""
    return np.sqrt(np.clip(np.diag(P_block), 0.0, None))


def sensor_name(s: "codec.SensorStatus") -> str:
    """``gyro0``, ``mag0``, ``sun3``: kind and head number of an ADS_SENSOR_STATUS."""
    return f"{s.kind.value}{s.sensor_id}"


@dataclass(slots=True)
class Attitude:
    """ATTITUDE_QUATERNION(_COV): ``q_ib``, ``omega_B`` (rad/s); ``P_att`` (3, 3) rad^2 or None."""

    t_s: float
    q_ib: np.ndarray
    omega_B: np.ndarray
    P_att: np.ndarray | None = None


@dataclass(slots=True)
class Imu:
    """HIGHRES_IMU: magnetic field ``mag_B`` (T) and rate ``gyro_B`` (rad/s), body frame."""

    t_s: float
    mag_B: np.ndarray
    gyro_B: np.ndarray


@dataclass(slots=True)
class StatusText:
    severity: int
    text: str


def _attitude_quaternion(m) -> Attitude:
    return Attitude(m.time_boot_ms * 1e-3, np.array([m.q1, m.q2, m.q3, m.q4], dtype=float),
                    np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=float))


def _attitude_quaternion_cov(m) -> Attitude:
    cov = np.asarray(m.covariance, dtype=float)
    # MAVLink: a NaN first element means "covariance unknown".
    P_att = cov.reshape(3, 3) if np.isfinite(cov[0]) else None
    return Attitude(m.time_usec * 1e-6, np.asarray(m.q, dtype=float),
                    np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=float), P_att)


def _highres_imu(m) -> Imu:
    return Imu(m.time_usec * 1e-6, GAUSS * np.array([m.xmag, m.ymag, m.zmag], dtype=float),
               np.array([m.xgyro, m.ygyro, m.zgyro], dtype=float))


def _statustext(m) -> StatusText:
    text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
    return StatusText(int(m.severity), text.rstrip("\x00"))


STANDARD = {
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "ATTITUDE_QUATERNION_COV": _attitude_quaternion_cov,
    "HIGHRES_IMU": _highres_imu,
    "STATUSTEXT": _statustext,
}


class DecodeError(ValueError):
    """A message that parsed (CRC good) but whose content this dialect version cannot read."""


def decode(msg):
    """The codec's dataclass for a dialect message, one of this module's for a standard one the
    ground shows, or None (the message is still recorded and counted).

    Raises :class:`DecodeError` for content the dialect cannot interpret (an enum value from a
    newer dialect): the caller counts it and goes on.
    """
    name = msg.get_type()
    f = STANDARD.get(name)
    try:
        if f is not None:
            return f(msg)
        if name in codec.UPLINK_MESSAGES:
            return None
        return codec.decode(msg)
    except (KeyError, ValueError, IndexError) as exc:
        raise DecodeError(f"{name}: {exc!r}") from None


# -- range checks ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """The ranges a field from the link must be in before the ground shows it, exports it or
    alarms on it (STYLE: everything from outside is checked where it enters). A field outside
    them refuses its whole message (counted by :class:`ground.app.Pipeline`, never shown); the
    frame is still recorded in the ``.tlog``, which keeps what arrived.

    Fields the dialect marks NaN as "not available" may be NaN; infinities never pass.
    """

    onboard_time_max_s: float = 10 * 365.25 * 86400.0     # mission time, s (ten years)
    rate_max_rad_s: float = SUITE_DEFAULT.gyro.range_rad_s  # the gyro's range (34.9 rad/s)
    field_max_T: float = SUITE_DEFAULT.mag.range_T          # the magnetometer's range (800 uT)
    unit_tol: float = 0.05        # |norm - 1| of a quaternion or a unit vector (float32 on the wire)
    sigma_att_max_rad: float = 2.0 * math.pi
    cov_abs_max: float = 1.0e6    # any covariance entry (rad^2, (rad/s)^2)
    nis_max: float = 1.0e12
    test_ratio_max: float = 1.0e12   # ESTIMATOR_STATUS innovation test ratios (NIS / gate)
    q_dy_max: float = 1.0e6       # rad^2/s^3
    age_max_s: float = 10 * 365.25 * 86400.0
    time_slip_max_s: float = 10 * 365.25 * 86400.0
    speed_max: float = 1.0e6      # simulation speed factor
    cpu_load_max: float = 1.0e3   # fraction of one core
    latency_max_s: float = 1.0e4


LIMITS = Limits()


class RangeError(ValueError):
    """A field outside :class:`Limits`: ``field`` names it (``ADS_ESTIMATE.omega_B``), ``value``
    is what came."""

    def __init__(self, field: str, value) -> None:
        self.field = field
        self.value = value
        super().__init__(f"{field} = {value!r} out of range")


def _scalar(name: str, x, lo: float, hi: float, nan_ok: bool = True) -> None:
    x = float(x)
    if math.isnan(x):
        if not nan_ok:
            raise RangeError(name, x)
        return
    if not lo <= x <= hi:          # also catches +-inf
        raise RangeError(name, x)


def _each(name: str, v, lo: float, hi: float, nan_ok: bool = True) -> None:
    a = np.asarray(v, dtype=float)
    bad = np.isinf(a) | (a < lo) | (a > hi)
    if not nan_ok:
        bad |= np.isnan(a)
    if bad.any():
        raise RangeError(name, a.tolist())


def _norm(name: str, v, lo: float, hi: float) -> None:
    """All NaN (not available), or finite with a norm in [lo, hi]."""
    a = np.asarray(v, dtype=float)
    if np.isnan(a).all():
        return
    n = float(np.linalg.norm(a)) if np.isfinite(a).all() else math.nan
    if not lo <= n <= hi:
        raise RangeError(name, a.tolist())


def _unit(name: str, v, lim: Limits) -> None:
    _norm(name, v, 1.0 - lim.unit_tol, 1.0 + lim.unit_tol)


def check(name: str, d, onboard_s: float | None, lim: Limits = LIMITS) -> None:
    """Raise :class:`RangeError` if the onboard time or a field of the decoded message ``d``
    (what :func:`decode` returned for message ``name``) is outside ``lim``."""
    if onboard_s is not None:
        _scalar(f"{name}.time", onboard_s, 0.0, lim.onboard_time_max_s, nan_ok=False)
    if d is None:
        return
    w = lim.rate_max_rad_s
    if isinstance(d, codec.EstimateMsg):
        _unit(f"{name}.q", d.q_ib, lim)
        _each(f"{name}.omega_b", d.omega_B, -w, w)
        _each(f"{name}.bias_b", d.bias_B, -w, w)
        _each(f"{name}.domega_b", d.domega_B, -w, w)
        _each(f"{name}.sigma_att", d.sigma_att, 0.0, lim.sigma_att_max_rad)
        _scalar(f"{name}.nis", d.nis, 0.0, lim.nis_max)
    elif isinstance(d, codec.CovarianceMsg):
        if d.n_states not in (6, 9):          # ATT, BIAS[, DOMEGA]: what the filters carry
            raise RangeError(f"{name}.n_states", d.n_states)
        _each(f"{name}.p_upper", d.P, -lim.cov_abs_max, lim.cov_abs_max)
        _each(f"{name}.p_upper (diagonal)", np.diag(d.P), 0.0, lim.cov_abs_max)
    elif isinstance(d, codec.VectorsMsg):
        _unit(f"{name}.sun_b", d.sun_B, lim)
        _unit(f"{name}.sun_i", d.sun_I, lim)
        _norm(f"{name}.mag_b", d.mag_B, 0.0, lim.field_max_T)
        _norm(f"{name}.mag_i", d.mag_I, 0.0, lim.field_max_T)
        _scalar(f"{name}.sun_age", d.sun_age_s, 0.0, lim.age_max_s)
        _scalar(f"{name}.mag_age", d.mag_age_s, 0.0, lim.age_max_s)
    elif isinstance(d, codec.FilterStatus):
        _scalar(f"{name}.nis", d.nis, 0.0, lim.nis_max)
        _scalar(f"{name}.q_dy", d.q_dy, 0.0, lim.q_dy_max)
    elif isinstance(d, codec.SensorStatus):
        _scalar(f"{name}.age", d.age_s, 0.0, lim.age_max_s)
    elif isinstance(d, codec.EstimatorStatus):
        _scalar(f"{name}.mag_ratio", d.mag_ratio, 0.0, lim.test_ratio_max)
        _scalar(f"{name}.{codec.SUN_RATIO_FIELD}", d.sun_ratio, 0.0, lim.test_ratio_max)
    elif isinstance(d, codec.LoopStatus):
        _scalar(f"{name}.time_slip", d.time_slip_s, -lim.time_slip_max_s, lim.time_slip_max_s)
        _scalar(f"{name}.speed", d.speed, 0.0, lim.speed_max)
        _scalar(f"{name}.cpu_load", d.cpu_load, 0.0, lim.cpu_load_max)
        _scalar(f"{name}.latency_max", d.latency_max_s, 0.0, lim.latency_max_s)
    elif isinstance(d, Attitude):
        _unit(f"{name}.q", d.q_ib, lim)
        _each(f"{name}.rates", d.omega_B, -w, w)
        if d.P_att is not None:
            _each(f"{name}.covariance", d.P_att, -lim.cov_abs_max, lim.cov_abs_max, nan_ok=False)
    elif isinstance(d, Imu):
        _each(f"{name}.mag", d.mag_B, -lim.field_max_T, lim.field_max_T)
        _each(f"{name}.gyro", d.gyro_B, -w, w)
    elif isinstance(d, StatusText):
        _scalar(f"{name}.severity", d.severity, 0, 7, nan_ok=False)
