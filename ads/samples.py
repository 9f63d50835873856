"""Shared vocabulary: timestamped sensor samples, truth samples and estimates.

Every sample carries a time, a validity flag and its SI value in the body frame; every estimate
carries its covariance, innovation statistics and counts (STYLE habit 4). These types cross
package boundaries (drivers -> flight loop -> telemetry -> ground/replay); nothing else should
invent its own.

Units: s, rad/s (gyro), T (magnetometer), unit vector (sun). Frames: body ``_B``, ECI ``_I``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


@enum.unique
class SensorKind(enum.Enum):
    GYRO = "gyro"    # angular rate omega_BN_B, rad/s
    MAG = "mag"      # magnetic field mag_B, T
    SUN = "sun"      # sun direction sHat_B, unit vector


@dataclass(slots=True)
class Sample:
    """One sensor reading, already in SI units and in the body frame.

    ``t_s`` is the sensor's own timestamp in mission seconds (not the reader's wall time).
    ``valid`` is False for a reading the sensor itself flags unusable (a sun sensor with no sun
    in its field of view, a saturated magnetometer); ``value`` may then be NaN.
    ``sensor_id`` tells heads of one kind apart (sun sensors on several faces); ``seq`` is the
    sensor's frame counter (-1 when the transport has none).
    """

    kind: SensorKind
    t_s: float
    value: np.ndarray
    valid: bool = True
    sensor_id: int = 0
    seq: int = -1


@dataclass(slots=True)
class TruthSample:
    """What the truth simulator knows at ``t_s``: for tests, studies and the demo's scoring."""

    t_s: float
    q_ib: np.ndarray          # (4,) true attitude, body -> ECI, scalar first
    omega_B: np.ndarray       # (3,) true body rate, rad/s
    eclipse: bool             # spacecraft in Earth's shadow
    sun_I: np.ndarray         # (3,) unit sun direction, ECI
    mag_I: np.ndarray         # (3,) magnetic field, ECI, T
    bias_B: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # true gyro bias, rad/s
    tau_B: np.ndarray = field(default_factory=lambda: np.zeros(3))  # disturbance torque, N m


@dataclass(slots=True)
class Estimate:
    """The filter's output after one step.

    ``P`` is the error-state covariance (6x6 or 9x9, blocks ATT, BIAS[, DOMEGA]) in the body-
    frame multiplicative convention of :mod:`ads.rotations`. ``domega_B`` is NaN when the filter
    has no dynamics state. ``mode`` is the filter's mode name (``"sun"`` or ``"eclipse"`` for the
    hybrid; see each filter's docstring). ``nis`` is the normalised innovation squared of the
    last fused measurement (NaN if none this step) with ``nis_dof`` degrees of freedom.
    """

    t_s: float
    q_ib: np.ndarray
    omega_B: np.ndarray
    bias_B: np.ndarray
    domega_B: np.ndarray
    P: np.ndarray
    mode: str
    nis: float = float("nan")
    nis_dof: int = 0
    rejected: int = 0          # measurements gated out this step
    fused: int = 0             # measurements fused this step

    @property
    def sigma_att(self) -> np.ndarray:
        """1-sigma attitude error per body axis (rad)."""
        return np.sqrt(np.diag(self.P)[:3])
