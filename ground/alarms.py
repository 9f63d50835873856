"""Limits and alarms from a TOML table, evaluated on packet time so replay raises the same alarms.

A rule watches one *signal* (a named number derived from telemetry, see :func:`signals_from`, or
from the link statistics, see :func:`link_signals`) and raises when it is beyond a limit for at
least ``for_s`` seconds, and clears when it is back past ``clear`` (hysteresis; default the
limit). Time is the packet's: the onboard time for telemetry signals, the receive time (the
``.tlog`` timestamp in replay) for link signals; no clock is read, so the same packets give the
same events live and in replay. A NaN value ("not available") leaves the alarm as it was.

Configuration (``ground/alarms.toml`` is the example shipped with the project)::

    [[alarm]]
    name = "attitude_3sigma"                  # unique
    signal = "estimate.sigma3_att_deg_max"    # a signal name; fnmatch patterns allowed:
    above = 10.0                              #   "sensor.*.age_s" makes one alarm per sensor
    # below = ...                             # exactly one of above / below
    for_s = 0.0                               # s the limit must be exceeded before raising
    clear = 9.0                               # optional hysteresis value
    severity = "warning"                      # "warning" or "critical"
    text = "attitude 3-sigma above 10 deg"    # optional description

A malformed table (unknown key, missing limit, duplicate name) raises ``ValueError`` naming the
file and the rule.

Signals (units in the names):

* ``estimate.sigma3_att_deg_max``: largest 3-sigma attitude error over the body axes, deg
* ``estimate.nis``, ``estimate.nis_over_upper``: NIS and NIS / its 97.5 % chi-square bound
* ``estimate.rejected``: measurements gated out in that step
* ``filter.sun_valid`` (0/1), ``filter.resets``, ``filter.cmd_rejected``
* ``sensor.<kind><id>.age_s``, ``sensor.<kind><id>.silent`` (0/1)
* ``loop.time_slip_s``, ``loop.cpu_load``, ``loop.latency_max_s``, ``loop.missed_samples``
* ``estimator.mag_ratio``, ``estimator.sun_ratio``: ESTIMATOR_STATUS innovation test ratios
  (above 1: that sensor's last sample was gated out); ``estimator.attitude_good`` (0/1). No
  rule in the shipped table: ``nis_bound`` and ``sensor.*.silent`` cover the same faults.
  SYS_STATUS gives no signal: it has no time of its own, and its health bits repeat what
  ``sensor.*.silent`` says with the sensor's time
* ``link.loss_pct``, ``link.rate_hz``, ``link.crc_errors``, ``link.forged``, ``link.unsigned``,
  ``link.refused`` (messages refused by the range checks, cumulative)
* ``record.failed`` (0/1): the ``.tlog`` could not be written and recording has stopped
* ``tuning.<sensor>.nis_over_band``, ``tuning.<sensor>.nis_under_band``: one value per complete
  window of that sensor's NIS (:class:`TuningSignals`): the window's mean NIS over the upper
  edge of its chi-square band, and the lower edge over the mean; either above 1 says the tuning
  does not fit the data (overconfident, underconfident). ``<sensor>`` is ``sun``, ``mag`` or
  ``gyro`` (:func:`estimate_sensor`).
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import numpy as np

from ads.tuning_check import DOF, WINDOW, NisWindows, WindowFit
from ground.decode import nis_bounds, sensor_name, sigma

SEVERITY_LEVEL = {"warning": "WARN", "critical": "ERROR"}
_KEYS = {"name", "signal", "above", "below", "for_s", "clear", "severity", "text"}


@dataclass(frozen=True)
class AlarmRule:
    """One limit. ``above`` xor ``below`` (the limit); ``clear`` defaults to the limit."""

    name: str
    signal: str
    above: float | None = None
    below: float | None = None
    for_s: float = 0.0
    clear: float | None = None
    severity: str = "warning"
    text: str = ""

    def violated(self, v: float) -> bool:
        return v > self.above if self.above is not None else v < self.below

    def cleared(self, v: float) -> bool:
        if self.above is not None:
            return v <= (self.clear if self.clear is not None else self.above)
        return v >= (self.clear if self.clear is not None else self.below)

    @property
    def limit(self) -> float:
        return self.above if self.above is not None else self.below


@dataclass(frozen=True)
class AlarmEvent:
    """An alarm raised (``kind == "raise"``) or cleared at packet time."""

    rule: str
    signal: str
    kind: str
    value: float
    limit: float
    level: str
    recv_time_s: float
    onboard_s: float | None
    text: str


def load_rules(path: str | Path) -> list[AlarmRule]:
    """Rules from a TOML file (module docstring); raises ValueError naming file and rule."""
    path = Path(path)
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    extra = set(doc) - {"alarm"}
    if extra:
        raise ValueError(f"{path}: unknown top-level key(s) {sorted(extra)}; expected [[alarm]] tables")
    return rules_from_dicts(doc.get("alarm", []), source=str(path))


def rules_from_dicts(items, source: str = "<alarms>") -> list[AlarmRule]:
    rules: list[AlarmRule] = []
    names: set[str] = set()
    for i, item in enumerate(items):
        where = f"{source}: alarm #{i + 1} ({item.get('name', '?')!r})"
        unknown = set(item) - _KEYS
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed {sorted(_KEYS)}")
        for k in ("name", "signal"):
            if not isinstance(item.get(k), str) or not item[k]:
                raise ValueError(f"{where}: {k!r} (a non-empty string) is required")
        if ("above" in item) == ("below" in item):
            raise ValueError(f"{where}: give exactly one of 'above' or 'below'")
        sev = item.get("severity", "warning")
        if sev not in SEVERITY_LEVEL:
            raise ValueError(f"{where}: severity {sev!r} is not one of {sorted(SEVERITY_LEVEL)}")
        if item["name"] in names:
            raise ValueError(f"{where}: duplicate alarm name")
        names.add(item["name"])
        try:
            rule = AlarmRule(
                name=item["name"], signal=item["signal"],
                above=float(item["above"]) if "above" in item else None,
                below=float(item["below"]) if "below" in item else None,
                for_s=float(item.get("for_s", 0.0)),
                clear=float(item["clear"]) if "clear" in item else None,
                severity=sev, text=str(item.get("text", "")),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        if rule.for_s < 0:
            raise ValueError(f"{where}: for_s must be >= 0")
        rules.append(rule)
    return rules


def signals_from(msg_type: str, d) -> dict[str, float]:
    """Alarm signals from one decoded message (:func:`ground.decode.decode`)."""
    if msg_type == "ADS_ESTIMATE":
        hi = nis_bounds(d.nis_dof)[1]
        return {"estimate.sigma3_att_deg_max": math.degrees(3.0 * float(np.max(d.sigma_att))),
                "estimate.nis": d.nis, "estimate.rejected": float(d.rejected),
                "estimate.nis_over_upper": d.nis / hi if math.isfinite(d.nis) else math.nan}
    if msg_type == "ATTITUDE_QUATERNION_COV" and d.P_att is not None:
        return {"estimate.sigma3_att_deg_max": math.degrees(3.0 * float(np.max(sigma(d.P_att))))}
    if msg_type == "ADS_FILTER_STATUS":
        return {"filter.sun_valid": float(d.flags & 1), "filter.resets": float(d.resets),
                "filter.cmd_rejected": float(d.cmd_rejected_unsigned + d.cmd_rejected_badsig)}
    if msg_type == "ADS_SENSOR_STATUS":
        s = sensor_name(d)
        return {f"sensor.{s}.age_s": d.age_s, f"sensor.{s}.silent": float(d.health == "silent")}
    if msg_type == "ESTIMATOR_STATUS":
        return {"estimator.mag_ratio": d.mag_ratio, "estimator.sun_ratio": d.sun_ratio,
                "estimator.attitude_good": float(d.attitude_good)}
    if msg_type == "ADS_LOOP_STATUS":
        return {"loop.time_slip_s": d.time_slip_s, "loop.cpu_load": d.cpu_load,
                "loop.latency_max_s": d.latency_max_s, "loop.missed_samples": float(d.missed_samples)}
    return {}


def link_signals(snap) -> dict[str, float]:
    """Alarm signals from a :class:`ground.linkstats.LinkSnapshot`."""
    return {"link.loss_pct": snap.loss_pct, "link.rate_hz": snap.rate_hz,
            "link.crc_errors": float(snap.crc_errors), "link.forged": float(snap.forged),
            "link.unsigned": float(snap.unsigned), "link.refused": float(snap.refused)}


def estimate_sensor(nis_dof: int, mode: str) -> str:
    """The sensor an ADS_ESTIMATE's NIS is most likely from (the message does not say).

    The NIS is of the last measurement fused in the step, in the one order of every caller
    (gyro, magnetometer, sun; ``ads.tuning_check``): 3 dof is the gyro-minus-dynamics update
    (eq. 7); 2 dof is the magnetometer in eclipse and the sun sensor in sun mode (at a step with
    a field but no sun sample it is the magnetometer's: then a ``sun`` window mixes the two,
    which a consistent filter passes all the same). Any other dof: ``dof<k>``.
    """
    if nis_dof == DOF["gyro"]:
        return "gyro"
    if nis_dof == DOF["sun"]:
        return "mag" if mode == "eclipse" else "sun"
    return f"dof{nis_dof}"


class TuningSignals:
    """The tuning check of ``ads estimate`` (``ads.tuning_check``) over the telemetry stream.

    Each clean NIS of ``ADS_ESTIMATE`` (finite, nothing gated out that step, filter past init)
    goes into the window of its sensor (:func:`estimate_sensor`); each complete window of
    ``window`` values gives a :class:`ads.tuning_check.WindowFit` and the two alarm signals
    ``tuning.<sensor>.nis_over_band`` / ``nis_under_band`` (module docstring). The same window
    length, band and verdict as ``ads estimate``'s, from the same code. Between windows there
    are no such signals, so an alarm raised by one window stays until a window fits again.
    """

    def __init__(self, window: int = WINDOW):
        self.windows = NisWindows(window)
        self.last: dict[str, WindowFit] = {}

    def update(self, msg_type: str, d, t_s: float | None) -> WindowFit | None:
        """Feed one decoded message; the fit of a window it completes, else None."""
        if msg_type != "ADS_ESTIMATE" or t_s is None:
            return None
        if not math.isfinite(d.nis) or d.rejected or d.mode == "init" or d.nis_dof < 1:
            return None
        fit = self.windows.add(estimate_sensor(d.nis_dof, d.mode), d.nis_dof, d.nis, t_s)
        if fit is not None:
            self.last[fit.sensor] = fit
        return fit

    @staticmethod
    def signals(fit: WindowFit) -> dict[str, float]:
        return {f"tuning.{fit.sensor}.nis_over_band": fit.over_band,
                f"tuning.{fit.sensor}.nis_under_band": fit.under_band}


@dataclass
class _State:
    active: bool = False
    since: float | None = None    # packet time the limit was first exceeded


@dataclass
class AlarmTable:
    """Evaluate :class:`AlarmRule` s on signals; keeps per-(rule, signal) state and counters."""

    rules: list[AlarmRule]
    raised: dict = field(default_factory=dict)          # rule name -> times raised
    _state: dict = field(default_factory=dict)          # (rule, signal) -> _State
    _match: dict = field(default_factory=dict)          # signal -> [rules]

    @classmethod
    def from_file(cls, path: str | Path) -> "AlarmTable":
        return cls(load_rules(path))

    @property
    def active(self) -> int:
        return sum(s.active for s in self._state.values())

    def active_alarms(self) -> list[tuple[str, str]]:
        return sorted(k for k, s in self._state.items() if s.active)

    def _rules_for(self, signal: str) -> list[AlarmRule]:
        r = self._match.get(signal)
        if r is None:
            r = self._match[signal] = [x for x in self.rules if fnmatch.fnmatchcase(signal, x.signal)]
        return r

    def evaluate(self, signals: dict[str, float], t_s: float, recv_time_s: float,
                 onboard_s: float | None = None) -> list[AlarmEvent]:
        """Update with signals sampled at packet time ``t_s``; return raise/clear events.

        ``t_s`` is the time persistence is measured on (onboard time for telemetry, receive
        time for link statistics); ``recv_time_s``/``onboard_s`` are stamped on the events.
        """
        events: list[AlarmEvent] = []
        for sig, v in signals.items():
            if v is None or not math.isfinite(v):
                continue
            for rule in self._rules_for(sig):
                st = self._state.setdefault((rule.name, sig), _State())
                if not st.active:
                    if rule.violated(v):
                        if st.since is None or t_s < st.since:   # (a restart sets time back)
                            st.since = t_s
                        if t_s - st.since >= rule.for_s:
                            st.active = True
                            self.raised[rule.name] = self.raised.get(rule.name, 0) + 1
                            events.append(self._event(rule, sig, "raise", v, recv_time_s, onboard_s))
                    else:
                        st.since = None
                elif rule.cleared(v):
                    st.active = False
                    st.since = None
                    events.append(self._event(rule, sig, "clear", v, recv_time_s, onboard_s))
        return events

    @staticmethod
    def _event(rule: AlarmRule, sig: str, kind: str, v: float, recv_s: float, on_s) -> AlarmEvent:
        cmp = ">" if rule.above is not None else "<"
        desc = f" ({rule.text})" if rule.text else ""
        if kind == "raise":
            text = f"ALARM {rule.name}: {sig} = {v:.4g} {cmp} {rule.limit:g}{desc}"
            level = SEVERITY_LEVEL[rule.severity]
        else:
            text = f"clear {rule.name}: {sig} = {v:.4g}"
            level = "INFO"
        return AlarmEvent(rule.name, sig, kind, float(v), rule.limit, level, recv_s, on_s, text)
