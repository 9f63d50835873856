"""Environment models: orbit, sun, geomagnetic field and eclipse, vectorised over time.

Every function takes mission time ``t_s`` (s from a UTC ``epoch``) as a scalar or an ``(N,)``
array and returns ``(3,)`` or ``(N, 3)`` alike (Skyfield's habit). Units SI: m, m/s, T.

The inertial frame ("ECI" everywhere in this project)
------------------------------------------------------
The models below all live in one quasi-inertial frame: the true equator and equinox *of date*,
which is what SGP4 outputs (TEME, treated here as ECI: TEME and true-of-date differ by the
equation of the equinoxes, < 0.005 deg), what the low-precision solar almanac gives, and what GMST
rotates into the Earth-fixed frame. It differs from J2000/GCRF by precession (about 0.014 deg per
year from 2000, ~0.35 deg in 2025), which is irrelevant to the attitude filters as long as the
references (sun, field) and the truth attitude share the frame, which they do. The Keplerian
orbit's elements are taken in this same frame.

Accuracy of each model
----------------------
* Keplerian two-body orbit: exact for the two-body problem (Newton on Kepler's equation to
  1e-13 rad); no J2 (the real orbit's node drifts ~1 deg/day, irrelevant over one orbit).
* TLE: SGP4 through the maintained ``sgp4`` package (Vallado's code): ~1 km at epoch.
* Sun: the Astronomical Almanac's low-precision formula (section C, "Low precision formulas for
  the Sun"): 0.01 deg in direction between 1950 and 2050; distance to 1e-4 AU.
* Earth rotation: GMST (IAU 1982, Vallado eq. 3-47) with UT1 = UTC (|UT1 - UTC| < 0.9 s, i.e.
  < 0.004 deg of Earth rotation); no polar motion (< 0.5 arcsec) and no nutation in longitude
  (the equation of the equinoxes, < 0.005 deg): together far below the 50 nT magnetometer noise.
* Field: IGRF-14 (degree 13) through the maintained ``ppigrf`` package, evaluated in geocentric
  spherical coordinates (``ppigrf.igrf_gc``: no geodetic conversion needed), with the
  coefficients of the epoch's date (secular variation over a day is ~0.01 %). The IGRF is
  evaluated on a 1 s grid and interpolated linearly: the interpolation error is below 0.1 nT
  in LEO (field curvature along the orbit), the model itself is ~100 nT from the real field.
* Tilted dipole: IGRF-14's degree-1 terms (2025.0 and 2030.0 coefficients, linear in time,
  extrapolated outside: ~50 nT off by 2000);
  it differs from the full IGRF by up to ~10 uT in LEO (the non-dipole field), so use it for
  speed and tests, not to score a filter against IGRF truth. ``"dipole"`` is the paper's
  aligned dipole with M = 7.96e15 T m^3 (Table 2).
* Eclipse: cylindrical (umbra only, sharp) or conical (umbra and penumbra, the visible fraction
  of the solar disk from the overlap of two discs, Montenbruck & Gill sec. 3.4); the spacecraft
  is flagged in eclipse when less than half the disk is visible (a LEO penumbra lasts ~10 s).

The onboard reference API (used by ``ads estimate`` and the flight loop)
--------------------------------------------------------------------------
::

    ref = OnboardReference(epoch_utc, orbit=ORBIT_TABLE1, field="igrf")   # or orbit=(line1, line2)
    sun_I, mag_I, eclipse = ref.at(t_s)      # t_s scalar -> (3,), (3,), bool
                                             # t_s (N,)   -> (N, 3), (N, 3), (N,) bool

``sun_I`` is the unit sun vector (ECI), ``mag_I`` the field (T, ECI), ``eclipse`` the geometric
shadow flag of the chosen eclipse model. ``t_s`` is mission time from ``epoch_utc`` (an aware
UTC ``datetime``, or a naive one taken as UTC). The object is pure (no clock, no file): it keeps
only a small cache of IGRF grid blocks. :class:`Environment` is the same with the orbit state and
the lit fraction too (the truth simulator uses it).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from ads.config import MU_EARTH, R_EARTH, OrbitSpec

__all__ = [
    "AU_M",
    "R_SUN_M",
    "M_EARTH_DIPOLE_T_M3",
    "julian_date",
    "KeplerOrbit",
    "TLEOrbit",
    "make_orbit",
    "gmst_rad",
    "eci_to_ecef",
    "ecef_to_eci",
    "sun_position",
    "sun_direction",
    "dipole_field",
    "tilted_dipole_field",
    "igrf_field",
    "igrf_field_ecef",
    "field_model",
    "eclipse_cylindrical",
    "lit_fraction_conical",
    "Environment",
    "EnvState",
    "OnboardReference",
    "parse_epoch",
    "parse_orbit",
    "format_orbit",
    "FIELD_MODELS",
    "ECLIPSE_MODELS",
]

AU_M = 149_597_870_700.0          # IAU 2012 astronomical unit, m
R_SUN_M = 695_700e3               # IAU 2015 nominal solar radius, m
M_EARTH_DIPOLE_T_M3 = 7.96e15     # paper Table 2 (Wertz's Earth dipole strength)
ECLIPSE_LIT_THRESHOLD = 0.5       # flagged in eclipse below half the solar disk (module doc)

# IGRF-14 degree-1 Gauss coefficients (nT) at 2025.0 and 2030.0 (the file shipped with ppigrf,
# doi:10.5281/zenodo.14012302): g10, g11, h11.
_IGRF_DIPOLE = {2025.0: (-29350.0, -1410.3, 4545.5), 2030.0: (-29287.0, -1360.3, 4438.0)}
_IGRF_REF_RADIUS_M = 6371.2e3


# --- time --------------------------------------------------------------------------------------
def _as_utc(epoch: _dt.datetime) -> _dt.datetime:
    if epoch.tzinfo is None:
        return epoch.replace(tzinfo=_dt.timezone.utc)
    return epoch.astimezone(_dt.timezone.utc)


def julian_date(epoch: _dt.datetime, t_s=0.0) -> tuple[float, np.ndarray]:
    """Julian date (UTC) of ``epoch + t_s`` as ``(jd_whole, fraction)`` for precision.

    ``jd_whole`` is the epoch's JD at the preceding 0h UT (ends in .5); ``fraction`` (days,
    shape of ``t_s``) is added to it.
    """
    e = _as_utc(epoch)
    midnight = e.replace(hour=0, minute=0, second=0, microsecond=0)
    jd0 = 2440587.5 + (midnight - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)).days
    day_s = (e - midnight).total_seconds()
    return jd0, (day_s + np.asarray(t_s, dtype=float)) / 86400.0


def _decimal_year(epoch: _dt.datetime) -> float:
    e = _as_utc(epoch)
    start = _dt.datetime(e.year, 1, 1, tzinfo=_dt.timezone.utc)
    end = _dt.datetime(e.year + 1, 1, 1, tzinfo=_dt.timezone.utc)
    return e.year + (e - start).total_seconds() / (end - start).total_seconds()


# --- orbits ------------------------------------------------------------------------------------
class KeplerOrbit:
    """Two-body Keplerian orbit from :class:`ads.config.OrbitSpec` (elements at mission t = 0).

    ``rv(t_s) -> (r_I, v_I)`` in m and m/s, shapes ``(3,)`` or ``(N, 3)``.
    """

    def __init__(self, spec: OrbitSpec, mu: float = MU_EARTH):
        if not (0.0 <= spec.e < 1.0) or spec.a_m <= 0.0:
            raise ValueError(f"KeplerOrbit: need 0 <= e < 1 and a > 0, got e={spec.e}, a={spec.a_m}")
        self.spec = spec
        self.mu = mu
        self.n_rad_s = math.sqrt(mu / spec.a_m ** 3)
        e = spec.e
        E0 = 2.0 * math.atan(math.sqrt((1 - e) / (1 + e)) * math.tan(spec.nu0_rad / 2.0))
        self.M0 = E0 - e * math.sin(E0)
        cO, sO = math.cos(spec.raan_rad), math.sin(spec.raan_rad)
        ci, si = math.cos(spec.inc_rad), math.sin(spec.inc_rad)
        cw, sw = math.cos(spec.argp_rad), math.sin(spec.argp_rad)
        # Perifocal -> ECI: R3(-raan) R1(-inc) R3(-argp); columns P and Q.
        self._P = np.array([cO * cw - sO * sw * ci, sO * cw + cO * sw * ci, sw * si])
        self._Q = np.array([-cO * sw - sO * cw * ci, -sO * sw + cO * cw * ci, cw * si])

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.n_rad_s

    def advanced(self, dt_s: float) -> OrbitSpec:
        """The same orbit with its elements at mission time ``dt_s`` (two-body: only nu moves)."""
        e = self.spec.e
        M = self.M0 + self.n_rad_s * dt_s
        E = M
        for _ in range(50):
            dE = (E - e * math.sin(E) - M) / (1.0 - e * math.cos(E))
            E -= dE
            if abs(dE) < 1e-14:
                break
        nu = 2.0 * math.atan2(math.sqrt(1 + e) * math.sin(E / 2), math.sqrt(1 - e) * math.cos(E / 2))
        return replace(self.spec, nu0_rad=math.remainder(nu, 2.0 * math.pi))

    def rv(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        a, e = self.spec.a_m, self.spec.e
        M = self.M0 + self.n_rad_s * t
        E = M.copy() if e > 0 else M
        if e > 0:
            for _ in range(30):
                dE = (E - e * np.sin(E) - M) / (1.0 - e * np.cos(E))
                E = E - dE
                if np.all(np.abs(dE) < 1e-13):
                    break
        cE, sE = np.cos(E), np.sin(E)
        x = a * (cE - e)
        y = a * math.sqrt(1 - e * e) * sE
        rdot = math.sqrt(self.mu * a) / (a * (1 - e * cE))
        vx = -rdot * sE
        vy = rdot * math.sqrt(1 - e * e) * cE
        r = x[..., None] * self._P + y[..., None] * self._Q
        v = vx[..., None] * self._P + vy[..., None] * self._Q
        return r, v


class TLEOrbit:
    """SGP4 propagation of a two-line element set through the ``sgp4`` package.

    Output is TEME, used as this project's ECI (module docstring). ``epoch`` is the UTC instant
    of mission t = 0 (not the TLE's own epoch). Raises ``ValueError`` on a bad TLE or an SGP4
    error code (e.g. decayed orbit) at any requested time.
    """

    def __init__(self, line1: str, line2: str, epoch: _dt.datetime):
        from sgp4.api import Satrec

        self.sat = Satrec.twoline2rv(line1.rstrip(), line2.rstrip())
        if self.sat.error:
            raise ValueError(f"TLE rejected by sgp4 (error {self.sat.error})")
        self.epoch = _as_utc(epoch)
        self.lines = (line1, line2)
        self.n_rad_s = self.sat.no_kozai / 60.0

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.n_rad_s

    def rv(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        jd0, fr = julian_date(self.epoch, t)
        fr1 = np.atleast_1d(fr).astype(float)
        err, r, v = self.sat.sgp4_array(np.full(fr1.shape, jd0), fr1)
        if np.any(err != 0):
            k = int(np.argmax(err != 0))
            raise ValueError(f"SGP4 error code {int(err[k])} at t = {np.atleast_1d(t)[k]} s")
        r = r * 1e3
        v = v * 1e3
        if t.ndim == 0:
            return r[0], v[0]
        return r.reshape(t.shape + (3,)), v.reshape(t.shape + (3,))


def make_orbit(orbit, epoch: _dt.datetime):
    """An orbit object from an :class:`OrbitSpec`, a ``(line1, line2)`` TLE, or an orbit object."""
    if isinstance(orbit, OrbitSpec):
        return KeplerOrbit(orbit)
    if isinstance(orbit, (tuple, list)) and len(orbit) == 2 and all(isinstance(x, str) for x in orbit):
        return TLEOrbit(orbit[0], orbit[1], epoch)
    if hasattr(orbit, "rv"):
        return orbit
    raise ValueError(f"orbit must be an OrbitSpec, a (line1, line2) TLE or have rv(); got {orbit!r}")


# --- Earth rotation ----------------------------------------------------------------------------
def gmst_rad(epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """Greenwich mean sidereal time (rad, in [0, 2 pi)), IAU 1982, UT1 taken = UTC."""
    jd0, fr = julian_date(epoch, t_s)
    T = ((jd0 - 2451545.0) + fr) / 36525.0
    gmst_s = (67310.54841 + (876600.0 * 3600.0 + 8640184.812866) * T
              + 0.093104 * T * T - 6.2e-6 * T ** 3)
    return np.mod(gmst_s, 86400.0) * (2.0 * math.pi / 86400.0)


def _rot3(theta: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R3(theta) v`` (frame rotation about z), broadcasting ``theta`` (...) with ``v`` (..., 3)."""
    c, s = np.cos(theta), np.sin(theta)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * y, -s * x + c * y, z * np.ones_like(c)], axis=-1)


def eci_to_ecef(v_I: np.ndarray, gmst: np.ndarray) -> np.ndarray:
    """ECI (of date) -> Earth-fixed: ``R3(GMST)``; no polar motion, no nutation (module doc)."""
    return _rot3(np.asarray(gmst), np.asarray(v_I, dtype=float))


def ecef_to_eci(v_E: np.ndarray, gmst: np.ndarray) -> np.ndarray:
    """Earth-fixed -> ECI: ``R3(-GMST)``."""
    return _rot3(-np.asarray(gmst), np.asarray(v_E, dtype=float))


# --- sun -------------------------------------------------------------------------------------
def sun_position(epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """Geocentric sun position (m, ECI of date), Astronomical Almanac low-precision formula.

    Accuracy 0.01 deg in direction (1950-2050). Shape ``(3,)`` or ``(N, 3)``.
    """
    jd0, fr = julian_date(epoch, t_s)
    n = (jd0 - 2451545.0) + fr
    L = np.deg2rad(np.mod(280.460 + 0.9856474 * n, 360.0))
    g = np.deg2rad(np.mod(357.528 + 0.9856003 * n, 360.0))
    lam = L + np.deg2rad(1.915 * np.sin(g) + 0.020 * np.sin(2 * g))
    eps = np.deg2rad(23.439 - 4.0e-7 * n)
    R = (1.00014 - 0.01671 * np.cos(g) - 0.00014 * np.cos(2 * g)) * AU_M
    return np.stack([R * np.cos(lam), R * np.cos(eps) * np.sin(lam),
                     R * np.sin(eps) * np.sin(lam)], axis=-1)


def sun_direction(epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """Unit sun vector (ECI). The ~8e-5 rad parallax of a LEO orbit is ignored."""
    s = sun_position(epoch, t_s)
    return s / np.linalg.norm(s, axis=-1, keepdims=True)


# --- geomagnetic field -----------------------------------------------------------------------
def _dipole(r_E: np.ndarray, m_hat_E: np.ndarray, M: float) -> np.ndarray:
    """``B = M / r^3 [3 (m.r_hat) r_hat - m]`` (T) for a dipole of strength ``M`` (T m^3)."""
    r = np.linalg.norm(r_E, axis=-1, keepdims=True)
    rh = r_E / r
    mr = np.sum(rh * m_hat_E, axis=-1, keepdims=True)
    return M / r ** 3 * (3.0 * mr * rh - m_hat_E)


def dipole_field(r_I: np.ndarray, M: float = M_EARTH_DIPOLE_T_M3) -> np.ndarray:
    """The paper's aligned dipole (moment along -z, strength M of Table 2): T, ECI.

    Axially symmetric, so no Earth rotation is needed. At the equator ``|B| = M / r^3``, at the
    poles ``2 M / r^3`` (eq. 16's B).
    """
    return _dipole(np.asarray(r_I, dtype=float), np.array([0.0, 0.0, -1.0]), M)


def _dipole_coeffs(epoch: _dt.datetime) -> np.ndarray:
    y = _decimal_year(epoch)
    a, b = np.array(_IGRF_DIPOLE[2025.0]), np.array(_IGRF_DIPOLE[2030.0])
    return a + (b - a) * (y - 2025.0) / 5.0


def tilted_dipole_field(r_I: np.ndarray, epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """IGRF-14 degree-1 (tilted, centred) dipole at ``epoch + t_s``: T, ECI.

    Moment direction in the Earth-fixed frame ``(g11, h11, g10)/B0`` (south-pointing),
    strength ``B0 a^3`` with ``a`` = 6371.2 km. Coefficients linear between 2025.0 and 2030.0.
    """
    g10, g11, h11 = _dipole_coeffs(epoch)
    B0 = math.sqrt(g10 * g10 + g11 * g11 + h11 * h11) * 1e-9
    m_hat = np.array([g11, h11, g10]) / (B0 * 1e9)
    gm = gmst_rad(epoch, t_s)
    r_E = eci_to_ecef(r_I, gm)
    return ecef_to_eci(_dipole(r_E, m_hat, B0 * _IGRF_REF_RADIUS_M ** 3), gm)


def igrf_field_ecef(r_E: np.ndarray, date: _dt.datetime, max_degree: int = 13) -> np.ndarray:
    """IGRF (ppigrf, degree 13) at Earth-fixed positions ``r_E`` (m): T, Earth-fixed.

    Geocentric spherical inputs (radius, colatitude, longitude) go straight to
    ``ppigrf.igrf_gc``; its (B_r, B_theta, B_phi) is turned back into Cartesian components.
    """
    import ppigrf  # heavy (pandas): imported only when the IGRF is used

    r_E = np.atleast_2d(np.asarray(r_E, dtype=float))
    rr = np.linalg.norm(r_E, axis=-1)
    theta = np.arccos(np.clip(r_E[:, 2] / rr, -1.0, 1.0))
    phi = np.arctan2(r_E[:, 1], r_E[:, 0])
    naive = _as_utc(date).replace(tzinfo=None)
    Br, Bt, Bp = ppigrf.igrf_gc(rr / 1e3, np.rad2deg(theta), np.rad2deg(phi), naive,
                                max_degree=max_degree)
    Br, Bt, Bp = (np.asarray(b).reshape(-1) * 1e-9 for b in (Br, Bt, Bp))
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    Bx = Br * st * cp + Bt * ct * cp - Bp * sp
    By = Br * st * sp + Bt * ct * sp + Bp * cp
    Bz = Br * ct - Bt * st
    return np.stack([Bx, By, Bz], axis=-1)


def igrf_field(r_I: np.ndarray, epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """IGRF at ECI positions ``r_I`` (m) at ``epoch + t_s``: T, ECI, ``(3,)`` or ``(N, 3)``.

    Direct evaluation (no grid); coefficients of the epoch's date. ~30 us per point.
    """
    r_I = np.asarray(r_I, dtype=float)
    t = np.broadcast_to(np.asarray(t_s, dtype=float), r_I.shape[:-1])
    gm = gmst_rad(epoch, t)
    r_E = eci_to_ecef(r_I, gm).reshape(-1, 3)
    out = np.empty_like(r_E)
    for s in range(0, r_E.shape[0], 2000):  # ppigrf builds (N, 390) matrices: keep N bounded
        out[s:s + 2000] = igrf_field_ecef(r_E[s:s + 2000], epoch)
    return ecef_to_eci(out.reshape(r_I.shape), gm)


FIELD_MODELS = ("igrf", "tilted-dipole", "dipole")
ECLIPSE_MODELS = ("conical", "cylindrical", "none")


def field_model(name: str, r_I: np.ndarray, epoch: _dt.datetime, t_s=0.0) -> np.ndarray:
    """The named field model (:data:`FIELD_MODELS`) at ECI positions: T, ECI."""
    if name == "igrf":
        return igrf_field(r_I, epoch, t_s)
    if name == "tilted-dipole":
        return tilted_dipole_field(r_I, epoch, t_s)
    if name == "dipole":
        return dipole_field(r_I)
    raise ValueError(f"unknown field model {name!r}; known: {', '.join(FIELD_MODELS)}")


# --- eclipse ---------------------------------------------------------------------------------
def eclipse_cylindrical(r_I: np.ndarray, sun_I: np.ndarray, R: float = R_EARTH) -> np.ndarray:
    """Cylindrical shadow: True where behind the Earth and within R of the Earth-sun line.

    ``r_I`` (m), ``sun_I`` unit (or any length: only its direction is used). Boolean ``()``/``(N,)``.
    """
    r_I = np.asarray(r_I, dtype=float)
    s = np.asarray(sun_I, dtype=float)
    s = s / np.linalg.norm(s, axis=-1, keepdims=True)
    along = np.sum(r_I * s, axis=-1)
    perp = np.linalg.norm(r_I - along[..., None] * s, axis=-1)
    return (along < 0.0) & (perp < R)


def lit_fraction_conical(r_I: np.ndarray, sun_pos_I: np.ndarray, R: float = R_EARTH,
                         R_sun: float = R_SUN_M) -> np.ndarray:
    """Visible fraction (0..1) of the solar disk: conical umbra/penumbra model.

    ``r_I`` spacecraft position (m), ``sun_pos_I`` geocentric sun position (m). The Earth and
    the sun are discs of apparent radii ``asin(R/|r|)`` and ``asin(R_sun/|d|)``; the hidden
    fraction is their overlap area (flat-disc approximation) over the sun disc's.
    """
    r = np.asarray(r_I, dtype=float)
    d = np.asarray(sun_pos_I, dtype=float) - r
    rn = np.linalg.norm(r, axis=-1)
    dn = np.linalg.norm(d, axis=-1)
    a_s = np.arcsin(np.clip(R_sun / dn, 0.0, 1.0))
    a_e = np.arcsin(np.clip(R / rn, 0.0, 1.0))
    cosc = np.sum(-r * d, axis=-1) / (rn * dn)
    c = np.arccos(np.clip(cosc, -1.0, 1.0))
    full = c >= a_s + a_e
    umbra = c <= a_e - a_s
    annular = c <= a_s - a_e
    cs = np.where(c > 0, c, 1e-30)
    x = np.clip((cs * cs + a_s * a_s - a_e * a_e) / (2 * cs * a_s), -1.0, 1.0)
    y = np.clip((cs * cs + a_e * a_e - a_s * a_s) / (2 * cs * a_e), -1.0, 1.0)
    prod = np.clip((-cs + a_s + a_e) * (cs + a_s - a_e) * (cs - a_s + a_e) * (cs + a_s + a_e),
                   0.0, None)
    area = a_s * a_s * np.arccos(x) + a_e * a_e * np.arccos(y) - 0.5 * np.sqrt(prod)
    lit = 1.0 - area / (math.pi * a_s * a_s)
    lit = np.where(annular, 1.0 - (a_e / a_s) ** 2, lit)
    lit = np.where(umbra, 0.0, lit)
    lit = np.where(full, 1.0, lit)
    return np.clip(lit, 0.0, 1.0)


# --- the bundle used by the simulator and onboard -------------------------------------------
@dataclass
class EnvState:
    """Environment at the requested times; shapes ``(3,)``/``()`` or ``(N, 3)``/``(N,)``."""

    r_I: np.ndarray       # position, m, ECI
    v_I: np.ndarray       # velocity, m/s, ECI
    sun_I: np.ndarray     # unit sun vector, ECI
    mag_I: np.ndarray     # geomagnetic field, T, ECI
    lit: np.ndarray       # visible fraction of the solar disk, 0..1
    eclipse: np.ndarray   # bool, lit < 0.5 (module docstring)


class Environment:
    """Orbit + sun + field + eclipse at mission times from a UTC epoch (module docstring).

    Parameters
    ----------
    epoch : UTC datetime of mission t = 0.
    orbit : :class:`OrbitSpec` (Keplerian), ``(line1, line2)`` (SGP4), or an object with ``rv``.
    field : one of :data:`FIELD_MODELS`.
    eclipse : one of :data:`ECLIPSE_MODELS` (``"none"``: always lit).
    igrf_grid_s : node spacing (s) of the IGRF interpolation grid (1 s: error < 0.1 nT).
    """

    _BLOCK_NODES = 600

    def __init__(self, epoch: _dt.datetime, orbit=None, field: str = "igrf",
                 eclipse: str = "conical", igrf_grid_s: float = 1.0):
        from ads.config import ORBIT_TABLE1

        if field not in FIELD_MODELS:
            raise ValueError(f"unknown field model {field!r}; known: {', '.join(FIELD_MODELS)}")
        if eclipse not in ECLIPSE_MODELS:
            raise ValueError(f"unknown eclipse model {eclipse!r}; known: {', '.join(ECLIPSE_MODELS)}")
        self.epoch = _as_utc(epoch)
        self.orbit = make_orbit(ORBIT_TABLE1 if orbit is None else orbit, self.epoch)
        self.field = field
        self.eclipse_model = eclipse
        self.igrf_grid_s = float(igrf_grid_s)
        self._blocks: OrderedDict[int, np.ndarray] = OrderedDict()

    def _igrf_block(self, b: int) -> np.ndarray:
        if b in self._blocks:
            self._blocks.move_to_end(b)
            return self._blocks[b]
        tn = (b * self._BLOCK_NODES + np.arange(self._BLOCK_NODES + 1)) * self.igrf_grid_s
        r, _ = self.orbit.rv(tn)
        B = igrf_field(r, self.epoch, tn)
        self._blocks[b] = B
        while len(self._blocks) > 8:
            self._blocks.popitem(last=False)
        return B

    def _igrf_interp(self, t: np.ndarray) -> np.ndarray:
        u = t / self.igrf_grid_s
        i = np.floor(u).astype(np.int64)
        f = (u - i)[:, None]
        out = np.empty((t.shape[0], 3))
        blk = np.floor_divide(i, self._BLOCK_NODES)
        for b in np.unique(blk):
            m = blk == b
            B = self._igrf_block(int(b))
            j = i[m] - b * self._BLOCK_NODES
            out[m] = B[j] * (1.0 - f[m]) + B[j + 1] * f[m]
        return out

    def mag(self, t_s, r_I: np.ndarray | None = None) -> np.ndarray:
        """Field (T, ECI) at mission times ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        if self.field == "igrf":
            return self._igrf_interp(t.reshape(-1)).reshape(t.shape + (3,))
        if r_I is None:
            r_I, _ = self.orbit.rv(t)
        return field_model(self.field, r_I, self.epoch, t)

    def at(self, t_s) -> EnvState:
        t = np.asarray(t_s, dtype=float)
        r, v = self.orbit.rv(t)
        sun_pos = sun_position(self.epoch, t)
        sun = sun_pos / np.linalg.norm(sun_pos, axis=-1, keepdims=True)
        if self.eclipse_model == "conical":
            lit = lit_fraction_conical(r, sun_pos)
        elif self.eclipse_model == "cylindrical":
            lit = np.where(eclipse_cylindrical(r, sun), 0.0, 1.0)
        else:
            lit = np.ones(t.shape)
        return EnvState(r_I=r, v_I=v, sun_I=sun, mag_I=self.mag(t, r), lit=lit,
                        eclipse=lit < ECLIPSE_LIT_THRESHOLD)


class OnboardReference:
    """The reference vectors the filters need, from a UTC epoch, an orbit and a field model.

    ``OnboardReference(epoch_utc, orbit=ORBIT_TABLE1 | (line1, line2), field="igrf",
    eclipse="conical")``; ``at(t_s) -> (sun_I, mag_I, eclipse)`` (see the module docstring for
    shapes and units). Pure: mission time comes in as an argument.
    """

    def __init__(self, epoch: _dt.datetime, orbit=None, field: str = "igrf",
                 eclipse: str = "conical"):
        self.env = Environment(epoch, orbit, field=field, eclipse=eclipse)

    @property
    def epoch(self) -> _dt.datetime:
        return self.env.epoch

    def at(self, t_s):
        s = self.env.at(t_s)
        if np.ndim(s.eclipse) == 0:
            return s.sun_I, s.mag_I, bool(s.eclipse)
        return s.sun_I, s.mag_I, s.eclipse

    @classmethod
    def from_meta(cls, meta: dict) -> "OnboardReference":
        """Rebuild the reference a log was simulated with, from its ``#`` comment lines.

        Uses the keys ``epoch`` (ISO 8601 UTC), ``orbit`` (``a_m=... e=... inc_deg=...
        raan_deg=... argp_deg=... nu0_deg=...`` or ``tle``), ``tle1``/``tle2`` and ``field``,
        as written by ``ads simulate``.
        """
        epoch = parse_epoch(meta["epoch"])
        if meta.get("tle1") and meta.get("tle2"):
            orbit = (meta["tle1"], meta["tle2"])
        else:
            orbit = parse_orbit(meta.get("orbit", ""))
        return cls(epoch, orbit, field=meta.get("field", "igrf"),
                   eclipse=meta.get("eclipse_model", "conical"))


def parse_epoch(text: str) -> _dt.datetime:
    """ISO 8601 (``2025-03-20T12:00:00Z`` or with an offset) -> aware UTC datetime."""
    s = text.strip()
    if s.endswith("Z"):
        s = s[:-1] + "+00:00"
    return _as_utc(_dt.datetime.fromisoformat(s))


def format_orbit(spec: OrbitSpec) -> str:
    """``a_m=... e=... inc_deg=...`` (the form :func:`parse_orbit` reads)."""
    return (f"a_m={spec.a_m:.6f} e={spec.e!r} inc_deg={math.degrees(spec.inc_rad)!r} "
            f"raan_deg={math.degrees(spec.raan_rad)!r} argp_deg={math.degrees(spec.argp_rad)!r} "
            f"nu0_deg={math.degrees(spec.nu0_rad)!r}")


def parse_orbit(text: str) -> OrbitSpec:
    """Inverse of :func:`format_orbit`; an empty string gives Table 1's orbit."""
    from ads.config import ORBIT_TABLE1

    if not text.strip():
        return ORBIT_TABLE1
    kv = dict(p.split("=", 1) for p in text.split())
    d = math.radians
    return OrbitSpec(a_m=float(kv["a_m"]), e=float(kv.get("e", 0.0)),
                     inc_rad=d(float(kv["inc_deg"])), raan_rad=d(float(kv.get("raan_deg", 0.0))),
                     argp_rad=d(float(kv.get("argp_deg", 0.0))),
                     nu0_rad=d(float(kv.get("nu0_deg", 0.0))))
