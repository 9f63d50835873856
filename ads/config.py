"""The one configuration of spacecraft, orbit and sensor grades, with the reason for each number.

The paper (PAPER.md) gives no sensor noise; the defaults below are taken from datasheets of parts
that fly on CubeSats, chosen as a CubeSat team would for a first design, and kept here so that the
simulator, the filters' default tuning, the drivers' scaling and the studies all read one place.
All values SI; the field names carry the unit where it is not obvious.

Gyro noise model (IEEE Std 952 terms): rate = omega + bias + ARW white noise; the bias moves by a
random walk (RRW). A datasheet gives the bias *instability* B (Allan deviation floor) rather than
the RRW coefficient K; we convert with the Allan-deviation slope of a random walk,
``sigma_A(T) = K sqrt(T / 3)``, set equal to B at ``T = BIAS_CORR_TIME_S``, i.e.
``K = B sqrt(3 / T)``. This is a conservative (pessimistic) random walk for 1000 s runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

DEG = math.pi / 180.0
ARCSEC = DEG / 3600.0
DEG_PER_SQRT_H = DEG / 60.0          # 1 deg/sqrt(h) in rad/sqrt(s)
DEG_PER_H = DEG / 3600.0             # 1 deg/h in rad/s
NT = 1e-9                            # 1 nT in T

BIAS_CORR_TIME_S = 1000.0


def rrw_from_bias_instability(b_rad_s: float, t_s: float = BIAS_CORR_TIME_S) -> float:
    """Rate random walk K (rad/s^1.5) whose Allan deviation reaches ``b_rad_s`` at ``t_s``."""
    return b_rad_s * math.sqrt(3.0 / t_s)


def bias_instability_from_rrw(k_rad_s_sqrt_s: float, t_s: float = BIAS_CORR_TIME_S) -> float:
    """The inverse of :func:`rrw_from_bias_instability`: the ``bias_instability_rad_s`` a
    :class:`GyroSpec` needs so that its ``rrw_rad_s_sqrt_s`` is ``k_rad_s_sqrt_s`` (a gyro
    described by its measured RRW, e.g. from an Allan fit, rather than by a datasheet floor)."""
    return k_rad_s_sqrt_s * math.sqrt(t_s / 3.0)


@dataclass(frozen=True)
class GyroSpec:
    """Rate gyro (3 axes, body-aligned unless the driver's mounting says otherwise)."""

    name: str
    arw_rad_sqrt_s: float          # angle random walk, rad/sqrt(s) (white rate noise PSD^0.5)
    bias_instability_rad_s: float  # Allan deviation floor, rad/s
    bias_init_sigma_rad_s: float   # 1-sigma turn-on bias per axis, rad/s
    rate_hz: float = 20.0
    range_rad_s: float = 2000 * DEG

    @property
    def rrw_rad_s_sqrt_s(self) -> float:
        """Bias random walk coefficient, rad/s^1.5 (see module docstring)."""
        return rrw_from_bias_instability(self.bias_instability_rad_s)

    def white_sigma_rad_s(self, rate_hz: float | None = None) -> float:
        """1-sigma white noise of one sample at ``rate_hz`` (ARW * sqrt(rate)), rad/s."""
        return self.arw_rad_sqrt_s * math.sqrt(rate_hz or self.rate_hz)


@dataclass(frozen=True)
class MagSpec:
    """Three-axis magnetometer."""

    name: str
    noise_T: float                 # 1-sigma white noise per axis per sample, T
    bias_sigma_T: float            # 1-sigma residual hard-iron bias per axis after calibration, T
    rate_hz: float = 10.0
    range_T: float = 800e-6


@dataclass(frozen=True)
class SunSpec:
    """Sun sensor heads, one per body face listed in ``faces_B``.

    Each head sees the sun when it is within ``fov_half_angle_rad`` of its boresight (the face's
    outward normal) and the spacecraft is not in eclipse; a face missing from the list leaves a
    blind zone (the paper's Fig. 5).
    """

    name: str
    noise_rad: float               # 1-sigma angular noise per axis, rad
    fov_half_angle_rad: float
    faces_B: tuple = ((1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
    rate_hz: float = 10.0

    @property
    def boresights_B(self) -> np.ndarray:
        return np.asarray(self.faces_B, dtype=float)


@dataclass(frozen=True)
class SensorSuite:
    gyro: GyroSpec
    mag: MagSpec
    sun: SunSpec


# --- Parts --------------------------------------------------------------------------------
# Analog Devices ADIS16460 (industrial MEMS IMU, flown on several CubeSats): ARW 0.12 deg/sqrt(h),
# in-run bias stability 8 deg/h. Turn-on bias after factory calibration: 0.05 deg/s 1-sigma.
GYRO_DEFAULT = GyroSpec(
    name="industrial MEMS (ADIS16460 class)",
    arw_rad_sqrt_s=0.12 * DEG_PER_SQRT_H,
    bias_instability_rad_s=8.0 * DEG_PER_H,
    bias_init_sigma_rad_s=0.05 * DEG,
)
# Low-cost consumer MEMS (MPU-9250 / BMI160 class), ten times worse in ARW and bias instability,
# as asked for the comparison of issue 2; turn-on bias 0.5 deg/s.
GYRO_LOW_COST = GyroSpec(
    name="low-cost MEMS (x10 ARW and bias instability)",
    arw_rad_sqrt_s=1.2 * DEG_PER_SQRT_H,
    bias_instability_rad_s=80.0 * DEG_PER_H,
    bias_init_sigma_rad_s=0.5 * DEG,
)
# Tactical-grade MEMS (Sensonor STIM210 class): ARW 0.15 deg/sqrt(h), bias instability 0.5 deg/h.
GYRO_TACTICAL = GyroSpec(
    name="tactical MEMS (STIM210 class)",
    arw_rad_sqrt_s=0.15 * DEG_PER_SQRT_H,
    bias_instability_rad_s=0.5 * DEG_PER_H,
    bias_init_sigma_rad_s=0.01 * DEG,
)
# PNI RM3100 class magneto-inductive magnetometer: ~15 nT noise at 200 cycle counts; we take
# 50 nT per sample (faster cycle count at 10 Hz plus spacecraft noise) and a 200 nT residual
# hard-iron bias after on-orbit calibration.
MAG_DEFAULT = MagSpec(name="RM3100 class", noise_T=50 * NT, bias_sigma_T=200 * NT)
# NewSpace NanoSSOC-A60 class fine sun sensor: FOV +-60 deg, accuracy < 0.5 deg (3-sigma) ->
# 0.2 deg 1-sigma per axis. Five heads (no head on the -X end face): blind zone around -X.
SUN_DEFAULT = SunSpec(name="NanoSSOC-A60 class", noise_rad=0.2 * DEG, fov_half_angle_rad=60 * DEG)

SUITE_DEFAULT = SensorSuite(GYRO_DEFAULT, MAG_DEFAULT, SUN_DEFAULT)
SUITE_LOW_COST = SensorSuite(GYRO_LOW_COST, MAG_DEFAULT, SUN_DEFAULT)
SUITE_TACTICAL = SensorSuite(GYRO_TACTICAL, MAG_DEFAULT, SUN_DEFAULT)

GRADES: dict[str, SensorSuite] = {
    "default": SUITE_DEFAULT,
    "low-cost": SUITE_LOW_COST,
    "tactical": SUITE_TACTICAL,
}


def suite(grade: str = "default", **rates_hz: float) -> SensorSuite:
    """The named grade, optionally with other sample rates: ``suite(gyro=10, mag=1, sun=1)``."""
    try:
        s = GRADES[grade]
    except KeyError:
        raise ValueError(f"unknown sensor grade {grade!r}; known: {', '.join(GRADES)}") from None
    if rates_hz:
        unknown = set(rates_hz) - {"gyro", "mag", "sun"}
        if unknown:
            raise ValueError(f"unknown sensor(s) {sorted(unknown)} in rates")
        s = SensorSuite(
            replace(s.gyro, rate_hz=rates_hz.get("gyro", s.gyro.rate_hz)),
            replace(s.mag, rate_hz=rates_hz.get("mag", s.mag.rate_hz)),
            replace(s.sun, rate_hz=rates_hz.get("sun", s.sun.rate_hz)),
        )
    return s


# --- Spacecraft and orbit (paper eq. 9, Tables 1-2) ----------------------------------------
@dataclass(frozen=True)
class SpacecraftSpec:
    """SNUSAT-1: 2U (10 x 10 x 20 cm), about 2 kg. J from eq. (9), products of inertia neglected.

    ``Ix`` is the smallest moment, so body x is the long (20 cm) axis; ``size_m`` follows.
    ``J_kg_m2``: the three principal moments (body axes principal), or the full symmetric 3x3
    tensor in body axes (kg m^2) as nested tuples (products of inertia allowed).
    ``residual_dipole_A_m2``: the residual magnetic dipole, A m^2 (Table 2's D = 1e-2): the truth
    simulator draws a dipole of this magnitude in a random body direction per run; the filters
    that estimate the dipole take it as their 1-sigma prior per axis (``FilterTuning
    .dipole_sigma_A_m2``, conservative by sqrt(3)).
    """

    J_kg_m2: tuple = (0.003, 0.007, 0.008)
    mass_kg: float = 2.0
    size_m: tuple = (0.20, 0.10, 0.10)
    residual_dipole_A_m2: float = 1e-2

    @property
    def J(self) -> np.ndarray:
        """The inertia tensor, (3, 3) kg m^2, body axes."""
        J = np.asarray(self.J_kg_m2, dtype=float)
        return np.diag(J) if J.shape == (3,) else J.reshape(3, 3)

    @property
    def J_min_kg_m2(self) -> float:
        """The smallest principal moment (kg m^2)."""
        J = np.asarray(self.J_kg_m2, dtype=float)
        return float(J.min()) if J.shape == (3,) else float(np.linalg.eigvalsh(J.reshape(3, 3)).min())

    @property
    def is_principal(self) -> bool:
        """True when the body axes are principal axes (J diagonal)."""
        J = self.J
        return bool(np.all(J == np.diag(np.diag(J))))

    def check(self) -> None:
        """Raise ``ValueError`` unless the description is physical (:func:`check_inertia`)."""
        check_inertia(self.J_kg_m2)
        for name, v in (("mass_kg", self.mass_kg), ("residual_dipole_A_m2",
                                                      self.residual_dipole_A_m2)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.mass_kg <= 0.0:
            raise ValueError(f"mass_kg must be > 0, got {self.mass_kg!r}")
        size = np.asarray(self.size_m, dtype=float)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0.0):
            raise ValueError(f"size_m must be three lengths > 0 (m), got {list(self.size_m)}")


def check_inertia(J_kg_m2) -> np.ndarray:
    """The (3, 3) inertia tensor of ``J_kg_m2`` (three principal moments or a 3x3 array, kg m^2),
    checked physical; ``ValueError`` naming the failed condition otherwise.

    A rigid body's tensor is symmetric and positive definite, and its principal moments obey
    the triangle inequalities ``I_a + I_b >= I_c`` (each moment is an integral of the squared
    distance to its axis, and ``x^2 + y^2 <= (x^2 + z^2) + (y^2 + z^2)``). Tolerances are
    relative to the largest moment (1e-9).
    """
    try:
        J = np.asarray(J_kg_m2, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"must be 3 numbers or a 3x3 array of numbers, got {J_kg_m2!r}") from None
    if J.shape == (3,):
        J = np.diag(J)
    if J.shape != (3, 3):
        raise ValueError(f"must be 3 principal moments or a 3x3 array, got shape {J.shape}")
    if not np.all(np.isfinite(J)):
        raise ValueError("must be finite")
    scale = float(np.abs(J).max())
    if scale == 0.0:
        raise ValueError("is zero")
    tol = 1e-9 * scale
    asym = float(np.abs(J - J.T).max())
    if asym > tol:
        i, j = np.unravel_index(int(np.argmax(np.abs(J - J.T))), J.shape)
        raise ValueError(f"is not symmetric: J[{i}][{j}] = {J[i, j]:g} but J[{j}][{i}] = "
                         f"{J[j, i]:g}")
    J = 0.5 * (J + J.T)
    ev = np.linalg.eigvalsh(J)
    if ev.min() <= tol:
        raise ValueError(f"is not positive definite: principal moments "
                         f"{', '.join(f'{e:.6g}' for e in ev)} kg m^2")
    a, b, c = ev            # ascending: the binding inequality is a + b >= c
    if a + b < c - tol:
        raise ValueError(f"breaks the triangle inequality of a rigid body: principal moments "
                         f"{a:.6g} + {b:.6g} < {c:.6g} kg m^2")
    return J


SNUSAT1 = SpacecraftSpec()


@dataclass(frozen=True)
class OrbitSpec:
    """Table 1: semi-major axis 6728.137 km (350 km altitude, not the 380 km the table also
    states: PAPER.md), inclination 98.6 deg, circular."""

    a_m: float = 6728.137e3
    e: float = 0.0
    inc_rad: float = 98.6 * DEG
    raan_rad: float = 0.0
    argp_rad: float = 0.0
    nu0_rad: float = 0.0


ORBIT_TABLE1 = OrbitSpec()

MU_EARTH = 3.986004418e14   # m^3/s^2 (Table 2 rounds to 3.99e14; we use WGS-84's value)
R_EARTH = 6378.137e3        # m, WGS-84 equatorial radius
