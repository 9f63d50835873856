"""Allan deviation of a static gyro recording and its IEEE Std 952 noise terms.

IEEE Std 952-1997 (Annex C) reads a rate gyro's noise off the log-log plot of its Allan
deviation ``sigma(tau)``: each noise process has its own slope,

====================  =========================  ======================  ==================
term                  sigma(tau)                 slope                   read at
====================  =========================  ======================  ==================
angle random walk N   ``N / sqrt(tau)``          -1/2                    ``tau = 1 s``: N
bias instability B    ``sqrt(2 ln 2 / pi) B``    0 (the floor)           the minimum
                      ``~= 0.664 B``
rate random walk K    ``K sqrt(tau / 3)``        +1/2                    ``tau = 3 s``: K
====================  =========================  ======================  ==================

in the units of this project: N in rad/sqrt(s) (``arw_rad_sqrt_s``), K in rad/s^1.5
(``rrw_rad_s_sqrt_s``), B in rad/s.

The estimator is the *overlapping* Allan deviation (IEEE Std 1139; every start sample used):
with the integrated angle ``theta_k`` and cluster length ``m`` samples (``tau = m / f_s``),

    sigma^2(tau) = sum_k (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2 / (2 tau^2 (n - 2m))

The fit (:func:`fit_ieee952`): the -1/2 and +1/2 lines above, taken together. Their sum
``sigma^2 = N^2 / tau + K^2 tau / 3`` is fitted to the measured ``sigma^2`` by weighted least
squares on the relative error (each point weighted by the square root of its number of
independent clusters, ``T / tau``: the long-tau points, from few clusters, count less), with
both coefficients kept >= 0. Fitting the two lines jointly uses the whole curve, also where they
overlap; reading each off the single point of slope -1/2 or +1/2 depends on that one point, and
the +1/2 region is where a recording of hours has only a few clusters. (A constant third term
for the floor was tried: with a recording of hours it trades off against K and made K worse.)
The bias instability is read from the floor of the measured curve, ``B = min sigma / 0.664``
(IEEE 952 C.4: its flicker plateau). When the recording is too short to show a +1/2 slope (K
fitted 0), K is derived from B as ``ads.config`` does for a datasheet
(``K = B sqrt(3 / 1000 s)``) and the result says so (``rrw_from_floor``).

How well: a random walk's Allan deviation at long tau comes from few independent clusters, so K
is known only as well as the recording is long against the crossover ``tau_c = sqrt(3) N / K``.
On synthetic white noise plus a random walk (``tests/ads/test_allan.py``) N came back within
1 % and K within 5 % over 24 axes of 4 h at 50 Hz with ``tau_c`` near 2.6 s (N = 3e-4,
K = 2e-4); with N = 3e-4, K = 1e-4 (``tau_c`` near 5 s), 2 h at 20 Hz gave K from 0.30x to
1.04x over 24 axes.

Pure: arrays in, numbers out; :mod:`ads.commands.tune` reads files and draws the plot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ads.config import BIAS_CORR_TIME_S, rrw_from_bias_instability

__all__ = ["overlapping_adev", "log_taus", "AllanFit", "fit_ieee952", "FLOOR_FACTOR"]

#: sigma(tau) at the flicker floor over the bias instability B: sqrt(2 ln 2 / pi)
FLOOR_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)


def log_taus(n: int, rate_hz: float, per_decade: int = 10) -> np.ndarray:
    """Cluster times (s), ``per_decade`` log-spaced per decade from one sample to ``n / (3 f_s)``
    (below three clusters the deviation is not an estimate), rounded to whole samples."""
    m_max = max(1, n // 3)
    m = np.unique(np.round(np.logspace(0, math.log10(m_max), max(2, int(
        per_decade * math.log10(max(m_max, 10))) + 1))).astype(np.int64))
    return m[m >= 1] / float(rate_hz)


def overlapping_adev(rate: np.ndarray, rate_hz: float, taus: np.ndarray | None = None):
    """Overlapping Allan deviation of rate samples (module docstring).

    Parameters
    ----------
    rate : (n,) or (n, k) rate samples (rad/s) at a constant ``rate_hz``; columns are axes.
    taus : cluster times (s); rounded to whole samples; None: :func:`log_taus`.

    Returns
    -------
    ``(tau (M,), adev (M,) or (M, k), clusters (M,))``: the cluster times actually used (s),
    the deviation (rad/s) and the number of overlapping differences of each.
    """
    y = np.asarray(rate, dtype=float)
    one = y.ndim == 1
    y = y[:, None] if one else y
    n = y.shape[0]
    if n < 4:
        raise ValueError(f"need at least 4 samples for an Allan deviation, got {n}")
    if not np.all(np.isfinite(y)):
        raise ValueError("the rate samples must be finite (a static recording without gaps)")
    if taus is None:
        taus = log_taus(n, rate_hz)
    m = np.unique(np.round(np.asarray(taus, dtype=float) * rate_hz).astype(np.int64))
    m = m[(m >= 1) & (2 * m < n)]
    if m.size == 0:
        raise ValueError("no cluster time fits the recording")
    dt = 1.0 / rate_hz
    # theta_0 = 0, theta_k = dt * sum_{j<k} y_j; centred first (the mean cancels in the
    # difference, and centring keeps the cumulative sum small: no cancellation)
    theta = np.vstack([np.zeros((1, y.shape[1])), np.cumsum((y - y.mean(axis=0)) * dt, axis=0)])
    out = np.empty((m.size, y.shape[1]))
    for i, mm in enumerate(m):
        d = theta[2 * mm:] - 2.0 * theta[mm:-mm] + theta[:-2 * mm]
        tau = mm * dt
        out[i] = np.sqrt(np.sum(d * d, axis=0) / (2.0 * tau * tau * d.shape[0]))
    tau = m * dt
    return tau, (out[:, 0] if one else out), (n - 2 * m)


@dataclass(frozen=True)
class AllanFit:
    """The IEEE Std 952 terms of one axis (module docstring). SI: rad/sqrt(s), rad/s, rad/s^1.5."""

    arw_rad_sqrt_s: float
    bias_instability_rad_s: float
    rrw_rad_s_sqrt_s: float
    floor_tau_s: float          # where the measured deviation is least
    rrw_from_floor: bool        # True: no +1/2 slope in the data, K derived from B

    def model(self, tau) -> dict:
        """The fitted lines at ``tau`` (s): ``{"arw", "bias", "rrw", "sum"}`` of sigma (rad/s)."""
        tau = np.asarray(tau, dtype=float)
        arw = self.arw_rad_sqrt_s / np.sqrt(tau)
        rrw = self.rrw_rad_s_sqrt_s * np.sqrt(tau / 3.0)
        bias = np.full_like(tau, FLOOR_FACTOR * self.bias_instability_rad_s)
        return {"arw": arw, "bias": bias, "rrw": rrw,
                "sum": np.sqrt(arw ** 2 + (0.0 if self.rrw_from_floor else rrw ** 2))}


def fit_ieee952(tau: np.ndarray, adev: np.ndarray, clusters: np.ndarray | None = None,
                duration_s: float | None = None) -> AllanFit:
    """Fit ``N, K`` of ``sigma^2 = N^2/tau + K^2 tau/3`` (>= 0; module docstring) to one axis'
    deviation, and read B from its floor.

    ``clusters``: the number of differences behind each point (:func:`overlapping_adev`);
    ``duration_s``: the recording's length (weights ``sqrt(T / tau)``; default ``tau[-1] * 3``).
    """
    tau = np.asarray(tau, dtype=float)
    s2 = np.asarray(adev, dtype=float) ** 2
    ok = np.isfinite(s2) & (s2 > 0)
    tau, s2 = tau[ok], s2[ok]
    if tau.size < 3:
        raise ValueError("need at least 3 cluster times for the fit")
    T = duration_s if duration_s else 3.0 * tau[-1]
    w = np.sqrt(np.maximum(T / tau, 1.0)) / s2           # relative error, by cluster count
    A = np.column_stack([1.0 / tau, tau / 3.0]) * w[:, None]
    b = s2 * w
    best, best_r = np.zeros(2), math.inf
    for cols in ((0, 1), (0,), (1,)):                    # nonnegative least squares
        x, *_ = np.linalg.lstsq(A[:, cols], b, rcond=None)
        if np.any(x < 0):
            continue
        r = float(np.sum((A[:, cols] @ x - b) ** 2))
        if r < best_r:
            best = np.zeros(2)
            best[list(cols)] = x
            best_r = r
    N2, K2 = best
    i = int(np.argmin(s2))
    B = math.sqrt(s2[i]) / FLOOR_FACTOR
    from_floor = not K2 > 0.0
    K = rrw_from_bias_instability(B, BIAS_CORR_TIME_S) if from_floor else math.sqrt(K2)
    return AllanFit(arw_rad_sqrt_s=math.sqrt(N2), bias_instability_rad_s=B, rrw_rad_s_sqrt_s=K,
                    floor_tau_s=float(tau[i]), rrw_from_floor=from_floor)
