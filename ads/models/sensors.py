"""Sensor models: gyro, magnetometer and sun sensor heads, with parameters from :mod:`ads.config`.

Pure numpy. Noise is never drawn here from a global generator: each model has a ``draw(rng, k)``
that takes a caller's :class:`numpy.random.Generator` and returns the standard-normal block for
``k`` consecutive samples, laid out time-major (sample ``j``'s numbers are contiguous). Drawing
``k1`` then ``k2`` samples therefore consumes the generator exactly like drawing ``k1 + k2``:
the truth simulator draws in chunks, and its batched, single-run and streaming forms see the
same numbers for the same seed. ``measure(...)`` turns truth and such a block into readings and
broadcasts over a leading run axis.

Models
------
* Gyro (IEEE Std 952 rate model, paper eq. 6's ``omega_gy = omega + eps + w_gy``)::

      gyro_B[k] = clip(omega_B[k] + bias_B[k] + sigma_w * n_w[k], +-range)
      bias_B[k+1] = bias_B[k] + K sqrt(dt) * n_b[k]

  ``omega_B[k]`` is the true rate at the sample instant (the sensor's own low-pass filter is not
  modelled: at 2 deg/s it changes the reading by far less than the noise).
  ``sigma_w = ARW sqrt(rate)`` (white noise of one sample at the sample rate), ``K`` the rate
  random walk (from the bias instability, :mod:`ads.config`), turn-on bias ``N(0, sigma_b0^2)``
  drawn by the caller once per run.
* Magnetometer: ``mag_B = clip(C_bi mag_I + b_m + sigma_m n, +-range)``, constant hard-iron
  residual ``b_m ~ N(0, sigma_bm^2)`` per run.
* Sun sensor heads, one per face normal in ``SunSpec.faces_B`` (paper Fig. 5). Head ``h`` gives a
  reading when the sun is within its field-of-view half angle of its boresight and the spacecraft
  is lit (not in eclipse); the reading is the true body sun vector turned by a small random
  rotation of ``noise_rad`` 1-sigma per axis (perpendicular to the line of sight), renormalised.
  A direction no head sees is a blind zone: with the default five faces (no -X head) and a
  60 deg half angle, a square-ish region around -X reaching 30 deg from -X toward the side
  faces and 45 deg toward their edges: 8.8 % of the sky (tests/ads/test_models_sensors.py).
"""

from __future__ import annotations

import math

import numpy as np

from ads.config import GyroSpec, MagSpec, SunSpec
from ads.rotations import rotate_inverse

__all__ = ["GyroModel", "MagModel", "SunHeads", "combine_sun_heads"]


class GyroModel:
    """Rate gyro at ``rate_hz`` (see module docstring). Shapes: ``(..., K, 3)``."""

    def __init__(self, spec: GyroSpec, rate_hz: float | None = None):
        self.spec = spec
        self.rate_hz = float(rate_hz or spec.rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.sigma_white = spec.white_sigma_rad_s(self.rate_hz)
        self.sigma_step = spec.rrw_rad_s_sqrt_s * math.sqrt(self.dt_s)

    def turn_on_bias(self, rng: np.random.Generator) -> np.ndarray:
        """Turn-on bias (rad/s, body), ``(3,)``."""
        return self.spec.bias_init_sigma_rad_s * rng.standard_normal(3)

    @staticmethod
    def draw(rng: np.random.Generator, k: int) -> np.ndarray:
        """Standard normals for ``k`` samples: ``(k, 2, 3)`` = [white, bias step] per sample."""
        return rng.standard_normal((k, 2, 3))

    def measure(self, omega_B: np.ndarray, bias0_B: np.ndarray, z: np.ndarray):
        """Readings for one block.

        Parameters
        ----------
        omega_B : (..., K, 3) true rate at the sample times, rad/s.
        bias0_B : (..., 3) bias at the first sample of the block, rad/s.
        z : (..., K, 2, 3) from :meth:`draw`.

        Returns
        -------
        gyro_B (..., K, 3), bias_B (..., K, 3) true bias at each sample, bias_next (..., 3).
        """
        steps = self.sigma_step * z[..., 1, :]
        # Sequential sum starting from bias0 (cumsum adds in order): the same numbers whatever
        # the block boundaries, so chunked and whole-run simulations agree bit for bit.
        csum = np.cumsum(np.concatenate([bias0_B[..., None, :], steps], axis=-2), axis=-2)
        bias_B = csum[..., :-1, :]
        bias_next = csum[..., -1, :]
        r = self.spec.range_rad_s
        gyro_B = np.clip(omega_B + bias_B + self.sigma_white * z[..., 0, :], -r, r)
        return gyro_B, bias_B, bias_next


class MagModel:
    """Three-axis magnetometer (module docstring)."""

    def __init__(self, spec: MagSpec, rate_hz: float | None = None):
        self.spec = spec
        self.rate_hz = float(rate_hz or spec.rate_hz)

    def hard_iron(self, rng: np.random.Generator) -> np.ndarray:
        """Residual constant bias (T, body), ``(3,)``."""
        return self.spec.bias_sigma_T * rng.standard_normal(3)

    @staticmethod
    def draw(rng: np.random.Generator, k: int) -> np.ndarray:
        return rng.standard_normal((k, 3))

    def measure(self, mag_I: np.ndarray, q_ib: np.ndarray, bias_B: np.ndarray,
                z: np.ndarray) -> np.ndarray:
        """``mag_I`` (K, 3) T ECI; ``q_ib`` (..., K, 4); ``bias_B`` (..., 3); ``z`` (..., K, 3)."""
        truth_B = rotate_inverse(q_ib, mag_I)
        r = self.spec.range_T
        return np.clip(truth_B + bias_B[..., None, :] + self.spec.noise_T * z, -r, r)


class SunHeads:
    """The sun sensor heads on the body faces of ``spec.faces_B`` (module docstring)."""

    def __init__(self, spec: SunSpec, rate_hz: float | None = None, faces_B=None):
        self.spec = spec
        self.rate_hz = float(rate_hz or spec.rate_hz)
        b = np.asarray(spec.faces_B if faces_B is None else faces_B, dtype=float)
        self.boresights_B = b / np.linalg.norm(b, axis=-1, keepdims=True)
        self.n_heads = self.boresights_B.shape[0]
        self.cos_fov = math.cos(spec.fov_half_angle_rad)

    def draw(self, rng: np.random.Generator, k: int) -> np.ndarray:
        return rng.standard_normal((k, self.n_heads, 3))

    def visible(self, sun_B: np.ndarray) -> np.ndarray:
        """Which heads see the direction ``sun_B`` (..., 3) geometrically: (..., H) bool."""
        return np.einsum("...j,hj->...h", sun_B, self.boresights_B) >= self.cos_fov

    def measure(self, sun_I: np.ndarray, q_ib: np.ndarray, lit: np.ndarray, z: np.ndarray):
        """Per-head readings.

        Parameters
        ----------
        sun_I : (K, 3) unit sun vector, ECI.
        q_ib : (..., K, 4) true attitude.
        lit : (K,) bool, spacecraft lit and sun sensors usable.
        z : (..., K, H, 3) from :meth:`draw`.

        Returns
        -------
        heads_B : (..., K, H, 3) unit vectors, NaN where the head gives no output.
        valid : (..., K, H) bool.
        """
        s_B = rotate_inverse(q_ib, sun_I)                       # (..., K, 3)
        valid = self.visible(s_B) & np.asarray(lit, dtype=bool)[..., :, None]
        s = s_B[..., None, :]                                   # (..., K, 1, 3)
        n = self.spec.noise_rad * z
        n_perp = n - np.sum(n * s, axis=-1, keepdims=True) * s
        m = s + n_perp
        m = m / np.linalg.norm(m, axis=-1, keepdims=True)
        heads_B = np.where(valid[..., None], m, np.nan)
        return heads_B, valid


def combine_sun_heads(heads_B: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The one body sun vector of the CSV contract from the heads that see the sun.

    The equal-weight mean of the valid heads' unit vectors, renormalised (heads of one part
    number have equal noise, so equal weights are the least-squares combination to first
    order); NaN when no head sees the sun.

    Parameters
    ----------
    heads_B : (..., H, 3) per-head unit vectors, NaN for a head without output.
    valid : (..., H) bool, optional; default: the heads whose vector is finite.

    Returns
    -------
    (..., 3) unit vector or NaN.
    """
    heads_B = np.asarray(heads_B, dtype=float)
    if valid is None:
        valid = np.all(np.isfinite(heads_B), axis=-1)
    w = np.where(valid[..., None], heads_B, 0.0)
    s = np.sum(w, axis=-2)
    n = np.linalg.norm(s, axis=-1, keepdims=True)
    ok = np.any(valid, axis=-1)[..., None] & (n > 0)
    return np.where(ok, s / np.where(n > 0, n, 1.0), np.nan)
