"""Simulation scenarios: frozen dataclasses with named overrides.

Scenarios
---------
``paper-1000s``
    The paper's section 4.1 run: 1000 s, the sun sensor unusable after 300 s (no output, the
    ``eclipse`` column 1 from then on; there is no geometric eclipse before), disturbance only
    the magnetic sinusoid at 1.85e-4 Hz of amplitude ``tau_Nm`` (default 5e-7 N m). Gyro 10 Hz,
    magnetometer and sun sensors 1 Hz (issue 3: "gyro at 10 Hz, vectors at 1 Hz or faster").
    Sun heads on all six faces: before 300 s the sun is always measured, so the sweep isolates
    the sun loss as the paper does. Field: tilted dipole (identical for truth and reference in
    this scenario; it keeps 100-run batches fast and needs no pandas).
``orbit``
    One orbit of Table 1's orbit (5493 s): real conical eclipse geometry, the grade's sun heads
    (five faces, blind zone around -X), IGRF, the four physical disturbance torques. Nominal
    rates: gyro 20 Hz, magnetometer and sun 10 Hz.
``pass``
    For the flight demo: ``duration_s`` (default 900 s) starting ``lead_s`` (120 s) before the
    first eclipse entry after ``epoch``; otherwise as ``orbit``. The epoch is shifted to the start
    by :meth:`Scenario.resolve` and the shift recorded in the log header.
``stress``
    The ``pass`` with every sensor fault of :data:`ads.sim.stress.STRESS` written into its
    measurements at a stated time (sun dropout, a wrong sun vector flagged valid, magnetometer
    dropout, NaN and spike, gyro NaN, a stuck axis, a spike, a bias jump, a whole-gyro loss).

Orbit and epoch
---------------
Table 1 gives the semi-major axis, the inclination and e = 0 but no node or date. We take the
epoch 2025-03-20 12:00 UTC (the equinox: sun near the vernal equinox direction) and RAAN = 0,
so the orbit plane contains the sun line (beta ~ 0, the longest eclipse of this orbit, 39 % of
the orbit): the hardest case for the eclipse filters, which is what the paper studies.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field, fields, replace

from ads.config import GRADES, ORBIT_TABLE1, OrbitSpec
from ads.models.environment import ECLIPSE_MODELS, FIELD_MODELS, format_orbit

__all__ = ["Scenario", "SCENARIOS", "get_scenario", "EPOCH_DEFAULT", "DISTURBANCES", "SUN_FACES_ALL"]

EPOCH_DEFAULT = _dt.datetime(2025, 3, 20, 12, 0, 0, tzinfo=_dt.timezone.utc)
DISTURBANCES = ("sinusoid", "physical", "none")
SUN_FACES_ALL = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def _utc(epoch: _dt.datetime) -> _dt.datetime:
    """An aware UTC datetime; a naive one is taken as UTC (as the environment models do)."""
    if epoch.tzinfo is None:
        return epoch.replace(tzinfo=_dt.timezone.utc)
    return epoch.astimezone(_dt.timezone.utc)


@dataclass(frozen=True)
class Scenario:
    """One simulation set-up. Override fields with :meth:`with_` (``None`` values are ignored).

    Fields (SI unless the name says otherwise): see the module docstring for the named ones.
    ``omega0_deg_s`` is the initial true rate magnitude (direction random per run): 2 deg/s, what
    a B-dot detumbling typically leaves a CubeSat with. The initial attitude is uniformly random
    per run. ``max_step_s`` bounds the RK4 step (the base step 1/gyro_hz is split evenly).
    ``control_Nm`` is a known constant control torque (body), written to the log's tau columns
    when non-zero. ``sun_faces`` is ``"grade"`` (the sensor grade's faces) or ``"all"``.
    """

    name: str
    duration_s: float
    gyro_hz: float = 20.0
    mag_hz: float = 10.0
    sun_hz: float = 10.0
    grade: str = "default"
    disturbance: str = "physical"
    tau_Nm: float = 5e-7
    dist_freq_hz: float = 1.85e-4
    sun_lost_after_s: float | None = None
    field: str = "igrf"
    eclipse_model: str = "conical"
    epoch: _dt.datetime = EPOCH_DEFAULT
    orbit: OrbitSpec = ORBIT_TABLE1
    tle: tuple | None = None
    sun_faces: str = "grade"
    omega0_deg_s: float = 2.0
    max_step_s: float = 0.05
    control_Nm: tuple = (0.0, 0.0, 0.0)
    start: str = "epoch"          # "epoch" or "before-eclipse"
    lead_s: float = 120.0
    epoch_shift_s: float = 0.0    # set by resolve() for start="before-eclipse"
    faults: str = "none"          # sensor faults written into the measurements (ads.sim.stress)
    dipole_A_m2: float = 1e-2     # residual dipole strength of the physical torques (Table 2's D)

    def with_(self, **overrides) -> "Scenario":
        """A copy with the given fields replaced; unknown names raise, ``None`` keeps the value."""
        names = {f.name for f in fields(self)}
        unknown = set(overrides) - names
        if unknown:
            raise ValueError(f"unknown scenario field(s) {sorted(unknown)}")
        kw = {k: v for k, v in overrides.items() if v is not None}
        return replace(self, **kw)

    def validate(self) -> None:
        if self.duration_s <= 0:
            raise ValueError(f"scenario {self.name}: duration_s must be > 0")
        if self.grade not in GRADES:
            raise ValueError(f"unknown sensor grade {self.grade!r}; known: {', '.join(GRADES)}")
        if self.disturbance not in DISTURBANCES:
            raise ValueError(f"unknown disturbance {self.disturbance!r}; known: {DISTURBANCES}")
        if self.field not in FIELD_MODELS:
            raise ValueError(f"unknown field model {self.field!r}; known: {FIELD_MODELS}")
        if self.eclipse_model not in ECLIPSE_MODELS:
            raise ValueError(f"unknown eclipse model {self.eclipse_model!r}; known: {ECLIPSE_MODELS}")
        if self.sun_faces not in ("grade", "all"):
            raise ValueError("sun_faces must be 'grade' or 'all'")
        for nm in ("mag_hz", "sun_hz"):
            ratio = self.gyro_hz / getattr(self, nm)
            if getattr(self, nm) <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ValueError(f"scenario {self.name}: gyro_hz ({self.gyro_hz}) must be an integer "
                                 f"multiple of {nm} ({getattr(self, nm)}): the base time grid is "
                                 f"the gyro's")
        if self.max_step_s <= 0:
            raise ValueError("max_step_s must be > 0")
        if not (0.0 <= self.dipole_A_m2 < 10.0):
            raise ValueError(f"dipole_A_m2 = {self.dipole_A_m2!r} out of range [0, 10) A m^2")
        from ads.sim.stress import SCHEDULES

        if self.faults not in SCHEDULES:
            raise ValueError(f"unknown fault schedule {self.faults!r}; known: {sorted(SCHEDULES)}")

    def resolve(self) -> "Scenario":
        """Validate and fix derived values (UTC epoch, the eclipse-relative start of ``pass``)."""
        self.validate()
        if self.epoch.tzinfo is None or self.epoch.utcoffset() != _dt.timedelta(0):
            return replace(self, epoch=_utc(self.epoch)).resolve()
        if self.start == "before-eclipse" and self.epoch_shift_s == 0.0:
            from ads.models.environment import Environment
            import numpy as np

            env = Environment(self.epoch, self.tle or self.orbit, field="dipole",
                              eclipse=self.eclipse_model if self.eclipse_model != "none" else "conical")
            period = getattr(env.orbit, "period_s", 6000.0)
            t = np.arange(0.0, 2.2 * period, 1.0)
            ecl = env.at(t).eclipse
            entries = np.flatnonzero(~ecl[:-1] & ecl[1:]) + 1
            if entries.size == 0:
                raise ValueError(f"scenario {self.name}: no eclipse entry within two orbits")
            entry = float(t[entries[0]])
            shift = entry - self.lead_s
            if shift < 0:
                shift += period
            # The Keplerian elements are those of mission t = 0: move them along with the epoch
            # (a TLE is absolute in time and needs nothing).
            orbit = self.orbit if self.tle else env.orbit.advanced(shift)
            return replace(self, epoch=self.epoch + _dt.timedelta(seconds=shift), orbit=orbit,
                           epoch_shift_s=shift)
        return self

    def meta(self, seed=None) -> dict:
        """The resolved configuration as ``key -> str`` for a log header."""
        m = {
            "scenario": self.name,
            "epoch": _utc(self.epoch).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
        }
        if self.tle:
            m["orbit"] = "tle"
            m["tle1"], m["tle2"] = self.tle
        else:
            m["orbit"] = format_orbit(self.orbit)
        if seed is not None:
            m["seed"] = str(seed)
        m.update({
            "grade": self.grade,
            "duration_s": f"{self.duration_s:g}",
            "rates_hz": f"gyro={self.gyro_hz:g} mag={self.mag_hz:g} sun={self.sun_hz:g}",
            "disturbance": self.disturbance,
            "tau_Nm": f"{self.tau_Nm:g}",
            "dist_freq_hz": f"{self.dist_freq_hz:g}",
            "sun_lost_after_s": "none" if self.sun_lost_after_s is None else f"{self.sun_lost_after_s:g}",
            "field": self.field,
            "eclipse_model": self.eclipse_model,
            "sun_faces": self.sun_faces,
            "omega0_deg_s": f"{self.omega0_deg_s:g}",
            "max_step_s": f"{self.max_step_s:g}",
            "control_Nm": " ".join(f"{c:g}" for c in self.control_Nm),
        })
        if self.disturbance == "physical":
            m["dipole_A_m2"] = f"{self.dipole_A_m2:g}"
        if self.faults != "none":
            m["faults"] = self.faults
        if self.epoch_shift_s:
            m["epoch_shift_s"] = f"{self.epoch_shift_s:.3f}"
        return m

    @property
    def orbital_period_s(self) -> float:
        return 2 * math.pi * math.sqrt(self.orbit.a_m ** 3 / 3.986004418e14)


_PERIOD_TABLE1 = 2 * math.pi * math.sqrt(ORBIT_TABLE1.a_m ** 3 / 3.986004418e14)

SCENARIOS: dict[str, Scenario] = {
    "paper-1000s": Scenario(
        name="paper-1000s", duration_s=1000.0, gyro_hz=10.0, mag_hz=1.0, sun_hz=1.0,
        disturbance="sinusoid", tau_Nm=5e-7, sun_lost_after_s=300.0, field="tilted-dipole",
        eclipse_model="none", sun_faces="all"),
    "orbit": Scenario(name="orbit", duration_s=round(_PERIOD_TABLE1, 1)),
    "pass": Scenario(name="pass", duration_s=900.0, start="before-eclipse"),
    # the pass with every sensor fault of ads.sim.stress.STRESS at its stated time
    "stress": Scenario(name="stress", duration_s=900.0, start="before-eclipse", faults="stress"),
}


def get_scenario(name: str, **overrides) -> Scenario:
    """The named scenario with overrides (``None`` values ignored), validated and resolved."""
    try:
        s = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
    return s.with_(**overrides).resolve()
