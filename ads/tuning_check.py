"""Does the tuning fit the data? The normalised innovation squared (NIS) against its chi-square band.

A filter whose noise specs match its sensors has innovations whose NIS ``nu^T S^-1 nu`` is
chi-square distributed with the measurement's degrees of freedom (Bar-Shalom, Li & Kirubarajan,
*Estimation with Applications to Tracking and Navigation*, sec. 5.4.2: the time-average NIS
test). The mean of ``N`` independent values of a ``d``-dof measurement then lies, with
probability ``1 - alpha``, inside ``[chi2_{alpha/2}(N d) / N, chi2_{1-alpha/2}(N d) / N]``.
A mean above the band says the innovations are larger than the filter thinks (noise specs or
Q_dy too small: an overconfident filter); below it, smaller (specs too large: a sluggish one).

:func:`check_nis` splits a run's per-step NIS (the estimate row's ``nis``: of the last
measurement fused that step) by the sensor that produced it, in consecutive windows of
``window`` values per sensor, and flags a sensor when at least ``min_fraction`` of its windows
lie outside the band (one window of a consistent filter falls outside with probability
``alpha``; 1 % by default). The band is widened to at least a factor ``ratio`` (2) either side
of the expected mean ``d``: a filter whose data are a little better or worse than its specs
(overlapping sun heads averaged, a gate that trims the tail, the consider approximation) is not
what this check is for; specs 3x off move the NIS by 9x. Which sensor a step's NIS is from follows the one order of every
caller (gyro, then magnetometer, then sun): the sun when the row has a sun sample, else the
magnetometer, else the gyro-minus-dynamics update (eq. 7, 3 dof); a row with a gated
measurement is left out (its NIS may be of an earlier measurement). Vector measurements have
2 dof (the projected residual, ads.filters.equations).

Pure: arrays in, a :class:`TuningCheck` out. ``ads estimate`` prints its :meth:`lines`.

The rule of one window (its length :data:`WINDOW`, :func:`window_band`, :func:`window_verdict`)
is written here once: :func:`check_nis` applies it to a whole run, :class:`NisWindows` to a
stream one NIS at a time (the ground's tuning alarm, ``ground.alarms.TuningSignals``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ads.filters import ROW
from ads.filters.core import HAS_GYRO, HAS_MAG, HAS_SUN
from ads.filters.tuning import chi2_quantile

__all__ = ["SensorFit", "TuningCheck", "check_nis", "nis_band", "window_band", "window_verdict",
           "NisWindows", "WindowFit", "DOF", "WINDOW", "ALPHA", "RATIO",
           "SUGGEST_ALLAN", "SUGGEST_ADAPTIVE"]

#: degrees of freedom of each sensor's update
DOF = {"sun": 2, "mag": 2, "gyro": 3}
#: NIS values per window and sensor
WINDOW = 200
#: two-sided probability that one window of a consistent filter falls outside the chi-square band
ALPHA = 0.01
#: the band is at least ``[dof / RATIO, dof * RATIO]`` (module docstring)
RATIO = 2.0
#: what to do about a tuning that does not fit (``ads estimate`` and the ground's alarm)
SUGGEST_ALLAN = ("measure the gyro with `ads tune allan` on a static bench recording and put its "
                 "[sensors.gyro] lines in the configuration (docs/your-spacecraft.md)")
SUGGEST_ADAPTIVE = "run `ads estimate --adaptive` (noise levels estimated online from the data)"
_NIS = ROW.offset("nis")
_REJ = ROW.offset("rejected")
_MODE = ROW.offset("mode")


def nis_band(n: int, dof: int, alpha: float = 0.01) -> tuple[float, float]:
    """The two-sided ``1 - alpha`` band of the mean of ``n`` NIS values of ``dof`` dof."""
    k = n * dof
    return chi2_quantile(alpha / 2.0, k) / n, chi2_quantile(1.0 - alpha / 2.0, k) / n


@lru_cache(maxsize=64)
def window_band(n: int, dof: int, alpha: float = ALPHA, ratio: float = RATIO) -> tuple[float, float]:
    """The band a window's mean NIS is tested against: :func:`nis_band` widened to at least
    ``[dof / ratio, dof * ratio]`` (module docstring). Cached: the same few windows recur."""
    lo, hi = nis_band(n, dof, alpha)
    return min(lo, dof / ratio), max(hi, dof * ratio)


def window_verdict(mean_nis: float, band: tuple[float, float]) -> str:
    """``"overconfident"`` (mean above the band: innovations larger than the tuning expects),
    ``"underconfident"`` (below it) or ``"fits"``."""
    lo, hi = band
    if mean_nis > hi:
        return "overconfident"
    if mean_nis < lo:
        return "underconfident"
    return "fits"


@dataclass(frozen=True)
class WindowFit:
    """One complete window of one sensor's NIS: its mean, band and verdict, times in s."""

    sensor: str
    dof: int
    n: int
    mean_nis: float
    band: tuple
    verdict: str
    t0_s: float
    t1_s: float

    @property
    def over_band(self) -> float:
        """Mean NIS over the band's upper edge: > 1 is an overconfident window."""
        return self.mean_nis / self.band[1]

    @property
    def under_band(self) -> float:
        """The band's lower edge over the mean NIS: > 1 is an underconfident window."""
        return self.band[0] / self.mean_nis if self.mean_nis > 0.0 else math.inf


class NisWindows:
    """:func:`check_nis`'s windows over a stream: consecutive windows of ``window`` NIS values
    per sensor; :meth:`add` returns the :class:`WindowFit` of a window it completes.

    A sensor's window starts afresh when its dof changes or time goes back (a restart of the
    flight loop); :meth:`reset` forgets everything.
    """

    def __init__(self, window: int = WINDOW, alpha: float = ALPHA, ratio: float = RATIO):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window, self.alpha, self.ratio = int(window), float(alpha), float(ratio)
        self._acc: dict = {}        # sensor -> [dof, n, sum, t0, t_last]

    def reset(self) -> None:
        self._acc.clear()

    def add(self, sensor: str, dof: int, nis: float, t_s: float) -> WindowFit | None:
        """One NIS value (finite, of a fused measurement) of ``sensor`` at ``t_s``."""
        a = self._acc.get(sensor)
        if a is None or a[0] != dof or t_s < a[4]:
            a = self._acc[sensor] = [dof, 0, 0.0, t_s, t_s]
        a[1] += 1
        a[2] += nis
        a[4] = t_s
        if a[1] < self.window:
            return None
        mean = a[2] / a[1]
        band = window_band(self.window, dof, self.alpha, self.ratio)
        fit = WindowFit(sensor, dof, a[1], mean, band, window_verdict(mean, band), a[3], t_s)
        del self._acc[sensor]
        return fit


@dataclass
class SensorFit:
    """One sensor's NIS windows: how many, how many above / below the band, the mean NIS."""

    sensor: str
    dof: int
    windows: int
    above: int
    below: int
    mean_nis: float
    band: tuple
    worst_t_s: tuple = ()          # (start, end) of the window farthest outside, s
    verdict: str = "fits"          # or "overconfident" (NIS above the band), "underconfident"


@dataclass
class TuningCheck:
    """The result of :func:`check_nis`: one :class:`SensorFit` per sensor with enough data."""

    window: int
    alpha: float
    min_fraction: float
    sensors: list = field(default_factory=list)
    adaptive_available: bool = False

    @property
    def fits(self) -> bool:
        return all(s.verdict == "fits" for s in self.sensors)

    def as_dict(self) -> dict:
        return {"fits": self.fits, "window": self.window, "alpha": self.alpha,
                "sensors": {s.sensor: {"verdict": s.verdict, "dof": s.dof, "windows": s.windows,
                                       "above": s.above, "below": s.below,
                                       "mean_nis": s.mean_nis, "band": list(s.band),
                                       "worst_t_s": list(s.worst_t_s)}
                            for s in self.sensors}}

    def lines(self) -> list[str]:
        """Human-readable lines: one summary, and a warning per sensor that does not fit."""
        if not self.sensors:
            return [f"tuning check: too few fused measurements for a window of {self.window}"]
        out = []
        for s in self.sensors:
            lo, hi = s.band
            out.append(f"tuning check {s.sensor:<5} mean NIS {s.mean_nis:6.2f} (expected {s.dof}; "
                       f"band of a {self.window}-update window {lo:.2f}..{hi:.2f}): "
                       f"{s.above} of {s.windows} windows above, {s.below} below -> {s.verdict}")
        bad = [s for s in self.sensors if s.verdict != "fits"]
        for s in bad:
            t0, t1 = s.worst_t_s
            if s.verdict == "overconfident":
                why = ("the innovations are larger than the tuning expects: the noise specs "
                       "(or Q_dy) are too small for this data")
            else:
                why = ("the innovations are smaller than the tuning expects: the noise specs "
                       "are too large for this data")
            out.append(f"WARNING: the tuning does not fit the data: {s.sensor} NIS outside its "
                       f"band in "
                       f"{s.above + s.below} of {s.windows} windows (worst "
                       f"t = {t0:.0f}..{t1:.0f} s); {why}.")
        if bad:
            hint = SUGGEST_ALLAN + (f", or {SUGGEST_ADAPTIVE}" if self.adaptive_available else "")
            out.append(f"  suggestion: {hint}.")
        return out


def check_nis(has: np.ndarray, rows: np.ndarray, t_s: np.ndarray | None = None, *,
              window: int = WINDOW, alpha: float = ALPHA, min_fraction: float = 0.25,
              ratio: float = RATIO, adaptive_available: bool = False) -> TuningCheck:
    """The time-average NIS test of a run (module docstring).

    Parameters
    ----------
    has : (K,) int, the HAS_* flags of each input row (``ads.estimation.log_inputs``).
    rows : (K, ROW.size) estimate rows (``AttitudeFilter.run_log``).
    t_s : (K,) times, s (for the report of the worst window); None: row indices.
    window : NIS values per window and sensor.
    alpha : two-sided probability outside the band of one window of a consistent filter.
    min_fraction : a sensor is flagged when at least this fraction of its windows is outside.
    ratio : the band is at least ``[dof / ratio, dof * ratio]`` (module docstring).
    """
    has = np.asarray(has)
    rows = np.asarray(rows, dtype=float)
    t = np.arange(rows.shape[0], dtype=float) if t_s is None else np.asarray(t_s, dtype=float)
    nis = rows[:, _NIS]
    clean = np.isfinite(nis) & (rows[:, _REJ] == 0) & (rows[:, _MODE] != 0)
    sun = (has & HAS_SUN) != 0
    mag = ((has & HAS_MAG) != 0) & ~sun
    gyro = ((has & HAS_GYRO) != 0) & ~sun & ~((has & HAS_MAG) != 0)
    res = TuningCheck(window=int(window), alpha=alpha, min_fraction=min_fraction,
                      adaptive_available=adaptive_available)
    if window < 1:
        return res
    for name, m in (("gyro", gyro), ("mag", mag), ("sun", sun)):
        idx = np.flatnonzero(m & clean)
        nw = idx.size // window
        if nw == 0:
            continue
        dof = DOF[name]
        lo, hi = window_band(int(window), dof, alpha, ratio)
        v = nis[idx[:nw * window]].reshape(nw, window)
        means = v.mean(axis=1)
        above = int(np.sum(means > hi))
        below = int(np.sum(means < lo))
        # the window farthest outside, in log distance from the band
        dist = np.where(means > hi, np.log(means / hi), np.where(means < lo, np.log(lo / means), 0))
        w = int(np.argmax(dist))
        span = (float(t[idx[w * window]]), float(t[idx[w * window + window - 1]]))
        f = SensorFit(name, dof, nw, above, below, float(v.mean()), (lo, hi), span)
        if max(above, below) >= max(1, math.ceil(min_fraction * nw)):
            f.verdict = "overconfident" if above >= below else "underconfident"
        res.sensors.append(f)
    return res
