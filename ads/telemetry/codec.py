"""Codec between the estimator's types and MAVLink 2 messages of the ``cubesat_ads`` dialect.

One schema for flight, ground and replay (STYLE habit 13): the flight loop encodes with this
module, the ground station and replay decode with it. Pure: no sockets, no clocks. Units and
conventions are in ``docs/telemetry.md``; in short, SI, ``q`` is ``q_ib`` (body -> ECI, Hamilton,
scalar first, as ``ATTITUDE_QUATERNION`` q1 = w), time is mission time in microseconds.

API
---
Dialect
    :data:`mavlink` is the generated module (``ads.telemetry.generated.cubesat_ads``);
    :func:`new_mav` makes a ``MAVLink`` encoder/parser object (pass ``file=None`` for a pure
    encoder, or any object with ``write(bytes)``); :func:`attach` switches an open
    ``pymavlink.mavutil`` connection to this dialect (MAVLink 2), so ``recv_match`` returns the
    custom messages too.
Flight side (encode)
    :func:`estimate_messages` (Estimate -> ATTITUDE_QUATERNION, ATTITUDE_QUATERNION_COV,
    ADS_ESTIMATE, ADS_COVARIANCE), :func:`vectors_message` (ADS_VECTORS from a :class:`VectorsMsg`),
    :func:`filter_status_message`, :func:`sensor_status_message`, :func:`loop_status_message`,
    :func:`heartbeat_message`, :func:`statustext_message`, :func:`command_ack_message`; the
    common dialect's status a stock GCS shows: :func:`sys_status_message` (SYS_STATUS from a
    :class:`SysStatus`), :func:`estimator_status_message` (ESTIMATOR_STATUS from an
    :class:`EstimatorStatus`), and :func:`timesync_reply_message` (TIMESYNC answered).
Ground side (decode)
    :func:`decode` takes any received message and returns a dataclass (:class:`EstimateMsg`,
    :class:`CovarianceMsg`, :class:`VectorsMsg`, :class:`FilterStatus`, :class:`SensorStatus`,
    :class:`LoopStatus`, :class:`SysStatus`, :class:`EstimatorStatus`, :class:`Command`) or
    ``None`` for messages this codec does not interpret (HEARTBEAT,
    STATUSTEXT, ATTITUDE_QUATERNION ... are read from the pymavlink message directly).
    :func:`to_dict` turns any of those into a plain dict of floats/lists (for Rerun, CSV, JSON).
    :func:`estimate_from_messages` rebuilds an :class:`ads.samples.Estimate` from an
    ADS_ESTIMATE and its ADS_COVARIANCE (same ``time_usec``).
Commands (ground -> flight)
    :func:`command_message` (the ground builds COMMAND_LONG), :func:`decode` on COMMAND_LONG gives
    a :class:`Command` (``kind`` one of ``"reset"``, ``"set_q_dy"``, ``"force_mode"``).
Covariance packing
    :func:`pack_upper` ((n, n) -> (45,) float32, NaN padded), :func:`unpack_upper` ((45,), n -> (n, n)).

Float32 on the wire: MAVLink has no float64 arrays and the standard attitude messages use float;
a unit quaternion in float32 is good to ~1e-7 rad, far below any sensor noise here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from ads.filters.layout import MODE_NAMES as _FILTER_MODE_NAMES
from ads.samples import Estimate, SensorKind
from ads.telemetry.generated import cubesat_ads as mavlink

__all__ = [
    "mavlink",
    "WIRE_MODES",
    "WIRE_MODE_NAMES",
    "SENSOR_KIND_CODES",
    "N_UPPER",
    "new_mav",
    "attach",
    "pack_upper",
    "unpack_upper",
    "time_usec",
    "EstimateMsg",
    "CovarianceMsg",
    "VectorsMsg",
    "FilterStatus",
    "SensorStatus",
    "LoopStatus",
    "SysStatus",
    "EstimatorStatus",
    "SYS_SENSOR_BITS",
    "SUN_RATIO_FIELD",
    "Command",
    "estimate_messages",
    "vectors_message",
    "filter_status_message",
    "sensor_status_message",
    "loop_status_message",
    "sys_status_message",
    "estimator_status_message",
    "timesync_reply_message",
    "heartbeat_message",
    "statustext_message",
    "command_message",
    "command_ack_message",
    "decode",
    "to_dict",
    "estimate_from_messages",
]

N_MAX = 9                         # largest error state carried (ATT, BIAS, DOMEGA)
N_UPPER = N_MAX * (N_MAX + 1) // 2  # 45 floats in ADS_COVARIANCE.p_upper

#: the filter's mode names (ads.filters.Mode) -> the dialect's ADS_FILTER_MODE values, and back
WIRE_MODES: dict[str, int] = {name: getattr(mavlink, f"ADS_FILTER_MODE_{name.upper()}")
                              for name in _FILTER_MODE_NAMES.values()}
WIRE_MODE_NAMES: dict[int, str] = {v: k for k, v in WIRE_MODES.items()}
WIRE_MODE_NAMES[mavlink.ADS_FILTER_MODE_OTHER] = "other"

MODE_REQUESTS: dict[str, int] = {
    "auto": mavlink.ADS_MODE_REQUEST_AUTO,
    "sun": mavlink.ADS_MODE_REQUEST_SUN,
    "eclipse": mavlink.ADS_MODE_REQUEST_ECLIPSE,
}
MODE_REQUEST_NAMES: dict[int, str] = {v: k for k, v in MODE_REQUESTS.items()}

SENSOR_KIND_CODES: dict[SensorKind, int] = {
    SensorKind.GYRO: mavlink.ADS_SENSOR_KIND_GYRO,
    SensorKind.MAG: mavlink.ADS_SENSOR_KIND_MAG,
    SensorKind.SUN: mavlink.ADS_SENSOR_KIND_SUN,
}
SENSOR_KINDS: dict[int, SensorKind] = {v: k for k, v in SENSOR_KIND_CODES.items()}

HEALTH_NAMES: dict[int, str] = {
    mavlink.ADS_SENSOR_HEALTH_UNKNOWN: "unknown",
    mavlink.ADS_SENSOR_HEALTH_OK: "ok",
    mavlink.ADS_SENSOR_HEALTH_SILENT: "silent",
    mavlink.ADS_SENSOR_HEALTH_INVALID: "invalid",
}
HEALTH_CODES: dict[str, int] = {v: k for k, v in HEALTH_NAMES.items()}

COMMAND_IDS: dict[str, int] = {
    "reset": mavlink.MAV_CMD_ADS_RESET_FILTER,
    "set_q_dy": mavlink.MAV_CMD_ADS_SET_Q_DY,
    "force_mode": mavlink.MAV_CMD_ADS_FORCE_MODE,
}
COMMAND_KINDS: dict[int, str] = {v: k for k, v in COMMAND_IDS.items()}

#: SYS_STATUS: the MAV_SYS_STATUS_SENSOR bit of each part of the estimator, by name. The common
#: dialect has no sun-sensor bit: the sun heads take OPTICAL_FLOW, the one bit for an onboard
#: optical sensor that aids the estimator (not VISION_POSITION, a camera's position fix, nor
#: EXTERNAL_GROUND_TRUTH, which says the data is truth); MAVProxy shows it as "FLO", and only
#: when present. ``ahrs`` is the attitude estimator itself (docs/telemetry.md, "Standard status").
SYS_SENSOR_BITS: dict[str, int] = {
    "gyro": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO,
    "mag": mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "sun": mavlink.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW,
    "ahrs": mavlink.MAV_SYS_STATUS_AHRS,
}
#: ESTIMATOR_STATUS: the field that carries the sun sensor's innovation test ratio. The message
#: has one attitude-reference ratio (``mag_ratio``); the rest are translational, which an
#: attitude-only estimator has none of. ``vel_ratio`` is the ratio of the primary aiding
#: measurement in PX4's ekf2 (GPS velocity) and the first every tool lists; the sun is ours in
#: sunlight. ESTIMATOR_VELOCITY_* are never set, so no tool takes it for a velocity solution.
SUN_RATIO_FIELD = "vel_ratio"

_UINT32 = 0xFFFFFFFF
_UINT16 = 0xFFFF
_UINT8 = 0xFF

# Row/column indices of the packed entries per state count, shared by pack and unpack.
_TRIU = {n: np.triu_indices(n) for n in range(1, N_MAX + 1)}


# ---------------------------------------------------------------------------------- dialect
def new_mav(file=None, sysid: int = 1, compid: int = 1):
    """A ``MAVLink`` object of this dialect (MAVLink 2) writing to ``file`` (None: encode only)."""
    mav = mavlink.MAVLink(file, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


def attach(conn, sysid: int | None = None, compid: int | None = None):
    """Switch an open ``mavutil`` connection to this dialect and MAVLink 2; returns ``conn.mav``.

    mavutil picks its dialect from a global that only knows modules inside pymavlink; replacing
    ``conn.mav`` (and declaring the link MAVLink 2, so mavutil's auto-detection never swaps it
    back) is how a dialect kept in the project's own package is used.
    """
    sysid = conn.source_system if sysid is None else sysid
    compid = conn.source_component if compid is None else compid
    conn.source_system, conn.source_component = sysid, compid
    conn.mav = new_mav(conn, sysid, compid)
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    return conn.mav


# ------------------------------------------------------------------------------- covariance
def pack_upper(P: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Upper triangle of ``P`` (n, n), row-major, into a (45,) float32 array padded with NaN.

    Entry k holds ``P[i, j]`` with (i, j) the k-th pair of ``np.triu_indices(n)``; for n = 6 the
    first 21 entries are used (the 6x6 triangle, not the 6x6 embedded in 9x9) and 21..44 are NaN.
    """
    P = np.asarray(P)
    n = P.shape[0]
    if P.shape != (n, n) or not 1 <= n <= N_MAX:
        raise ValueError(f"covariance must be square with 1..{N_MAX} states, got shape {P.shape}")
    if out is None:
        out = np.empty(N_UPPER, dtype=np.float32)
    m = n * (n + 1) // 2
    iu, ju = _TRIU[n]
    out[:m] = P[iu, ju]
    out[m:] = np.nan
    return out


def unpack_upper(p_upper, n: int) -> np.ndarray:
    """Symmetric (n, n) float64 covariance from the packed upper triangle (see :func:`pack_upper`)."""
    if not 1 <= n <= N_MAX:
        raise ValueError(f"n_states must be 1..{N_MAX}, got {n}")
    p = np.asarray(p_upper, dtype=float)
    m = n * (n + 1) // 2
    iu, ju = _TRIU[n]
    P = np.empty((n, n))
    P[iu, ju] = p[:m]
    P[ju, iu] = p[:m]
    return P


def time_usec(t_s: float) -> int:
    """Mission time (s) -> MAVLink ``time_usec`` (us, non-negative int)."""
    return max(0, int(round(t_s * 1e6)))


def _mode_code(mode: str) -> int:
    return WIRE_MODES.get(mode, mavlink.ADS_FILTER_MODE_OTHER)


def _f(x) -> float:
    return float(x)


def _fixed(fraction: float, full: int) -> int:
    """A fraction in [0, 1] as an integer out of ``full`` (permille, c%); 0 if not finite."""
    if not math.isfinite(fraction):
        return 0
    return min(max(int(round(fraction * full)), 0), full)


# ------------------------------------------------------------------------------- dataclasses
@dataclass(slots=True)
class EstimateMsg:
    """Decoded ADS_ESTIMATE. Arrays (float64) in SI, body frame; ``q_ib`` scalar first."""

    t_s: float
    q_ib: np.ndarray
    omega_B: np.ndarray
    bias_B: np.ndarray
    domega_B: np.ndarray
    sigma_att: np.ndarray
    nis: float
    nis_dof: int
    mode: str
    fused: int
    rejected: int
    step: int = 0


@dataclass(slots=True)
class CovarianceMsg:
    """Decoded ADS_COVARIANCE: ``P`` (n, n) float64, blocks ATT (rad), BIAS, DOMEGA (rad/s)."""

    t_s: float
    P: np.ndarray

    @property
    def n_states(self) -> int:
        return self.P.shape[0]


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


@dataclass(slots=True)
class VectorsMsg:
    """ADS_VECTORS: the vector pairs behind the estimate at ``t_s`` (see the dialect).

    ``sun_B`` (unit, body) and ``mag_B`` (T, body): the last valid sun and magnetometer
    measurements offered to the filter (``sun_B`` NaN while the sun is invalid); ``sun_I`` (unit,
    ECI) and ``mag_I`` (T, ECI): the onboard models' references; ``sun_age_s``/``mag_age_s``:
    ``t_s`` minus the samples' times (NaN if none yet). ``eclipse``: the onboard eclipse model;
    ``sun_rejected``/``mag_rejected``: that measurement was gated out. The flight loop keeps one
    and updates its arrays in place; :func:`decode` returns a new one (float64 arrays).
    """

    t_s: float = 0.0
    sun_B: np.ndarray = field(default_factory=_nan3)
    mag_B: np.ndarray = field(default_factory=_nan3)
    sun_I: np.ndarray = field(default_factory=_nan3)
    mag_I: np.ndarray = field(default_factory=_nan3)
    sun_age_s: float = float("nan")
    mag_age_s: float = float("nan")
    eclipse: bool = False
    sun_rejected: bool = False
    mag_rejected: bool = False
    sun_id: int = 0
    step: int = 0


@dataclass(slots=True)
class FilterStatus:
    """ADS_FILTER_STATUS. The flight loop keeps one and updates it in place; decode returns one."""

    t_s: float = 0.0
    mode: str = "init"
    mode_request: str = "auto"
    nis: float = float("nan")
    nis_dof: int = 0
    q_dy: float = float("nan")
    fused_total: int = 0
    rejected_sun: int = 0
    rejected_mag: int = 0
    rejected_dyn: int = 0
    flags: int = 0
    mode_changes: int = 0
    resets: int = 0
    cmd_accepted: int = 0
    cmd_rejected_unsigned: int = 0
    cmd_rejected_badsig: int = 0
    cmd_invalid: int = 0
    gyro_faults: int = 0
    gyro_spikes: int = 0
    gyro_bias_jumps: int = 0
    gyro_lost: int = 0
    noise_scale: tuple = (1.0, 1.0, 1.0)
    q_dy_scale: float = 1.0
    rrw_scale: float = 1.0


@dataclass(slots=True)
class SensorStatus:
    """ADS_SENSOR_STATUS of one head. ``health`` is ``"unknown" | "ok" | "silent" | "invalid"``."""

    kind: SensorKind
    sensor_id: int = 0
    t_s: float = 0.0
    health: str = "unknown"
    age_s: float = float("nan")
    samples: int = 0
    invalid: int = 0
    rejected: int = 0
    late: int = 0
    out_of_order: int = 0
    seq_gaps: int = 0
    silent_events: int = 0
    driver_errors: int = 0


@dataclass(slots=True)
class LoopStatus:
    """ADS_LOOP_STATUS: health of the flight loop (see the dialect for each field)."""

    t_s: float = 0.0
    time_slip_s: float = 0.0
    speed: float = float("nan")
    cpu_load: float = float("nan")
    latency_max_s: float = 0.0
    steps: int = 0
    missed_samples: int = 0
    late: int = 0
    out_of_order: int = 0
    overruns: int = 0
    log_bytes: int = 0
    log_errors: int = 0
    log_files: int = 0
    tx_dropped: int = 0


@dataclass(slots=True)
class SysStatus:
    """SYS_STATUS (common, msg 1) as the flight side fills it. ``present``, ``enabled``,
    ``health``: MAV_SYS_STATUS_SENSOR bitmasks (:data:`SYS_SENSOR_BITS`; a health bit is set
    only for a present part that has no error). ``load``: CPU seconds per wall second of the
    process (the wire's permille / 1000, at most 1; NaN: not measured yet, 0 on the wire).
    ``drop_rate``: the fraction of received packets that were corrupt or refused (the wire's
    c% / 10000); ``errors_comm``: how many. Battery fields go as "not sent" (UINT16_MAX, -1, -1)."""

    present: int = 0
    enabled: int = 0
    health: int = 0
    load: float = float("nan")
    drop_rate: float = 0.0
    errors_comm: int = 0

    def healthy(self, name: str) -> bool | None:
        """Health of the part ``name`` (:data:`SYS_SENSOR_BITS`), None when it is not present."""
        bit = SYS_SENSOR_BITS[name]
        return None if not self.present & bit else bool(self.health & bit)


@dataclass(slots=True)
class EstimatorStatus:
    """ESTIMATOR_STATUS (common, msg 230). ``flags``: ESTIMATOR_STATUS_FLAGS (only
    ESTIMATOR_ATTITUDE applies to an attitude estimator). ``mag_ratio``, ``sun_ratio``: the
    innovation test ratios (NIS over the gate: above 1, the sample was refused), 0 while that
    sensor has not been tested lately (what PX4 sends for an aiding source not in use); the sun's
    travels in :data:`SUN_RATIO_FIELD`. The other ratios go as 0, the accuracies as NaN (no
    position estimate)."""

    t_s: float = 0.0
    flags: int = 0
    mag_ratio: float = 0.0
    sun_ratio: float = 0.0

    @property
    def attitude_good(self) -> bool:
        return bool(self.flags & mavlink.ESTIMATOR_ATTITUDE)


@dataclass(slots=True)
class Command:
    """A ground command. ``kind``: ``"reset"``, ``"set_q_dy"`` (``value`` = Q_dy) or
    ``"force_mode"`` (``value`` = ``"auto" | "sun" | "eclipse"``); ``None`` value if not needed.
    The flight link also hands on ``"unknown"`` (a COMMAND_LONG id outside the dialect) and
    ``"command_int"`` (any COMMAND_INT; the dialect's commands are COMMAND_LONG only), so that
    every command addressed to the spacecraft is answered."""

    kind: str
    value: float | str | None = None
    command_id: int = 0
    src_system: int = 0
    src_component: int = 0
    signed: bool = False
    extras: dict = field(default_factory=dict)


@dataclass(slots=True)
class ParamRequest:
    """A request of the MAVLink parameter protocol (:mod:`ads.flight.params`). ``kind``:
    ``"list"`` (PARAM_REQUEST_LIST), ``"read"`` (PARAM_REQUEST_READ: by ``name``, or by ``index``
    when it is >= 0) or ``"set"`` (PARAM_SET: ``name``, ``value`` as sent, ``param_type``)."""

    kind: str
    name: str = ""
    index: int = -1
    value: float = math.nan
    param_type: int = 0
    src_system: int = 0
    src_component: int = 0
    signed: bool = False


# ---------------------------------------------------------------------------------- encode
def estimate_messages(mav, est: Estimate, step: int = 0) -> list:
    """The four messages of one estimate: standard attitude pair plus the dialect's pair.

    ``ATTITUDE_QUATERNION`` and ``ATTITUDE_QUATERNION_COV`` carry ``q_ib`` and the estimated body
    rate; the latter's 3x3 ``covariance`` is ``P[ATT, ATT]`` (rad^2, body-frame small-angle
    error; the standard calls its axes roll, pitch, yaw, which for us are body x, y, z).
    ``time_boot_ms`` wraps at 2^32 ms (49.7 days) as the standard's uint32 does.
    """
    tu = time_usec(est.t_s)
    q = est.q_ib
    w = est.omega_B
    P = est.P
    att_cov = [_f(P[0, 0]), _f(P[0, 1]), _f(P[0, 2]),
               _f(P[1, 0]), _f(P[1, 1]), _f(P[1, 2]),
               _f(P[2, 0]), _f(P[2, 1]), _f(P[2, 2])]
    qf = [_f(q[0]), _f(q[1]), _f(q[2]), _f(q[3])]
    wf = [_f(w[0]), _f(w[1]), _f(w[2])]
    sig = [math.sqrt(max(v, 0.0)) for v in (att_cov[0], att_cov[4], att_cov[8])]
    dom = est.domega_B
    n = P.shape[0]
    return [
        mav.attitude_quaternion_encode((tu // 1000) & _UINT32, qf[0], qf[1], qf[2], qf[3],
                                       wf[0], wf[1], wf[2]),
        mav.attitude_quaternion_cov_encode(tu, qf, wf[0], wf[1], wf[2], att_cov),
        mav.ads_estimate_encode(
            tu, qf, wf, [_f(b) for b in est.bias_B],
            [_f(d) for d in dom] if dom is not None else [math.nan] * 3,
            sig, _f(est.nis), min(int(est.nis_dof), _UINT8), _mode_code(est.mode),
            min(int(est.fused), _UINT8), min(int(est.rejected), _UINT8), int(step) & _UINT32),
        mav.ads_covariance_encode(tu, pack_upper(P).tolist(), n, int(step) & _UINT32),
    ]


def vectors_message(mav, v: VectorsMsg):
    """ADS_VECTORS from a :class:`VectorsMsg` (float32 on the wire; NaN passes through)."""
    flags = ((mavlink.ADS_VECTORS_FLAGS_ECLIPSE if v.eclipse else 0)
             | (mavlink.ADS_VECTORS_FLAGS_SUN_REJECTED if v.sun_rejected else 0)
             | (mavlink.ADS_VECTORS_FLAGS_MAG_REJECTED if v.mag_rejected else 0))
    return mav.ads_vectors_encode(
        time_usec(v.t_s), v.sun_B.tolist(), v.mag_B.tolist(), v.sun_I.tolist(), v.mag_I.tolist(),
        _f(v.sun_age_s), _f(v.mag_age_s), flags, v.sun_id & _UINT8, int(v.step) & _UINT32)


def filter_status_message(mav, s: FilterStatus):
    """ADS_FILTER_STATUS from a :class:`FilterStatus`; counters saturate at the field width."""
    return mav.ads_filter_status_encode(
        time_usec(s.t_s), _f(s.nis), _f(s.q_dy),
        min(s.fused_total, _UINT32), min(s.rejected_sun, _UINT32), min(s.rejected_mag, _UINT32),
        min(s.rejected_dyn, _UINT32), s.flags & _UINT16, min(s.mode_changes, _UINT16),
        min(s.resets, _UINT16), min(s.cmd_accepted, _UINT16), min(s.cmd_rejected_unsigned, _UINT16),
        min(s.cmd_rejected_badsig, _UINT16), min(s.nis_dof, _UINT8), _mode_code(s.mode),
        MODE_REQUESTS.get(s.mode_request, 0), min(s.cmd_invalid, _UINT16),
        min(s.gyro_faults, _UINT16), min(s.gyro_spikes, _UINT16), min(s.gyro_bias_jumps, _UINT16),
        min(s.gyro_lost, _UINT16), [_f(x) for x in s.noise_scale], _f(s.q_dy_scale),
        _f(s.rrw_scale))


def sensor_status_message(mav, s: SensorStatus):
    """ADS_SENSOR_STATUS of one head."""
    return mav.ads_sensor_status_encode(
        time_usec(s.t_s), _f(s.age_s), min(s.samples, _UINT32), min(s.invalid, _UINT32),
        min(s.rejected, _UINT32), min(s.late, _UINT32), min(s.out_of_order, _UINT32),
        min(s.seq_gaps, _UINT32), min(s.silent_events, _UINT32), SENSOR_KIND_CODES[s.kind],
        s.sensor_id & _UINT8, HEALTH_CODES.get(s.health, 0), min(s.driver_errors, _UINT32))


def loop_status_message(mav, s: LoopStatus):
    """ADS_LOOP_STATUS; ``log_bytes`` wraps at 2^32 (it is a rate indicator, not a size)."""
    return mav.ads_loop_status_encode(
        time_usec(s.t_s), _f(s.time_slip_s), _f(s.speed), _f(s.cpu_load), _f(s.latency_max_s),
        min(s.steps, _UINT32), min(s.missed_samples, _UINT32), min(s.late, _UINT32),
        min(s.out_of_order, _UINT32), min(s.overruns, _UINT32), s.log_bytes & _UINT32,
        min(s.log_errors, _UINT16), min(s.log_files, _UINT16), min(s.tx_dropped, _UINT32))


def sys_status_message(mav, s: SysStatus):
    """SYS_STATUS from a :class:`SysStatus`: the sensor bits, ``load`` in permille (0 when not
    measured), battery "not sent", ``drop_rate_comm`` in c%, the autopilot-specific error
    counters 0."""
    return mav.sys_status_encode(
        s.present & _UINT32, s.enabled & _UINT32, s.health & _UINT32, _fixed(s.load, 1000),
        _UINT16, -1, -1, _fixed(s.drop_rate, 10000), min(s.errors_comm, _UINT16), 0, 0, 0, 0)


def estimator_status_message(mav, s: EstimatorStatus):
    """ESTIMATOR_STATUS from an :class:`EstimatorStatus` (the sun's ratio in
    :data:`SUN_RATIO_FIELD`)."""
    ratios = dict(vel_ratio=0.0, pos_horiz_ratio=0.0, pos_vert_ratio=0.0, hagl_ratio=0.0,
                  tas_ratio=0.0)
    ratios[SUN_RATIO_FIELD] = _f(s.sun_ratio)
    return mav.estimator_status_encode(
        time_usec(s.t_s), s.flags & _UINT16, mag_ratio=_f(s.mag_ratio),
        pos_horiz_accuracy=math.nan, pos_vert_accuracy=math.nan, **ratios)


def timesync_reply_message(mav, request, tc1_ns: int):
    """The TIMESYNC answer to ``request`` (a received TIMESYNC with ``tc1 == 0``): ``tc1`` our
    clock (ns, non-zero), ``ts1`` the request's, mirrored. A common dialect with the
    ``target_system``/``target_component`` extensions addresses it to the requester (pymavlink
    2.4.50's has not got them)."""
    kw = {}
    if "target_system" in mavlink.MAVLink_timesync_message.fieldnames:
        kw = dict(target_system=request.get_srcSystem(),
                  target_component=request.get_srcComponent())
    return mav.timesync_encode(max(int(tc1_ns), 1), int(request.ts1), **kw)


def heartbeat_message(mav, mode: str = "init", critical: bool = False):
    """HEARTBEAT of the estimator: MAV_TYPE_SPACECRAFT_ORBITER, generic autopilot.

    ``custom_mode`` carries the ADS_FILTER_MODE code so a generic tool shows the mode;
    ``system_status`` is ACTIVE, or CRITICAL while a watchdog has fired (``critical``).
    """
    status = mavlink.MAV_STATE_CRITICAL if critical else mavlink.MAV_STATE_ACTIVE
    return mav.heartbeat_encode(mavlink.MAV_TYPE_SPACECRAFT_ORBITER, mavlink.MAV_AUTOPILOT_GENERIC,
                                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, _mode_code(mode), status)


def statustext_message(mav, text: str, severity: int = mavlink.MAV_SEVERITY_INFO):
    """STATUSTEXT with ``text`` (ASCII, cut to the standard's 50 characters)."""
    data = text.encode("ascii", "replace")[:50]
    return mav.statustext_encode(severity, data)


def command_message(mav, kind: str, value: float | str | None = None, target_system: int = 1,
                    target_component: int = 1):
    """COMMAND_LONG for a ground command (see :class:`Command`); raises ValueError on a bad one."""
    if kind not in COMMAND_IDS:
        raise ValueError(f"unknown command {kind!r}; known: {', '.join(COMMAND_IDS)}")
    p1 = 0.0
    if kind == "set_q_dy":
        if value is None or not float(value) > 0.0:
            raise ValueError(f"set_q_dy needs a positive Q_dy, got {value!r}")
        p1 = float(value)
    elif kind == "force_mode":
        if value not in MODE_REQUESTS:
            raise ValueError(f"force_mode needs one of {list(MODE_REQUESTS)}, got {value!r}")
        p1 = float(MODE_REQUESTS[value])
    return mav.command_long_encode(target_system, target_component, COMMAND_IDS[kind], 0,
                                   p1, 0, 0, 0, 0, 0, 0)


def param_value_message(mav, name: str, value: float, param_type: int, count: int, index: int):
    """PARAM_VALUE: one parameter's value as sent (float32; integers C-cast: ``float(n)``)."""
    return mav.param_value_encode(name.encode("ascii"), float(value), param_type, count, index)


def command_ack_message(mav, cmd: Command, result: int):
    """COMMAND_ACK for ``cmd`` with ``result`` (a ``MAV_RESULT``), addressed to its sender."""
    return mav.command_ack_encode(cmd.command_id, result, 0, 0, cmd.src_system, cmd.src_component)


# ---------------------------------------------------------------------------------- decode
def _t(msg) -> float:
    return msg.time_usec * 1e-6


def _arr(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _decode_estimate(m) -> EstimateMsg:
    return EstimateMsg(_t(m), _arr(m.q), _arr(m.omega_b), _arr(m.bias_b), _arr(m.domega_b),
                       _arr(m.sigma_att), float(m.nis), m.nis_dof, WIRE_MODE_NAMES.get(m.mode, "other"),
                       m.fused, m.rejected, getattr(m, "step", 0))


def _decode_covariance(m) -> CovarianceMsg:
    return CovarianceMsg(_t(m), unpack_upper(m.p_upper, m.n_states))


def _decode_vectors(m) -> VectorsMsg:
    fl = m.flags
    return VectorsMsg(
        t_s=_t(m), sun_B=_arr(m.sun_b), mag_B=_arr(m.mag_b), sun_I=_arr(m.sun_i),
        mag_I=_arr(m.mag_i), sun_age_s=float(m.sun_age), mag_age_s=float(m.mag_age),
        eclipse=bool(fl & mavlink.ADS_VECTORS_FLAGS_ECLIPSE),
        sun_rejected=bool(fl & mavlink.ADS_VECTORS_FLAGS_SUN_REJECTED),
        mag_rejected=bool(fl & mavlink.ADS_VECTORS_FLAGS_MAG_REJECTED),
        sun_id=m.sun_id, step=getattr(m, "step", 0))


def _decode_filter_status(m) -> FilterStatus:
    return FilterStatus(
        t_s=_t(m), mode=WIRE_MODE_NAMES.get(m.mode, "other"),
        mode_request=MODE_REQUEST_NAMES.get(m.mode_request, "auto"), nis=float(m.nis),
        nis_dof=m.nis_dof, q_dy=float(m.q_dy), fused_total=m.fused_total,
        rejected_sun=m.rejected_sun, rejected_mag=m.rejected_mag, rejected_dyn=m.rejected_dyn,
        flags=m.flags, mode_changes=m.mode_changes, resets=m.resets, cmd_accepted=m.cmd_accepted,
        cmd_rejected_unsigned=m.cmd_rejected_unsigned, cmd_rejected_badsig=m.cmd_rejected_badsig,
        cmd_invalid=getattr(m, "cmd_invalid", 0), gyro_faults=getattr(m, "gyro_faults", 0),
        gyro_spikes=getattr(m, "gyro_spikes", 0), gyro_bias_jumps=getattr(m, "gyro_bias_jumps", 0),
        gyro_lost=getattr(m, "gyro_lost", 0),
        noise_scale=tuple(float(x) for x in getattr(m, "noise_scale", (1.0, 1.0, 1.0))),
        q_dy_scale=float(getattr(m, "q_dy_scale", 1.0)),
        rrw_scale=float(getattr(m, "rrw_scale", 1.0)))


def _decode_sensor_status(m) -> SensorStatus:
    return SensorStatus(
        kind=SENSOR_KINDS[m.sensor_kind], sensor_id=m.sensor_id, t_s=_t(m),
        health=HEALTH_NAMES.get(m.health, "unknown"), age_s=float(m.age), samples=m.samples,
        invalid=m.invalid, rejected=m.rejected, late=m.late, out_of_order=m.out_of_order,
        seq_gaps=m.seq_gaps, silent_events=m.silent_events,
        driver_errors=getattr(m, "driver_errors", 0))


def _decode_loop_status(m) -> LoopStatus:
    return LoopStatus(
        t_s=_t(m), time_slip_s=float(m.time_slip), speed=float(m.speed), cpu_load=float(m.cpu_load),
        latency_max_s=float(m.latency_max), steps=m.steps, missed_samples=m.missed_samples,
        late=m.late, out_of_order=m.out_of_order, overruns=m.overruns, log_bytes=m.log_bytes,
        log_errors=m.log_errors, log_files=m.log_files, tx_dropped=getattr(m, "tx_dropped", 0))


def _decode_sys_status(m) -> SysStatus:
    load = m.load / 1000.0
    return SysStatus(m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                     m.onboard_control_sensors_health, load, m.drop_rate_comm / 10000.0,
                     m.errors_comm)


def _decode_estimator_status(m) -> EstimatorStatus:
    return EstimatorStatus(_t(m), m.flags, float(m.mag_ratio), float(getattr(m, SUN_RATIO_FIELD)))


def _decode_command(m) -> Command | None:
    kind = COMMAND_KINDS.get(m.command)
    if kind is None:
        return None
    value: float | str | None = None
    if kind == "set_q_dy":
        value = float(m.param1)
    elif kind == "force_mode":
        value = MODE_REQUEST_NAMES.get(int(m.param1)) if math.isfinite(m.param1) else None
    signed = bool(m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
    return Command(kind, value, m.command, m.get_srcSystem(), m.get_srcComponent(), signed)


def _param_id(m) -> str:
    """The 16-character ``param_id`` as text (pymavlink gives str or bytes, NUL-padded)."""
    v = m.param_id
    if isinstance(v, (bytes, bytearray)):
        v = v.decode("ascii", "replace")
    return v.split("\0", 1)[0]


def _decode_param(m) -> ParamRequest:
    t = m.get_type()
    signed = bool(m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
    src = (m.get_srcSystem(), m.get_srcComponent())
    if t == "PARAM_REQUEST_LIST":
        return ParamRequest("list", src_system=src[0], src_component=src[1], signed=signed)
    if t == "PARAM_REQUEST_READ":
        return ParamRequest("read", _param_id(m), int(m.param_index), src_system=src[0],
                            src_component=src[1], signed=signed)
    return ParamRequest("set", _param_id(m), -1, float(m.param_value), int(m.param_type),
                        src[0], src[1], signed)


_DECODERS = {
    "ADS_ESTIMATE": _decode_estimate,
    "ADS_COVARIANCE": _decode_covariance,
    "ADS_VECTORS": _decode_vectors,
    "ADS_FILTER_STATUS": _decode_filter_status,
    "ADS_SENSOR_STATUS": _decode_sensor_status,
    "ADS_LOOP_STATUS": _decode_loop_status,
    "SYS_STATUS": _decode_sys_status,
    "ESTIMATOR_STATUS": _decode_estimator_status,
    "COMMAND_LONG": _decode_command,
    "PARAM_REQUEST_LIST": _decode_param,
    "PARAM_REQUEST_READ": _decode_param,
    "PARAM_SET": _decode_param,
}


#: messages the ground sends to the spacecraft: the flight link decodes them; a ground that sees
#: one (another station's uplink relayed to it) records it and shows nothing
UPLINK_MESSAGES = frozenset({"COMMAND_LONG", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})


def decode(msg):
    """A received message -> the codec's dataclass, or ``None`` if this codec does not interpret it.

    A COMMAND_LONG with an id outside the dialect's commands also gives ``None``; a sensor status
    with an unknown ``sensor_kind`` raises KeyError (a newer dialect: regenerate).
    """
    fn = _DECODERS.get(msg.get_type())
    return fn(msg) if fn is not None else None


def to_dict(obj) -> dict:
    """Plain dict of a decoded dataclass: numpy arrays -> lists, enums -> their value."""
    out = {}
    for f in fields(obj):
        k, v = f.name, getattr(obj, f.name)
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, SensorKind):
            v = v.value
        out[k] = v
    if isinstance(obj, CovarianceMsg):
        out["n_states"] = obj.n_states
    return out


def estimate_from_messages(est: EstimateMsg, cov: CovarianceMsg | None) -> Estimate:
    """An :class:`ads.samples.Estimate` from decoded ADS_ESTIMATE (+ ADS_COVARIANCE, same time).

    Without the covariance (or with one from another time) ``P`` is diagonal with the attitude
    block from ``sigma_att`` and NaN elsewhere.
    """
    if cov is not None and abs(cov.t_s - est.t_s) < 0.5e-6:
        P = cov.P
    else:
        n = 6 if np.all(np.isnan(est.domega_B)) else 9
        P = np.full((n, n), np.nan)
        P[:3, :3] = np.diag(est.sigma_att ** 2)
    return Estimate(t_s=est.t_s, q_ib=est.q_ib, omega_B=est.omega_B, bias_B=est.bias_B,
                    domega_B=est.domega_B, P=P, mode=est.mode, nis=est.nis, nis_dof=est.nis_dof,
                    rejected=est.rejected, fused=est.fused)
